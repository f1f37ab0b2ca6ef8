"""``dwell [key=value ...]`` (or ``python -m pipeline``): run ``target`` (default: the
full report). ``dwell --help`` lists the stages, the main keys and the presets.

The runner, the stages and the tracker are imported when a run needs them, so that
``--cfg`` and ``--help`` start as fast as Hydra itself; a command line run before is
answered without importing Hydra at all (:mod:`pipeline.fastrun`)."""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline import console, fastrun
from pipeline.codehash import ROOT

if TYPE_CHECKING:
    from hydra.errors import HydraException
    from omegaconf import DictConfig

    from pipeline.provenance import Invocation
    from pipeline.stage import Stage

log = logging.getLogger("dwell")


def _needs(stage: Stage) -> str:
    """What ``stage`` consumes; for inputs that depend on its config, with the defaults."""
    from pipeline import runner

    if not callable(stage.inputs):
        return ", ".join(stage.inputs)
    try:
        return ", ".join(runner.stage_inputs(stage, stage.schema())) + " (with its defaults)"
    except Exception:  # noqa: BLE001 - a schema without defaults
        return "depends on its config"


def stage_help() -> str:
    """The stages for ``--help``: name, description, what it consumes."""
    from pipeline.stage import registry

    stages = registry()
    width = max(map(len, stages))
    lines = ["== Stages (target=<stage> runs it and the stages it consumes) =="]
    for name, st in sorted(stages.items()):
        needs = _needs(st)
        lines.append(f"  {name.ljust(width)}  {st.description}" + (f" (needs: {needs})" if needs else ""))
    return "\n".join(lines)


console.install()
ROOT_ENV = "DWELL_ROOT"  # paths.root in conf/config.yaml


def main(cfg: DictConfig) -> None:
    """Hydra's task function (see :func:`hydra_main`): :func:`job` with what Hydra says
    about the run."""
    from hydra.core.hydra_config import HydraConfig

    from pipeline.callbacks import RunDirGuard
    from pipeline.provenance import Invocation

    hc = HydraConfig.get()
    multirun = hc.mode.name == "MULTIRUN"
    inv = Invocation(experiment=hc.runtime.choices["experiment"], overrides=tuple(hc.overrides.task),
                     run_dir=Path(hc.runtime.output_dir), sweep_dir=Path(hc.sweep.dir) if multirun else None)
    job(cfg, inv, multirun=multirun, existed=RunDirGuard.existed)


def hydra_main() -> Any:
    """:func:`main` as Hydra's application (imports Hydra)."""
    import hydra

    return hydra.main(version_base="1.3", config_path=str(ROOT / "conf"), config_name="config")(main)


def job(cfg: DictConfig, inv: Invocation, multirun: bool, existed: set[Path]) -> None:
    """Run ``cfg`` (one run, or one job of a sweep) and write its run record; a failure is
    one line and exit 1 (2 for a config error; a rejected run leaves nothing behind,
    except directories in ``existed``), a bug a traceback. A sweep's failed job writes
    its error line into its job dir and returns."""
    from pipeline import runner
    from pipeline.errors import ConfigError, DwellError

    console.set_verbose(bool(cfg.get("verbose", False)))
    out = inv.run_dir
    try:
        results = runner.run(cfg, inv.experiment, inv)
    except Exception as err:  # noqa: BLE001 - a sweep's other jobs go on; one line each
        code = 2 if isinstance(err, ConfigError) else 1
        if not multirun and not isinstance(err, DwellError):
            raise  # a bug: the full traceback
        message = f"{'config error' if code == 2 else 'error'}: {err}" if isinstance(err, DwellError) \
            else f"error: {type(err).__name__}: {(str(err).splitlines() or [''])[0]}"
        print(message, file=sys.stderr, flush=True)
        if multirun:
            if not isinstance(err, DwellError):
                log.debug("job failed", exc_info=err)
            (out / runner.JOB_ERROR).write_text(json.dumps({"exit_code": code, "error": message}))
            return
        if code == 2:  # rejected before any work: leave nothing behind
            runner.remove_run_dir(out, Path(cfg.paths.outputs), existed)
        sys.exit(code)
    runner.write_run_record(results, out / runner.RUN_RECORD)


def composition_error(err: HydraException) -> str:
    """One line for a Hydra composition error (unknown key, bad option, syntax), with the
    closest valid key or option where there is one."""
    from hydra.errors import MissingConfigException

    from pipeline.suggest import did_you_mean, unknown_key_hint

    cause = err.__cause__
    key = getattr(cause, "full_key", None)
    if key:
        rule = str(getattr(cause, "msg", cause)).strip().splitlines()[0]
        return f"{key}: {rule}{unknown_key_hint(cause)} (a new key needs a leading +, e.g. +{key}=...)"
    if isinstance(err, MissingConfigException) and err.missing_cfg_file and err.options:
        group, _, option = err.missing_cfg_file.rpartition("/")
        return (f"{group}: no option {option!r} (options: {', '.join(err.options)})"
                f"{did_you_mean(option, err.options)}")
    message = " ".join(str(err).split("Config search path")[0].split())
    override = getattr(err, "override", None)  # OverrideParseException: the offending override
    return f"{override}: {message}" if override else message


def cli() -> None:
    """The ``dwell`` console script: a command line run before answered without Hydra
    (:mod:`pipeline.fastrun`), else :func:`hydra_app`; paths anchored at the checkout
    (``DWELL_ROOT``), and a hint after an unresolved ``--cfg`` print."""
    os.environ.setdefault(ROOT_ENV, str(ROOT))  # anchor paths at the checkout, not the cwd
    args = sys.argv[1:]
    if not fastrun.serve(args, job):
        hydra_app(args)
    if any(a in ("--cfg", "-c") or a.startswith("--cfg=") for a in args) and "--resolve" not in args:
        print("# ${...} are interpolations; add --resolve to print their values", file=sys.stderr)


def hydra_app(args: list[str]) -> None:
    """:func:`hydra_main`, with Hydra's multi-line composition errors as one line (unless
    HYDRA_FULL_ERROR=1 asks for full traces), compositions kept across runs
    (:mod:`pipeline.composecache`), Hydra's YAML and config copies made cheap
    (:mod:`pipeline.hydrafast`), the stages after ``--help`` and a sweep's exit status
    from its jobs."""
    from hydra.errors import HydraException

    from pipeline import composecache, hydrafast

    traces = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"  # let composition errors reach us, unformatted
    composecache.install()
    hydrafast.install()
    try:
        hydra_main()()
    except HydraException as err:
        if traces:
            raise
        print(f"config error: {composition_error(err)}", file=sys.stderr)
        sys.exit(2)
    except SystemExit:  # Hydra exits after printing --help
        if "--help" in args or "-h" in args:
            print(stage_help())
        raise
    from pipeline.callbacks import SweepSummary

    if SweepSummary.exit_code:
        sys.exit(SweepSummary.exit_code)


if __name__ == "__main__":
    cli()
