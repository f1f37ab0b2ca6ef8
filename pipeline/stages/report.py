"""Stage ``report``: gather every chapter's Section into ``outputs/reports/<experiment>/``.

Layout (DESIGN.md, results contract): ``report.md``, ``summary.json``,
``tables/<name>.csv`` + ``.md``, ``figures/<name>.png`` + ``.pdf``, and the
cross-chapter tables ``theory_audit.csv`` and ``paper_vs_ours.csv``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline import plotting
from pipeline.config import validate
from pipeline.stage import (
    AUDIT_COLUMNS,
    PAPER_VS_OURS_COLUMNS,
    Section,
    Stage,
    StageContext,
    register,
    registry,
)
from pipeline.store import MANIFEST


@dataclass
class ReportConfig:
    # stages whose sections to include; empty = every registered stage with a report
    sections: list[str] = field(default_factory=list)
    paper: dict[str, Any] = field(default_factory=dict)  # interpolated from the `paper` node

    def problems(self):
        known = registry()
        for name in self.sections:
            if name not in known or known[name].report is None:
                yield "sections", f"{name!r} is not a stage with a report section"


def _inputs(cfg: ReportConfig) -> tuple[str, ...]:
    if cfg.sections:
        return tuple(cfg.sections)
    return tuple(name for name, st in registry().items() if st.report is not None)


def _markdown_table(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False, floatfmt=".4g")


def relative_diff(paper: float, ours: float) -> float:
    """``|ours - paper| / |paper|``; NaN where the paper's value is 0 or missing."""
    if paper is None or ours is None or not math.isfinite(paper) or paper == 0:
        return math.nan
    return abs(ours - paper) / abs(paper)


def paper_vs_ours(rows: list[pd.DataFrame]) -> pd.DataFrame:
    df = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=PAPER_VS_OURS_COLUMNS)
    df = df.astype({"paper": float, "ours": float})
    df["abs_diff"] = (df["ours"] - df["paper"]).abs()
    df["rel_diff"] = [relative_diff(p, o) for p, o in zip(df["paper"], df["ours"])]
    return df


def _check_columns(df: pd.DataFrame, columns: tuple[str, ...], what: str, stage: str) -> pd.DataFrame:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"{stage}: {what} lacks columns {missing}")
    return df


def write_report(sections: list[tuple[str, Section]], out: Path, experiment_note: str = "") -> dict:
    """Write the whole report tree into ``out``; return the summary dict."""
    tables_dir, figures_dir = out / "tables", out / "figures"
    tables_dir.mkdir(parents=True, exist_ok=True)
    figures_dir.mkdir(parents=True, exist_ok=True)
    seen: set[str] = set()
    audits, pvo, summary = [], [], {}
    md = ["# Dwell: reproduction report", "",
          "Each table shows the dissertation's value beside ours. Tables are in `tables/`, "
          "figures in `figures/`; `theory_audit.csv` evaluates every theorem precondition on "
          "the parameters actually used, `paper_vs_ours.csv` lists every reported number.", ""]
    if experiment_note:
        md += [experiment_note, ""]
    for stage, sec in sorted(sections, key=lambda s: s[1].chapter):
        md += [f"## Chapter {sec.chapter}: {sec.title}", "", sec.markdown.strip(), ""]
        for name, df in sec.tables.items():
            if name in seen:
                raise ValueError(f"{stage}: table/figure name {name!r} used twice")
            seen.add(name)
            df.to_csv(tables_dir / f"{name}.csv", index=False)
            table_md = _markdown_table(df)
            (tables_dir / f"{name}.md").write_text(table_md + "\n")
            md += [f"### `{name}`", "", sec.captions.get(name, ""), "", table_md, ""]
        for name, fig in sec.figures.items():
            if name in seen:
                raise ValueError(f"{stage}: table/figure name {name!r} used twice")
            seen.add(name)
            plotting.save(fig, figures_dir / name)
            md += [f"### `{name}`", "", sec.captions.get(name, ""), "", f"![{name}](figures/{name}.png)", ""]
        if sec.deviations:
            links = ", ".join(f"[{d}](../../../docs/deviations/{d})" for d in sec.deviations)
            md += [f"Deviations from the dissertation that apply: {links}.", ""]
        if sec.audit is not None and len(sec.audit):
            audits.append(_check_columns(sec.audit, AUDIT_COLUMNS, "audit", stage).assign(stage=stage))
        if sec.paper_vs_ours is not None and len(sec.paper_vs_ours):
            pvo.append(_check_columns(sec.paper_vs_ours, PAPER_VS_OURS_COLUMNS, "paper_vs_ours",
                                      stage).assign(stage=stage))
        summary[stage] = sec.summary
    audit = pd.concat(audits, ignore_index=True) if audits else pd.DataFrame(columns=AUDIT_COLUMNS)
    audit.to_csv(out / "theory_audit.csv", index=False)
    comparison = paper_vs_ours(pvo)
    comparison.to_csv(out / "paper_vs_ours.csv", index=False)
    md += ["## Theory audit", "", "Every precondition and gain condition, evaluated on the "
           "parameters used (`holds = False` is reported, never patched).", "",
           _markdown_table(audit) if len(audit) else "(no checks)", "",
           "## Paper vs ours", "", _markdown_table(comparison) if len(comparison) else "(none)", ""]
    summary["theory_audit"] = {"checks": int(len(audit)),
                               "failing": [str(c) for c, h in zip(audit["check"], audit["holds"]) if not h]}
    (out / "report.md").write_text("\n".join(md))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=float))
    return summary


def run(cfg: ReportConfig, ctx: StageContext) -> dict[str, float]:
    stages = registry()
    sections = []
    for name in ctx.progress(list(ctx.inputs), desc="report"):
        stage, path = stages[name], ctx.inputs[name]
        manifest = json.loads((path / MANIFEST).read_text())
        stage_cfg = validate(stage.schema, manifest["config"], name)
        sections.append((name, stage.report(stage_cfg, path, cfg.paper)))
    summary = write_report(sections, ctx.out)
    return {"sections": float(len(sections)), "audit_checks": float(summary["theory_audit"]["checks"]),
            "audit_failing": float(len(summary["theory_audit"]["failing"]))}


STAGE = register(Stage(name="report", schema=ReportConfig, run=run, inputs=_inputs, version="1",
                       consumes_reports=True, publish_to="reports",
                       description="tables, figures and paper-vs-ours for every chapter"))
