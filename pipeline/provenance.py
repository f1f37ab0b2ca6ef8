"""What produced a result: commit, overrides, package versions, machine.

Read by the report's provenance block, by the tracking tags and by the rule that names
the report directory (:func:`report_name`). Cheap: no third-party import, one ``git``
call per process, package metadata read only when asked for.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline.codehash import ROOT

if TYPE_CHECKING:
    from importlib import metadata

# top-level config keys that change how or where a run works, never what it computes:
# overriding them does not make a new report directory
NOT_RESULTS = ("runtime", "tracking", "verbose", "force", "paths", "target", "experiment", "sweep",
               "hydra")
# distributions whose versions a report lists
DISTRIBUTIONS = ("numpy", "scipy", "pandas", "torch", "lightning", "matplotlib", "pybullet",
                 "hydra-core", "omegaconf", "mlflow-skinny")
OVERRIDE_HASH_LENGTH = 8


def override_key(override: str) -> str:
    """The key an override sets: ``+a.b=1`` -> ``a.b``, ``hydra/launcher=local`` ->
    ``hydra/launcher``, ``~a`` -> ``a``."""
    return override.lstrip("+~").partition("=")[0]


def result_overrides(overrides: Iterable[str]) -> list[str]:
    """The overrides that may change a result (sorted): every one whose top-level key is
    not in :data:`NOT_RESULTS`."""
    return sorted(o for o in overrides
                  if override_key(o).replace("/", ".").split(".")[0] not in NOT_RESULTS)


def overrides_hash(overrides: Iterable[str]) -> str:
    return hashlib.sha256("\n".join(result_overrides(overrides)).encode()).hexdigest()[:OVERRIDE_HASH_LENGTH]


def report_name(experiment: str, overrides: Iterable[str]) -> str:
    """``<experiment>`` when no override changes a result, else
    ``<experiment>+<short hash of those overrides>``."""
    return f"{experiment}+{overrides_hash(overrides)}" if result_overrides(overrides) else experiment


def _git(*args: str, root: Path) -> str | None:
    try:
        res = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() if res.returncode == 0 else None


@functools.cache
def git_state(root: Path = ROOT) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout at ``root``
    (dirty: tracked files differ from the commit; untracked files do not count). One
    ``git status``: its header names the commit, its entries the changed files."""
    status = _git("status", "--porcelain=v2", "--branch", "--untracked-files=no", root=root)
    lines = (status or "").splitlines()
    commit = next((line.split()[2] for line in lines if line.startswith("# branch.oid ")), None)
    if commit is None or commit == "(initial)":  # not a checkout, or no commit yet
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": any(not line.startswith("#") for line in lines)}


@functools.cache
def versions() -> dict[str, str]:
    """Python and the installed version of each of :data:`DISTRIBUTIONS`, nothing
    imported, once per process: from the names of the metadata directories
    (:func:`listed_versions`), else from the package metadata."""
    listed = listed_versions()
    found = {"python": platform.python_version()}
    for dist in DISTRIBUTIONS:
        version = listed.get(_normalised(dist)) or _metadata_version(dist)
        if version is not None:
            found[dist] = version
    return found


def _normalised(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def listed_versions() -> dict[str, str]:
    """{normalised name: version} from the ``<name>-<version>.dist-info`` directories on
    ``sys.path`` (the names the wheel standard gives them), for the distributions found
    once: reading a directory listing is much cheaper than importing
    ``importlib.metadata``, the largest cost of a cached run's provenance."""
    seen: dict[str, list[str]] = {}
    for directory in dict.fromkeys(sys.path):
        try:
            names = os.listdir(directory or ".")
        except OSError:
            continue
        for name in names:
            if name.endswith(".dist-info"):
                dist, _, version = name.removesuffix(".dist-info").partition("-")
                seen.setdefault(_normalised(dist), []).append(version)
    return {dist: found[0] for dist, found in seen.items() if len(found) == 1 and found[0]}


def _metadata_version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return _version(metadata.distribution(dist))
    except metadata.PackageNotFoundError:
        return None


def _version(dist: metadata.Distribution) -> str:
    """``dist.version`` from the metadata's header alone (``dist.version`` parses the
    whole file, long description included: most of the cost of a cached run's provenance)."""
    text = dist.read_text("METADATA") or dist.read_text("PKG-INFO") or ""
    found = re.search(r"^Version:[ \t]*(.*?)[ \t]*$", text.partition("\n\n")[0], re.M)
    return found.group(1) if found else dist.version


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.cache
def machine() -> dict[str, Any]:
    """CPU model and count, OS, and the GPUs ``nvidia-smi`` lists (none without it)."""
    from pipeline.runtime import available_cpus

    gpus: list[str] = []
    if shutil.which("nvidia-smi"):
        try:
            out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=10).stdout
            gpus = [g.strip() for g in out.splitlines() if g.strip()]
        except (OSError, subprocess.SubprocessError):
            pass
    return {"cpu": _cpu_model(), "cpus": available_cpus(), "os": platform.platform(terse=True),
            "gpus": gpus}


@dataclass(frozen=True)
class Invocation:
    """One ``python -m pipeline`` call: the preset, the command-line overrides, Hydra's run
    directory and, in a multirun, the sweep directory."""

    experiment: str
    overrides: tuple[str, ...] = ()
    run_dir: Path | None = None
    sweep_dir: Path | None = None
    started: float = field(default_factory=time.time)
