"""The runner on a fake graph: a -> b, c (independent), b + c -> d (published)."""

import importlib.util
import json
import os
import sys
import textwrap
from dataclasses import dataclass

import pytest
from omegaconf import OmegaConf

from pipeline import runner, stage
from pipeline.callbacks import RunCheck
from pipeline.config import param
from pipeline.errors import ConfigError
from pipeline.provenance import Invocation, overrides_hash
from pipeline.stage import Stage


@dataclass
class P:
    value: float = param(1.0, ge=0)


def _stage(name, inputs=(), **kw):
    def run(cfg, ctx):
        upstream = sum(float((ctx.inputs[d] / "v.txt").read_text()) for d in ctx.inputs)
        (ctx.out / "v.txt").write_text(str(cfg.value + upstream))
        return {"value": cfg.value + upstream}
    return Stage(name=name, schema=P, run=run, inputs=inputs, **kw)


def _stamp(tree, facts):
    (tree / "provenance.json").write_text(json.dumps(facts))


STAGES = {"a": _stage("a"), "b": _stage("b", ("a",)), "c": _stage("c"),
          "d": _stage("d", ("b", "c"), publish_to="reports", finalize=_stamp)}


def _cfg(tmp_path, **over):
    base = {"target": "d", "force": False, "tracking": {"backend": "none"},
            "paths": {"data": str(tmp_path / "data"), "outputs": str(tmp_path / "out")},
            "a": {"value": 1.0}, "b": {"value": 2.0}, "c": {"value": 3.0}, "d": {"value": 0.0}}
    return OmegaConf.merge(OmegaConf.create(base), OmegaConf.create(over))


@pytest.fixture
def fake(monkeypatch, tmp_path):
    monkeypatch.setattr(runner, "registry", lambda: STAGES)
    return (lambda **over: _cfg(tmp_path, **over)), tmp_path


def computed(results):
    return sorted(n for n, r in results.items() if not r.cached)


def test_runs_graph_in_order_then_everything_is_cached(fake):
    cfg, tmp = fake
    first = runner.run(cfg(), "exp")
    assert list(first) == ["a", "b", "c", "d"]
    assert computed(first) == ["a", "b", "c", "d"]
    assert (tmp / "out" / "reports" / "exp" / "v.txt").read_text() == "6.0"
    assert computed(runner.run(cfg(), "exp")) == []


def test_changing_one_parameter_recomputes_that_stage_and_its_dependents(fake):
    cfg, _ = fake
    runner.run(cfg(), "exp")
    assert computed(runner.run(cfg(a={"value": 5.0}), "exp")) == ["a", "b", "d"]
    assert computed(runner.run(cfg(a={"value": 5.0}, c={"value": 4.0}), "exp")) == ["c", "d"]


def test_target_runs_only_what_it_needs_and_force_recomputes(fake):
    cfg, _ = fake
    assert list(runner.run(cfg(target="b"), "exp")) == ["a", "b"]
    assert computed(runner.run(cfg(target="b", force=["b"]), "exp")) == ["b"]
    assert computed(runner.run(cfg(target="b", force=True), "exp")) == ["a", "b"]


def test_execution_settings_are_outside_the_key(fake):
    cfg, tmp = fake
    one = runner.run(cfg(runtime={"workers": 1, "threads": 1}), "exp")
    two = runner.run(cfg(runtime={"workers": 2, "threads": 3, "device": "cpu"}), "exp")
    assert computed(two) == [] and {n: r.key for n, r in one.items()} == {n: r.key for n, r in two.items()}


@pytest.mark.parametrize("over, message", [
    ({"target": "nope"}, "target: unknown stage 'nope'"),
    ({"force": ["nope"]}, "force: unknown stage 'nope'"),
    ({"c": {"value": -1.0}}, "c.value: must be >= 0"),
    ({"runtime": {"device": "tpu"}}, "runtime.device: must be one of"),
    ({"tracking": {"backend": "mlfow"}}, "tracking.backend: must be one of mlflow, none"),
])
def test_bad_config_fails_before_any_work(fake, over, message):
    cfg, tmp = fake
    with pytest.raises(ConfigError, match=message):
        runner.run(cfg(**over), "exp")
    assert not (tmp / "data").exists() and not (tmp / "out").exists()


def test_the_run_start_check_plans_a_run_before_hydra_makes_its_dir_and_the_job_uses_that_plan(
        fake, monkeypatch, capsys):
    cfg, tmp = fake
    monkeypatch.setattr(stage, "registry", lambda: STAGES)
    run_dir = tmp / "out" / "runs" / "r1"
    hydra = {"hydra": {"run": {"dir": str(run_dir)}}}
    with pytest.raises(SystemExit) as exited:
        RunCheck().on_run_start(config=cfg(c={"value": -1.0}, **hydra))
    assert exited.value.code == 2
    assert capsys.readouterr().err.startswith("config error: c.value: must be >= 0")
    assert not (tmp / "out").exists() and str(run_dir) not in runner.PLANNED
    RunCheck().on_run_start(config=cfg(**hydra))
    assert runner.PLANNED[str(run_dir)].order == ["a", "b", "c", "d"]
    monkeypatch.setattr(runner, "plan", lambda *a: pytest.fail("the job planned the run again"))
    assert computed(runner.run(cfg(), "exp", Invocation("exp", run_dir=run_dir))) == ["a", "b", "c", "d"]
    assert str(run_dir) not in runner.PLANNED


def test_timing_table_and_report_path_are_printed(fake, capsys):
    cfg, tmp = fake
    runner.run(cfg(), "exp")
    runner.run(cfg(), "exp")
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[:2] for line in out[-5:-1]] == [[s, "cached"] for s in "abcd"]
    assert out[-1] == f"report: {tmp / 'out' / 'reports' / 'exp' / 'report.md'}"


def test_result_changing_overrides_publish_beside_the_plain_report(fake):
    cfg, tmp = fake
    reports = tmp / "out" / "reports"
    runner.run(cfg(), "exp", Invocation("exp", ("runtime.workers=1", "tracking=none", "force=[a]")))
    runner.run(cfg(a={"value": 5.0}), "exp", Invocation("exp", ("a.value=5.0", "runtime.workers=1")))
    changed = f"exp+{overrides_hash(['a.value=5.0'])}"
    assert sorted(p.name for p in reports.iterdir() if not p.name.startswith(".")) == ["exp", changed]
    assert (reports / "exp" / "v.txt").read_text() == "6.0"  # not replaced by the override run
    facts = json.loads((reports / changed / "provenance.json").read_text())
    assert facts["result_overrides"] == ["a.value=5.0"] and facts["report"] == changed
    assert [(s["stage"], s["status"]) for s in facts["stages"]] == [
        ("a", "computed"), ("b", "computed"), ("c", "cached"), ("d", "computed")]


def test_publish_replaces_the_tree_and_clears_a_killed_publisher(tmp_path):
    src, dest = tmp_path / "src", tmp_path / "reports" / "exp"
    src.mkdir(mode=0o700)  # as a store entry made by tempfile.mkdtemp
    (src / "f.txt").write_text("new")
    leftover = dest.with_name(".exp.tmp-dead")
    (leftover / "sub").mkdir(parents=True)
    runner.publish(src, dest, finalize=lambda tree: (tree / "g.txt").write_text("added"))
    assert sorted(p.name for p in dest.iterdir()) == ["f.txt", "g.txt"] and not leftover.exists()
    assert dest.stat().st_mode & 0o777 == 0o777 & ~runner._umask()


def test_a_rejected_run_removes_only_what_it_created(tmp_path):
    outputs = tmp_path / "outputs"
    outputs.mkdir()  # created by the user before the run
    run_dir = outputs / "runs" / "2026-01-01" / "00-00-00"
    existed = runner.existing_dirs(run_dir)
    run_dir.mkdir(parents=True)
    (run_dir / ".hydra").mkdir()
    runner.remove_run_dir(run_dir, outputs, existed)
    assert outputs.is_dir() and not any(outputs.iterdir())
    runner.remove_run_dir(outputs, outputs, runner.existing_dirs(outputs))  # pre-existing: kept
    assert outputs.is_dir()


def test_editing_a_stage_function_body_recomputes_it(monkeypatch, tmp_path):
    """The stale-code test at the runner: same config, edited code -> new key, recomputed."""
    source = tmp_path / "dwell_fake_stage.py"

    def load(body: str):
        source.write_text(textwrap.dedent(f"""
            def run(cfg, ctx):
                (ctx.out / "v.txt").write_text(str({body}))
                return {{}}
            """))
        spec = importlib.util.spec_from_file_location("dwell_fake_stage", source)
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, "dwell_fake_stage", module)
        spec.loader.exec_module(module)
        stages = {**STAGES, "a": Stage(name="a", schema=P, run=module.run)}  # the config names b, c, d too
        monkeypatch.setattr(runner, "registry", lambda: stages)
        return runner.run(_cfg(tmp_path, target="a"), "exp")["a"]

    first, again = load("cfg.value"), load("cfg.value")
    edited = load("cfg.value * 2")
    assert again.cached and again.key == first.key
    assert not edited.cached and edited.key != first.key
    assert (edited.path / "v.txt").read_text() == "2.0"


def test_stage_code_hashes_are_kept_until_a_project_source_file_changes(tmp_path, monkeypatch):
    stages = stage.registry().values()
    kept = runner._StageCode()
    monkeypatch.setattr(runner._StageCode, "file", staticmethod(lambda: tmp_path / "kept.json"))
    assert all(kept.code(st) == st.code() for st in stages)
    kept.save()
    again = runner._StageCode()  # another process: served from the file, not hashed
    assert all(again._get("code", (st.run, st.schema.__module__), lambda: pytest.fail("hashed again"))
               == st.code() for st in stages)
    # the stamp: every source file's size and modification time; none while one was just written
    package = tmp_path / "tree" / "pipeline"
    package.mkdir(parents=True)
    monkeypatch.setattr(runner, "ROOT", tmp_path / "tree")
    (package / "a.py").write_text("x = 1\n")
    assert runner._StageCode._stamp() is None
    old = 1_000_000_000_000_000_000
    os.utime(package / "a.py", ns=(old, old))
    stamp = runner._StageCode._stamp()
    assert stamp is not None and runner._StageCode._stamp() == stamp
    (package / "b.py").write_text("")
    os.utime(package / "b.py", ns=(old, old))
    assert runner._StageCode._stamp() not in (None, stamp)
