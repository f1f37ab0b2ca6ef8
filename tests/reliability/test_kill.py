"""kill -9 at seeded random moments of a smoke run, each followed by a rerun (issue 15).

A moment is a stage computation of the run (trial i: the (i mod 4 + 1)-th of its 4
stages) and a seeded random delay after it began (0 to 1 s: inside that stage's work,
its write-out or its commit, or the next stage's). Every rerun must exit 0 and leave a store equal,
file by file, to an uninterrupted run's (timing fields aside), with no corrupt entry and
no crash leftover. The runs are children forked from one warm interpreter
(``cli_fork.py``), so no kill is wasted on the start-up imports.
"""

from __future__ import annotations

import random

import pytest

KILLS = 5
STAGES = 4  # in h.TARGET


def _trials(h, tmp_path, n: int, tracking: str = "none") -> dict:
    rng = random.Random(15)
    steps = []
    for i in range(n):
        d = tmp_path / f"trial{i}"
        argv = h.cli_args(d, f"target={h.TARGET}", tracking=tracking)
        kill = {"store": str(d / "data"), "nth": 1 + i % STAGES, "delay": rng.uniform(0.0, 1.0)}
        steps += [[{"id": f"kill{i}", "argv": argv, "kill": kill}], [{"id": f"rerun{i}", "argv": argv}]]
    return h.forked(tmp_path, steps)


def _check_reruns(h, reference, tmp_path, results: dict, n: int) -> list[str]:
    problems = []
    for i in range(n):
        rerun, data = results[f"rerun{i}"], tmp_path / f"trial{i}" / "data"
        if rerun["code"] != 0 or "Traceback" in rerun["err"]:
            problems.append(f"rerun {i}: exit {rerun['code']}: {rerun['err'][-1500:]}")
            continue
        found = h.corrupt_entries(data) + h.artifact_differences(reference, data)
        problems += [f"trial {i}: {p}" for p in found]
    return problems


def test_kill_9_at_random_moments_then_a_rerun_completes_with_identical_artifacts(h, reference, tmp_path):
    results = _trials(h, tmp_path, KILLS)
    assert all(results[f"kill{i}"]["killed"] for i in range(KILLS)), {
        k: (r["code"], round(r["wall_s"], 1)) for k, r in results.items()}
    problems = _check_reruns(h, reference, tmp_path, results, KILLS)
    assert not problems, "\n".join(problems)


def test_kill_9_with_tracking_leaves_an_mlflow_db_at_its_schema_head(h, reference, tmp_path):
    """Kills also land while tracking records a stage (and the first, while the DB is made)."""
    if not h.tracking_is_crash_safe():
        pytest.skip("needs MLflow DB creation under a lock with a schema-head check (backbone, issue 15)")
    n = 3
    results = _trials(h, tmp_path, n, tracking="mlflow")
    problems = _check_reruns(h, reference, tmp_path, results, n)
    problems += [f"trial {i}: {p}" for i in range(n)
                 if (p := h.mlflow_db_problem(tmp_path / f"trial{i}" / "outputs")) is not None]
    assert not problems, "\n".join(problems)
