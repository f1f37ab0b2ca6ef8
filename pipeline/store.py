"""Content-addressed stage store (DESIGN.md, "The stage store").

Artifacts live at ``<root>/<stage>/<key>/``. The key hashes the stage name, its
resolved config subtree (canonical JSON), the keys of its inputs and the stage code
version, so a parameter the stage does not read cannot invalidate it. A stage writes
into a temporary sibling directory that is renamed into place only after its
``manifest.json`` is written; a directory without a valid manifest is never a hit.
Concurrent computations of one key serialise on a file lock: the first computes, the
others wait and then find the hit.

The manifest records every artifact's size and sha256, and a hit is served only once
its files match (:func:`check_files`): on every hit, sizes everywhere, the full hash of
small and text files and a sampled hash of larger binary ones (``quick``); the full
hash of every file with ``verify=full``, and of an input entry's files before a stage
that reads it is computed (:meth:`Store.get_or_compute`'s ``inputs``), once per process. An entry that
fails is moved to ``<root>/.quarantine/`` (never deleted), with a one-line warning
naming the file, and recomputed. Temporary directories of crashed runs (``.tmp-*``)
whose lock is free, and temporary files ``.<name>.<pid>.tmp`` (written, then renamed
into place: the tracker's records) whose writer is gone, are removed the first time a
process touches their stage.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import secrets
import shutil
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.errors import DataError

MANIFEST = "manifest.json"
QUARANTINE = ".quarantine"
ABSENT = "absent"  # Store.problem of an entry that does not exist
KEY_LENGTH = 16
VERIFY_LEVELS = ("quick", "full")
# A quick check hashes in full the files up to SMALL_FILE bytes and every text file (the
# tables, JSON and markdown people read and the report publishes); it samples the others
# (arrays, images) in SAMPLES evenly spaced blocks of SAMPLE_BYTES.
SMALL_FILE = 1 << 16
FULL_HASH_SUFFIXES = (".csv", ".md", ".json", ".txt")
SAMPLES, SAMPLE_BYTES = 8, 1 << 12
_CHUNK = 1 << 20

log = logging.getLogger("dwell.store")
# entry dir -> (manifest identity, level) verified in this process; only passes are kept
_VERIFIED: dict[str, tuple[tuple[int, int], str]] = {}
_WRITER_TMP = re.compile(r"^\..+\.(\d+)\.tmp$")  # a file of process <pid> about to be renamed
_SWEPT: set[str] = set()  # stage dirs whose crash leftovers this process has removed


def canonical_json(obj: Any) -> str:
    """Sorted-key, whitespace-free JSON: the byte string that is hashed."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=str)


def stage_key(stage: str, config: Mapping[str, Any], input_keys: Mapping[str, str], version: str) -> str:
    """The cache key of one stage computation."""
    payload = canonical_json({"stage": stage, "config": config, "inputs": dict(input_keys),
                              "version": version})
    return hashlib.sha256(payload.encode()).hexdigest()[:KEY_LENGTH]


# ----------------------------------------------------------------------------- checksums
def file_sha256(path: Path) -> str:
    """The sha256 of a whole file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while block := fh.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def sample_sha256(path: Path, size: int) -> str:
    """The sha256 of :data:`SAMPLES` blocks of :data:`SAMPLE_BYTES` spread evenly over a
    file of ``size`` bytes (first and last block included): cheap evidence that a large
    file still holds what was written."""
    h = hashlib.sha256()
    step = max(size - SAMPLE_BYTES, 0) / (SAMPLES - 1)
    with path.open("rb") as fh:
        for i in range(SAMPLES):
            fh.seek(round(i * step))
            h.update(fh.read(SAMPLE_BYTES))
    return h.hexdigest()


def describe_files(root: Path) -> dict[str, dict[str, Any]]:
    """``{relative path: {size, sha256[, sample]}}`` for every file under ``root`` except
    the manifest: what the manifest records and :func:`check_files` compares against."""
    files = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name != MANIFEST):
        size = path.stat().st_size
        entry: dict[str, Any] = {"size": size, "sha256": file_sha256(path)}
        if size > SMALL_FILE and path.suffix not in FULL_HASH_SUFFIXES:
            entry["sample"] = sample_sha256(path, size)
        files[path.relative_to(root).as_posix()] = entry
    return files


def check_files(root: Path, files: Mapping[str, Mapping[str, Any]], level: str = "quick") -> str | None:
    """The first way the files under ``root`` differ from ``files`` (``"<file>: <what>"``),
    or None. ``quick`` hashes small and text files in full and samples the others (those
    with a ``sample`` digest); ``full`` hashes everything."""
    for rel, want in files.items():
        path = root / rel
        try:
            size = path.stat().st_size
            if size != want["size"]:
                return f"{rel}: {size} bytes, the manifest says {want['size']}"
            if level == "full" or "sample" not in want:
                ok = file_sha256(path) == want["sha256"]
            else:
                ok = sample_sha256(path, size) == want["sample"]
        except FileNotFoundError:
            return f"{rel}: missing"
        except OSError as err:
            return f"{rel}: unreadable ({err.strerror or err})"
        if not ok:
            return f"{rel}: content differs from its sha256 in the manifest"
    return None


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's
        return True
    return True


def make_tempdir(parent: Path, prefix: str) -> Path:
    """A new empty directory ``parent/<prefix><random>`` with the umask's mode
    (``tempfile.mkdtemp`` makes 0700, unreadable to a group sharing the store)."""
    parent.mkdir(parents=True, exist_ok=True)
    while True:
        path = parent / f"{prefix}{secrets.token_hex(4)}"
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue


@dataclass(frozen=True)
class Result:
    """The outcome of :meth:`Store.get_or_compute`."""

    stage: str
    key: str
    path: Path
    cached: bool
    wall_s: float
    manifest: Mapping[str, Any]


Compute = Callable[[Path], Mapping[str, Any]]


class Store:
    """The stage store rooted at ``root`` (``data/`` by default); ``verify`` is the level
    every hit is checked at (:data:`VERIFY_LEVELS`)."""

    def __init__(self, root: Path | str, verify: str = "quick") -> None:
        if verify not in VERIFY_LEVELS:
            raise ValueError(f"verify must be one of {VERIFY_LEVELS} (got {verify!r})")
        self.root = Path(root)
        self.verify = verify
        self._recipes: dict[tuple[str, str], tuple[Mapping[str, Any], Compute]] = {}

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

    def problem(self, stage: str, key: str, level: str = "quick") -> str | None:
        """Why the entry ``stage/key`` is not a servable hit at ``level`` (None if it is).
        A pass is remembered for the process; ``full`` implies ``quick``."""
        entry = self.path(stage, key)
        try:
            st = (entry / MANIFEST).stat()
        except OSError:
            return f"{MANIFEST}: missing" if os.path.lexists(entry) else ABSENT
        identity = (st.st_ino, st.st_mtime_ns)
        seen = _VERIFIED.get(str(entry))
        if seen is not None and seen[0] == identity and (seen[1] == "full" or level == "quick"):
            return None
        manifest = self.manifest(stage, key)
        if manifest is None:
            return f"{MANIFEST}: unreadable or not this entry's"
        files = manifest.get("files")
        if not isinstance(files, dict):
            return f"{MANIFEST}: no checksums (written by an older version)"
        problem = check_files(entry, files, level)
        if problem is None:
            _VERIFIED[str(entry)] = (identity, level)
        return problem

    @contextmanager
    def _lock(self, stage: str, key: str) -> Iterator[None]:
        from filelock import FileLock  # not needed to plan a run (a config error)

        (self.root / stage).mkdir(parents=True, exist_ok=True)
        with FileLock(str(self.root / stage / f".{key}.lock")):
            yield

    def _remove_leftovers(self, stage: str) -> None:
        """Delete what a killed run left under ``stage``: ``.tmp-<key>-*`` directories whose
        key's lock is free (a live run holds the lock of what it writes) and
        ``.<name>.<pid>.tmp`` files whose process is gone."""
        from filelock import FileLock, Timeout

        where = self.root / stage
        if str(where) in _SWEPT:
            return
        _SWEPT.add(str(where))
        try:
            found = list(where.iterdir())
        except OSError:
            return
        for tmp in found:
            match = _WRITER_TMP.match(tmp.name)
            if match and tmp.is_file() and not _alive(int(match[1])):
                tmp.unlink(missing_ok=True)
                log.info("store: removed %s, left by an interrupted run", tmp)
        for tmp in (p for p in found if p.name.startswith(".tmp-") and p.is_dir()):
            key = tmp.name[len(".tmp-"):].split("-", 1)[0]
            try:
                with FileLock(str(where / f".{key}.lock"), timeout=0):
                    size = sum(f.stat().st_size for f in tmp.rglob("*") if f.is_file())
                    shutil.rmtree(tmp, ignore_errors=True)
                    log.info("store: removed %s, left by an interrupted run (%.1f MB)", tmp, size / 1e6)
            except Timeout:
                continue

    def quarantine(self, stage: str, key: str, reason: str) -> Path:
        """Move the entry ``stage/key`` to ``<root>/.quarantine/`` and warn in one line."""
        dest = self.root / QUARANTINE / stage / f"{key}-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.path(stage, key), dest)
        _VERIFIED.pop(str(self.path(stage, key)), None)
        log.warning("store: %s/%s; moved the entry to %s, recomputing it",
                    self.path(stage, key), reason, dest)
        return dest

    def use(self, result: Result) -> Result:
        """``result``'s entry, about to be read by a computing stage: every file hashed in
        full (once per process); an entry that fails is quarantined and recomputed with the
        recipe of its :meth:`get_or_compute` call."""
        problem = self.problem(result.stage, result.key, "full")
        if problem is None:
            return result
        if (result.stage, result.key) not in self._recipes:
            raise DataError(f"{result.path}/{problem}; recompute it with force=[{result.stage}]")
        record, compute = self._recipes[(result.stage, result.key)]
        return self.get_or_compute(result.stage, result.key, record, compute, level="full")

    def get_or_compute(self, stage: str, key: str, record: Mapping[str, Any], compute: Compute,
                       force: bool = False, inputs: Sequence[Result] = (),
                       level: str | None = None) -> Result:
        """Return the artifact for ``key``, computing it with ``compute(tmpdir)`` if needed.

        ``compute`` fills the directory and returns metrics; ``record`` (config, inputs,
        version) goes into the manifest with every file's size and sha256. With ``force``
        an existing hit is replaced. ``inputs`` are the entries ``compute`` reads: they are
        verified in full (:meth:`use`) before it runs. A hit is verified at ``level``
        (default: the store's). If ``compute`` raises, nothing is left behind.
        """
        level = level or self.verify
        self._recipes[(stage, key)] = (record, compute)
        self._remove_leftovers(stage)
        final = self.path(stage, key)
        if not force and self.problem(stage, key, level) is None:
            return Result(stage, key, final, True, 0.0, self.manifest(stage, key) or {})
        for res in inputs:
            self.use(res)
        with self._lock(stage, key):
            if not force:
                problem = self.problem(stage, key, level)  # another process may have repaired it
                if problem is None:
                    return Result(stage, key, final, True, 0.0, self.manifest(stage, key) or {})
                if problem != ABSENT:
                    self.quarantine(stage, key, problem)
            tmp = make_tempdir(self.root / stage, f".tmp-{key}-")
            try:
                start = time.time()
                t0 = time.perf_counter()
                metrics = dict(compute(tmp))
                wall = time.perf_counter() - t0
                manifest = {"stage": stage, "key": key, **record, "metrics": metrics,
                            "start_time": start, "end_time": time.time(), "wall_s": wall,
                            "pid": os.getpid(), "files": describe_files(tmp)}
                (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True, default=str))
                if os.path.lexists(final):  # forced: swap, so readers never see a half-deleted entry
                    old = make_tempdir(self.root / stage, f".tmp-{key}-replaced-")
                    os.replace(final, old / key)
                    os.replace(tmp, final)
                    shutil.rmtree(old, ignore_errors=True)
                else:
                    os.replace(tmp, final)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        st = (final / MANIFEST).stat()
        _VERIFIED[str(final)] = ((st.st_ino, st.st_mtime_ns), "full")
        return Result(stage, key, final, False, wall, manifest)
