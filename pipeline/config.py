"""Config schemas and up-front validation.

Every stage's config node is checked against its dataclass schema before any stage
runs: unknown keys and wrong types come from OmegaConf's structured merge, numeric
ranges from :func:`param` metadata, and cross-field rules from an optional
``problems()`` method on the dataclass that yields ``(relative_key, rule)`` pairs.
Any failure becomes one :class:`ConfigError` whose message is a single line naming
the full dotted key.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pipeline.errors import ConfigError
from pipeline.suggest import unknown_key_hint

T = TypeVar("T")


def param(default: Any = dataclasses.MISSING, *, gt: float | None = None, ge: float | None = None,
          lt: float | None = None, le: float | None = None, doc: str = "") -> Any:
    """A dataclass field with numeric bounds (applied elementwise to lists).

    ``doc`` should cite where the value comes from (equation / table number).
    Mutable defaults (lists, dicts) are copied per instance.
    """
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "doc": doc}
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


def _bound_problems(obj: Any, prefix: str) -> Iterator[str]:
    for f in dataclasses.fields(obj):
        key = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _bound_problems(value, key)
            continue
        meta = f.metadata
        rules = (("gt", lambda x, b: x > b, ">"), ("ge", lambda x, b: x >= b, ">="),
                 ("lt", lambda x, b: x < b, "<"), ("le", lambda x, b: x <= b, "<="))
        for name, ok, sym in rules:
            bound = meta.get(name)
            if bound is None:
                continue
            for x in _numbers(value):
                if math.isnan(x) or not ok(x, bound):
                    yield f"{key}: must be {sym} {bound:g} (got {value})"
                    break
    problems = getattr(obj, "problems", None)
    if callable(problems):
        for rel, rule in problems():
            yield f"{prefix}.{rel}: {rule}" if prefix else f"{rel}: {rule}"


def validate(schema: type[T], node: DictConfig | Mapping[str, Any] | None, key: str) -> T:
    """Check ``node`` (the config at dotted ``key``) against ``schema``; return the object.

    Raises :class:`ConfigError` with a one-line message naming the offending full key.
    """
    if node is None:
        raise ConfigError(f"{key}: missing config node (is conf/{key}/ present for this experiment?)")
    try:
        if OmegaConf.is_config(node):  # resolve against the full tree before detaching
            node = OmegaConf.to_container(node, resolve=True)
        merged = OmegaConf.merge(OmegaConf.structured(schema), node)
        obj = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        sub = getattr(err, "full_key", None) or ""
        msg = str(getattr(err, "msg", None) or err).strip().splitlines()[0]
        hint = unknown_key_hint(err)
        raise ConfigError(f"{key}.{sub}: {msg}{hint}" if sub else f"{key}: {msg}{hint}") from None
    for problem in _bound_problems(obj, key):
        raise ConfigError(problem)
    return obj  # type: ignore[return-value]


def to_plain(node: Any) -> Any:
    """A resolved, JSON-ready copy of a config node or schema object."""
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        node = OmegaConf.structured(node)
    if isinstance(node, DictConfig) or OmegaConf.is_config(node):
        return OmegaConf.to_container(node, resolve=True, enum_to_str=True)
    return node


@dataclass
class SinusoidConfig:
    """The sum-of-sinusoids disturbance model of :mod:`pipeline.sim.disturbance`."""

    terms: int = param(3, ge=1, doc="sinusoids per component")
    freq_hz: list[float] = param([0.05, 0.5], gt=0, doc="frequency range [low, high], Hz")
    fill: float = param(1.0, ge=0, le=1, doc="fraction of the bound the disturbance may use (0: none)")

    def problems(self):
        if len(self.freq_hz) != 2 or self.freq_hz[0] > self.freq_hz[1]:
            yield "freq_hz", "must be [low, high] with low <= high"


@dataclass
class MonteCarloConfig:
    """Monte Carlo bound tightness: seeded disturbance draws run as one vectorised batch."""

    draws: int = param(1000, ge=1, doc="number of draws; draw 0 is the recorded run")
