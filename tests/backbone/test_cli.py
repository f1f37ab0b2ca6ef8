"""`python -m pipeline` end to end on the smoke preset, in a fresh temporary store.

This is also CI's cache check: the second identical run must compute nothing, and a
change to one stage's parameter must recompute exactly that stage and its dependents
(read from each run's own record, ``stages.json`` in its Hydra run dir). The tests of
this module run in order on one store and one MLflow DB.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.stage import registry
from pipeline.store import MANIFEST
from pipeline.tracking import RECORD_SUFFIX

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "lightning", "pybullet", "matplotlib", "pandas", "scipy", "mlflow")


def cli(tmp: Path, *overrides: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "pipeline", f"paths.data={tmp / 'data'}",
            f"paths.outputs={tmp / 'outputs'}", *overrides]
    env = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "DWELL_ROOT")}
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=900, env=env)


def last_record(tmp: Path) -> dict:
    records = sorted((tmp / "outputs" / "runs").glob("*/*/stages.json"), key=lambda p: p.stat().st_mtime)
    return json.loads(records[-1].read_text())


def computed(record: dict) -> set[str]:
    return {name for name, r in record.items() if not r["cached"]}


def mlflow_client(tmp: Path, db: str = "mlflow.db"):
    from mlflow.tracking import MlflowClient

    return MlflowClient(f"sqlite:///{tmp / 'outputs' / db}")


def mlflow_runs(tmp: Path, db: str = "mlflow.db") -> list:
    client = mlflow_client(tmp, db)
    exp = client.get_experiment_by_name("dwell-smoke")
    return client.search_runs([exp.experiment_id], order_by=["attributes.start_time ASC"]) if exp else []


def invocations(runs: list) -> list:
    return [r for r in runs if r.data.tags.get("dwell.kind") == "invocation"]


def children(runs: list, parent) -> dict:
    return {r.data.tags["dwell.stage"]: r for r in runs
            if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id}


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
    for name in ("report.md", "summary.json", "theory_audit.csv", "paper_vs_ours.csv", "deviations.md"):
        assert (report / name).is_file(), name
    md = (report / "report.md").read_text().splitlines()
    assert md[0].startswith("# ") and md[2] == "## Provenance"
    assert json.loads((report / "summary.json").read_text())["provenance"]["experiment"] == "smoke"
    lines = first.stdout.strip().splitlines()
    assert lines[-1] == f"report: {report / 'report.md'}" and "computed" in first.stdout  # the timing table
    assert "INFO: " not in first.stderr and "Tip:" not in first.stderr  # Lightning's own handler is quiet


def test_mlflow_has_an_invocation_run_with_a_nested_run_per_stage(smoke):
    tmp, _ = smoke
    runs = mlflow_runs(tmp)
    (parent,) = invocations(runs)
    tags = parent.data.tags
    assert parent.info.status == "FINISHED" and tags["dwell.experiment"] == "smoke"
    assert "experiment=smoke" in tags["dwell.overrides"] and len(tags["mlflow.source.git.commit"]) == 40
    assert Path(tags["dwell.run_dir"]).parent.parent == tmp / "outputs" / "runs"
    stages = children(runs, parent)
    assert set(stages) == set(registry())
    for name, run in stages.items():
        assert run.info.status == "FINISHED" and run.data.tags["dwell.status"] == "computed", name
        assert run.data.tags["mlflow.note.content"] == registry()[name].description
        assert run.data.tags["dwell.key"] == last_record(tmp)[name]["key"]
        assert "wall_s" in run.data.metrics and run.data.params
    # opened before the stage ran: the run lasts as long as the stage's computation
    report_run = stages["report"]
    duration = (report_run.info.end_time - report_run.info.start_time) / 1000
    assert duration >= last_record(tmp)["report"]["wall_s"]
    client = mlflow_client(tmp)
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert {"report/report.md", "report/summary.json", "report/tables", "report/figures"} <= artifacts
    assert str(tmp / "outputs") in client.get_experiment(parent.info.experiment_id).artifact_location


def test_identical_rerun_is_all_cached_and_logs_nothing(smoke):
    tmp, _ = smoke
    before = len(mlflow_runs(tmp))
    again = cli(tmp, "experiment=smoke")
    assert again.returncode == 0, again.stderr[-3000:]
    assert computed(last_record(tmp)) == set()
    assert len(mlflow_runs(tmp)) == before



def probe(tmp: Path, *overrides: str, expect: int = 0) -> list[str]:
    """Run the CLI in a process that prints which of HEAVY (and importlib.metadata) it
    loaded; returns them."""
    code = ("import runpy, sys\n"
            f"HEAVY = set({HEAVY!r}) | {{'importlib.metadata'}}\n"
            "try:\n    runpy.run_module('pipeline', run_name='__main__', alter_sys=True)\n"
            "finally:\n    print('loaded:', *sorted({m if m in HEAVY else m.split('.')[0]"
            " for m in sys.modules} & HEAVY))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "DWELL_ROOT")}
    res = subprocess.run([sys.executable, "-c", code, "experiment=smoke", f"paths.data={tmp / 'data'}",
                          f"paths.outputs={tmp / 'outputs'}", *overrides], cwd=ROOT, capture_output=True,
                         text=True, timeout=900, env=env)
    assert res.returncode == expect, res.stderr[-3000:]
    return res.stdout.strip().splitlines()[-1].split()[1:]


def test_a_fully_cached_run_imports_no_heavy_library(smoke):
    """The fast cached path (issue 13): store, tracker, report publishing and every stage's
    registration stay clear of the heavy libraries when nothing needs computing; a config
    error does not read package metadata either (that is for a report's provenance)."""
    tmp, _ = smoke
    assert set(probe(tmp)) <= {"importlib.metadata"}  # read for the report's provenance
    assert computed(last_record(tmp)) == set()
    assert probe(tmp, "relay_explorer.dt=-1", expect=2) == []


def test_a_parameter_change_recomputes_its_cone_and_publishes_beside_the_report(smoke):
    tmp, _ = smoke
    stages = registry()
    consumers = {d for s in stages.values() if not s.consumes_reports and not callable(s.inputs)
                 for d in s.inputs}
    # a stage is also consumed where another stage's config interpolates it (planner.loop: ${nonholonomic})
    conf = {n: " ".join(p.read_text() for p in (ROOT / "conf" / n).glob("*.yaml")) for n in stages}
    consumers |= {n for n in stages if any(f"${{{n}" in text for other, text in conf.items() if other != n)}
    leaf = sorted(n for n, s in stages.items() if n not in consumers and not s.consumes_reports
                  and "seed" in s.schema.__dataclass_fields__)[0]
    plain = (tmp / "outputs" / "reports" / "smoke" / "report.md").read_bytes()
    changed = cli(tmp, "experiment=smoke", f"{leaf}.seed=7")
    assert changed.returncode == 0, changed.stderr[-3000:]
    assert computed(last_record(tmp)) == {leaf, "report"}
    published = Path(changed.stdout.strip().splitlines()[-1].removeprefix("report: "))
    assert published.parent.name.startswith("smoke+") and published.is_file()
    assert (tmp / "outputs" / "reports" / "smoke" / "report.md").read_bytes() == plain
    runs = mlflow_runs(tmp)
    first, second = invocations(runs)
    computing, now = children(runs, first), children(runs, second)
    assert {n for n, r in now.items() if r.data.tags["dwell.status"] == "computed"} == {leaf, "report"}
    for name, run in now.items():
        if run.data.tags["dwell.status"] == "cached":
            assert run.data.tags["dwell.computed_run"] == computing[name].info.run_id, name


def test_force_reaches_the_report_section_of_the_forced_stage(smoke):
    tmp, _ = smoke
    sections = tmp / "data" / "report_sections"

    def rendered() -> dict:
        return {p.parent.parent.name: json.loads(p.read_text())["end_time"]
                for p in sections.glob(f"*/*/{MANIFEST}")}
    before = rendered()
    forced = cli(tmp, "experiment=smoke", "force=[relay_explorer]", "tracking=none")
    assert forced.returncode == 0, forced.stderr[-3000:]
    assert computed(last_record(tmp)) == {"relay_explorer", "report"}
    after = rendered()
    assert {n for n in after if after[n] != before.get(n)} == {"relay_explorer"}


def test_lost_tracking_records_are_logged_again_from_the_manifests(smoke):
    """A DB lost (or replaced, or a new tracking URI): the next run logs every stage it
    finds in the store from its manifest."""
    tmp, _ = smoke
    res = cli(tmp, "experiment=smoke", f"tracking.uri=sqlite:///{tmp / 'outputs' / 'new.db'}")
    assert res.returncode == 0, res.stderr[-3000:]
    assert computed(last_record(tmp)) == set()
    runs = mlflow_runs(tmp, "new.db")
    recovered = {r.data.tags["dwell.stage"]: r for r in runs if r.data.tags.get("dwell.recovered") == "true"}
    assert set(recovered) == set(registry())
    report_key = last_record(tmp)["report"]["key"]
    manifest = json.loads((tmp / "data" / "report" / report_key / MANIFEST).read_text())
    assert recovered["report"].info.start_time == int(manifest["start_time"] * 1000)
    assert all(r.info.status == "FINISHED" for r in runs)
    assert all(json.loads(p.read_text()) for p in (tmp / "data").glob(f"*/.*{RECORD_SUFFIX}"))


def test_a_single_file_preset_runs_beside_the_per_stage_ones(smoke):
    tmp, _ = smoke
    res = cli(tmp, "experiment=ch2", "fidelity=smoke", "tracking=none")
    assert res.returncode == 0, res.stderr[-3000:]
    assert computed(last_record(tmp)) == {"report"}  # relay_explorer: the smoke run's entry
    published = Path(res.stdout.strip().splitlines()[-1].removeprefix("report: "))
    assert published.parent.name.startswith("ch2+")  # fidelity=smoke changes results
    md = published.read_text()
    assert [line for line in md.splitlines() if line.startswith("## Chapter")] == [
        line for line in (tmp / "outputs" / "reports" / "smoke" / "report.md").read_text().splitlines()
        if line.startswith("## Chapter 2")]


@pytest.mark.parametrize("override, message", [
    ("target=nope", "target"),
    ("+report.typo=1", "report.typo"),
    ("report.typo=1", "report.typo"),           # rejected by Hydra at composition
    ("report.sections=[", "report.sections=["),  # override syntax
    ("report.sections=[nope]", "report.sections"),
    ("force=[nope]", "force"),
    ("tracking=mlfow", "tracking: no option 'mlfow' (options: mlflow, none) (did you mean mlflow?)"),
    ("report.sectons=[]", "report.sectons: Key 'sectons' is not in struct (did you mean sections?)"),
    ("+report.sectons=[]", "report.sectons: Key 'sectons' not in 'ReportConfig' (did you mean sections?)"),
])
def test_invalid_config_fails_with_one_line_and_writes_nothing(tmp_path, override, message):
    res = cli(tmp_path, "experiment=smoke", override)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"config error: {message}"), res.stderr
    assert not (tmp_path / "data").exists() and not (tmp_path / "outputs").exists()


def test_a_rejected_run_keeps_a_pre_created_outputs_directory(tmp_path):
    (tmp_path / "outputs").mkdir()
    res = cli(tmp_path, "experiment=smoke", "relay_explorer.dt=-1")
    assert res.returncode == 2 and "relay_explorer.dt" in res.stderr
    assert (tmp_path / "outputs").is_dir() and not any((tmp_path / "outputs").iterdir())


def test_help_lists_stages_keys_and_presets_and_paths_follow_the_checkout(tmp_path):
    helped = subprocess.run([sys.executable, "-m", "pipeline", "--help"], cwd=tmp_path, capture_output=True,
                            text=True, timeout=300)
    assert helped.returncode == 0
    presets = ", ".join(sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml")))
    for word in ("target=", "force=", "tracking=", "runtime.workers", f"experiment: {presets}", *registry()):
        assert word in helped.stdout, word
    shown = subprocess.run([sys.executable, "-m", "pipeline", "--cfg", "job", "--resolve"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
    assert f"data: {ROOT / 'data'}" in shown.stdout and "${" not in shown.stdout  # not the cwd
    unresolved = subprocess.run([sys.executable, "-m", "pipeline", "--cfg", "job"], cwd=tmp_path,
                                capture_output=True, text=True, timeout=300)
    assert "${" in unresolved.stdout and "--resolve" in unresolved.stderr
