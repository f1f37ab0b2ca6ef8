"""Value overrides applied without Hydra, for a config error on a new command line
(start-up, issue 13; used by :mod:`pipeline.fastrun`).

A command line never run before is Hydra's to compose. But when it is a command line that
ran before plus some ``key=value`` overrides of existing leaves, Hydra's composition of
it is the earlier one with those leaves set: value overrides are applied after the
defaults list is composed, in order, and do not change which config files are chosen.
:func:`split` finds such a command line; :func:`apply` sets the leaves in the earlier
composition's plain copy. Only a conservative part of Hydra's override grammar is taken,
read exactly as Hydra reads it (a test compares with Hydra's parser on many values):

- the key: a dotted path of names, without ``+``, ``~`` or ``@``, and not a config group
  (a directory under ``conf/``: ``tracking=none`` chooses a file);
- the value: an int, a float (no ``inf``/``nan``), a bool, ``null``, or a word of letters,
  digits, ``_ / . -`` starting with a letter, ``_`` or ``/`` (a string as written).

Anything else (lists, quotes, interpolations, sweeps, ``+``/``~``, a key that is not an
existing leaf, a key another override also sets) leaves the command line to Hydra.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

_KEY = re.compile(r"[A-Za-z_][\w-]*(?:\.[A-Za-z_][\w-]*)*", re.ASCII)
_UNSIGNED = r"(?:0|[1-9]\d*)"
_INT = re.compile(rf"[+-]?{_UNSIGNED}", re.ASCII)
_POINT = rf"(?:{_UNSIGNED}?\.\d+|{_UNSIGNED}\.)"
_FLOAT = re.compile(rf"[+-]?(?:{_POINT}(?:[eE][+-]?\d+)?|{_UNSIGNED}[eE][+-]?\d+)", re.ASCII)
_WORD = re.compile(r"[A-Za-z_/][\w/.-]*", re.ASCII)
_KEYWORDS = {"true": True, "false": False, "null": None}
_NOT_WORDS = {"inf", "nan"}  # Hydra reads these as floats
Leaf = tuple[tuple[str, ...], Any]  # (key path, value)


def value(text: str) -> Any:
    """``text`` as Hydra's grammar reads the value of ``key=text``; raises ValueError
    for anything outside the part taken here."""
    if _INT.fullmatch(text):
        return int(text)
    if _FLOAT.fullmatch(text):
        return float(text)
    if text.lower() in _KEYWORDS:
        return _KEYWORDS[text.lower()]
    if _WORD.fullmatch(text) and text.lower() not in _NOT_WORDS:
        return text
    raise ValueError(text)


def leaf(override: str, names: set[str]) -> Leaf | None:
    """(key path, value) of a value override taken here, else None (``names``: the
    config groups)."""
    key, eq, text = override.partition("=")
    if not eq or not _KEY.fullmatch(key) or key in names:
        return None
    try:
        return tuple(key.split(".")), value(text)
    except ValueError:
        return None


def groups(conf: Path) -> set[str]:
    """The config groups under ``conf`` (as an override names them: ``a`` or ``a/b``)."""
    return {p.relative_to(conf).as_posix() for p in conf.rglob("*") if p.is_dir() and p.name != "__pycache__"}


def split(overrides: Sequence[str], conf: Path) -> Iterator[tuple[tuple[str, ...], list[Leaf]]]:
    """(earlier command line, leaves to set in order) pairs that make up ``overrides``:
    the value overrides taken here at its end, the longest tail first (Hydra applies them
    last, in order, as :func:`apply` does), then all of them, unless one of those sets a
    key that a value override left in the earlier command line also sets (their order
    would change)."""
    names = groups(conf)
    parsed = [leaf(o, names) for o in overrides]
    tail = len(parsed)
    while tail and parsed[tail - 1] is not None:
        tail -= 1
    for i in range(len(parsed) - 1, tail - 1, -1):
        yield tuple(overrides[:i]), parsed[i:]  # type: ignore[misc]  # none is None past the tail
    if not any(parsed[:tail]):
        return
    base = tuple(o for o, p in zip(overrides, parsed, strict=True) if p is None)
    others = {k for o in base if (k := o.lstrip("+~").partition("=")[0].partition("@")[0]) not in names}
    leaves = [p for p in parsed if p is not None]
    if not any(_overlap(".".join(path), o) for path, _ in leaves for o in others):
        yield base, leaves


def apply(plain: dict[str, Any], leaves: Sequence[Leaf]) -> dict[str, Any] | None:
    """A copy of the unresolved ``plain`` config with ``leaves`` set, as Hydra sets them;
    None where Hydra does more: a key that is not an existing leaf (a new key, a whole
    node)."""
    out = copy.deepcopy(plain)
    for path, val in leaves:
        node: Any = out
        for part in path[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
        if not isinstance(node, dict) or path[-1] not in node or isinstance(node[path[-1]], (dict, list)):
            return None
        node[path[-1]] = val
    return out


def _overlap(a: str, b: str) -> bool:
    """Whether dotted keys ``a`` and ``b`` name the same node or one lies under the other."""
    return a == b or a.startswith(f"{b}.") or b.startswith(f"{a}.")
