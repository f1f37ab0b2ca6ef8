"""The runner on a fake three-stage graph: a -> b, c (independent), b -> report-like d."""

from dataclasses import dataclass

import pytest
from omegaconf import OmegaConf

from pipeline import runner
from pipeline.config import param
from pipeline.errors import ConfigError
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


STAGES = {"a": _stage("a"), "b": _stage("b", ("a",)), "c": _stage("c"),
          "d": _stage("d", ("b", "c"), publish_to="reports")}


@pytest.fixture
def fake(monkeypatch, tmp_path):
    monkeypatch.setattr(runner, "registry", lambda: STAGES)

    def cfg(**over):
        base = {"target": "d", "force": False, "tracking": "none",
                "paths": {"data": str(tmp_path / "data"), "outputs": str(tmp_path / "out")},
                "a": {"value": 1.0}, "b": {"value": 2.0}, "c": {"value": 3.0}, "d": {"value": 0.0}}
        return OmegaConf.merge(OmegaConf.create(base), OmegaConf.create(over))
    return cfg, tmp_path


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


@pytest.mark.parametrize("over, message", [
    ({"target": "nope"}, "target: unknown stage 'nope'"),
    ({"force": ["nope"]}, "force: unknown stage 'nope'"),
    ({"c": {"value": -1.0}}, "c.value: must be >= 0"),
])
def test_bad_config_fails_before_any_work(fake, over, message):
    cfg, tmp = fake
    with pytest.raises(ConfigError, match=message):
        runner.run(cfg(**over), "exp")
    assert not (tmp / "data").exists() and not (tmp / "out").exists()


def test_timing_table_lists_every_stage(fake, capsys):
    cfg, _ = fake
    runner.run(cfg(), "exp")
    runner.run(cfg(), "exp")
    out = capsys.readouterr().out.splitlines()
    last = out[-4:]
    assert [line.split()[:2] for line in last] == [[s, "cached"] for s in "abcd"]
