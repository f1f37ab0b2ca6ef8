"""Hydra callbacks (configured under ``hydra.callbacks`` in conf/config.yaml)."""

from __future__ import annotations

from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from pipeline.tracking import ensure_store, experiment_name, tracking_uri


class TrackingSetup(Callback):
    """Create the MLflow sqlite store and experiment before the jobs of a multirun start.

    (A single run creates it lazily, only once a stage has been computed, so that a
    run rejected by config validation writes nothing.)
    """

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        if config.tracking != "none":
            experiment = config.hydra.runtime.choices.experiment
            ensure_store(tracking_uri(config.paths.outputs), experiment_name(experiment))


class SweepSummary(Callback):
    """At the end of a multirun, write ``sweep_summary.csv`` (one row per job: overrides and
    stage metrics) and ``sweep_summary.png`` (``sweep.metrics`` against ``sweep.x``)."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        from pathlib import Path

        from pipeline import sweep

        sweep_dir = Path(config.hydra.sweep.dir)
        df = sweep.collect(sweep_dir)
        if df.empty:
            return
        df.to_csv(sweep_dir / sweep.SUMMARY, index=False)
        metrics = list(config.sweep.metrics or sweep.default_metrics(df))
        png = sweep.plot(df, metrics, config.sweep.x, sweep_dir / "sweep_summary")
        print(f"sweep summary: {sweep_dir / sweep.SUMMARY}" + (f", plot: {png}" if png else ""))
