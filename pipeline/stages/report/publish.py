"""Completing the published copy of the report: provenance first, deviations beside it.

The report in the store is a pure function of its inputs; what a particular run adds
(commit, date, overrides, which stages it computed or found cached, versions, machine)
is written only into the published copy, by :func:`finalize`. The deviations notes the
report links to are copied next to it, so that every link works from the report
directory and from a CI artifact of it. Stdlib only: a fully cached run publishes too.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipeline.codehash import ROOT
from pipeline.stages.report.markdown import table
from pipeline.stages.report.schema import DEVIATIONS

DOCS = ROOT / "docs"


def _commit(facts: Mapping[str, Any]) -> str:
    if not facts.get("commit"):
        return "unknown (not a git checkout)"
    dirty = {True: ", with uncommitted changes", False: ", clean", None: ""}[facts.get("dirty")]
    return f"`{facts['commit']}`{dirty}"


def provenance_markdown(facts: Mapping[str, Any]) -> str:
    """The ``## Provenance`` block of report.md."""
    overrides = " ".join(f"`{o}`" for o in facts["overrides"]) or "none"
    counted = " ".join(f"`{o}`" for o in facts["result_overrides"]) or "none"
    m = facts["machine"]
    gpus = f", GPUs: {', '.join(m['gpus'])}" if m["gpus"] else ""
    machine = f"{m['cpu']}, {m['cpus']} CPUs available{gpus}"
    rt = facts["runtime"]
    rows = [("commit", _commit(facts)), ("date", facts["date"]), ("experiment", facts["experiment"]),
            ("overrides", overrides), ("overrides that change results", counted),
            ("report directory", f"`{facts['report']}`"),
            ("Hydra run dir", f"`{facts['run_dir']}`" if facts["run_dir"] else ""),
            ("machine", f"{machine}; {m['os']}"),
            ("runtime", ", ".join(f"{k}={v}" for k, v in rt.items())),
            ("versions", ", ".join(f"{k} {v}" for k, v in facts["versions"].items()))]
    stages = [(s["stage"], f"`{s['key']}`", s["status"], s["wall_s"], s["computed_at"])
              for s in facts["stages"]]
    return "\n".join([
        "## Provenance", "",
        table(("", "value"), rows), "",
        "Stages of this run (status: computed now or found in the store; wall_s and computed at: "
        "of the computation that produced the artifact):", "",
        table(("stage", "key", "status", "wall_s", "computed at"), stages), ""])


def finalize(tree: Path, facts: Mapping[str, Any]) -> None:
    """Put the provenance block after report.md's title and into summary.json (first key),
    and copy ``docs/deviations/`` (and its index) into the report."""
    md = tree / "report.md"
    title, _, body = md.read_text().partition("\n")
    md.write_text(f"{title}\n\n{provenance_markdown(facts)}\n{body.lstrip()}")
    summary_file = tree / "summary.json"
    summary = json.loads(summary_file.read_text())
    summary_file.write_text(json.dumps({"provenance": dict(facts), **summary}, indent=2, default=str))
    if (DOCS / DEVIATIONS).is_dir():
        shutil.copytree(DOCS / DEVIATIONS, tree / DEVIATIONS, dirs_exist_ok=True)
    if (DOCS / f"{DEVIATIONS}.md").is_file():
        shutil.copyfile(DOCS / f"{DEVIATIONS}.md", tree / f"{DEVIATIONS}.md")
