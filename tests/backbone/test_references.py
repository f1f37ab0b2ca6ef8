"""References resolved without OmegaConf's grammar (pipeline.references) resolve as
OmegaConf resolves them."""

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline import references
from pipeline.config import PROJECT_ROOT
from pipeline.stage import registry

PRESETS = sorted(p.stem for p in (PROJECT_ROOT / "conf" / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("experiment", PRESETS)
def test_every_stage_config_resolves_as_omegaconf_resolves_it_without_its_grammar(experiment, monkeypatch):
    import omegaconf.base

    with initialize_config_dir(str(PROJECT_ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={experiment}"])
    nodes = [k for k in cfg if OmegaConf.is_config(cfg._get_node(k))]
    expected = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in nodes}
    ours = {k: v for k in nodes if (v := references.resolved(cfg[k])) is not None}
    assert ours == {k: expected[k] for k in ours}
    tree = references.Unresolved(cfg)  # one tree for every node, as a plan shares it
    assert {k: v for k in nodes if (v := references.resolved(cfg[k], tree)) is not None} == ours
    monkeypatch.setattr(omegaconf.base, "parse", lambda *a, **k: pytest.fail("parsed an interpolation"))
    assert {n: references.resolved(cfg[n]) for n in registry()} == {n: expected[n] for n in registry()}


def test_relative_and_chained_references_resolve_and_anything_else_is_left_to_omegaconf():
    cfg = OmegaConf.create({"a": {"x": 1, "up": "${..b}", "rel": "${.x}", "via": "${a.rel}"},
                            "b": [1, "${a.x}"], "env": {"e": "${oc.env:DWELL_TEST_UNSET,7}"},
                            "text": {"t": "n=${a.x}, ${a.rel}"}, "gone": {"g": "${nope.x}"},
                            "miss": {"m": "${c}"}, "c": "???"})
    assert references.resolved(cfg.a) == {"x": 1, "up": [1, 1], "rel": 1, "via": 1}
    assert references.resolved(cfg.a) == OmegaConf.to_container(cfg.a, resolve=True)
    assert references.resolved(cfg.text) == OmegaConf.to_container(cfg.text, resolve=True) == {"t": "n=1, 1"}
    assert [references.resolved(cfg[k]) for k in ("env", "gone", "miss")] == [None] * 3


# values the plain resolver takes (each checked against OmegaConf), and values it leaves
RESOLVED = ["${oc.env:DWELL_TEST_SET}", "${oc.env:DWELL_TEST_SET,null}", "${oc.env:DWELL_TEST_UNSET,null}",
            "${oc.env:DWELL_TEST_UNSET,.}", "${oc.env:DWELL_TEST_UNSET,a/b-c.d}",
            "${oc.env:DWELL_TEST_UNSET,.}/data", "x${a.n}y${a.f}${a.none}", "${a.s}/${a.n}", "plain",
            "${.n}-${..a.s}"]
LEFT = ["${oc.env:DWELL_TEST_UNSET}", "${oc.env:DWELL_TEST_UNSET,7}", "${oc.env:DWELL_TEST_UNSET,true}",
        "${oc.env:DWELL_TEST_UNSET,NaN}", "${oc.env:DWELL_TEST_UNSET, x}", "${oc.env:DWELL_TEST_UNSET,'x'}",
        "${now:%Y}", "\\${a.n}", "${a.l}/x", "${a.${a.s}}", "a${a.n", "${oc.decode:${a.s}}"]


@pytest.mark.parametrize("value", RESOLVED + LEFT)
def test_the_plain_tree_resolves_env_and_text_as_omegaconf_or_leaves_them(value, monkeypatch):
    monkeypatch.setenv("DWELL_TEST_SET", "from-env")
    monkeypatch.delenv("DWELL_TEST_UNSET", raising=False)
    plain = {"a": {"n": 3, "f": 0.5, "none": None, "s": "n", "l": [1]}, "b": {"v": value, "n": 4}}
    if value in LEFT:
        with pytest.raises(references.NeedsGrammar):
            references.resolved_tree(plain)
        return
    expected = OmegaConf.to_container(OmegaConf.create(plain), resolve=True)
    assert references.resolved_tree(plain) == expected
    assert references.resolved_tree(plain, skip=("a",)) == {"b": expected["b"]}


@pytest.mark.parametrize("experiment", PRESETS)
@pytest.mark.parametrize("env", [{}, {"DWELL_ROOT": "/somewhere", "MLFLOW_TRACKING_URI": "http://host:5000"}])
def test_a_composed_job_config_resolves_as_omegaconf_does_without_omegaconf(experiment, env, monkeypatch):
    for name in ("DWELL_ROOT", "MLFLOW_TRACKING_URI"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with initialize_config_dir(str(PROJECT_ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={experiment}"])
    plain = OmegaConf.to_container(cfg, resolve=False)
    assert references.resolved_tree(plain) == OmegaConf.to_container(cfg, resolve=True)


@pytest.mark.parametrize("experiment", PRESETS)
def test_a_plan_from_the_plain_copy_is_the_plan_from_the_composed_config(experiment, tmp_path):
    """What pipeline.fastrun plans without OmegaConf is what RunCheck plans with it."""
    from pipeline import runner

    overrides = [f"experiment={experiment}", "target=report", f"paths.data={tmp_path / 'd'}",
                 f"paths.outputs={tmp_path / 'o'}"]
    with initialize_config_dir(str(PROJECT_ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    plain = OmegaConf.to_container(cfg, resolve=False)
    assert runner.plan(references.resolved_tree(plain), registry(), raw=plain) == runner.plan(cfg, registry())
