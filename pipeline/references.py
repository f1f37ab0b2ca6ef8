"""Config nodes resolved without OmegaConf's interpolation grammar where that is plain
lookup (start-up cost, issue 13).

OmegaConf parses every interpolation with an ANTLR grammar, about a millisecond each in
Python, and the stage configs hold about a hundred, nearly all references to another key
(``${seed}``, ``${world.landmarks}``, ``${.reported_seeds}``): most of the cost of
validating a cached run. :func:`resolved` looks such references up in the unresolved
tree instead. Anything else (a resolver such as ``${oc.env:...}``, text around a
reference, a missing target, a typed node) is left to OmegaConf.
"""

from __future__ import annotations

import re
from typing import Any

from omegaconf import Container, DictConfig, OmegaConf

# one reference: ${a.b.c}, or relative to the value's container: ${.b}, ${..a.b}
_REFERENCE = re.compile(r"\$\{(\.*)([A-Za-z_][\w-]*(?:\.[A-Za-z_][\w-]*)*)\}")
_MAX_DEPTH = 16  # references through references


class _Grammar(Exception):
    """An interpolation only OmegaConf's grammar may resolve."""


def _raw_at(root: Container, path: tuple[str, ...]) -> Any:
    """The unresolved value at ``path`` of ``root`` (a container as a plain tree)."""
    node: Any = root
    for part in path:
        if not isinstance(node, DictConfig) or (node := node._get_node(part)) is None:
            raise _Grammar
    if OmegaConf.is_config(node) and not node._is_interpolation():
        return OmegaConf.to_container(node, resolve=False)
    value = node._value()
    if value == "???":  # missing: OmegaConf's error
        raise _Grammar
    return value


def _substitute(value: Any, path: tuple[Any, ...], root: Container, depth: int = 0) -> Any:
    """``value`` (the unresolved tree at ``path`` of ``root``) with its references resolved."""
    if isinstance(value, dict):
        return {k: _substitute(v, (*path, k), root, depth) for k, v in value.items()}
    if isinstance(value, list):
        return [_substitute(v, (*path, i), root, depth) for i, v in enumerate(value)]
    if isinstance(value, str) and "${" in value:
        found = _REFERENCE.fullmatch(value)
        ups = len(found.group(1)) - 1 if found else 0  # ${.b}: in the value's container
        if found is None or depth >= _MAX_DEPTH or ups >= len(path):
            raise _Grammar
        base = path[:len(path) - 1 - ups] if found.group(1) else ()
        target = (*base, *found.group(2).split("."))
        return _substitute(_raw_at(root, target), target, root, depth + 1)
    return value


def resolved(node: Container) -> Any | None:
    """``OmegaConf.to_container(node, resolve=True)`` when every interpolation in the
    untyped ``node`` is a reference; None when OmegaConf has to resolve it."""
    if node._metadata.object_type not in (None, dict, list):
        return None
    path: list[Any] = []
    at: Any = node
    while (parent := at._get_parent()) is not None:
        path.insert(0, at._key())
        at = parent
    try:
        return _substitute(OmegaConf.to_container(node, resolve=False), tuple(path), at)
    except _Grammar:
        return None
