"""Stage ``report``: gather every chapter's Section into ``outputs/reports/<name>/``.

Layout (DESIGN.md, results contract): ``report.md`` (provenance first), ``summary.json``,
``tables/<name>.csv`` + ``.md``, ``figures/<name>.png`` + ``.pdf``, the cross-chapter
tables ``theory_audit.csv`` and ``paper_vs_ours.csv``, and ``deviations/`` (the notes the
report links to). ``compute`` renders (pandas, matplotlib); ``publish`` adds the
provenance of the run that publishes (stdlib only, so a cached rerun stays light).
"""

from __future__ import annotations

from typing import Any

from pipeline.stage import Stage, register
from pipeline.stages.report.schema import VERSION, ReportConfig, inputs

STAGE = register(Stage(name="report", schema=ReportConfig, run="pipeline.stages.report.compute:run",
                       inputs=inputs, version=VERSION, consumes_reports=True, publish_to="reports",
                       finalize="pipeline.stages.report.publish:finalize",
                       description="tables, figures and paper-vs-ours for every chapter"))

_RENDERER = ("assemble", "render_section", "paper_vs_ours", "relative_diff")


def __getattr__(name: str) -> Any:
    """The renderer's public functions, imported on first use (they need pandas)."""
    if name in _RENDERER:
        from pipeline.stages.report import compute

        return getattr(compute, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
