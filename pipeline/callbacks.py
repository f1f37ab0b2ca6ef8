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
