"""The code part of a cache key: a hash of a module's source and of every project module
it imports, transitively.

The import closure is read from the syntax tree (imports inside functions included), so
nothing is imported: hashing the closure of a stage that trains a network does not load
torch. Only modules of the project's own packages (:data:`PACKAGES`) are followed;
third-party versions go into the manifest and the report's provenance instead. Importing
``a.b.c`` runs ``a/__init__.py`` and ``a/b/__init__.py``, so those are part of its
closure too.

A file is hashed through its normalised syntax tree, without comments, formatting or
docstrings: reflowing a paragraph or fixing a comment keeps every key, any change to what
the code does changes it. Closures are cached for the process, parsed files across
processes (keyed by size and modification time).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import json
import os
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "models")  # the project's top-level packages (pyproject.toml)
HASH_LENGTH = 16
RACY_NS = 2_000_000_000


@functools.cache
def module_file(name: str, root: Path = ROOT) -> Path | None:
    """The source file of project module ``name`` (``a.b`` -> ``a/b.py`` or
    ``a/b/__init__.py``), or None for a module outside :data:`PACKAGES` or no module."""
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = root.joinpath(*parts)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _strip_docstrings(tree: ast.AST) -> None:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                and body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]


# an import statement as (level, module, names): ``import a`` is (0, None, ("a",))
ImportRef = tuple[int, str | None, tuple[str, ...]]


class _ParseCache:
    """(digest, import statements) per source file, kept across processes in
    ``<root>/pipeline/__pycache__/`` and keyed by size and modification time, so that a
    run parses only the files that changed since the last one (parsing every module
    costs about half a second)."""

    def __init__(self) -> None:
        self.entries: dict[str, list[Any]] = {}
        self.loaded: set[Path] = set()
        self.dirty: set[Path] = set()

    @staticmethod
    def file(root: Path) -> Path:
        return root / PACKAGES[0] / "__pycache__" / "dwell-codehash.json"

    def load(self, root: Path) -> None:
        if root in self.loaded:
            return
        self.loaded.add(root)
        try:
            self.entries.update(json.loads(self.file(root).read_text()))
        except (OSError, ValueError):
            pass

    def get(self, path: Path, root: Path) -> tuple[str, tuple[ImportRef, ...]]:
        self.load(root)
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns]
        entry = self.entries.get(str(path))
        # a file modified within RACY_NS may change again within one timestamp tick, keeping
        # its stamp (git's "racily clean" entries): parse it again
        if entry is None or entry[:2] != stamp or time.time_ns() - st.st_mtime_ns < RACY_NS:
            digest, refs = _parse_file(path)
            entry = self.entries[str(path)] = [*stamp, digest, [list(r) for r in refs]]
            self.dirty.add(root)
        return entry[2], tuple((level, module, tuple(names)) for level, module, names in entry[3])

    def save(self) -> None:
        for root in self.dirty:
            target = self.file(root)
            mine = {k: v for k, v in self.entries.items() if Path(k).is_relative_to(root)}
            try:
                target.parent.mkdir(exist_ok=True)
                tmp = target.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_text(json.dumps(mine))
                os.replace(tmp, target)
            except OSError:  # a read-only checkout: parse again next time
                pass
        self.dirty.clear()


_CACHE = _ParseCache()


def _parse_file(path: Path) -> tuple[str, tuple[ImportRef, ...]]:
    """(digest of the normalised tree, import statements) of one source file."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    refs: list[ImportRef] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            refs.extend((0, None, (alias.name,)) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            refs.append((node.level, node.module, tuple(a.name for a in node.names if a.name != "*")))
    _strip_docstrings(tree)
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest(), tuple(refs)


def _imported(path: Path, package: str, root: Path) -> set[str]:
    """Names of the modules ``path`` may import; ``package`` anchors relative imports.
    ``from a import b`` yields ``a`` and ``a.b`` (b may be a module)."""
    names: set[str] = set()
    for level, module, aliases in _CACHE.get(path, root)[1]:
        if module is None and level == 0:  # import a.b
            names.update(aliases)
            continue
        if level:
            parts = package.split(".")
            base = ".".join(parts[:len(parts) - level + 1] + ([module] if module else []))
        else:
            base = module or ""
        names.add(base)
        names.update(f"{base}.{alias}" for alias in aliases)
    return names


def _package_of(name: str, path: Path) -> str:
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


@functools.cache
def closure(name: str, root: Path = ROOT) -> frozenset[Path]:
    """Source files of project module ``name`` and of everything it imports, transitively
    (parent packages included). Empty when ``name`` is not a project module."""
    seen: set[Path] = set()
    names: set[str] = set()
    todo = [name]
    while todo:
        parts = todo.pop().split(".")
        for i in range(1, len(parts) + 1):  # the module and the packages it lives in
            sub = ".".join(parts[:i])
            if sub in names:
                continue
            names.add(sub)
            path = module_file(sub, root)
            if path is None:
                continue
            seen.add(path)
            todo.extend(_imported(path, _package_of(sub, path), root))
    return frozenset(seen)


def _file_closure(path: Path, root: Path) -> frozenset[Path]:
    """Like :func:`closure` for a file outside the project packages (a test's stage)."""
    files = {path}
    for mod in _imported(path, "", root):
        files |= closure(mod, root)
    return frozenset(files)


def _files(ref: Callable[..., Any] | str, root: Path) -> frozenset[Path]:
    if isinstance(ref, str):
        return closure(ref.partition(":")[0], root)
    module = inspect.getmodule(ref)
    name = getattr(module, "__name__", "")
    if module_file(name, root) is not None:
        return closure(name, root)
    source = getattr(module, "__file__", None) or getattr(sys.modules.get(name), "__file__", None)
    return _file_closure(Path(source), root) if source else frozenset()


def code_hash(refs: Iterable[Callable[..., Any] | str | None], root: Path = ROOT) -> str:
    """One hash of the closures of ``refs``: module names, ``"module:function"``
    references or callables (their defining module); None entries are skipped."""
    files: set[Path] = set()
    for ref in refs:
        if ref is not None:
            files |= _files(ref, root)
    digest = hashlib.sha256()
    for path in sorted(files):
        rel = path.relative_to(root).as_posix() if path.is_relative_to(root) else path.name
        digest.update(f"{rel}\0{_CACHE.get(path, root)[0]}\n".encode())
    _CACHE.save()
    return digest.hexdigest()[:HASH_LENGTH]
