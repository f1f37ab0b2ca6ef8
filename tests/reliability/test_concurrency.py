"""Two tracked runs started together on a fresh store and fresh outputs (issue 15): both
exit 0 (the first use of the MLflow DB is migrated once, under its lock), every stage is
computed once (the other run waits on its lock and reuses it), the store equals an
uninterrupted single run's, and the DB is at its schema head with every entry recorded.
``DWELL_CONCURRENCY_TRIALS`` sets the number of pairs (CI: 1; the issue's goal is 10 of
10); the test prints ``concurrency: N pairs tried, M passed`` (seen with ``-s``):

    DWELL_CONCURRENCY_TRIALS=10 .venv/bin/python -m pytest -s tests/reliability/test_concurrency.py
"""

from __future__ import annotations

import os

PAIRS = int(os.environ.get("DWELL_CONCURRENCY_TRIALS", "1"))


def test_two_tracked_runs_on_a_fresh_store_both_succeed_and_compute_each_stage_once(h, reference, tmp_path):
    steps = [[{"id": f"pair{i}{side}", "argv": h.cli_args(tmp_path / f"pair{i}", f"target={h.TARGET}",
                                                           tracking="mlflow")}
              for side in "ab"] for i in range(PAIRS)]
    results = h.forked(tmp_path, steps)
    problems, failed = [], 0
    for i in range(PAIRS):
        d, before = tmp_path / f"pair{i}", len(problems)
        for side in "ab":
            r = results[f"pair{i}{side}"]
            if r["code"] != 0 or "Traceback" in r["err"]:
                problems.append(f"pair {i}{side}: exit {r['code']}: {r['err'][-1500:]}")
        records = h.run_records(d / "outputs")
        if len(records) != 2:
            problems.append(f"pair {i}: {len(records)} run records")
        for stage in records[0] if records else ():
            computed = sum(not rec[stage]["cached"] for rec in records)
            if computed != 1:
                problems.append(f"pair {i}: {stage} computed {computed} times")
        found = h.corrupt_entries(d / "data") + h.artifact_differences(reference, d / "data")
        found += h.tracking_problems(d)
        problems += [f"pair {i}: {p}" for p in found]
        failed += len(problems) > before
    print(f"concurrency: {PAIRS} pairs tried, {PAIRS - failed} passed")
    assert not problems, "\n".join(problems)
