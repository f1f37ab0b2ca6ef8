"""Shared helpers of the reliability suite (issue 15): the real CLI in a subprocess, the
composed smoke config, and snapshots of directory trees. Tests reach them through the
``h`` fixture (test modules cannot import each other under ``--import-mode=importlib``)."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

ROOT = Path(__file__).resolve().parents[2]
# small smoke targets: every artifact kind (npz, parquet, json) in a few seconds of compute
TARGET = "[drift_data,drift_pretrain,adaptive,relay_explorer]"


def cli_args(tmp: Path, *overrides: str, tracking: str = "none") -> list[str]:
    """The arguments of ``python -m pipeline`` on the smoke preset (no tracking unless
    asked), with its store and outputs under ``tmp``. In-process trainings
    (``runtime.workers=1``): the results are the same for any worker count, and starting
    a pool of spawned processes costs more than the smoke trainings themselves (the pools
    ending with a killed run are tested in ``tests/backbone/test_runtime.py``)."""
    return ["experiment=smoke", f"tracking={tracking}", f"paths.data={tmp / 'data'}",
            f"paths.outputs={tmp / 'outputs'}", "runtime.workers=1", *overrides]


def dwell(tmp: Path, *overrides: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m pipeline`` as a plain subprocess."""
    return subprocess.run([sys.executable, "-m", "pipeline", *cli_args(tmp, *overrides)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@functools.cache
def smoke_config(*overrides: str) -> DictConfig:
    """The composed config of ``experiment=smoke`` (as the CLI's job sees it)."""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=["experiment=smoke", *overrides])


def tree(path: Path) -> dict[str, int]:
    """``{relative path: size}`` of everything under ``path`` (directories: -1)."""
    if not path.exists():
        return {}
    return {p.relative_to(path).as_posix(): (p.stat().st_size if p.is_file() else -1)
            for p in sorted(path.rglob("*"))}


def store_entries(data: Path) -> dict[str, dict]:
    """``{"<stage>/<key>": manifest}`` of every complete entry of a store (report sections
    included), for comparing stores file by file (``manifest["files"]``)."""
    entries = {}
    for manifest in sorted(data.rglob("manifest.json")):
        if ".quarantine" in manifest.parts or any(p.startswith(".tmp-") for p in manifest.parts):
            continue
        entry = manifest.parent
        entries[entry.relative_to(data).as_posix()] = json.loads(manifest.read_text())
    return entries


def forked(tmp: Path, steps: list[list[dict]], refuse_compute: bool = False, timeout: float = 1800) -> dict:
    """Run ``steps`` of CLI jobs through ``cli_fork.py`` (its docstring says how);
    return ``{job id: {code, killed, wall_s, out, err}}``."""
    plan, results = tmp / "fork-plan.json", tmp / "fork-results.json"
    plan.write_text(json.dumps({"refuse_compute": refuse_compute, "steps": steps}))
    driver = [sys.executable, str(Path(__file__).with_name("cli_fork.py")), str(plan), str(results)]
    proc = subprocess.run(driver, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(results.read_text())


def run_records(outputs: Path) -> list[dict]:
    """Each run's ``stages.json`` (per-stage key and cached flag), oldest first."""
    files = sorted(outputs.glob("runs/*/*/stages.json"), key=lambda p: p.stat().st_mtime)
    return [json.loads(f.read_text()) for f in files]


# in the names of the fields (JSON keys, npz arrays, columns) that hold a measured duration
TIMING = ("wall_s", "cpu_s")


def _timed(name: str) -> bool:
    return any(t in name for t in TIMING)


def _without_timing(path: Path):
    """The content of an artifact with its timing fields dropped, for comparison."""
    if path.suffix == ".json":
        def strip(value):
            if isinstance(value, dict):
                return {k: strip(v) for k, v in value.items() if not _timed(k)}
            return [strip(v) for v in value] if isinstance(value, list) else value
        return strip(json.loads(path.read_text()))
    if path.suffix == ".npz":
        import numpy as np

        with np.load(path) as z:
            return {k: z[k].tobytes() for k in z.files if not _timed(k)}
    if path.suffix in (".csv", ".parquet"):
        import pandas as pd

        df = pd.read_csv(path) if path.suffix == ".csv" else pd.read_parquet(path)
        return df[[c for c in df.columns if not _timed(c)]].to_csv(index=False)
    return path.read_bytes()


def artifact_differences(ref: Path, other: Path) -> list[str]:
    """Entries and files of the store ``other`` that differ from the store ``ref``: by
    sha256, unless the only difference is a timing field (``wall_s``, ``cpu_s``: durations
    are measured, not computed)."""
    a, b = store_entries(ref), store_entries(other)
    problems = [f"{e}: missing" for e in sorted(set(a) - set(b))]
    problems += [f"{e}: unexpected" for e in sorted(set(b) - set(a))]
    for entry in sorted(set(a) & set(b)):
        fa, fb = a[entry]["files"], b[entry]["files"]
        if sorted(fa) != sorted(fb):
            problems.append(f"{entry}: files {sorted(fa)} != {sorted(fb)}")
            continue
        for name in fa:
            if fa[name]["sha256"] != fb[name]["sha256"] and \
                    _without_timing(ref / entry / name) != _without_timing(other / entry / name):
                problems.append(f"{entry}/{name}: content differs")
    return problems


def corrupt_entries(data: Path) -> list[str]:
    """Entries of a store that fail a full check, and crash leftovers (``.tmp-*``
    directories, ``.<name>.<pid>.tmp`` files)."""
    from pipeline.store import Store

    store = Store(data)
    problems = [f"{e}: {p}" for e in store_entries(data)
                if (p := store.problem(*e.rsplit("/", 1), level="full")) is not None]
    leftovers = {*data.rglob(".tmp-*"), *data.rglob(".*.tmp")}
    return problems + [f"leftover {p.relative_to(data)}" for p in sorted(leftovers)]


def tracking_problems(run: Path) -> list[str]:
    """Why the MLflow DB of a run's ``outputs/`` is not at its schema head, and the store
    entries of ``data/`` without a finished run in it (their ``.<key>.tracking.json``)."""
    import sqlite3

    from mlflow.store.db.utils import _get_latest_schema_revision

    from pipeline import tracking

    db, uri = run / "outputs" / "mlflow.db", tracking.default_uri(run / "outputs")
    if not db.is_file():
        return ["no mlflow.db"]
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
            (version,) = con.execute("select version_num from alembic_version").fetchone()
            status = dict(con.execute("select run_uuid, status from runs").fetchall())
    except (sqlite3.Error, TypeError) as err:
        return [f"mlflow.db unreadable: {err}"]
    head = _get_latest_schema_revision()
    problems = [] if version == head else [f"mlflow.db schema {version} is not the head {head}"]
    for entry in store_entries(run / "data"):
        stage, key = entry.rsplit("/", 1)
        rec = tracking.read_record(tracking.record_path(run / "data", stage, key)).get(uri, {})
        if rec.get("state") != "finished" or status.get(rec.get("run_id")) != "FINISHED":
            problems.append(f"{entry}: no finished MLflow run ({rec or 'no record'})")
    return problems


@pytest.fixture(scope="session")
def reference(tmp_path_factory) -> Path:
    """The store of an uninterrupted smoke run of :data:`TARGET` on a fresh store (what
    every crash or corruption trial must end up equal to)."""
    tmp = tmp_path_factory.mktemp("reference")
    result = forked(tmp, [[{"id": "ref", "argv": cli_args(tmp, f"target={TARGET}")}]])["ref"]
    assert result["code"] == 0, result["err"][-3000:]
    return tmp / "data"


@pytest.fixture(scope="session")
def h() -> SimpleNamespace:
    return SimpleNamespace(ROOT=ROOT, TARGET=TARGET, cli_args=cli_args, dwell=dwell, forked=forked,
                           smoke_config=smoke_config, tree=tree, store_entries=store_entries,
                           run_records=run_records, artifact_differences=artifact_differences,
                           corrupt_entries=corrupt_entries, tracking_problems=tracking_problems)
