"""Hydra callbacks (configured under ``hydra.callbacks`` in conf/config.yaml)."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

log = logging.getLogger("dwell.sweep")


class RunCheck(Callback):
    """Validate a run before Hydra creates its run or sweep directory under
    ``paths.outputs`` (listed first in ``hydra.callbacks``): a bad value is then one line
    and exit 2, as ``pipeline.__main__`` reports a config error, not a traceback from
    ``mkdir``, and nothing is left behind. A single run is planned whole here
    (``runner.plan``: every stage config), so that a config error exits before Hydra's job
    machinery (copies of the config, YAML files, logging); its job takes that plan
    (``runner.PLANNED``, by run dir) instead of validating again. A sweep's top-level keys
    are checked here and each job plans itself. Hydra turns an exception raised in a
    callback into a warning, so the check exits itself (any other error is raised again
    by the job)."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        from pipeline import fastrun, runner
        from pipeline.stage import registry

        fastrun.keep(config)  # before ${now:...} is resolved
        run_dir = os.path.abspath(str(config.hydra.run.dir))  # as Hydra's run_job makes it
        with runner.exit_on_config_error():
            runner.PLANNED[run_dir] = runner.plan(config, registry())

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from pipeline.config import validate_run
        from pipeline.runner import exit_on_config_error
        from pipeline.stage import registry

        with exit_on_config_error():
            validate_run(config, registry(), ignore=("hydra",))


class RunDirGuard(Callback):
    """Note which directories on the way to the run dir exist before Hydra creates it, so
    that a run rejected by validation removes only what it created itself
    (:func:`pipeline.runner.remove_run_dir`): never a user's pre-created
    ``paths.outputs`` or a mount point."""

    existed: set[Path] = set()

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        from pipeline.runner import existing_dirs

        RunDirGuard.existed = existing_dirs(Path(config.hydra.run.dir))


class TrackingSetup(Callback):
    """Open the sweep's parent run before the jobs of a multirun start (they nest their
    invocation runs under it) and close it, with the sweep summary, at the end."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from pipeline.config import validate
        from pipeline.errors import ConfigError
        from pipeline.tracking import TrackingConfig, open_sweep

        try:
            cfg = validate(TrackingConfig, config.get("tracking", {}), "tracking")
        except ConfigError:
            return  # every job reports it
        overrides = list(config.hydra.overrides.task)
        open_sweep(cfg, Path(config.paths.outputs), config.hydra.runtime.choices.experiment,
                   Path(config.hydra.sweep.dir), overrides)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from pipeline import sweep
        from pipeline.tracking import close_sweep

        sweep_dir = Path(config.hydra.sweep.dir)
        artifacts = [p for p in (sweep_dir / sweep.SUMMARY, sweep_dir / "sweep_summary.png") if p.is_file()]
        close_sweep(sweep_dir, SweepSummary.exit_code != 0, artifacts)


class SweepSummary(Callback):
    """At the end of a multirun, write ``sweep_summary.csv`` (one row per job: status,
    overrides, stage metrics; a failed job's row has its error line) and
    ``sweep_summary.png`` (``sweep.metrics`` against ``sweep.x``, finished jobs).
    ``exit_code`` becomes the worst exit code of the jobs (the sweep's exit status)."""

    exit_code = 0

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from pipeline import sweep

        sweep_dir = Path(config.hydra.sweep.dir)
        df = sweep.collect(sweep_dir)
        if df.empty:
            return
        df.to_csv(sweep_dir / sweep.SUMMARY, index=False)
        done = df[df["status"] == "ok"]
        metrics = list(config.sweep.metrics or sweep.default_metrics(done))
        png = sweep.plot(done, metrics, config.sweep.x, sweep_dir / "sweep_summary") if len(done) else None
        print(f"sweep summary: {sweep_dir / sweep.SUMMARY}" + (f", plot: {png}" if png else ""), flush=True)
        failed = df[df["status"] != "ok"]
        if len(failed):
            log.warning("%d of %d jobs did not finish (see the status and error columns)",
                        len(failed), len(df))
            SweepSummary.exit_code = int(failed["exit_code"].fillna(1).max())
