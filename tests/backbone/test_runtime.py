"""Execution settings: what the process may use, never part of a key."""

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
