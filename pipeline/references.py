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


def _plain(node: Any) -> Any:
    """A node's unresolved value: a container as plain containers, a leaf as stored."""
    if OmegaConf.is_config(node) and not node._is_interpolation():
        return OmegaConf.to_container(node, resolve=False)
    return node._value()


class Unresolved:
    """The unresolved tree under a config root as plain containers, each top-level node
    converted on its first lookup: the configs of one plan look their references up in
    one of these, so that a node many of them refer to (``world``) is converted once. It
    does not follow changes made to the root after a lookup."""

    def __init__(self, root: Container) -> None:
        self.root = root
        self._top: dict[str, Any] = {}

    def at(self, path: tuple[str, ...]) -> Any:
        """The unresolved value at ``path`` (keys of nested mappings)."""
        head, *rest = path
        if head not in self._top:
            node = self.root._get_node(head) if isinstance(self.root, DictConfig) else None
            if node is None:
                raise _Grammar
            self._top[head] = _plain(node)
        value = self._top[head]
        for part in rest:
            if not isinstance(value, dict) or part not in value:
                raise _Grammar
            value = value[part]
        if value == "???":  # missing: OmegaConf's error
            raise _Grammar
        return value


def _substitute(value: Any, path: tuple[Any, ...], tree: Unresolved, depth: int = 0) -> Any:
    """``value`` (the unresolved value at ``path`` of ``tree``) with its references
    resolved, as new containers."""
    if isinstance(value, dict):
        return {k: _substitute(v, (*path, k), tree, depth) for k, v in value.items()}
    if isinstance(value, list):
        return [_substitute(v, (*path, i), tree, depth) for i, v in enumerate(value)]
    if isinstance(value, str) and "${" in value:
        found = _REFERENCE.fullmatch(value)
        ups = len(found.group(1)) - 1 if found else 0  # ${.b}: in the value's container
        if found is None or depth >= _MAX_DEPTH or ups >= len(path):
            raise _Grammar
        base = path[:len(path) - 1 - ups] if found.group(1) else ()
        target = (*base, *found.group(2).split("."))
        return _substitute(tree.at(target), target, tree, depth + 1)
    return value


def resolved(node: Container, tree: Unresolved | None = None) -> Any | None:
    """``OmegaConf.to_container(node, resolve=True)`` when every interpolation in the
    untyped ``node`` is a reference; None when OmegaConf has to resolve it. ``tree``: the
    :class:`Unresolved` tree of ``node``'s root, shared by the calls of one plan."""
    if node._metadata.object_type not in (None, dict, list):
        return None
    path: list[Any] = []
    at: Any = node
    while (parent := at._get_parent()) is not None:
        path.insert(0, at._key())
        at = parent
    tree = tree or Unresolved(at)
    try:
        return _substitute(_plain(node), tuple(path), tree)
    except _Grammar:
        return None
