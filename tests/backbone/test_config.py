import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pipeline import config
from pipeline.config import PROJECT_ROOT, RunConfig, param, path_problem, validate, validate_run
from pipeline.errors import ConfigError
from pipeline.stage import registry


@dataclass
class Inner:
    radius: float = param(1.0, gt=0)


@dataclass
class Schema:
    k: float = param(1.0, gt=0, doc="gain")
    dt: float = param(0.01, gt=0)
    gains: list[float] = param([1.0, 2.0], ge=0)
    inner: Inner = field(default_factory=Inner)
    lo: float = 0.0
    hi: float = 1.0
    limit: float = param(1.0, gt=0, finite=False, doc="may be inf")
    points: list[list[float]] = param([[0.0, 0.0]])
    seed: int = 0
    world_seed: int = 0

    def problems(self):
        if self.lo >= self.hi:
            yield "lo", f"must be < hi ({self.hi})"


def test_valid_config_becomes_schema_object():
    obj = validate(Schema, OmegaConf.create({"k": 2, "inner": {"radius": 0.5}}), "stage")
    assert isinstance(obj, Schema) and obj.k == 2.0 and obj.inner.radius == 0.5


def test_ints_are_accepted_where_floats_are_expected_also_in_nested_lists():
    obj = validate(Schema, OmegaConf.create({"points": [[0, 0], [0.5, 0]], "gains": [1, 2], "k": 3}), "stage")
    assert obj.points == [[0.0, 0.0], [0.5, 0.0]] and all(type(x) is float for p in obj.points for x in p)
    assert obj.gains == [1.0, 2.0] and type(obj.k) is float


def test_a_field_declared_infinite_capable_takes_inf_but_never_nan():
    assert validate(Schema, OmegaConf.create({"limit": math.inf}), "stage").limit == math.inf
    with pytest.raises(ConfigError, match=r"^stage.limit: must not be nan \(got nan\)$"):
        validate(Schema, OmegaConf.create({"limit": math.nan}), "stage")


@pytest.mark.parametrize("node, expected", [
    ({"k": -1}, "stage.k: must be > 0"),
    ({"dt": 0}, "stage.dt: must be > 0"),
    ({"gains": [1.0, -2.0]}, "stage.gains: must be >= 0"),
    ({"inner": {"radius": -3}}, "stage.inner.radius: must be > 0"),
    ({"k": "abc"}, "stage.k:"),
    ({"typo": 1}, "stage.typo:"),
    ({"lo": 2.0}, "stage.lo: must be < hi"),
    ({"k": math.nan}, "stage.k: must be finite (got nan)"),
    ({"k": math.inf}, "stage.k: must be finite (got inf)"),
    ({"lo": -math.inf}, "stage.lo: must be finite"),  # no param(): still finite
    ({"gains": [1.0, math.nan]}, "stage.gains: must be finite"),
    ({"points": [[0.0, math.inf]]}, "stage.points: must be finite"),
    ({"inner": {"radius": math.inf}}, "stage.inner.radius: must be finite"),
    ({"seed": -1}, "stage.seed: must be >= 0"),
    ({"world_seed": 2**40}, "stage.world_seed: must be <= 4.29497e+09"),
    ({"points": [[0, "x"]]}, "stage.points[0]:"),
])
def test_invalid_config_is_one_line_naming_the_key(node, expected):
    with pytest.raises(ConfigError) as err:
        validate(Schema, OmegaConf.create(node), "stage")
    message = str(err.value)
    assert message.startswith(expected)
    assert "\n" not in message


def test_an_interpolated_value_names_its_source_key():
    cfg = OmegaConf.create({"shared": {"r": -1.0}, "stage": {"inner": {"radius": "${shared.r}"}}})
    with pytest.raises(ConfigError, match=r"^stage.inner.radius \(set by shared.r\): must be > 0"):
        validate(Schema, cfg.stage, "stage")
    cfg = OmegaConf.create({"shared": {"p": [[0, "x"]]}, "stage": {"points": "${shared.p}"}})
    with pytest.raises(ConfigError, match=r"^stage.points\[0\] \(set by shared.p\):"):
        validate(Schema, cfg.stage, "stage")


def test_missing_node_is_reported():
    with pytest.raises(ConfigError, match="^stage: missing config node"):
        validate(Schema, None, "stage")


# ----------------------------------------------------------------------------- footprint
@dataclass
class Grid:
    cells: int = param(10, ge=1)

    def footprint(self):
        yield "cells", self.cells * 8.0


@dataclass
class Sim:
    steps: int = param(100, ge=1)
    draws: int = param(10, ge=1)
    grid: Grid = field(default_factory=Grid)

    def footprint(self):
        yield "steps", self.steps * 3 * 8.0  # the trajectory
        yield "draws", self.steps * self.draws * 3 * 8.0  # the Monte Carlo batch


def test_footprint_collects_every_level_with_full_keys():
    sizes = dict(config.footprint(Sim(), "sim"))
    assert sizes == {"sim.grid.cells": 80.0, "sim.steps": 2400.0, "sim.draws": 24000.0}


def test_a_config_that_cannot_fit_in_memory_names_its_biggest_key(monkeypatch):
    monkeypatch.setattr(config, "available_memory", lambda: 1e6)
    assert validate(Sim, OmegaConf.create({"steps": 1000, "draws": 10}), "sim").draws == 10  # 264 KB
    with pytest.raises(ConfigError) as err:
        validate(Sim, OmegaConf.create({"steps": 1000, "draws": 1000}), "sim")  # 24 MB
    assert str(err.value) == ("sim.draws: needs about 22.9 MiB of the stage's 22.9 MiB of memory, "
                              "more than the 977 KiB available")
    with pytest.raises(ConfigError, match=r"^sim.grid.cells: needs about 7.45 GiB"):
        validate(Sim, OmegaConf.create({"grid": {"cells": 10**9}}), "sim")


def test_the_memory_check_runs_only_on_an_otherwise_valid_config(monkeypatch):
    monkeypatch.setattr(config, "available_memory", lambda: 1.0)
    with pytest.raises(ConfigError, match=r"^sim.steps: must be >= 1"):
        validate(Sim, OmegaConf.create({"steps": 0}), "sim")


def test_available_memory_is_positive_and_at_most_the_machine_total():
    total = int(next(line for line in Path("/proc/meminfo").read_text().splitlines()
                     if line.startswith("MemTotal")).split()[1]) * 1024
    assert 0 < config.available_memory() <= total


# ----------------------------------------------------------------------------- top level
def _run_cfg(tmp_path, **over):
    base = {"target": "a", "force": False, "seed": 0, "tracking": "none", "verify": "quick",
            "paths": {"data": str(tmp_path / "data"), "outputs": str(tmp_path / "out")},
            "a": {"value": 1.0}}
    return OmegaConf.merge(OmegaConf.create(base), OmegaConf.create(over))


def test_the_top_level_schema_accepts_a_valid_run(tmp_path):
    run = validate_run(_run_cfg(tmp_path, seed=3, target=["a"]), ["a"])
    assert isinstance(run, RunConfig) and run.seed == 3 and run.paths.data == str(tmp_path / "data")


@pytest.mark.parametrize("over, expected", [
    ({"seed": -1}, "seed: must be >= 0 (got -1)"),
    ({"seed": 2**40}, "seed: must be <= 4.29497e+09"),
    ({"seed": 1.5}, "seed:"),
    ({"target": []}, "target: must name at least one stage"),
    ({"foo": 1}, "foo: unknown top-level key (known: "),
    ({"sed": 1}, "sed: unknown top-level key (did you mean seed?)"),
    ({"verify": "some"}, "verify: must be one of quick, full (got 'some')"),
    ({"paths": {"data": ""}}, "paths.data: must not be empty"),
    ({"paths": {"outputs": "  "}}, "paths.outputs: must not be empty"),
    ({"paths": {"data": str(PROJECT_ROOT)}}, "paths.data: must not be the project root"),
    ({"paths": {"cache": "x"}}, "paths.cache:"),
])
def test_bad_top_level_values_are_one_line_naming_the_key(tmp_path, over, expected):
    with pytest.raises(ConfigError) as err:
        validate_run(_run_cfg(tmp_path, **over), ["a"])
    assert str(err.value).startswith(expected) and "\n" not in str(err.value)


def test_a_path_that_is_a_file_or_under_one_is_rejected(tmp_path):
    (tmp_path / "file").write_text("x")
    assert path_problem(str(tmp_path / "file")) == f"{tmp_path / 'file'} is a file"
    assert path_problem(str(tmp_path / "file" / "a" / "b")) == (
        f"{tmp_path / 'file'} is a file, so {tmp_path / 'file' / 'a' / 'b'} cannot be created")
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    assert path_problem(str(tmp_path / "link" / "x")) == f"{tmp_path / 'link'} is a broken symbolic link"
    with pytest.raises(ConfigError, match=r"^paths.outputs: .* is a file, so"):
        validate_run(_run_cfg(tmp_path, paths={"outputs": str(tmp_path / "file" / "out")}), ["a"])


def test_an_existing_or_creatable_directory_is_accepted(tmp_path):
    assert path_problem(str(tmp_path)) is None
    assert path_problem(str(tmp_path / "new" / "deeper")) is None
    assert path_problem("relative/dir") is None
    assert not (tmp_path / "new").exists()  # checking creates nothing


def test_a_path_on_a_read_only_place_is_rejected(tmp_path, monkeypatch):
    ro = tmp_path / "ro"  # as if on a read-only mount: access(2) says EROFS, also to root
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: real(p, mode) and Path(p) != ro)
    assert path_problem(str(ro)) == f"{ro} is not writable"
    assert path_problem(str(ro / "store")) == f"{ro} is not writable, so {ro / 'store'} cannot be created"
    assert path_problem(str(tmp_path / "rw")) is None


@pytest.mark.parametrize("experiment", ["smoke", "paper"])
def test_every_key_of_the_shipped_config_is_known_to_the_top_level_schema(experiment):
    with initialize_config_dir(str(PROJECT_ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={experiment}"])
    run = validate_run(cfg, registry())
    assert run.seed == 0 and run.verify == "quick"


@pytest.mark.parametrize("experiment", ["smoke", "paper"])
def test_the_direct_conversion_gives_what_the_structured_merge_gives(experiment):
    """validate() converts plain nodes itself (_convert) instead of through OmegaConf's
    structured merge (_structured); for every shipped stage config both must give equal
    objects and byte-identical plain configs (so that no cache key changes)."""
    from pipeline.store import canonical_json

    with initialize_config_dir(str(PROJECT_ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={experiment}"])
    for name, stage in registry().items():
        plain = OmegaConf.to_container(cfg[name], resolve=True)
        direct = config._convert(stage.schema, plain, objects=True)
        merged = config._structured(stage.schema, plain)
        assert direct == merged, name
        structured = OmegaConf.to_container(OmegaConf.structured(merged), resolve=True, enum_to_str=True)
        assert canonical_json(config.to_plain(direct)) == canonical_json(structured), name


@pytest.mark.parametrize("hint, value", [
    (int, 1.0), (int, True), (float, "1"), (str, 3), (str, "${a.b}"), (str, "???"), (bool, 1),
    (list[float], (1.0,)), (list[float], [1.0, "x"]), (Inner, {"radius": 1.0, "typo": 2}),
    (Inner, None), (Any, Inner()),
])
def test_values_the_direct_conversion_cannot_vouch_for_go_to_the_structured_merge(hint, value):
    with pytest.raises(config._Unsure):
        config._convert(hint, value, objects=True)


def test_defaults_are_converted_like_given_values():
    @dataclass
    class IntDefaults:
        x: float = 1
        xs: list[float] = param([1, 2])

    plain = config.to_plain(validate(IntDefaults, OmegaConf.create({}), "s"))
    assert plain == {"x": 1.0, "xs": [1.0, 2.0]} and type(plain["x"]) is float
    structured = config.to_plain(OmegaConf.structured(IntDefaults()))
    assert repr(config.to_plain(IntDefaults())) == repr(structured) == "{'x': 1.0, 'xs': [1.0, 2.0]}"


def test_stage_rules_that_held_are_not_checked_again_for_the_same_config_and_code(tmp_path, monkeypatch):
    monkeypatch.setattr(config._Held, "file", staticmethod(lambda: tmp_path / "held.json"))
    monkeypatch.setattr(config, "_HELD", config._Held())
    schema = registry()["relay_explorer"].schema
    with initialize_config_dir(str(PROJECT_ROOT / "conf"), version_base="1.3"):
        node = compose("config", overrides=["experiment=smoke"]).relay_explorer
    checked = []
    real = config.problems_of
    monkeypatch.setattr(config, "problems_of", lambda obj, key="": checked.append(key) or real(obj, key))
    first = validate(schema, node, "relay_explorer", memo=True)
    config._HELD = config._Held()  # as a new process: read back from the file
    assert validate(schema, node, "relay_explorer", memo=True) == first
    assert checked.count("relay_explorer") == 1
    node.dt = 0.01  # another config: checked
    validate(schema, node, "relay_explorer", memo=True)
    with pytest.raises(ConfigError, match=r"^relay_explorer.dt: must be > 0"):
        node.dt = -1.0  # never held
        validate(schema, node, "relay_explorer", memo=True)
    node.dt = first.dt
    monkeypatch.setattr(config, "code_hash", lambda refs: "edited")  # other code: checked again
    validate(schema, node, "relay_explorer", memo=True)
    assert checked.count("relay_explorer") == 4
    monkeypatch.setattr(config, "available_memory", lambda: 1.0)  # the memory check always runs
    with pytest.raises(ConfigError, match="of memory, more than the 1 B available"):
        validate(schema, node, "relay_explorer", memo=True)
