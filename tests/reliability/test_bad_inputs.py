"""Bad inputs (issue 15): each is one line naming the key, exit 2, nothing written.

The cases are generated from the schemas: every numeric key of every stage (and of
``runtime``) with ``nan``, ``inf`` (unless the field may be infinite), ``-1`` where that
is out of range, and a huge value where an upper bound or a memory footprint applies;
plus the hand-written cases of the issue (top-level keys, paths, cross-field rules).

Every generated case goes through the checks of :func:`pipeline.config.validate`
in-process (the whole of it where OmegaConf's type check decides). Through the real CLI
go all hand-written cases and a seeded sample of the generated ones (one per stage and
kind, every kind present), at least 60 in all (``DWELL_BAD_INPUTS=all``: every generated case),
2 at a time as processes forked from one warm interpreter (``cli_fork.py``); one case
also runs as a plain ``python -m pipeline`` subprocess, to show both see the same.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from pipeline import config
from pipeline.errors import ConfigError
from pipeline.runtime import RuntimeConfig
from pipeline.stage import registry

HUGE = 10**12
CLI_CASES = 62  # through the CLI: every hand-written case and a seeded sample of generated ones
PARALLEL = 2  # CLI cases at a time

# (override, keys the line may name).
# The world.landmarks zigzag and the order [0,1,0,1,2] make the tour reverse (a U-turn).
# {file} is a regular file in the case's own directory.
HAND = [
    ("seed=-1", ("seed",)),
    ("seed=nan", ("seed",)),
    ("seed=99999999999", ("seed",)),
    ("+foo=1", ("foo",)),
    ("+sed=1", ("sed",)),
    ("target=[]", ("target",)),
    ("target=nope", ("target",)),
    ("force=[nope]", ("force",)),
    ("verify=sometimes", ("verify",)),
    ("tracking=wandb", ("tracking",)),
    ("paths.data=", ("paths.data",)),
    ("paths.outputs=", ("paths.outputs",)),
    ("paths.data=.", ("paths.data",)),  # the project root (the CLI runs there)
    ("paths.data={file}", ("paths.data",)),
    ("paths.data={file}/store", ("paths.data",)),
    ("paths.outputs={file}", ("paths.outputs",)),
    ("paths.outputs={file}/out", ("paths.outputs",)),
    ("runtime.device=tpu", ("runtime.device",)),
    ("runtime.workers=-1", ("runtime.workers",)),
    ("relay_explorer.horizon_s=inf", ("relay_explorer.horizon_s",)),
    ("relay_explorer.horizon_s=1e9", ("relay_explorer.horizon_s",)),
    ("relay_explorer.dt=100", ("relay_explorer.dt",)),
    ("relay_explorer.montecarlo.draws=100000000", ("relay_explorer.montecarlo.draws",)),
    ("relay_explorer.x_r_init=[nan,-5.15]", ("relay_explorer.x_r_init",)),
    ("relay_explorer.omega=nan", ("relay_explorer.omega",)),
    ("nonholonomic.dt=inf", ("nonholonomic.dt",)),
    ("nonholonomic.projection.lo=[nan,-2.0,-6.3]", ("nonholonomic.projection.lo",)),
    ("nonholonomic.circle.settle_s=100", ("nonholonomic.circle.settle_s",)),
    ("nonholonomic.circle.dt=100", ("nonholonomic.circle.dt",)),
    ("world.region_radius=2.0", ("world.region_radius",)),  # regions overlap
    ("world.landmarks=[[0,0],[6,0],[0.5,1.7],[6,1.8],[0,3.4]]", ("nonholonomic.reference.order",)),
    ("nonholonomic.reference.order=[0,1,0,1,2]", ("nonholonomic.reference.order",)),  # a U-turn
    ("world.landmarks=[[0,0],[3,nan]]", ("world.landmarks",)),
    ("nonholonomic.montecarlo.draws=100000000", ("nonholonomic.montecarlo.draws",)),
    ("landmarks.camera.width=100000", ("landmarks.camera.width",)),
    ("landmarks.sets.train_circle.sequences=10000000", ("landmarks.sets.train_circle.sequences",)),
    ("localizer.batch_size=100000000", ("localizer.batch_size",)),
    ("adaptive.gains.Gamma_W=inf", ("adaptive.gains.Gamma_W",)),
    ("adaptive.horizon_s=1e12", ("adaptive.horizon_s",)),
    ("drift_data.horizon_s=1e12", ("drift_data.horizon_s",)),
]


# ----------------------------------------------------------------------------- generation
def _numeric(value) -> bool:
    return any(True for _ in config._numbers(value))


def _replace_first(value, bad):
    """``value`` with its first number replaced by ``bad`` (lists keep their shape)."""
    if isinstance(value, list):
        return [_replace_first(value[0], bad), *copy.deepcopy(value[1:])] if value else [bad]
    return bad


def _fields(obj, prefix):
    for f in dataclasses.fields(obj):
        value, key = getattr(obj, f.name), f"{prefix}.{f.name}"
        if dataclasses.is_dataclass(value):
            yield from _fields(value, key)
        elif _numeric(value):
            yield key, f, value


def _set(obj, rel: str, value) -> None:
    *parents, name = rel.split(".")
    for part in parents:
        obj = getattr(obj, part)
    setattr(obj, name, value)


def _set_item(tree: dict, path: list[str], value) -> None:
    for part in path[:-1]:
        tree = tree[part]
    tree[path[-1]] = value


def _overflows(obj, prefix: str, key: str, value) -> bool:
    """Whether setting ``key`` to ``value``, an otherwise valid config, fails the memory
    check (as :func:`pipeline.config.validate` applies it)."""
    trial = copy.deepcopy(obj)
    _set(trial, key[len(prefix) + 1:], value)
    valid = next(config.problems_of(trial, prefix), None) is None
    return valid and config._memory_problem(trial, prefix) is not None


def _bad_values(obj, prefix: str, key: str, f: dataclasses.Field, value):
    """``(kind, bad value)`` for one numeric field."""
    meta = f.metadata
    ints = all(isinstance(x, int) and not isinstance(x, bool) for x in _flat(value))
    yield "nan", _replace_first(value, math.nan)
    if meta.get("finite", True):
        yield "inf", _replace_first(value, math.inf)
    ge, gt = meta.get("ge"), meta.get("gt")
    if config._is_seed(f.name) or (ge is not None and -1 < ge) or (gt is not None and -1 <= gt):
        yield "-1", _replace_first(value, -1 if ints else -1.0)
    huge = _replace_first(value, HUGE if ints else float(HUGE))
    bounded = any(meta.get(b) is not None and HUGE > meta[b] for b in ("le", "lt"))
    if bounded or config._is_seed(f.name) or _overflows(obj, prefix, key, huge):
        yield "huge", huge


def _flat(value):
    if isinstance(value, list):
        for v in value:
            yield from _flat(v)
    else:
        yield value


def generated_cases(cfg) -> list[tuple[str, object, str, str]]:
    """``(key, bad value, kind, target)`` for every numeric key of every schema, from the
    composed smoke config ``cfg``."""
    cases = []
    for name, schema in sorted(_schemas().items()):
        target = "relay_explorer" if name == "runtime" else name
        obj = config.validate(schema, cfg.get(name), name)
        for key, f, value in _fields(obj, name):
            for kind, bad in _bad_values(obj, name, key, f, value):
                cases.append((key, bad, kind, target))
    return cases


def render(value) -> str:
    """A value as Hydra override syntax."""
    if isinstance(value, list):
        return "[" + ",".join(render(v) for v in value) + "]"
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return repr(value)


# ----------------------------------------------------------------------------- validation
def _schemas():
    return {**{name: st.schema for name, st in registry().items()}, "runtime": RuntimeConfig}


def test_every_generated_bad_value_is_rejected_naming_its_key(h):
    """All generated cases through :func:`pipeline.config.validate`, as ``runner.plan``
    calls it for each node (on the node resolved once, so the battery stays fast)."""
    base = h.smoke_config()
    cases = generated_cases(base)
    kinds = {kind for _, _, kind, _ in cases}
    assert len(cases) >= 200 and kinds >= {"nan", "inf", "-1", "huge"}, (len(cases), kinds)
    schemas = _schemas()
    nodes = {name: OmegaConf.to_container(base[name], resolve=True) for name in schemas}
    objs = {name: config.validate(schema, nodes[name], name) for name, schema in schemas.items()}
    failures = []
    for key, bad, _, _ in cases:
        name, *rel = key.split(".")
        try:
            if _type_breaking(bad, getattr(objs[name], rel[0]) if len(rel) == 1 else None):
                node = copy.deepcopy(nodes[name])  # OmegaConf's type check: the whole validate
                _set_item(node, rel, bad)
                config.validate(schemas[name], node, name)
            else:  # what validate checks after OmegaConf's merge (that merge is slow: 0.1 s a node)
                trial = copy.deepcopy(objs[name])
                _set(trial, ".".join(rel), bad)
                found = next(config.problems_of(trial, name), None) or config._memory_problem(trial, name)
                if found is not None:
                    raise ConfigError(f"{found[0]}: {found[1]}")
            failures.append(f"{key}={render(bad)}: accepted")
        except ConfigError as err:
            if not str(err).startswith(key) or "\n" in str(err):
                failures.append(f"{key}={render(bad)}: {err}")
    assert not failures, f"{len(failures)} of {len(cases)}:\n" + "\n".join(failures)


def _type_breaking(bad, current) -> bool:
    """Whether OmegaConf's merge rejects ``bad`` for a top-level field holding ``current``
    (a non-integer for an int field); nested fields go through the object check."""
    return isinstance(current, int) and not isinstance(current, bool) and not (
        isinstance(bad, int) or (isinstance(bad, float) and bad.is_integer()))


# ----------------------------------------------------------------------------- CLI level
def cli_cases(cfg) -> dict[str, tuple[str, tuple[str, ...], str]]:
    """``{id: (override(s), keys the line may name, kind)}`` for the CLI battery."""
    cases = {f"hand:{o}": (o, keys, "hand") for o, keys in HAND}
    raw = OmegaConf.to_container(cfg, resolve=False)
    generated = [c for c in generated_cases(cfg) if not _interpolated(raw, c[0])]  # set elsewhere
    if os.environ.get("DWELL_BAD_INPUTS") != "all":
        groups: dict[tuple[str, str], list] = {}
        for case in generated:
            groups.setdefault((case[0].split(".")[0], case[2]), []).append(case)
        rng = random.Random(15)
        picks = [rng.choice(group) for group in groups.values()]
        rng.shuffle(picks)
        firsts = list({c[2]: c for c in reversed(picks)}.values())  # the first case of each kind
        picks = firsts + [c for c in picks if c not in firsts]
        generated = picks[:max(CLI_CASES - len(HAND), 0)]
    for key, bad, kind, target in generated:
        override = f"{key}={render(bad)}"
        cases[f"gen:{override}"] = (f"{_hydra_override(cfg, key, bad)} target={target}", (key,), kind)
    return cases


def _interpolated(raw, key: str) -> bool:
    """Whether a node above ``key`` in the unresolved config is an interpolation
    (``planner.loop: ${nonholonomic}``): the user sets such a key at its source."""
    for part in key.split(".")[:-1]:
        raw = raw.get(part) if isinstance(raw, dict) else None
        if isinstance(raw, str):
            return True
    return False


def _hydra_override(cfg, key: str, bad) -> str:
    """``key=bad`` as a user would write it, where ``key`` (a schema default) is absent
    from the composed ``cfg``: its deepest present ancestor set to a dict
    (``++a.b={c:{d:bad}}``)."""
    parts = key.split(".")
    have = max(i for i in range(1, len(parts) + 1) if OmegaConf.select(cfg, ".".join(parts[:i])) is not None)
    if have == len(parts):
        return f"{key}={render(bad)}"
    value = render(bad)
    for part in reversed(parts[have + 1:]):
        value = f"{{{part}:{value}}}"
    return f"++{'.'.join(parts[:have + 1])}={value}"


def _argv(override: str, tmp: Path) -> list[str]:
    """The CLI arguments of a case; a stage's (or world's) key runs the stage(s) reading it."""
    first = override.lstrip("+").split(".")[0]
    target = first if first in registry() else "relay_explorer"
    target = "[nonholonomic,landmarks]" if first == "world" else target
    return ["experiment=smoke", "tracking=none", f"paths.data={tmp / 'data'}",
            f"paths.outputs={tmp / 'outputs'}", f"target={target}",
            *override.format(file=tmp / "file").split(" ")]


@pytest.fixture(scope="module")
def battery(h, tmp_path_factory):
    """Every CLI case run: ``(cases, {id: (result, tree before, tree after)})``. Each case
    has its own directory holding a regular file (``{file}``); its store and outputs
    would go there. Cases run 2 at a time."""
    cases = cli_cases(h.smoke_config())
    base = tmp_path_factory.mktemp("bad-inputs")
    jobs, dirs = [], {}
    for i, (case, (override, _, _)) in enumerate(sorted(cases.items())):
        dirs[case] = d = base / f"c{i:03d}"
        d.mkdir()
        (d / "file").write_text("a regular file\n")
        jobs.append({"id": case, "argv": _argv(override, d)})
    before = {case: h.tree(d) for case, d in dirs.items()}
    root_before = sorted(p.name for p in h.ROOT.iterdir())
    steps = [jobs[i:i + PARALLEL] for i in range(0, len(jobs), PARALLEL)]
    results = h.forked(base, steps, refuse_compute=True)
    assert sorted(p.name for p in h.ROOT.iterdir()) == root_before  # nothing in the project root
    return cases, {case: (results[case], before[case], h.tree(dirs[case])) for case in cases}


def _verdict(result: dict, keys: tuple[str, ...], before: dict, after: dict) -> str | None:
    """Why a case's outcome breaks the contract (None if it keeps it)."""
    lines = (result["out"] + result["err"]).strip().splitlines()
    if result["code"] == ACCEPTED:
        return "accepted: validation passed, the run reached the store"
    if result["code"] != 2:
        return f"exit {result['code']}: {lines[-1] if lines else ''}"
    if len(lines) != 1 or "Traceback" in result["err"]:
        return f"{len(lines)} lines: {lines[:3]}"
    if not lines[0].startswith("config error: ") or not any(k in lines[0] for k in keys):
        return f"does not name {keys}: {lines[0]}"
    if after != before:
        return f"wrote {sorted(set(after) - set(before))}"
    return None


ACCEPTED = 99  # cli_fork.ACCEPTED


def _outcome(battery, case: str) -> str | None:
    cases, results = battery
    result, before, after = results[case]
    return _verdict(result, cases[case][1], before, after)


@pytest.mark.parametrize("override, keys", HAND, ids=[o for o, _ in HAND])
def test_a_bad_input_is_one_line_naming_the_key_exit_2_and_nothing_written(battery, override, keys):
    verdict = _outcome(battery, f"hand:{override}")
    assert verdict is None, verdict


def test_generated_bad_values_through_the_cli(battery):
    cases, _ = battery
    generated = sorted(c for c in cases if c.startswith("gen:"))
    failures = [f"{c}: {v}" for c in generated if (v := _outcome(battery, c)) is not None]
    assert not failures, f"{len(failures)} of {len(generated)}:\n" + "\n".join(failures)


def test_the_battery_tries_at_least_60_bad_inputs_of_every_kind(battery):
    cases, _ = battery
    assert len(cases) >= 60
    assert {kind for _, _, kind in cases.values()} >= {"hand", "nan", "inf", "-1", "huge"}


def test_the_batch_sees_what_a_user_of_python_m_pipeline_sees(battery, h, tmp_path):
    """One case as a plain subprocess: the same exit code and the same line."""
    (tmp_path / "file").write_text("a regular file\n")
    override = "relay_explorer.omega=nan"
    proc = subprocess.run([sys.executable, "-m", "pipeline", *_argv(override, tmp_path)], cwd=h.ROOT,
                          capture_output=True, text=True, timeout=300)
    cases, results = battery
    result = next(r for case, (r, _, _) in results.items() if case == f"hand:{override}")
    assert (proc.returncode, proc.stderr.strip()) == (result["code"], result["err"].strip())
    assert proc.returncode == 2 and proc.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
