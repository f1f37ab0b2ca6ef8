"""Content-addressed stage store (DESIGN.md, "The stage store").

Artifacts live at ``<root>/<stage>/<key>/``. The key hashes the stage name, its
resolved config subtree (canonical JSON), the keys of its inputs and the stage code
version, so a parameter the stage does not read cannot invalidate it. A stage writes
into a temporary sibling directory that is renamed into place only after its
``manifest.json`` is written; a directory without a valid manifest is never a hit.
Concurrent computations of one key serialise on a file lock: the first computes, the
others wait and then find the hit.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from filelock import FileLock

MANIFEST = "manifest.json"
KEY_LENGTH = 16


def canonical_json(obj: Any) -> str:
    """Sorted-key, whitespace-free JSON: the byte string that is hashed."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)


def stage_key(stage: str, config: Mapping[str, Any], input_keys: Mapping[str, str], version: str) -> str:
    """The cache key of one stage computation."""
    payload = canonical_json({"stage": stage, "config": config, "inputs": dict(input_keys),
                              "version": version})
    return hashlib.sha256(payload.encode()).hexdigest()[:KEY_LENGTH]


@dataclass(frozen=True)
class Result:
    """The outcome of :meth:`Store.get_or_compute`."""

    stage: str
    key: str
    path: Path
    cached: bool
    wall_s: float
    manifest: Mapping[str, Any]


class Store:
    """The stage store rooted at ``root`` (``data/`` by default)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def manifest(self, stage: str, key: str) -> dict[str, Any] | None:
        """The manifest of a complete artifact, or None if absent or invalid."""
        try:
            data = json.loads((self.path(stage, key) / MANIFEST).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("key") != key or data.get("stage") != stage:
            return None
        return data

    @contextmanager
    def _lock(self, stage: str, key: str) -> Iterator[None]:
        (self.root / stage).mkdir(parents=True, exist_ok=True)
        with FileLock(str(self.root / stage / f".{key}.lock")):
            yield

    def get_or_compute(self, stage: str, key: str, record: Mapping[str, Any],
                       compute: Callable[[Path], Mapping[str, Any]], force: bool = False) -> Result:
        """Return the artifact for ``key``, computing it with ``compute(tmpdir)`` if needed.

        ``compute`` fills the directory and returns metrics; ``record`` (config, inputs,
        version) goes into the manifest. With ``force`` an existing hit is replaced.
        If ``compute`` raises, nothing is left behind.
        """
        hit = None if force else self.manifest(stage, key)
        if hit is not None:
            return Result(stage, key, self.path(stage, key), True, 0.0, hit)
        with self._lock(stage, key):
            hit = None if force else self.manifest(stage, key)
            if hit is not None:  # another process finished it while we waited
                return Result(stage, key, self.path(stage, key), True, 0.0, hit)
            final = self.path(stage, key)
            tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key}-", dir=self.root / stage))
            try:
                start = time.time()
                t0 = time.perf_counter()
                metrics = dict(compute(tmp))
                wall = time.perf_counter() - t0
                manifest = {"stage": stage, "key": key, **record, "metrics": metrics,
                            "start_time": start, "end_time": time.time(), "wall_s": wall,
                            "pid": os.getpid()}
                (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True, default=str))
                if final.exists():
                    shutil.rmtree(final)
                os.replace(tmp, final)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        return Result(stage, key, final, False, wall, manifest)
