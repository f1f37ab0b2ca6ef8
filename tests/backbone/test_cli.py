"""`python -m pipeline` end to end on the smoke preset, in a fresh temporary store.

This is also CI's cache check: the second identical run must compute nothing, and a
change to one stage's parameter must recompute exactly that stage and its dependents
(read from each run's own record, ``stages.json`` in its Hydra run dir).
"""

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.stage import registry

ROOT = Path(__file__).resolve().parents[2]


def cli(tmp: Path, *overrides: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "pipeline", f"paths.data={tmp / 'data'}",
            f"paths.outputs={tmp / 'outputs'}", *overrides]
    return subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)


def last_record(tmp: Path) -> dict:
    records = sorted((tmp / "outputs" / "runs").glob("*/*/stages.json"), key=lambda p: p.stat().st_mtime)
    return json.loads(records[-1].read_text())


def computed(record: dict) -> set[str]:
    return {name for name, r in record.items() if not r["cached"]}


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    first = cli(tmp, "experiment=smoke")
    assert first.returncode == 0, first.stderr[-3000:]
    return tmp, first


def test_smoke_run_computes_every_stage_and_writes_the_report(smoke):
    tmp, first = smoke
    record = last_record(tmp)
    assert set(record) == set(registry()) and computed(record) == set(record)
    report = tmp / "outputs" / "reports" / "smoke"
    for name in ("report.md", "summary.json", "theory_audit.csv", "paper_vs_ours.csv"):
        assert (report / name).is_file(), name
    with sqlite3.connect(tmp / "outputs" / "mlflow.db") as db:  # one tracked run per computed stage
        runs = dict(db.execute("select name, run_uuid from runs").fetchall())
        notes = dict(db.execute("select run_uuid, value from tags where key = 'mlflow.note.content'"))
    assert sorted(name.rsplit("-", 1)[0] for name in runs) == sorted(record)
    assert all(notes[uuid] == registry()[name.rsplit("-", 1)[0]].description for name, uuid in runs.items())
    assert "report" in first.stdout and "computed" in first.stdout  # the timing table


def test_identical_rerun_is_all_cached_and_a_parameter_change_recomputes_its_cone(smoke):
    tmp, _ = smoke
    again = cli(tmp, "experiment=smoke")
    assert again.returncode == 0, again.stderr[-3000:]
    assert computed(last_record(tmp)) == set()
    stages = registry()
    consumers = {d for s in stages.values() if not s.consumes_reports and not callable(s.inputs)
                 for d in s.inputs}
    leaf = sorted(n for n, s in stages.items() if n not in consumers and not s.consumes_reports
                  and "seed" in s.schema.__dataclass_fields__)[0]
    changed = cli(tmp, "experiment=smoke", f"{leaf}.seed=7")
    assert changed.returncode == 0, changed.stderr[-3000:]
    assert computed(last_record(tmp)) == {leaf, "report"}


@pytest.mark.parametrize("override, key", [
    ("target=nope", "target"),
    ("+report.typo=1", "report.typo"),
    ("report.typo=1", "report.typo"),           # rejected by Hydra at composition
    ("report.sections=[", "report.sections=["),  # override syntax
    ("report.sections=[nope]", "report.sections"),
    ("force=[nope]", "force"),
])
def test_invalid_config_fails_with_one_line_and_writes_nothing(tmp_path, override, key):
    res = cli(tmp_path, "experiment=smoke", override)
    assert res.returncode == 2
    message = res.stderr.strip().splitlines()
    assert len(message) == 1 and message[0].startswith(f"config error: {key}"), res.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "outputs").exists()
