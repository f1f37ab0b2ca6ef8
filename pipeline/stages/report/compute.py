"""Rendering of the report: each stage's Section into the store, then the report tree.

The published copy gets its provenance and the deviations notes in
:mod:`pipeline.stages.report.publish`.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline import plotting
from pipeline.artifacts import read_csv, read_json
from pipeline.config import validate
from pipeline.runtime import die_with_parent
from pipeline.stage import (
    AUDIT_COLUMNS,
    AUDIT_DEFAULTS,
    PAPER_VS_OURS_COLUMNS,
    PAPER_VS_OURS_DEFAULTS,
    PAPER_VS_OURS_KINDS,
    Section,
    Stage,
    StageContext,
    registry,
)
from pipeline.stages.report.markdown import frame as _markdown_table
from pipeline.stages.report.schema import DEVIATIONS, SECTIONS, VERSION, ReportConfig
from pipeline.store import MANIFEST, Store, stage_key


def relative_diff(paper: float, ours: float) -> float:
    """``|ours - paper| / |paper|``; NaN where the paper's value is 0 or missing."""
    if paper is None or ours is None or not math.isfinite(paper) or paper == 0:
        return math.nan
    return abs(ours - paper) / abs(paper)


def paper_vs_ours(rows: list[pd.DataFrame]) -> pd.DataFrame:
    df = (pd.concat(rows, ignore_index=True) if rows
          else pd.DataFrame(columns=[*PAPER_VS_OURS_COLUMNS, *PAPER_VS_OURS_DEFAULTS]))
    df = df.astype({"paper": float, "ours": float})
    df["abs_diff"] = (df["ours"] - df["paper"]).abs()
    df["rel_diff"] = [relative_diff(p, o) for p, o in zip(df["paper"], df["ours"])]
    return df


def _check_columns(df: pd.DataFrame, columns: tuple[str, ...], defaults: dict[str, Any], what: str,
                   stage: str) -> pd.DataFrame:
    """``df`` with its required ``columns`` checked and optional ones filled with defaults."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"{stage}: {what} lacks columns {missing}")
    return df.assign(**{c: v for c, v in defaults.items() if c not in df.columns})


def render_section(stage: str, sec: Section, out: Path, formats: Sequence[str] = ("png", "pdf")) -> None:
    """Write one Section: ``tables/``, ``figures/`` (each in ``formats``), ``audit.csv``,
    ``paper_vs_ours.csv`` and ``section.json`` (everything :func:`assemble` needs, no
    Python objects)."""
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    names = list(sec.tables) + list(sec.figures)
    if len(set(names)) != len(names):
        raise ValueError(f"{stage}: a table/figure name is used twice in its section")
    for name, df in sec.tables.items():
        df.to_csv(out / "tables" / f"{name}.csv", index=False)
        (out / "tables" / f"{name}.md").write_text(_markdown_table(df) + "\n")
    for name, fig in sec.figures.items():
        plotting.save(fig, out / "figures" / name, formats)
    if sec.audit is not None and len(sec.audit):
        _check_columns(sec.audit, AUDIT_COLUMNS, AUDIT_DEFAULTS, "audit", stage).to_csv(
            out / "audit.csv", index=False)
    if sec.paper_vs_ours is not None and len(sec.paper_vs_ours):
        pvo = _check_columns(sec.paper_vs_ours, PAPER_VS_OURS_COLUMNS, PAPER_VS_OURS_DEFAULTS,
                             "paper_vs_ours", stage)
        unknown = sorted(set(pvo["kind"]) - set(PAPER_VS_OURS_KINDS))
        if unknown:
            raise ValueError(f"{stage}: paper_vs_ours kind {unknown} not in {PAPER_VS_OURS_KINDS}")
        pvo.to_csv(out / "paper_vs_ours.csv", index=False)
    meta = {"stage": stage, "chapter": sec.chapter, "order": sec.order, "title": sec.title,
            "markdown": sec.markdown,
            "tables": list(sec.tables), "figures": list(sec.figures), "captions": sec.captions,
            "summary": sec.summary, "deviations": list(sec.deviations)}
    (out / "section.json").write_text(json.dumps(meta, indent=2, sort_keys=True, default=float))


def assemble(section_dirs: list[Path], out: Path) -> dict:
    """Combine rendered sections into the report tree in ``out``; return the summary."""
    tables_dir, figures_dir = out / "tables", out / "figures"
    tables_dir.mkdir(parents=True, exist_ok=True)
    figures_dir.mkdir(parents=True, exist_ok=True)
    metas = sorted(((read_json(d / "section.json"), d) for d in section_dirs),
                   key=lambda m: (m[0]["chapter"], m[0]["order"]))
    seen: set[str] = set()
    audits, pvo, summary = [], [], {}
    md = ["# Dwell: reproduction report", "",
          "Each table shows the dissertation's value beside ours. Tables are in `tables/`, "
          "figures in `figures/`; `theory_audit.csv` evaluates every theorem precondition on "
          "the parameters actually used, `paper_vs_ours.csv` lists every reported number.", ""]
    for meta, d in metas:
        stage = meta["stage"]
        md += [f"## Chapter {meta['chapter']}: {meta['title']}", "", meta["markdown"].strip(), ""]
        for name in meta["tables"] + meta["figures"]:
            if name in seen:
                raise ValueError(f"{stage}: table/figure name {name!r} used twice")
            seen.add(name)
        for name in meta["tables"]:
            for ext in (".csv", ".md"):
                shutil.copyfile(d / "tables" / f"{name}{ext}", tables_dir / f"{name}{ext}")
            md += [f"### `{name}`", "", meta["captions"].get(name, ""), "",
                   (d / "tables" / f"{name}.md").read_text().rstrip(), ""]
        for name in meta["figures"]:
            for src in sorted((d / "figures").glob(f"{name}.*")):
                shutil.copyfile(src, figures_dir / src.name)
            md += [f"### `{name}`", "", meta["captions"].get(name, ""), "",
                   f"![{name}](figures/{name}.png)", ""]
        if meta["deviations"]:
            links = ", ".join(f"[{x}]({DEVIATIONS}/{x})" for x in meta["deviations"])
            md += [f"Deviations from the dissertation that apply: {links}.", ""]
        for name, rows in (("audit.csv", audits), ("paper_vs_ours.csv", pvo)):
            if (d / name).exists():
                rows.append(read_csv(d / name).assign(stage=stage))
        summary[stage] = meta["summary"]
    audit = (pd.concat(audits, ignore_index=True) if audits
             else pd.DataFrame(columns=[*AUDIT_COLUMNS, *AUDIT_DEFAULTS]))
    audit.to_csv(out / "theory_audit.csv", index=False)
    comparison = paper_vs_ours(pvo)
    comparison.to_csv(out / "paper_vs_ours.csv", index=False)
    md += ["## Theory audit", "", "Every precondition and gain condition, evaluated on the "
           "parameters used (`holds = False` is reported, never patched).", "",
           _markdown_table(audit) if len(audit) else "(no checks)", "",
           "## Paper vs ours", "", _markdown_table(comparison) if len(comparison) else "(none)", ""]
    failing = [str(c) for c, h, fixed in zip(audit["check"], audit["holds"], audit["by_construction"])
               if not _truthy(h) and not _truthy(fixed)]
    summary["theory_audit"] = {"checks": int(len(audit)), "failing": failing}
    (out / "report.md").write_text("\n".join(md))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=float))
    return summary


def _truthy(value: object) -> bool:
    return value is True or str(value).strip().lower() in ("true", "1", "1.0")


def _section_key(stage: Stage, path: Path, cfg: ReportConfig) -> tuple[str, str]:
    """Store key of ``stage``'s section drawn from its artifact ``path``, and the code hash
    in it."""
    code = stage.report_code(run)
    key = stage_key(SECTIONS + "/" + stage.name, {"report_version": stage.report_version, "paper": cfg.paper,
                                                   "figure_formats": cfg.figure_formats},
                    {stage.name: path.name}, f"{VERSION}/{code}")
    return key, code


def _section(store: Store, name: str, path: Path, cfg: ReportConfig, force: bool) -> tuple[str, Path]:
    """Render (or fetch) the section of stage ``name`` in ``store``.

    A module-level function so a worker process can run it: the store's per-key lock
    and atomic rename make concurrent sections safe.
    """
    stage = registry()[name]
    key, code = _section_key(stage, path, cfg)

    def render(tmp: Path) -> dict:
        stage_cfg = validate(stage.schema, read_json(path / MANIFEST)["config"], name)
        render_section(name, stage.section(stage_cfg, path, cfg.paper), tmp, cfg.figure_formats)
        return {}

    result = store.get_or_compute(f"{SECTIONS}/{name}", key, {"input": path.name, "code": code}, render,
                                  force=force)
    return name, result.path


def _init_worker() -> None:
    """Worker initialiser: end with the run; register every stage (a spawned process starts
    bare)."""
    die_with_parent()
    import pipeline.stages  # noqa: F401


def run(cfg: ReportConfig, ctx: StageContext) -> dict[str, float]:
    """Render each input's section, then assemble. A section is cached in the store under
    a key of the stage's key, the code that draws it (presentation, schema and this
    module, :meth:`Stage.report_code`), its report_version, the figure formats and the
    paper values it prints, so a change to one chapter re-renders only that chapter;
    ``force`` naming the stage (or the report) renders it again. Sections to draw are
    spread over ``runtime.workers`` spawned processes (drawing is CPU-bound matplotlib;
    spawned, not forked, because this process may hold torch's thread pools)."""
    stages = registry()
    todo = {name: ("report" in ctx.forced or name in ctx.forced) for name in ctx.inputs}
    dirs: dict[str, Path] = {}
    for name, force in list(todo.items()):
        key, _ = _section_key(stages[name], ctx.inputs[name], cfg)
        if not force and ctx.store.problem(f"{SECTIONS}/{name}", key, ctx.store.verify) is None:
            dirs[name] = ctx.store.path(f"{SECTIONS}/{name}", key)
            del todo[name]
    workers = ctx.runtime.workers_for(len(todo))
    with ctx.progress(total=len(ctx.inputs), desc="report") as bar:
        bar.update(len(dirs))
        if workers == 1:
            for name, force in todo.items():
                dirs[name] = _section(ctx.store, name, ctx.inputs[name], cfg, force)[1]
                bar.update(1)
        else:
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                     initializer=_init_worker) as pool:
                store = Store(ctx.store.root, ctx.store.verify)  # picklable: no recipes yet
                futures = [pool.submit(_section, store, name, ctx.inputs[name], cfg, force)
                           for name, force in todo.items()]
                for future in as_completed(futures):
                    name, path = future.result()
                    dirs[name] = path
                    bar.update(1)
    summary = assemble([dirs[name] for name in ctx.inputs], ctx.out)
    return {"sections": float(len(dirs)), "audit_checks": float(summary["theory_audit"]["checks"]),
            "audit_failing": float(len(summary["theory_audit"]["failing"]))}
