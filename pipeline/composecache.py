"""Hydra's composed config, kept across processes (start-up cost, issue 13).

Composing the config tree (defaults list, yaml loading, OmegaConf merges, overrides) is
most of the start-up of a run, and Hydra composes twice per run (once to read
``hydra.mode``). :func:`install` wraps Hydra's ``ConfigLoaderImpl.load_configuration``
so that a composition whose inputs are all unchanged is read back from a pickle instead:
the result is Hydra's own, from an earlier process. For the first composition, which
``Hydra.get_mode`` makes only to read ``hydra.mode``, that value alone is kept beside
the pickle and read back instead of the whole config.

The key covers every input of a composition: its arguments (config name, overrides,
run mode, flags), the working directory and job name Hydra records, the versions of
Python, Hydra and OmegaConf, the content of every file of every config source (the
project's ``conf/``, Hydra's and its plugins' packages), the source files of the Hydra
plugins (they register structured configs) and the names in Hydra's ConfigStore.
Interpolations (``${now:...}``, ``${oc.env:...}``) are not resolved by a composition, so
they stay live; the environment variables it copies (``hydra.job.env_copy``) are
compared on every hit. Only successful compositions are kept: an error is Hydra's,
every time.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import pickle
import sys
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from pipeline.codehash import ROOT

CACHE_DIR = ROOT / "pipeline" / "__pycache__" / "dwell-compose"
KEEP = 64  # entries kept (the most recently used)
FORMAT = "1"


def _files(directory: Path) -> Iterator[Path]:
    for base, dirs, names in os.walk(directory):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(names):
            yield Path(base, name)


def feed_tree(digest: Any, directory: Path | None) -> None:
    """Feed every file under ``directory`` (path and content) into ``digest``."""
    if directory is None or not directory.is_dir():
        digest.update(f"missing {directory}\n".encode())
        return
    for path in _files(directory):
        digest.update(f"{path.relative_to(directory)}\0".encode())
        digest.update(hashlib.sha256(path.read_bytes()).digest())


def _package_dirs(module: str) -> list[Path]:
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return []
    return [Path(p) for p in (spec.submodule_search_locations or [])] if spec else []


def _store_names(node: Any, prefix: str = "") -> Iterator[str]:
    for name in sorted(node):
        value = node[name]
        if isinstance(value, dict):
            yield from _store_names(value, f"{prefix}{name}/")
        else:
            yield f"{prefix}{name}:{getattr(value, 'provider', '')}:{getattr(value, 'package', '')}"


def key(loader: Any, args: tuple[Any, ...]) -> str:
    """The cache key of ``loader.load_configuration(*args)``."""
    import hydra
    import omegaconf
    from hydra import version
    from hydra.core.config_store import ConfigStore
    from hydra.core.utils import JobRuntime

    try:
        name = JobRuntime().get("name")
    except KeyError:
        name = None
    digest = hashlib.sha256()
    digest.update(repr((FORMAT, sys.version, hydra.__version__, omegaconf.__version__, version.getbase(),
                        os.getcwd(), name, args)).encode())
    for source in loader.repository.get_sources():
        digest.update(f"\n{source.scheme()}:{source.path}:{source.provider}\n".encode())
        if source.scheme() == "file":
            feed_tree(digest, Path(source.path))
        elif source.scheme() == "pkg":
            for directory in _package_dirs(source.path) or [None]:
                feed_tree(digest, directory)
    for directory in _package_dirs("hydra_plugins"):
        feed_tree(digest, directory)
    digest.update("\n".join(_store_names(ConfigStore.instance().repo)).encode())
    return digest.hexdigest()


def _env(cfg: Any) -> dict[str, str | None]:
    return {k: os.environ.get(k) for k in cfg.hydra.job.env_copy}


def load(entry: Path) -> Any | None:
    """The config kept at ``entry`` if the environment variables it copied are unchanged."""
    try:
        env, cfg = pickle.loads(entry.read_bytes())
    except Exception:  # noqa: BLE001 - absent, partly written or from an older format: compose
        return None
    if _env(cfg) != env:
        return None
    os.utime(entry)  # most recently used
    return cfg


def _write(path: Path, data: Any) -> None:
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(pickle.dumps(data, protocol=pickle.HIGHEST_PROTOCOL))
    os.replace(tmp, path)


def save(entry: Path, cfg: Any) -> None:
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        _write(entry, (_env(cfg), cfg))
        entries = sorted(entry.parent.glob("*.pkl"), key=lambda p: p.stat().st_mtime, reverse=True)
        for old in entries[KEEP:]:
            for kept in old.parent.glob(f"{old.stem}.*"):  # the entry and what is kept beside it
                kept.unlink(missing_ok=True)
    except OSError:  # a read-only checkout: compose again next time
        pass


def save_plain(entry: Path, cfg: Any, plain: dict[str, Any]) -> None:
    """Keep beside ``entry`` a plain copy (unresolved containers) of what was composed
    into ``cfg``, read back by :func:`load_plain` without importing OmegaConf."""
    try:
        _write(entry.with_suffix(".plain"), (_env(cfg), plain))
    except OSError:
        pass


def load_plain(entry: Path) -> dict[str, Any] | None:
    """The plain copy kept beside ``entry`` if the environment variables its composition
    copied are unchanged."""
    try:
        env, plain = pickle.loads(entry.with_suffix(".plain").read_bytes())
    except Exception:  # noqa: BLE001 - absent, partly written or from an older format
        return None
    return plain if {k: os.environ.get(k) for k in env} == env else None


def load_mode(entry: Path) -> Any | None:
    """A stand-in for the config kept at ``entry`` that holds its ``hydra.mode`` alone
    (all ``Hydra.get_mode`` reads), if it was kept; the entry itself counts as used."""
    try:
        (mode,) = pickle.loads(entry.with_suffix(".mode").read_bytes())
        os.utime(entry)  # most recently used; a mode without its entry is not served
    except Exception:  # noqa: BLE001 - absent, partly written or from an older format
        return None
    return SimpleNamespace(hydra=SimpleNamespace(mode=mode))


def save_mode(entry: Path, cfg: Any) -> None:
    try:
        _write(entry.with_suffix(".mode"), (cfg.hydra.mode,))
    except OSError:
        pass


_MODE_ONLY = [False]  # Hydra.get_mode is composing: only hydra.mode will be read


def install(cache_dir: Path = CACHE_DIR) -> None:
    """Serve Hydra's compositions from ``cache_dir`` (idempotent)."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl
    from hydra._internal.hydra import Hydra

    if not getattr(Hydra.get_mode, "mode_only", False):
        get_mode = Hydra.get_mode

        @functools.wraps(get_mode)
        def mode_only(self: Any, *args: Any, **kwargs: Any) -> Any:
            _MODE_ONLY[0] = True
            try:
                return get_mode(self, *args, **kwargs)
            finally:
                _MODE_ONLY[0] = False

        mode_only.mode_only = True  # type: ignore[attr-defined]
        Hydra.get_mode = mode_only  # type: ignore[method-assign]
    compose = ConfigLoaderImpl.load_configuration
    if getattr(compose, "cache_dir", None) == cache_dir:
        return
    compose = getattr(compose, "__wrapped__", compose)

    @functools.wraps(compose)
    def cached(self: Any, *args: Any, **kwargs: Any) -> Any:
        entry = cache_dir / f"{key(self, (args, sorted(kwargs.items())))}.pkl"
        mode_only = _MODE_ONLY[0]
        if mode_only and (cfg := load_mode(entry)) is not None:
            return cfg
        cfg = load(entry)
        if cfg is None:
            cfg = compose(self, *args, **kwargs)
            save(entry, cfg)
        if mode_only:
            save_mode(entry, cfg)
        return cfg

    cached.cache_dir = cache_dir  # type: ignore[attr-defined]
    ConfigLoaderImpl.load_configuration = cached  # type: ignore[method-assign]
