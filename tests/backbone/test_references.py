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
                            "text": {"t": "n=${a.x}"}, "gone": {"g": "${nope.x}"}, "miss": {"m": "${c}"},
                            "c": "???"})
    assert references.resolved(cfg.a) == {"x": 1, "up": [1, 1], "rel": 1, "via": 1}
    assert references.resolved(cfg.a) == OmegaConf.to_container(cfg.a, resolve=True)
    assert [references.resolved(cfg[k]) for k in ("env", "text", "gone", "miss")] == [None] * 4
