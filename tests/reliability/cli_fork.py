"""Run ``python -m pipeline`` invocations as forked children of one warm interpreter.

``python cli_fork.py PLAN.json RESULTS.json``. The parent imports the project once;
each job is a child process forked from it that runs the real entry point,
``pipeline/__main__.py`` as ``__main__`` (what ``python -m pipeline`` executes), with
its stdout and stderr in files. So a battery of runs pays the start-up imports once,
the jobs of a step start together (a concurrency test), and a job can be killed with
SIGKILL at a chosen moment (a crash test).

``PLAN.json``: ``{"refuse_compute": bool, "steps": [[job, ...], ...]}``; the jobs of a
step run at the same time, steps one after the other. A job is ``{"id", "argv",
"kill"}``; ``kill`` (optional) is ``{"store", "nth", "delay"}``: SIGKILL ``delay``
seconds after the ``nth`` stage computation of a run on a fresh store began, seen as the
``nth`` stage directory appearing in ``store`` (so the moment follows the run's
progress, not the machine's load), or ``{"path", "delay"}``: ``delay`` seconds after
``path`` appeared (e.g. the MLflow DB, to kill while it is created). With
``refuse_compute`` a run that passes validation stops at its first store access (exit
:data:`ACCEPTED`), so a bad input that is not rejected up front computes nothing.

``RESULTS.json``: ``{id: {"code", "killed", "wall_s", "out", "err"}}``.
"""

from __future__ import annotations

import itertools
import json
import os
import runpy
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path

ACCEPTED = 99  # validation passed: the run reached the store
_LOG_NUMBERS = itertools.count()


def _refuse(*args, **kwargs):
    print("accepted: the run reached the store", file=sys.stderr)
    sys.stderr.flush()
    os._exit(ACCEPTED)


def _child(argv: list[str], out: Path, err: Path) -> None:
    """Run the CLI in this (forked) process and exit with its status."""
    code = 1
    try:
        for fd, path in ((1, out), (2, err)):
            os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644), fd)
        sys.argv = ["pipeline", *argv]
        try:
            runpy.run_module("pipeline", run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
        except BaseException:  # noqa: BLE001 - what a user would see as a traceback
            traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


class _Killer:
    """When to SIGKILL a job: ``delay`` s after its ``nth`` stage computation started (the
    store makes ``<store>/<stage>/`` before it computes a stage there), or after ``path``
    appeared."""

    def __init__(self, delay: float, store: str = "", nth: int = 1, path: str = "") -> None:
        self.store, self.nth, self.path, self.delay = Path(store), nth, Path(path), delay
        self.at: float | None = None

    def _began(self) -> bool:
        if self.path != Path():
            return os.path.lexists(self.path)
        if not self.store.is_dir():
            return False
        return len([p for p in self.store.iterdir() if p.is_dir() and not p.name.startswith(".")]) >= self.nth

    def due(self, now: float) -> bool:
        if self.at is None and self._began():
            self.at = now + self.delay
        return self.at is not None and now >= self.at


def run_step(jobs: list[dict], logs: Path) -> dict[str, dict]:
    started: dict[int, tuple[dict, float, _Killer | None]] = {}
    for job in jobs:
        kill = _Killer(**job["kill"]) if job.get("kill") else None
        n = next(_LOG_NUMBERS)
        out, err = logs / f"{n}.out", logs / f"{n}.err"
        job = {**job, "_out": out, "_err": err}
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _child(job["argv"], out, err)
        started[pid] = (job, time.monotonic(), kill)
    results = {}
    while started:
        now = time.monotonic()
        for pid, (job, t0, kill) in list(started.items()):
            done, status = os.waitpid(pid, os.WNOHANG)
            if done == 0 and kill is not None and kill.due(now):
                os.kill(pid, signal.SIGKILL)
                done, status = os.waitpid(pid, 0)
            if done:
                del started[pid]
                killed = os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
                results[job["id"]] = {"code": os.waitstatus_to_exitcode(status), "killed": killed,
                                      "wall_s": time.monotonic() - t0, "out": job["_out"].read_text(),
                                      "err": job["_err"].read_text()}
        time.sleep(0.01)
    return results


def main() -> None:
    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    plan = json.loads(src.read_text())
    from pipeline.stage import registry, resolve
    from pipeline.store import Store

    for stage in registry().values():  # import every stage's code and mlflow once, before forking
        for ref in (stage.run, stage.report):
            if ref is not None:
                resolve(ref)
    # mlflow, what the entry point imports, and Hydra's run machinery with its plugins discovered
    import hydra._internal.hydra  # noqa: F401
    import hydra._internal.utils  # noqa: F401
    import mlflow.store.db.utils  # noqa: F401
    import mlflow.tracking  # noqa: F401
    from hydra.core.plugins import Plugins

    import pipeline.callbacks  # noqa: F401
    import pipeline.console  # noqa: F401
    import pipeline.provenance  # noqa: F401
    import pipeline.runner  # noqa: F401
    import pipeline.suggest  # noqa: F401
    Plugins.instance()
    if plan.get("refuse_compute"):
        Store.get_or_compute = _refuse  # type: ignore[method-assign]
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="cli-fork-") as logs:
        for step in plan["steps"]:
            results.update(run_step(step, Path(logs)))
    dst.write_text(json.dumps(results))


if __name__ == "__main__":
    main()
