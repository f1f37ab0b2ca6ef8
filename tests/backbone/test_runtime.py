"""Execution settings: what the process may use, never part of a key."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import runtime as rt


def test_automatic_values_follow_affinity_and_slurm(monkeypatch):
    monkeypatch.setattr(rt.os, "sched_getaffinity", lambda pid: set(range(8)))
    monkeypatch.delenv("SLURM_CPUS_PER_TASK", raising=False)
    assert rt.available_cpus() == 8
    monkeypatch.setenv("SLURM_CPUS_PER_TASK", "3")
    assert rt.available_cpus() == 3
    assert rt.resolve(rt.RuntimeConfig()) == rt.Runtime(workers=3, threads=1, device="auto",
                                                        inference_batch=256)
    assert rt.resolve(rt.RuntimeConfig(workers=2), cpus=8).threads == 4


@pytest.mark.parametrize("workers, tasks, used", [(4, 2, 2), (4, 9, 4), (1, 5, 1), (3, 0, 1)])
def test_workers_for_never_exceeds_the_tasks_or_the_setting(workers, tasks, used):
    assert rt.Runtime(workers, 1, "cpu", 1).workers_for(tasks) == used


PARENT = """
import sys, time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pipeline.runtime import die_with_parent

def work(_):
    import os
    print(os.getpid(), flush=True)
    time.sleep(120)

if __name__ == "__main__":
    with ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=die_with_parent) as pool:
        pool.submit(work, 0)
        time.sleep(120)
"""


def _worker_outlives_its_killed_parent(tmp_path: Path, source: str) -> bool:
    """Run ``source`` (a parent whose pool worker prints its pid), kill -9 the parent once
    the pid is printed, and say whether the worker is still alive 30 s later (if so, it is
    killed here, so that a failing test leaves no orphan)."""
    script = tmp_path / "parent.py"
    script.write_text(source)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[2])
    worker = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and _alive(worker):
        time.sleep(0.1)
    alive = _alive(worker)
    if alive:
        os.kill(worker, signal.SIGKILL)
    return alive


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_worker_ends_when_its_run_is_killed(tmp_path):
    """kill -9 of a run must not leave its pool's workers computing as orphans."""
    assert not _worker_outlives_its_killed_parent(tmp_path, PARENT)


FITTING_PARENT = """
import sys, time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pipeline.runtime import die_with_parent

def fit(_):
    import os
    import lightning as L
    import torch

    class Slow(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))

        def training_step(self, batch, batch_idx):
            if batch_idx == 0 and self.current_epoch == 0:
                print(os.getpid(), flush=True)
            time.sleep(0.05)
            return (self.w - batch[0]).pow(2).sum()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.ones(64, 1)))
    L.Trainer(max_epochs=1000, logger=False, enable_checkpointing=False, enable_progress_bar=False,
              enable_model_summary=False, accelerator="cpu").fit(Slow(), data)

if __name__ == "__main__":
    with ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=die_with_parent) as pool:
        for i in range(2):   # the second is queued behind the first
            pool.submit(fit, i)
        time.sleep(120)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_worker_inside_a_lightning_fit_ends_when_its_run_is_killed(tmp_path):
    """Lightning's fit catches SIGTERM and ends with a SystemExit, which a pool's worker
    would report and then take the next queued job: the worker must end instead."""
    assert not _worker_outlives_its_killed_parent(tmp_path, FITTING_PARENT)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"
