"""MLflow runs that mirror what a run did, and that can neither break nor lose it.

In the experiment ``dwell-<preset>`` (``tracking.experiment`` renames it):

- an *invocation* run per ``python -m pipeline``: its overrides (tag and ``override.*``
  params), git commit, Hydra run dir; the published report (report.md, summary.json,
  tables/, figures/) as artifacts. In a multirun it is nested under the *sweep* run that
  :class:`pipeline.callbacks.TrackingSetup` opens (``<sweep dir>/tracking.json``);
- a nested run per computed stage, opened before the stage runs (true duration) and
  handed to it as ``ctx.tracking`` (:class:`StageRun`): the flattened config as params,
  key and input keys as tags, the stage's metrics, its step metrics (curves), FAILED when
  the stage raises;
- a run per cached stage, tagged ``dwell.status=cached``, linking to the run that
  computed it.

Nothing is lost: once a stage's run is finished, ``<store>/<stage>/.<key>.tracking.json``
records it for the tracking URI. A store hit without a finished record there (the process
was killed before the run ended, the DB was lost or replaced, the URI changed) is logged
again from its manifest, tagged ``dwell.recovered``.

Nothing breaks: every MLflow call is guarded; the first failure is one warning line and
tracking is off for the rest of the run. The sqlite DB is created and migrated under a
file lock and checked to be at the schema head; a DB that cannot be brought there is
moved aside. mlflow (seconds to import) is imported only when something is logged: a run
that computes nothing and finds every stage recorded never imports it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sqlite3
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.provenance import Invocation, git_state, override_key

log = logging.getLogger("dwell.tracking")

BACKENDS = ("mlflow", "none")
RECORD_SUFFIX = ".tracking.json"
SWEEP_RECORD = "tracking.json"  # in a multirun's sweep dir: the sweep run its jobs nest under
PARAM_CHARS = 500
BATCH = 100  # MLflow's limit of params (and tags) per log_batch call


@dataclass
class TrackingConfig:
    """Schema of the ``tracking`` node (``conf/tracking/<backend>.yaml``)."""

    backend: str = "mlflow"
    # MLflow tracking URI; null: sqlite:///<paths.outputs>/mlflow.db (MLFLOW_TRACKING_URI wins)
    uri: str | None = None
    experiment: str | None = None  # MLflow experiment; null: dwell-<experiment preset>

    def problems(self):
        if self.backend not in BACKENDS:
            yield "backend", f"must be one of {', '.join(BACKENDS)} (got {self.backend!r})"


def default_uri(outputs: str | Path) -> str:
    return f"sqlite:///{Path(outputs).resolve() / 'mlflow.db'}"


def experiment_name(experiment: str) -> str:
    return f"dwell-{experiment}"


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


def numeric(metrics: Mapping[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in flatten(metrics).items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)}


def _ms(t: float) -> int:
    return int(t * 1000)


def _line(err: BaseException) -> str:
    return f"{type(err).__name__}: {(str(err).strip().splitlines() or [''])[0][:300]}"


# ------------------------------------------------------------------ the store of MLflow
def sqlite_path(uri: str) -> Path | None:
    return Path(uri.removeprefix("sqlite:///")) if uri.startswith("sqlite:///") else None


def prepare_sqlite(path: Path) -> None:
    """Create or migrate the sqlite DB at ``path`` to MLflow's schema head, under a file
    lock (first-time migrations of one file by parallel jobs race). A DB that cannot be
    brought to the head (a half-finished migration, not a database) is renamed to
    ``<name>.broken-<time>`` and a new one is made; its stages are logged again from their
    manifests on the runs that find them."""
    import sqlalchemy
    from filelock import FileLock
    from mlflow.store.db import utils

    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path.with_name(path.name + ".lock"))):
        for attempt in (0, 1):
            engine = sqlalchemy.create_engine(f"sqlite:///{path}")
            try:
                if utils._is_empty_database(engine):
                    utils._initialize_tables(engine)
                if utils._get_schema_version(engine) != utils._get_latest_schema_revision():
                    utils._upgrade_db(engine)
                utils._verify_schema(engine)
                return
            except Exception as err:  # noqa: BLE001 - any failure means "not a usable DB"
                if attempt:
                    raise
                aside = path.with_name(f"{path.name}.broken-{time.strftime('%Y%m%d-%H%M%S')}")
                log.warning("tracking DB %s is not at MLflow's schema head (%s); moved to %s, "
                            "starting a new one", path, _line(err), aside.name)
            finally:
                engine.dispose()
            os.replace(path, aside)


def _sqlite_finished(path: Path, run_ids: list[str]) -> set[str]:
    """Those of ``run_ids`` that a sqlite tracking DB holds as FINISHED, read straight from
    it in one query (no mlflow import); none when it is absent or unreadable."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5)) as db:
            rows = db.execute(f"select run_uuid from runs where status = 'FINISHED' and run_uuid in "
                              f"({', '.join('?' * len(run_ids))})", run_ids).fetchall()
    except sqlite3.Error:
        return set()
    return {row[0] for row in rows}


_CLIENTS: dict[str, Any] = {}


def client(uri: str):
    """An MlflowClient for ``uri`` (one per process and URI; sqlite DBs prepared first)."""
    if uri not in _CLIENTS:
        from mlflow.tracking import MlflowClient

        path = sqlite_path(uri)
        if path is not None:
            prepare_sqlite(path)
        _CLIENTS[uri] = MlflowClient(tracking_uri=uri)
    return _CLIENTS[uri]


def artifact_root(uri: str, outputs: Path) -> Path | None:
    """Where a new experiment keeps its artifacts: under ``outputs`` for a local store
    (MLflow's default is ``./mlruns`` in the working directory), the server's choice
    otherwise."""
    return outputs / "mlartifacts" if sqlite_path(uri) is not None or uri.startswith("file:") else None


def ensure_experiment(uri: str, name: str, artifacts: Path | None) -> str:
    """The id of experiment ``name``, created if needed (artifacts under ``artifacts``
    for a local store, else where the server puts them)."""
    from mlflow.exceptions import MlflowException

    c = client(uri)
    found = c.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    try:
        location = artifacts.resolve().as_uri() if artifacts else None
        return c.create_experiment(name, artifact_location=location)
    except MlflowException:  # created by a parallel job meanwhile
        return c.get_experiment_by_name(name).experiment_id


def _batch(c: Any, run_id: str, params: Mapping[str, Any] = {}, metrics: Mapping[str, float] = {},
           tags: Mapping[str, Any] = {}, step: int = 0) -> None:
    """Log in chunks of MLflow's batch limit; metrics at ``step``, timestamped now."""
    from mlflow.entities import Metric, Param, RunTag

    ts = _ms(time.time())
    p = [Param(k[:250], str(v)[:PARAM_CHARS]) for k, v in params.items()]
    m = [Metric(k[:250], v, ts, step) for k, v in metrics.items()]
    t = [RunTag(k, str(v)) for k, v in tags.items()]
    for i in range(0, max(len(p), len(m), len(t)), BATCH):
        c.log_batch(run_id, metrics=m[i:i + BATCH], params=p[i:i + BATCH], tags=t[i:i + BATCH])


# ------------------------------------------------------------------ the stage's handle
_WARNED: set[str] = set()


def _warn_once(what: str, err: BaseException) -> None:
    if what not in _WARNED:
        _WARNED.add(what)
        log.warning("tracking: %s failed (%s); the run goes on", what, _line(err))


@dataclass(frozen=True)
class StageRun:
    """``ctx.tracking`` of a tracked stage (the interface :class:`pipeline.stage.NoTracking`
    documents). Picklable: a worker process may log into the run too, e.g. with
    ``lightning.pytorch.loggers.MLFlowLogger(tracking_uri=uri, run_id=run_id)``."""

    uri: str
    run_id: str

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log step metrics (a training curve); a failure is a warning, never an error."""
        try:
            _batch(client(self.uri), self.run_id, metrics=numeric(metrics), step=step or 0)
        except Exception as err:  # noqa: BLE001
            _warn_once("log_metrics", err)


# ------------------------------------------------------------------ per-entry records
def record_path(store_root: Path, stage: str, key: str) -> Path:
    return Path(store_root) / stage / f".{key}{RECORD_SUFFIX}"


def read_record(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def write_record(path: Path, uri: str, entry: Mapping[str, Any]) -> None:
    data = {**read_record(path), uri: dict(entry)}
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    os.replace(tmp, path)


@dataclass
class _Hit:
    stage: str
    key: str
    manifest: Mapping[str, Any]
    record: Path
    description: str
    seen: float


class Tracker:
    """All tracking of one invocation (see the module docstring). With ``backend=none``
    every method does nothing."""

    def __init__(self, cfg: TrackingConfig, outputs: str | Path, store_root: str | Path,
                 invocation: Invocation) -> None:
        self.on = cfg.backend != "none"
        self.uri = cfg.uri or default_uri(outputs)
        self.name = cfg.experiment or experiment_name(invocation.experiment)
        self.outputs, self.store_root, self.inv = Path(outputs), Path(store_root), invocation
        self.parent: str | None = None
        self.hits: list[_Hit] = []
        self._experiment: str | None = None

    # guarded access ------------------------------------------------------------
    def _guard(self, what: str, fn: Callable[[], Any]) -> Any:
        if not self.on:
            return None
        try:
            return fn()
        except Exception as err:  # noqa: BLE001 - tracking must never fail the pipeline
            self.on = False
            log.warning("tracking off for the rest of this run: %s failed (%s)", what, _line(err))
            return None

    @property
    def _client(self):
        return client(self.uri)

    def _experiment_id(self) -> str:
        if self._experiment is None:
            self._experiment = ensure_experiment(self.uri, self.name, artifact_root(self.uri, self.outputs))
        return self._experiment

    def _sweep_parent(self) -> str | None:
        if self.inv.sweep_dir is None:
            return None
        rec = read_record(self.inv.sweep_dir / SWEEP_RECORD)
        return rec.get("run_id") if rec.get("uri") == self.uri else None

    def _parent_id(self) -> str:
        if self.parent is None:
            git = git_state()
            tags = {"dwell.kind": "invocation", "dwell.experiment": self.inv.experiment,
                    "dwell.overrides": " ".join(self.inv.overrides),
                    "dwell.run_dir": str(self.inv.run_dir or ""), "dwell.git_dirty": str(git["dirty"]),
                    "mlflow.source.git.commit": git["commit"] or "unknown"}
            sweep = self._sweep_parent()
            if sweep:
                tags["mlflow.parentRunId"] = sweep
            name = " ".join([self.inv.experiment, *self.inv.overrides])[:200]
            run = self._client.create_run(self._experiment_id(), start_time=_ms(self.inv.started),
                                          tags=tags, run_name=name)
            self.parent = run.info.run_id
            _batch(self._client, self.parent,
                   params={f"override.{override_key(o)}": o.partition("=")[2] for o in self.inv.overrides})
        return self.parent

    def _stage_tags(self, stage: str, key: str, status: str, description: str) -> dict[str, str]:
        return {"mlflow.parentRunId": self._parent_id(), "dwell.stage": stage, "dwell.key": key,
                "dwell.status": status, "mlflow.note.content": description,
                "mlflow.source.git.commit": git_state()["commit"] or "unknown"}

    def connect(self) -> None:
        """Import mlflow and open the store and experiment now (a stage is about to run)."""
        self._guard("connecting to the tracking store", self._experiment_id)

    # stages --------------------------------------------------------------------
    def start_stage(self, stage: str, key: str, config: Mapping[str, Any], inputs: Mapping[str, str],
                    description: str = "") -> StageRun | None:
        """Open the stage's run before it computes; a run left open by a killed
        computation of the same key is closed as KILLED."""
        def start() -> StageRun:
            record = record_path(self.store_root, stage, key)
            stale = read_record(record).get(self.uri, {})
            if stale.get("state") == "open" and self._get_run(stale["run_id"]) is not None:
                self._client.set_terminated(stale["run_id"], "KILLED")  # we hold the key's lock: it died
            tags = self._stage_tags(stage, key, "running", description)
            tags.update({f"dwell.input.{name}": k for name, k in inputs.items()})
            run = self._client.create_run(self._experiment_id(), tags=tags, run_name=stage)
            handle = StageRun(self.uri, run.info.run_id)
            _batch(self._client, handle.run_id, params=flatten(config))
            write_record(record, self.uri, {"run_id": handle.run_id, "state": "open"})
            return handle
        return self._guard(f"opening the run of {stage}", start)

    def end_stage(self, run: StageRun | None, stage: str, key: str, manifest: Mapping[str, Any] | None,
                  error: BaseException | None = None) -> None:
        """Close the stage's run: FINISHED with its metrics, or FAILED with the error."""
        if run is None:
            return

        def end() -> None:
            if error is not None:
                _batch(self._client, run.run_id, tags={"dwell.status": "failed", "dwell.error": _line(error)})
                self._client.set_terminated(run.run_id, "FAILED")
                return
            metrics = {**numeric(manifest.get("metrics", {})), "wall_s": float(manifest.get("wall_s", 0.0))}
            _batch(self._client, run.run_id, metrics=metrics, tags={"dwell.status": "computed"})
            self._client.set_terminated(run.run_id, "FINISHED")
            write_record(record_path(self.store_root, stage, key), self.uri,
                         {"run_id": run.run_id, "state": "finished"})
        self._guard(f"closing the run of {stage}", end)

    def cached_stage(self, stage: str, key: str, manifest: Mapping[str, Any], description: str = "") -> None:
        """Note a store hit; logged by :meth:`finish` (only if anything is logged at all)."""
        if self.on:
            self.hits.append(_Hit(stage, key, manifest, record_path(self.store_root, stage, key),
                                  description, time.time()))

    def _recorded(self, hits: list[_Hit]) -> list[str | None]:
        """For each hit, the id of the finished run that computed it, if its record says
        so (for a sqlite store, checked in the DB itself)."""
        entries = [read_record(h.record).get(self.uri, {}) for h in hits]
        ids = [e.get("run_id") if e.get("state") == "finished" else None for e in entries]
        path = sqlite_path(self.uri)
        if path is not None and any(ids):
            finished = _sqlite_finished(path, [i for i in ids if i])
            ids = [i if i in finished else None for i in ids]
        return ids

    def _recover(self, hit: _Hit) -> str:
        """Log the computation behind ``hit`` from its manifest (true start and end times);
        an open run of it (a kill after the store commit) is completed instead of
        duplicated."""
        m = hit.manifest
        entry = read_record(hit.record).get(self.uri, {})
        run_id = entry.get("run_id")
        if run_id is None or self._get_run(run_id) is None:
            tags = self._stage_tags(hit.stage, hit.key, "computed", hit.description)
            tags.update({f"dwell.input.{n}": k for n, k in dict(m.get("inputs", {})).items()})
            start = _ms(m.get("start_time", hit.seen))
            run_id = self._client.create_run(self._experiment_id(), start_time=start, tags=tags,
                                             run_name=hit.stage).info.run_id
            _batch(self._client, run_id, params=flatten(dict(m.get("config", {}))))
        metrics = {**numeric(m.get("metrics", {})), "wall_s": float(m.get("wall_s", 0.0))}
        _batch(self._client, run_id, metrics=metrics,
               tags={"dwell.status": "computed", "dwell.recovered": "true"})
        self._client.set_terminated(run_id, "FINISHED", end_time=_ms(m.get("end_time", hit.seen)))
        write_record(hit.record, self.uri, {"run_id": run_id, "state": "finished"})
        return run_id

    def _get_run(self, run_id: str) -> Any:
        try:
            return self._client.get_run(run_id)
        except Exception:  # noqa: BLE001 - absent from this store
            return None

    def _log_hit(self, hit: _Hit, origin: str | None) -> None:
        origin = origin or self._recover(hit)
        tags = self._stage_tags(hit.stage, hit.key, "cached", "")
        link = f"#/experiments/{self._experiment_id()}/runs/{origin}"
        tags.update({"dwell.cached": "true", "dwell.computed_run": origin,
                     "mlflow.note.content": f"Cached: computed by run [{origin}]({link}). {hit.description}"})
        run_id = self._client.create_run(self._experiment_id(), start_time=_ms(hit.seen), tags=tags,
                                         run_name=f"{hit.stage} (cached)").info.run_id
        self._client.set_terminated(run_id, "FINISHED", end_time=_ms(hit.seen))

    # the invocation ---------------------------------------------------------------
    def finish(self, failed: bool = False, report: Path | None = None) -> None:
        """Log the hits, the report's artifacts and close the invocation run. When nothing
        was computed and every hit is recorded, nothing is logged (no mlflow import)."""
        if not self.on:
            return
        recorded = self._recorded(self.hits)
        if self.parent is None and all(recorded):
            return

        def finish() -> None:
            for hit, origin in zip(self.hits, recorded):
                self._log_hit(hit, origin)
            if report is not None and report.is_dir():
                self._client.log_artifacts(self._parent_id(), str(report), artifact_path="report")
            self._client.set_terminated(self._parent_id(), "FAILED" if failed else "FINISHED")
        self._guard("closing the invocation run", finish)


# ------------------------------------------------------------------ sweeps
def open_sweep(cfg: TrackingConfig, outputs: Path, experiment: str, sweep_dir: Path,
               overrides: list[str]) -> None:
    """The parent run of a multirun; its jobs find it in ``<sweep_dir>/tracking.json``."""
    if cfg.backend == "none":
        return
    uri = cfg.uri or default_uri(outputs)
    try:
        name = cfg.experiment or experiment_name(experiment)
        exp = ensure_experiment(uri, name, artifact_root(uri, outputs))
        git = git_state()
        run = client(uri).create_run(exp, run_name=f"sweep {' '.join(overrides)}"[:200], tags={
            "dwell.kind": "sweep", "dwell.experiment": experiment, "dwell.overrides": " ".join(overrides),
            "dwell.sweep_dir": str(sweep_dir), "mlflow.source.git.commit": git["commit"] or "unknown"})
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / SWEEP_RECORD).write_text(json.dumps({"uri": uri, "run_id": run.info.run_id}))
    except Exception as err:  # noqa: BLE001
        log.warning("tracking: opening the sweep run failed (%s); jobs are tracked unnested", _line(err))


def close_sweep(sweep_dir: Path, failed: bool, artifacts: list[Path]) -> None:
    rec = read_record(sweep_dir / SWEEP_RECORD)
    if not rec:
        return
    try:
        c = client(rec["uri"])
        for path in artifacts:
            c.log_artifact(rec["run_id"], str(path))
        c.set_terminated(rec["run_id"], "FAILED" if failed else "FINISHED")
    except Exception as err:  # noqa: BLE001
        log.warning("tracking: closing the sweep run failed (%s)", _line(err))
