"""Two runs started together on a fresh store and fresh outputs (issue 15): both exit 0,
every stage is computed once (the other run waits on its lock and reuses it), and the
store equals an uninterrupted single run's. ``DWELL_CONCURRENCY_TRIALS`` sets the number
of pairs (CI: 1; the issue's goal is 10 of 10)."""

from __future__ import annotations

import os

import pytest

PAIRS = int(os.environ.get("DWELL_CONCURRENCY_TRIALS", "1"))


def _pairs(h, tmp_path, tracking: str) -> tuple[dict, list[str]]:
    steps = [[{"id": f"pair{i}{side}", "argv": h.cli_args(tmp_path / f"pair{i}", f"target={h.TARGET}",
                                                           tracking=tracking)}
              for side in "ab"] for i in range(PAIRS)]
    results = h.forked(tmp_path, steps)
    problems = []
    for i in range(PAIRS):
        for side in "ab":
            r = results[f"pair{i}{side}"]
            if r["code"] != 0:
                problems.append(f"pair {i}{side}: exit {r['code']}: {r['err'][-1500:]}")
        records = h.run_records(tmp_path / f"pair{i}" / "outputs")
        if len(records) == 2:
            for stage in records[0]:
                computed = sum(not rec[stage]["cached"] for rec in records)
                if computed != 1:
                    problems.append(f"pair {i}: {stage} computed {computed} times")
    return results, problems


def test_two_runs_on_a_fresh_store_both_succeed_and_compute_each_stage_once(h, reference, tmp_path):
    _, problems = _pairs(h, tmp_path, "none")
    for i in range(PAIRS):
        data = tmp_path / f"pair{i}" / "data"
        found = h.corrupt_entries(data) + h.artifact_differences(reference, data)
        problems += [f"pair {i}: {p}" for p in found]
    assert not problems, "\n".join(problems)


def test_two_tracked_runs_on_fresh_outputs_both_succeed_with_the_mlflow_db_at_its_head(h, tmp_path):
    if not h.tracking_is_crash_safe():
        pytest.skip("needs MLflow DB creation under a lock with a schema-head check (backbone, issue 15)")
    _, problems = _pairs(h, tmp_path, "mlflow")
    problems += [f"pair {i}: {p}" for i in range(PAIRS)
                 if (p := h.mlflow_db_problem(tmp_path / f"pair{i}" / "outputs")) is not None]
    assert not problems, "\n".join(problems)
