"""Execution settings: how a run uses the machine, never what it computes.

The ``runtime`` config node (``conf/config.yaml``) holds the worker-process count, the
torch threads per process, the device and the inference batch size. Stages must give
identical artifacts for any value of these, so the node is outside every cache key
(DESIGN.md, "The stage store"). ``0`` / ``auto`` mean "what this process may use": the
CPUs of its affinity mask, or SLURM's ``SLURM_CPUS_PER_TASK`` where that is smaller.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from dataclasses import dataclass

from pipeline.config import param

DEVICES = ("auto", "cpu", "cuda")


def available_cpus() -> int:
    """CPUs this process may run on (affinity mask, capped by SLURM's grant)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    if slurm.isdigit() and int(slurm) > 0:
        cpus = min(cpus, int(slurm))
    return max(cpus, 1)


@dataclass
class RuntimeConfig:
    """Schema of the ``runtime`` node (0 = automatic)."""

    workers: int = param(0, ge=0, le=1024, doc="parallel worker processes; 0: one per available CPU")
    threads: int = param(0, ge=0, le=1024, doc="torch threads per process; 0: CPUs / workers")
    device: str = param("auto", doc="auto (cuda where torch sees a GPU), cpu or cuda")
    inference_batch: int = param(256, ge=1, le=65536, doc="frames per localizer forward pass")

    def problems(self):
        if self.device not in DEVICES:
            yield "device", f"must be one of {', '.join(DEVICES)} (got {self.device!r})"


@dataclass(frozen=True)
class Runtime:
    """Resolved execution settings handed to stages (:attr:`StageContext.runtime`)."""

    workers: int
    threads: int
    device: str
    inference_batch: int

    def workers_for(self, tasks: int) -> int:
        """Worker processes for ``tasks`` independent tasks (at least 1)."""
        return max(1, min(self.workers, tasks))


def resolve(cfg: RuntimeConfig, cpus: int | None = None) -> Runtime:
    """Fill the automatic values of ``cfg`` for a process that may use ``cpus`` CPUs."""
    cpus = cpus or available_cpus()
    workers = cfg.workers or cpus
    threads = cfg.threads or max(1, cpus // workers)
    return Runtime(workers=workers, threads=threads, device=cfg.device,
                   inference_batch=cfg.inference_batch)


def torch_device(runtime: Runtime) -> str:
    """The torch device for ``runtime``: ``auto`` becomes cuda where a GPU is visible.

    Resolved here, not in :func:`resolve`, because only a stage that trains or infers
    may import torch (a fully cached run never does).
    """
    import torch

    if runtime.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return runtime.device


def _end_now(signum: int, frame) -> None:
    """SIGTERM handler: die of the signal at once, as its default action does."""
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def die_with_parent() -> None:
    """Worker-process initialiser: end this process when its parent dies.

    A run killed with SIGKILL cannot stop its pool, so without this its spawned or forked
    workers live on as orphans, still computing (Linux: ``PR_SET_PDEATHSIG``; elsewhere a
    no-op). If the parent died before the call, exit at once.

    The death signal is SIGTERM, and its handler here ends the process outright. Without
    one, a worker inside a Lightning ``fit`` lives on: Lightning's own SIGTERM handler only
    flags the signal, the fit ends in a ``SystemExit``, and the pool's worker loop catches
    that and takes the next queued job. Lightning runs an existing handler after its own.
    """
    if not sys.platform.startswith("linux"):
        return
    signal.signal(signal.SIGTERM, _end_now)
    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() == 1:
        os._exit(1)
