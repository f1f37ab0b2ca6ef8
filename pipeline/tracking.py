"""Run/metric tracking: MLflow with a sqlite backend (``outputs/mlflow.db``), or none."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

from omegaconf import DictConfig

log = logging.getLogger("dwell.tracking")


class Tracker(Protocol):
    def log_stage(self, stage: str, key: str, params: Mapping[str, Any],
                  metrics: Mapping[str, Any], wall_s: float, description: str = "") -> None: ...


class NullTracker:
    """``tracking=none``: log nothing."""

    def log_stage(self, stage: str, key: str, params: Mapping[str, Any],
                  metrics: Mapping[str, Any], wall_s: float, description: str = "") -> None:
        return None


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists stay whole values."""
    flat: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            flat.update(flatten(v, key))
        else:
            flat[key] = v
    return flat


def tracking_uri(outputs: str | Path) -> str:
    return f"sqlite:///{Path(outputs).resolve() / 'mlflow.db'}"


def ensure_store(uri: str, experiment: str) -> None:
    """Create the sqlite schema and the experiment once, before parallel jobs start
    (concurrent first-time migrations of one sqlite file race)."""
    import mlflow

    Path(uri.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    mlflow.set_tracking_uri(uri)
    if mlflow.get_experiment_by_name(experiment) is None:
        mlflow.create_experiment(experiment)


class MlflowTracker:
    """One MLflow run per computed stage: params = flattened config, metrics = stage metrics."""

    def __init__(self, uri: str, experiment: str) -> None:
        self.uri, self.experiment = uri, experiment

    def log_stage(self, stage: str, key: str, params: Mapping[str, Any],
                  metrics: Mapping[str, Any], wall_s: float, description: str = "") -> None:
        import mlflow

        ensure_store(self.uri, self.experiment)
        mlflow.set_experiment(self.experiment)
        numeric = {k: float(v) for k, v in flatten(metrics).items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)}
        with mlflow.start_run(run_name=f"{stage}-{key}", tags={"stage": stage, "key": key,
                                                                   "mlflow.note.content": description}):
            mlflow.log_params({k: str(v)[:500] for k, v in flatten(params).items()})
            mlflow.log_metrics({**numeric, "wall_s": wall_s})


def experiment_name(experiment: str) -> str:
    return f"dwell-{experiment}"


def make_tracker(cfg: DictConfig, experiment: str) -> Tracker:
    if cfg.tracking == "none":
        return NullTracker()
    return MlflowTracker(tracking_uri(cfg.paths.outputs), experiment_name(experiment))
