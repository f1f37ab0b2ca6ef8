"""Config schemas and up-front validation.

Every stage's config node is checked against its dataclass schema before any stage
runs, and the top-level keys against :class:`RunConfig` (:func:`validate_run`):

- unknown keys and wrong types come from OmegaConf's structured merge (ints are
  accepted where floats are expected, also inside nested lists);
- every number must be finite unless its field says ``param(..., finite=False)``;
  fields named ``seed`` or ``*_seed`` must lie in ``[0, 2**32 - 1]``;
- numeric ranges come from :func:`param` metadata (``gt``, ``ge``, ``lt``, ``le``);
- cross-field rules from an optional ``problems()`` method on any dataclass of the
  tree, yielding ``(relative_key, rule)``;
- sizes from an optional ``footprint()`` method yielding ``(relative_key,
  estimated_peak_bytes)``: a stage whose estimates add up to more than the memory this
  process may use (:func:`available_memory`) is rejected, naming its biggest key.

Any failure becomes one :class:`ConfigError` whose message is a single line naming
the full dotted key (and, for a value interpolated from elsewhere, its source key).
The top-level keys (seed, target, ``paths.*``: writable or creatable directories, not
the project root) are checked by ``runner.plan`` and, before Hydra creates its run
directory, by the ``pipeline.callbacks.RunCheck`` callback.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import sys
import types
import typing
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from pipeline.codehash import code_hash, module_file
from pipeline.errors import ConfigError
from pipeline.store import VERIFY_LEVELS, canonical_json
from pipeline.suggest import did_you_mean, unknown_key_hint

if TYPE_CHECKING:
    from omegaconf import DictConfig

T = TypeVar("T")
SEED_MAX = 2**32 - 1  # numpy's legacy seeding and most libraries accept [0, 2**32)
PROJECT_ROOT = Path(__file__).resolve().parents[1]


def is_config(node: Any) -> bool:
    """Whether ``node`` is an OmegaConf container; OmegaConf is not imported for it (before
    it is, nothing can be one: a served config error never loads it)."""
    module = sys.modules.get("omegaconf")
    return module is not None and module.OmegaConf.is_config(node)


def _omegaconf() -> Any:
    """OmegaConf, imported where a node needs it (a plain config never does)."""
    from omegaconf import OmegaConf

    return OmegaConf


def _omegaconf_error(err: Exception) -> bool:
    errors = sys.modules.get("omegaconf.errors")
    return errors is not None and isinstance(err, errors.OmegaConfBaseException)


def param(default: Any = dataclasses.MISSING, *, gt: float | None = None, ge: float | None = None,
          lt: float | None = None, le: float | None = None, finite: bool = True, doc: str = "") -> Any:
    """A dataclass field with numeric bounds (applied elementwise to lists).

    ``doc`` should cite where the value comes from (equation / table number).
    ``finite=False`` lets the field hold ``inf`` (never ``nan``). Mutable defaults
    (lists, dicts) are copied per instance.
    """
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "finite": finite, "doc": doc}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _numbers(value: Any) -> Iterator[float]:
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        yield float(value)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _numbers(v)


def _is_seed(name: str) -> bool:
    return name == "seed" or name.endswith("_seed")


_RULES = (("gt", lambda x, b: x > b, ">"), ("ge", lambda x, b: x >= b, ">="),
          ("lt", lambda x, b: x < b, "<"), ("le", lambda x, b: x <= b, "<="))


def _field_problem(f: dataclasses.Field, value: Any) -> str | None:
    """The first rule ``value`` breaks (finiteness, seed range, bounds), or None."""
    numbers = list(_numbers(value))
    meta = dict(f.metadata)
    if meta.get("finite", True) and not all(map(math.isfinite, numbers)):
        return f"must be finite (got {value})"
    if any(map(math.isnan, numbers)):
        return f"must not be nan (got {value})"
    if _is_seed(f.name):  # explicit bounds win over the seed range
        meta = {"ge": 0, "le": SEED_MAX, **{k: v for k, v in meta.items() if v is not None}}
    for name, ok, sym in _RULES:
        bound = meta.get(name)
        if bound is not None and not all(ok(x, bound) for x in numbers):
            return f"must be {sym} {bound:g} (got {value})"
    return None


def problems_of(obj: Any, prefix: str = "") -> Iterator[tuple[str, str]]:
    """``(full_key, rule)`` for every field rule and ``problems()`` rule ``obj`` breaks."""
    for f in dataclasses.fields(obj):
        key = _join(prefix, f.name)
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from problems_of(value, key)
        elif (problem := _field_problem(f, value)) is not None:
            yield key, problem
    problems = getattr(obj, "problems", None)
    if callable(problems):
        for rel, rule in problems():
            yield _join(prefix, rel), rule


def footprint(obj: Any, prefix: str = "") -> Iterator[tuple[str, float]]:
    """``(full_key, bytes)`` from the ``footprint()`` method of every dataclass in the tree."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from footprint(value, _join(prefix, f.name))
    method = getattr(obj, "footprint", None)
    if callable(method):
        for rel, size in method():
            yield _join(prefix, rel), float(size)


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _cgroup_limit() -> float:
    """Bytes the memory cgroup of this process may still allocate (inf if unlimited)."""
    for limit, used in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                        ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                         "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            cap, current = Path(limit).read_text().strip(), Path(used).read_text().strip()
        except OSError:
            continue
        if cap.isdigit() and current.isdigit():
            return max(float(cap) - float(current), 0.0)
    return math.inf


def available_memory() -> float:
    """Bytes this process can allocate without swapping: the kernel's MemAvailable,
    capped by the memory cgroup (SLURM, containers); physical free pages elsewhere."""
    try:
        meminfo = Path("/proc/meminfo").read_text()
        free = float(re.search(r"^MemAvailable:\s+(\d+) kB", meminfo, re.M).group(1)) * 1024
    except (OSError, AttributeError):
        free = float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))
    return min(free, _cgroup_limit())


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"  # unreachable; keeps type checkers quiet


def _memory_problem(obj: Any, prefix: str) -> tuple[str, str] | None:
    sizes = [(k, b) for k, b in footprint(obj, prefix) if b > 0]
    if not sizes:
        return None
    total, avail = sum(b for _, b in sizes), available_memory()
    if total <= avail:
        return None
    key, biggest = max(sizes, key=lambda kb: kb[1])
    share = f" of the stage's {_size(total)}" if len(sizes) > 1 else ""
    return key, f"needs about {_size(biggest)}{share} of memory, more than the {_size(avail)} available"


def _float_hint(hint: Any) -> bool:
    return hint is float or (typing.get_origin(hint) in (typing.Union, types.UnionType)
                             and float in typing.get_args(hint))


def _coerce(hint: Any, value: Any) -> Any:
    """``value`` with ints turned into floats wherever ``hint`` expects a float
    (OmegaConf accepts ``1`` for a float field but not inside nested lists)."""
    if isinstance(value, int) and not isinstance(value, bool) and _float_hint(hint):
        return float(value)
    if isinstance(value, list) and typing.get_origin(hint) in (list, tuple):
        args = typing.get_args(hint)
        return [_coerce(args[0] if args else Any, v) for v in value]
    if isinstance(value, dict) and isinstance(hint, type) and dataclasses.is_dataclass(hint):
        hints = typing.get_type_hints(hint)
        return {k: _coerce(hints.get(k, Any), v) for k, v in value.items()}
    return value


def _source(raw: Any, key: str) -> str:
    """`` (set by <key>)`` when the value at dotted ``key`` of the unresolved ``raw``
    tree is an interpolation such as ``${world.landmarks}``, else ''."""
    for part in key.split("."):
        if not isinstance(raw, Mapping) or part not in raw:
            return ""
        raw = raw[part]
    found = re.fullmatch(r"\$\{([\w.]+)\}", raw) if isinstance(raw, str) else None
    return f" (set by {found.group(1)})" if found else ""


class _Unsure(Exception):
    """A value the direct conversion cannot vouch for: OmegaConf's structured merge decides."""


_SCALARS = (int, float, bool, str, type(None))


@functools.cache
def _fields(schema: type) -> tuple[tuple[dataclasses.Field, Any], ...]:
    hints = typing.get_type_hints(schema)
    return tuple((f, hints[f.name]) for f in dataclasses.fields(schema))


def _convert(hint: Any, value: Any, objects: bool) -> Any:
    """``value`` as OmegaConf's structured merge and ``to_object`` (``objects``) or
    ``to_container`` (not ``objects``: dataclasses become dicts) would give it, for the
    plain cases: exact scalar types (an int where a float is expected becomes a float),
    lists, string-keyed dicts, ``X | None`` and dataclasses. Anything else (a value
    OmegaConf would convert or reject, an enum, a tuple, a string OmegaConf would read as
    an interpolation or a missing value) raises :class:`_Unsure`."""
    kind = type(value)
    if hint is Any:
        if kind in (list, dict):
            return _convert(list[Any] if kind is list else dict[str, Any], value, objects)
        if kind not in _SCALARS:
            raise _Unsure
        hint = kind
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if len(args) != 2 or type(None) not in args:
            raise _Unsure
        inner = next(a for a in args if a is not type(None))
        return None if value is None else _convert(inner, value, objects)
    if hint is float and kind is int:
        return float(value)
    if hint in _SCALARS and hint is not str and kind is hint:
        return value
    if hint is str and kind is str:
        if "${" in value or value == "???":
            raise _Unsure
        return value
    if origin is list and kind is list:
        item = (typing.get_args(hint) or (Any,))[0]
        return [_convert(item, v, objects) for v in value]
    if origin is dict and kind is dict and all(type(k) is str for k in value):
        item = (typing.get_args(hint) or (str, Any))[1]
        return {k: _convert(item, v, objects) for k, v in value.items()}
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if kind is hint:
            value = {f.name: getattr(value, f.name) for f in dataclasses.fields(hint)}
        elif kind is not dict:
            raise _Unsure
        return _dataclass(hint, value, objects)
    raise _Unsure


def _dataclass(schema: type, values: Mapping[str, Any], objects: bool) -> Any:
    fields = _fields(schema)
    if not set(values) <= {f.name for f, _ in fields}:
        raise _Unsure  # an unknown key
    out = {}
    for f, hint in fields:
        if not f.init:
            raise _Unsure
        if f.name in values:
            value = values[f.name]
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            raise _Unsure  # a missing mandatory value
        out[f.name] = _convert(hint, value, objects)
    return schema(**out) if objects else out


@functools.cache
def _template(schema: type) -> DictConfig:
    """The structured config of ``schema`` (``OmegaConf.merge`` copies it, never changes it)."""
    return _omegaconf().structured(schema)


def _structured(schema: type[T], plain: Any) -> T:
    """``plain`` (a resolved container) through OmegaConf's structured merge: its type
    checks and conversions, its errors."""
    oc = _omegaconf()
    return oc.to_object(oc.merge(_template(schema), _coerce(schema, plain)))  # type: ignore[return-value]


class _Held:
    """Digests of (schema, code hash of its module's closure, plain config) whose rules
    held (field rules and ``problems()``; the memory check depends on the machine and
    always runs), kept across processes in ``pipeline/__pycache__/``. A stage's rules are
    pure functions of its config and code, so a config that passed with unchanged code
    passes again: a cached run does not re-plan a tour or import numpy to check it."""

    KEEP = 4096

    def __init__(self) -> None:
        self.digests: dict[str, None] | None = None  # ordered: the newest last

    @staticmethod
    def file() -> Path:
        return PROJECT_ROOT / "pipeline" / "__pycache__" / "dwell-valid.json"

    @staticmethod
    def digest(schema: type, obj: Any) -> str:
        name = f"{schema.__module__}:{schema.__qualname__}"
        payload = canonical_json([name, code_hash([schema.__module__]), to_plain(obj)])
        return hashlib.sha256(payload.encode()).hexdigest()

    def _load(self) -> dict[str, None]:
        if self.digests is None:
            try:
                self.digests = dict.fromkeys(json.loads(self.file().read_text()))
            except (OSError, ValueError):
                self.digests = {}
        return self.digests

    def __contains__(self, digest: str) -> bool:
        return digest in self._load()

    def add(self, digest: str) -> None:
        digests = self._load()
        digests[digest] = None
        target = self.file()
        try:
            target.parent.mkdir(exist_ok=True)
            tmp = target.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(list(digests)[-self.KEEP:]))
            os.replace(tmp, target)
        except OSError:  # a read-only checkout: check again next time
            pass


_HELD = _Held()


def validate(schema: type[T], node: DictConfig | Mapping[str, Any] | None, key: str, memo: bool = False,
             raw: Any = None) -> T:
    """Check ``node`` (the config at dotted ``key``; '' for the root) against ``schema``;
    return the schema object. ``raw``: the unresolved tree of a plain, resolved ``node``,
    for messages naming an interpolated value's source key (an OmegaConf node has its own).

    A plain node is converted directly (:func:`_convert`: what OmegaConf's structured
    merge would give, at a fraction of its cost); one it cannot vouch for, and every
    wrong key or type, goes through the merge (:func:`_structured`), whose message names
    the key. With ``memo`` (stage configs, whose rules must not depend on anything but
    the config), rules that held before for this config and code are not checked again
    (:class:`_Held`). Raises :class:`ConfigError` with a one-line message naming the
    offending full key.
    """
    if node is None:
        raise ConfigError(f"{key}: missing config node (is conf/{key}/ present for this experiment?)")

    def unresolved() -> Any:  # the unresolved tree, for messages naming an interpolation's source
        if is_config(node):
            return _omegaconf().to_container(node, resolve=False)
        return node if raw is None else raw

    try:
        # resolve against the full tree before detaching
        plain = node
        if is_config(node):
            plain = _omegaconf().to_container(node, resolve=True)
        try:
            obj = _convert(schema, plain, objects=True)
        except _Unsure:
            obj = _structured(schema, plain)
    except Exception as err:
        if not _omegaconf_error(err):
            raise
        sub = str(getattr(err, "full_key", None) or "")
        msg = str(getattr(err, "msg", None) or err).strip().splitlines()[0]
        where = _join(key, sub) if sub else key
        source = _source(unresolved(), sub.split("[")[0])
        raise ConfigError(f"{where}{source}: {msg}{unknown_key_hint(err)}") from None
    digest = _HELD.digest(schema, obj) if memo and module_file(schema.__module__) else None
    held = digest is not None and digest in _HELD
    found = None if held else next(problems_of(obj, key), None)
    if found is None and digest is not None and not held:
        _HELD.add(digest)
    found = found or _memory_problem(obj, key)
    if found is not None:
        full, rule = found
        rel = full[len(key) + 1:] if key else full
        raise ConfigError(f"{full}{_source(unresolved(), rel)}: {rule}")
    return obj


def to_plain(node: Any) -> Any:
    """A resolved, JSON-ready copy of a config node or schema object."""
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        try:
            return _convert(type(node), node, objects=False)
        except _Unsure:
            node = _omegaconf().structured(node)
    if is_config(node):
        return _omegaconf().to_container(node, resolve=True, enum_to_str=True)
    return node


# ----------------------------------------------------------------------------- top level
def path_problem(path: str) -> str | None:
    """Why ``path`` cannot serve as an output directory (None if it can): empty, a
    file, under a file, or neither writable nor creatable."""
    if not str(path).strip():
        return "must not be empty"
    p = Path(path).expanduser().absolute()
    for candidate in (p, *p.parents):
        if os.path.lexists(candidate) and not candidate.exists():
            return f"{candidate} is a broken symbolic link"
        if not candidate.exists():
            continue
        if not candidate.is_dir():
            return f"{candidate} is a file" + (f", so {p} cannot be created" if candidate != p else "")
        if not os.access(candidate, os.W_OK | os.X_OK):
            return f"{candidate} is not writable" + (f", so {p} cannot be created" if candidate != p else "")
        return None
    return None


@dataclass
class PathsConfig:
    """Where a run writes: each must be a writable directory, or creatable."""

    root: str = param(".", doc="the checkout; data and outputs default to directories in it")
    data: str = param("data", doc="the stage store (DESIGN.md, 'The stage store')")
    outputs: str = param("outputs", doc="Hydra run dirs, tracking store, published reports")

    def problems(self):
        for name in ("root", "data", "outputs"):
            path = getattr(self, name)
            if (problem := path_problem(path)) is not None:
                yield name, problem
            elif name != "root" and Path(path).expanduser().resolve() == PROJECT_ROOT:
                yield name, "must not be the project root (it would fill the source tree)"


@dataclass
class RunConfig:
    """Schema of the top-level keys of ``conf/config.yaml`` other than the stage nodes
    and the nodes in :data:`OTHER_TOP_LEVEL`.

    A new top-level key in ``conf/config.yaml`` needs a field here or an entry there
    (a test checks the shipped config against both).
    """

    target: Any = "report"  # a stage name or a list of them
    force: Any = False  # true, or a list of stage names
    seed: int = param(0, doc="every stage's seed interpolates this")
    verbose: bool = False  # third-party INFO logs too
    verify: str = param("quick", doc="how a store hit is checked: quick | full (pipeline/store.py)")
    paths: PathsConfig = field(default_factory=PathsConfig)

    def problems(self):
        if self.target in ([], "", None):
            yield "target", "must name at least one stage"
        if self.verify not in VERIFY_LEVELS:
            yield "verify", f"must be one of {', '.join(VERIFY_LEVELS)} (got {self.verify!r})"


# top-level nodes checked elsewhere (or free-form): where their schema lives
OTHER_TOP_LEVEL = {
    "tracking": "conf/tracking (mlflow | none): pipeline.tracking.TrackingConfig, checked by runner.plan",
    "runtime": "pipeline.runtime.RuntimeConfig, checked by runner.plan",
    "sweep": "read by pipeline.callbacks.SweepSummary",
    "paper": "conf/paper: the dissertation's numbers, printed by the report",
    "world": "conf/world: read (and so checked) by the stages through ${world.*}",
}


def validate_run(cfg: DictConfig | Mapping[str, Any], stages: Iterable[str], ignore: Iterable[str] = (),
                 raw: Mapping[str, Any] | None = None) -> RunConfig:
    """Check the top-level keys of ``cfg`` (all but the ``stages`` nodes and ``ignore``)
    against :class:`RunConfig`; unknown keys are rejected with the closest known one.
    ``raw``: the unresolved tree of a plain, resolved ``cfg`` (:func:`validate`)."""
    own = [f.name for f in dataclasses.fields(RunConfig)]
    known = sorted({*own, *OTHER_TOP_LEVEL, *stages})
    for key in cfg:
        if key not in known and key not in ignore:
            hint = did_you_mean(key, known) or f" (known: {', '.join(known)})"
            raise ConfigError(f"{key}: unknown top-level key{hint}")
    keys = [k for k in cfg if k in own]
    if is_config(cfg):
        return validate(RunConfig, _omegaconf().masked_copy(cfg, keys), "")
    own_raw = None if raw is None else {k: raw[k] for k in keys}
    return validate(RunConfig, {k: cfg[k] for k in keys}, "", raw=own_raw)


@dataclass
class SinusoidConfig:
    """The sum-of-sinusoids disturbance model of :mod:`pipeline.sim.disturbance`."""

    terms: int = param(3, ge=1, le=1000, doc="sinusoids per component (cost grows linearly)")
    freq_hz: list[float] = param([0.05, 0.5], gt=0, doc="frequency range [low, high], Hz")
    fill: float = param(1.0, ge=0, le=1, doc="fraction of the bound the disturbance may use (0: none)")

    def problems(self):
        if len(self.freq_hz) != 2 or self.freq_hz[0] > self.freq_hz[1]:
            yield "freq_hz", "must be [low, high] with low <= high"


@dataclass
class MonteCarloConfig:
    """Monte Carlo bound tightness: seeded disturbance draws run as one vectorised batch."""

    draws: int = param(1000, ge=1, le=100_000, doc="number of draws; draw 0 is the recorded run "
                       "(time and memory grow linearly: the paper preset uses 1000)")
