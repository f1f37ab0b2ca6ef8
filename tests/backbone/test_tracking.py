"""Tracking on a fake graph a -> b: nested runs, curves, failures, records that survive a
lost DB or a kill, and a tracking store that fails without failing the run."""

import json
import multiprocessing as mp
import time
from dataclasses import dataclass

import pytest
from omegaconf import OmegaConf

from pipeline import runner, tracking
from pipeline.config import param
from pipeline.provenance import Invocation
from pipeline.stage import Stage
from pipeline.store import MANIFEST


@dataclass
class P:
    value: float = param(1.0)
    fail: bool = False


def _run_a(cfg, ctx):
    started = time.time()
    for step in range(3):
        ctx.tracking.log_metrics({"loss": 1.0 / (step + 1)}, step=step)
    time.sleep(0.2)
    (ctx.out / "v.txt").write_text(json.dumps({"started": started, "run_id": ctx.tracking.run_id}))
    return {"value": cfg.value}


def _run_b(cfg, ctx):
    if cfg.fail:
        raise RuntimeError("b broke")
    (ctx.out / "v.txt").write_text("b")
    return {"value": cfg.value}


STAGES = {"a": Stage(name="a", schema=P, run=_run_a, description="stage a"),
          "b": Stage(name="b", schema=P, run=_run_b, inputs=("a",))}


@pytest.fixture
def fake(monkeypatch, tmp_path):
    monkeypatch.setattr(runner, "registry", lambda: STAGES)

    def run(uri=None, **over):
        cfg = OmegaConf.merge(OmegaConf.create({
            "target": "b", "force": False, "tracking": {"backend": "mlflow", "uri": uri},
            "paths": {"data": str(tmp_path / "data"), "outputs": str(tmp_path / "out")},
            "a": {"value": 1.0}, "b": {"value": 2.0}}), OmegaConf.create(over))
        return runner.run(cfg, "exp", Invocation("exp", ("b.value=2.0",)))
    return run, tmp_path


def _client(tmp):
    return tracking.client(tracking.default_uri(tmp / "out"))


def _runs(tmp):
    c = _client(tmp)
    exp = c.get_experiment_by_name("dwell-exp")
    return c.search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"])


def _by_stage(runs, status=None):
    return {r.data.tags["dwell.stage"]: r for r in runs if "dwell.stage" in r.data.tags
            and (status is None or r.data.tags["dwell.status"] == status)}


def test_a_stage_logs_into_its_own_run_opened_before_it_computes(fake):
    run, tmp = fake
    results = run()
    runs = _runs(tmp)
    (parent,) = [r for r in runs if r.data.tags.get("dwell.kind") == "invocation"]
    assert parent.data.params == {"override.b.value": "2.0"}
    a = _by_stage(runs)["a"]
    seen = json.loads((results["a"].path / "v.txt").read_text())
    assert seen["run_id"] == a.info.run_id and a.data.tags["mlflow.parentRunId"] == parent.info.run_id
    assert a.info.start_time <= seen["started"] * 1000 and a.info.end_time - a.info.start_time >= 200
    history = _client(tmp).get_metric_history(a.info.run_id, "loss")
    assert [(m.step, m.value) for m in history] == [(0, 1.0), (1, 0.5), (2, pytest.approx(1 / 3))]
    assert a.data.params == {"value": "1.0", "fail": "False"} and a.data.metrics["value"] == 1.0


def test_a_failing_stage_is_a_failed_run(fake):
    run, tmp = fake
    with pytest.raises(RuntimeError, match="b broke"):
        run(b={"fail": True})
    runs = _runs(tmp)
    b = _by_stage(runs)["b"]
    assert b.info.status == "FAILED" and b.data.tags["dwell.error"] == "RuntimeError: b broke"
    assert [r.info.status for r in runs if r.data.tags.get("dwell.kind") == "invocation"] == ["FAILED"]


def test_a_cached_stage_links_to_the_run_that_computed_it(fake, monkeypatch):
    run, tmp = fake
    run()
    run(b={"value": 3.0})  # a is a hit, b computes
    runs = _runs(tmp)
    computing = _by_stage(runs[:3], "computed")["a"]
    cached = _by_stage(runs, "cached")
    assert set(cached) == {"a"} and cached["a"].data.tags["dwell.computed_run"] == computing.info.run_id
    before = len(_runs(tmp))
    connect, opened = tracking.sqlite3.connect, []
    monkeypatch.setattr(tracking.sqlite3, "connect", lambda *a, **k: opened.append(a) or connect(*a, **k))
    run(b={"value": 3.0})  # nothing computed, everything recorded: nothing logged
    assert len(opened) == 1  # both hits checked in one query of the DB
    assert len(_runs(tmp)) == before


def test_a_run_killed_after_the_store_commit_is_completed_on_the_next_run(fake):
    run, tmp = fake
    results = run()
    record = tracking.record_path(tmp / "data", "a", results["a"].key)
    entry = json.loads(record.read_text())
    (uri,) = entry
    _client(tmp).set_terminated(entry[uri]["run_id"], "RUNNING")  # as if killed before it ended
    record.write_text(json.dumps({uri: {**entry[uri], "state": "open"}}))
    run()
    a = _client(tmp).get_run(entry[uri]["run_id"])
    manifest = json.loads((results["a"].path / MANIFEST).read_text())
    assert a.info.status == "FINISHED" and a.data.tags["dwell.recovered"] == "true"
    assert a.info.end_time == int(manifest["end_time"] * 1000)
    assert json.loads(record.read_text())[uri]["state"] == "finished"


def test_a_broken_tracking_store_is_a_warning_never_a_failed_run(fake, caplog):
    run, tmp = fake
    (tmp / "file").write_text("")
    results = run(uri=f"sqlite:///{tmp / 'file' / 'mlflow.db'}")  # a DB under a regular file
    assert set(results) == {"a", "b"} and (results["b"].path / "v.txt").read_text() == "b"
    warnings = [r.getMessage() for r in caplog.records if r.name == "dwell.tracking"]
    assert len(warnings) == 1 and warnings[0].startswith("tracking off for the rest of this run")


def _at_head(db) -> bool:
    from mlflow.store.db import utils
    from sqlalchemy import create_engine

    engine = create_engine(f"sqlite:///{db}")
    try:
        return utils._get_schema_version(engine) == utils._get_latest_schema_revision()
    finally:
        engine.dispose()


def test_a_db_that_cannot_reach_the_schema_head_is_moved_aside(tmp_path, caplog):
    db = tmp_path / "mlflow.db"
    db.write_bytes(b"not a database")  # a killed first migration, a full disk
    tracking.prepare_sqlite(db)
    (aside,) = tmp_path.glob("mlflow.db.broken-*")
    assert aside.read_bytes() == b"not a database" and _at_head(db)
    assert "moved to mlflow.db.broken-" in caplog.text


def test_parallel_first_use_of_a_fresh_db_migrates_it_once_to_the_head(tmp_path):
    db = tmp_path / "mlflow.db"
    procs = [mp.get_context("spawn").Process(target=tracking.prepare_sqlite, args=(db,)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0] and _at_head(db)
