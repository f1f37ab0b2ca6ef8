"""kill -9 at seeded random moments of a tracked smoke run, each followed by a rerun
(issue 15).

Trial 0 is killed while the MLflow DB is being created (a seeded delay after
``outputs/mlflow.db`` appears); trial i > 0 during its i-th stage computation (of 4), a
seeded delay of 0 to 1 s after it began: inside that stage's work, its write-out, its
store commit, its tracking record, or the next stage's (a run that ends before its moment
is tried again on a fresh store with the delay halved, up to 3 times: every trial must
end killed). Every rerun must exit 0 and
leave a store equal, file by file, to an uninterrupted run's (timing fields aside), with
no corrupt entry and no crash leftover, an MLflow DB at its schema head, and every
store entry recorded as a finished run in it (stages whose record the kill lost are
logged again from their manifests). The runs are children forked from one warm
interpreter (``cli_fork.py``), so no kill is wasted on the start-up imports; trials run
2 at a time, each on its own store and outputs (a kill follows its run's progress, not
the clock of the other).
"""

from __future__ import annotations

import random
from pathlib import Path

KILLS = 5
STAGES = 4  # in h.TARGET
PARALLEL = 2  # trials at a time
RETRIES = 3  # a trial whose run ended before its kill moment is tried again, its delay halved


def _trials(rng: random.Random) -> list[dict]:
    """Each trial's kill moment: trial 0 after ``outputs/mlflow.db`` appears, trial i > 0
    after its i-th stage computation began (paths relative to the trial's directory)."""
    return [{"path": "outputs/mlflow.db", "delay": rng.uniform(0.0, 0.3)} if i == 0 else
            {"store": "data", "nth": 1 + (i - 1) % STAGES, "delay": rng.uniform(0.0, 1.0)}
            for i in range(KILLS)]


def test_kill_9_at_random_moments_then_a_rerun_completes_with_identical_artifacts_and_records(
        h, reference, tmp_path):
    moments = _trials(random.Random(15))
    dirs: dict[int, Path] = {}
    results: dict[str, dict] = {}
    pending = list(range(KILLS))
    for attempt in range(RETRIES + 1):
        # a stage may end before a late moment (the last stage, a fast machine): then the run
        # ends unkilled, and the trial runs again on a fresh store, its seeded delay halved
        trials = []
        for i in pending:
            dirs[i] = d = tmp_path / (f"trial{i}" if attempt == 0 else f"trial{i}-retry{attempt}")
            kill = {k: str(d / v) if k in ("path", "store") else v for k, v in moments[i].items()}
            kill["delay"] /= 2 ** attempt
            argv = h.cli_args(d, f"target={h.TARGET}", tracking="mlflow")
            trials.append(({"id": f"kill{i}", "argv": argv, "kill": kill}, {"id": f"rerun{i}", "argv": argv}))
        steps = []
        for first in range(0, len(trials), PARALLEL):  # the kills of a group side by side, then their reruns
            group = trials[first:first + PARALLEL]
            steps += [[kill for kill, _ in group], [rerun for _, rerun in group]]
        (tmp_path / f"attempt{attempt}").mkdir()
        results.update(h.forked(tmp_path / f"attempt{attempt}", steps))
        pending = [i for i in pending if not results[f"kill{i}"]["killed"]]
        if not pending:
            break
    assert not pending, {k: (r["code"], round(r["wall_s"], 1)) for k, r in results.items()}
    problems = []
    for i in range(KILLS):
        rerun, d = results[f"rerun{i}"], dirs[i]
        if rerun["code"] != 0 or "Traceback" in rerun["err"]:
            problems.append(f"rerun {i}: exit {rerun['code']}: {rerun['err'][-1500:]}")
            continue
        found = h.corrupt_entries(d / "data") + h.artifact_differences(reference, d / "data")
        found += h.tracking_problems(d)
        problems += [f"trial {i}: {p}" for p in found]
    assert not problems, "\n".join(problems)
