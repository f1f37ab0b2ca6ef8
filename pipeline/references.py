"""Config nodes resolved without OmegaConf's interpolation grammar where that is plain
lookup (start-up cost, issue 13).

OmegaConf parses every interpolation with an ANTLR grammar, about a millisecond each in
Python, and the stage configs hold about a hundred, nearly all references to another key
(``${seed}``, ``${world.landmarks}``, ``${.reported_seeds}``): most of the cost of
validating a cached run. :func:`resolved` looks such references up in the unresolved
tree instead. Anything else (a resolver such as ``${now:...}``, a missing target, a
typed node) is left to OmegaConf.

:func:`resolved_tree` resolves a whole config kept as plain containers (the served
composition of :mod:`pipeline.fastrun`) without importing OmegaConf at all; besides
references it takes the two other forms the shipped config uses: text around references
(``${paths.root}/data``) and ``${oc.env:NAME}`` / ``${oc.env:NAME,default}`` with a
``null`` or plain-word default. Anything else raises :class:`NeedsGrammar`.
"""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from omegaconf import Container

# one reference: ${a.b.c}, or relative to the value's container: ${.b}, ${..a.b}
_KEY = r"(\.*)([A-Za-z_][\w-]*(?:\.[A-Za-z_][\w-]*)*)"
_REFERENCE = re.compile(rf"\$\{{{_KEY}\}}")
# ${oc.env:NAME} or ${oc.env:NAME,default}, the default a word: null, or one OmegaConf's
# grammar reads as the string written (not a bool, inf or nan: str() of those differs)
_ENV = re.compile(r"\$\{oc\.env:([A-Za-z_]\w*)(?:,([A-Za-z_./][\w./-]*))?\}")
_NOT_TEXT = re.compile(r"(?i:true|false|inf|nan)")
_MAX_DEPTH = 16  # references through references


class NeedsGrammar(Exception):
    """An interpolation only OmegaConf's grammar may resolve."""


def _env(found: re.Match[str]) -> str | None:
    """``${oc.env:NAME,default}`` as OmegaConf's ``oc.env`` resolver gives it."""
    name, default = found.groups()
    if name in os.environ:
        return os.environ[name]
    if default == "null":
        return None
    if default is None or _NOT_TEXT.fullmatch(default):
        raise NeedsGrammar  # OmegaConf's error (no default), or a default it reads as a value
    return default


def _plain(node: Any) -> Any:
    """A node's unresolved value: a container as plain containers, a leaf as stored."""
    from omegaconf import OmegaConf

    if OmegaConf.is_config(node) and not node._is_interpolation():
        return OmegaConf.to_container(node, resolve=False)
    return node._value()


class Unresolved:
    """The unresolved tree under a config root as plain containers, each top-level node
    converted on its first lookup: the configs of one plan look their references up in
    one of these, so that a node many of them refer to (``world``) is converted once. It
    does not follow changes made to the root after a lookup."""

    def __init__(self, root: Container | dict[str, Any]) -> None:
        self.root = root
        self._top: dict[str, Any] = root if type(root) is dict else {}

    def at(self, path: tuple[str, ...]) -> Any:
        """The unresolved value at ``path`` (keys of nested mappings)."""
        head, *rest = path
        if head not in self._top:
            node = self.root._get_node(head) if type(self.root) is not dict and _is_dict(self.root) else None
            if node is None:
                raise NeedsGrammar
            self._top[head] = _plain(node)
        value = self._top[head]
        for part in rest:
            if not isinstance(value, dict) or part not in value:
                raise NeedsGrammar
            value = value[part]
        if value == "???":  # missing: OmegaConf's error
            raise NeedsGrammar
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
        if found is None:
            return _text(value, path, tree, depth)
        return _lookup(found, path, tree, depth)
    return value


def _lookup(found: re.Match[str], path: tuple[Any, ...], tree: Unresolved, depth: int) -> Any:
    """The resolved value of the reference ``found`` in the value at ``path``."""
    ups = len(found.group(1)) - 1  # ${.b}: in the value's container
    if depth >= _MAX_DEPTH or ups >= len(path):
        raise NeedsGrammar
    base = path[:len(path) - 1 - ups] if found.group(1) else ()
    target = (*base, *found.group(2).split("."))
    return _substitute(tree.at(target), target, tree, depth + 1)


_PIECE = re.compile(rf"\$\{{(?:{_KEY}|oc\.env:[^}}]*)\}}")


def _text(value: str, path: tuple[Any, ...], tree: Unresolved, depth: int) -> str | None:
    """A string of text and ``${...}`` pieces, or one ``${oc.env:...}``, as OmegaConf
    resolves it (each piece of a text through ``str``)."""
    if (env := _ENV.fullmatch(value)) is not None:
        return _env(env)
    pieces: list[str] = []
    last = 0
    for found in _PIECE.finditer(value):
        pieces.append(value[last:found.start()])
        if found.group(2) is not None:
            got = _lookup(found, path, tree, depth)
        elif (env := _ENV.fullmatch(found.group(0))) is not None:
            got = _env(env)
        else:
            raise NeedsGrammar
        if not isinstance(got, (str, int, float, type(None))):
            raise NeedsGrammar  # a container or a typed value in text: OmegaConf's str of it
        pieces.append(str(got))
        last = found.end()
    pieces.append(value[last:])
    if any(c in text for text in pieces[::2] for c in "\\${}"):
        raise NeedsGrammar  # escapes, nested or unknown interpolations
    return "".join(pieces)


def _is_dict(node: Any) -> bool:
    from omegaconf import DictConfig

    return isinstance(node, DictConfig)


def resolved_tree(plain: dict[str, Any], skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """``OmegaConf.to_container(OmegaConf.create(plain), resolve=True)`` of an unresolved
    config kept as plain containers, without OmegaConf; the top-level keys in ``skip``
    are left out. Raises :class:`NeedsGrammar` where only OmegaConf may resolve it."""
    tree = Unresolved(plain)
    return {k: _substitute(v, (k,), tree) for k, v in plain.items() if k not in skip}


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
    except NeedsGrammar:
        return None
