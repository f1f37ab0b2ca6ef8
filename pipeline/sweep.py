"""Multirun summaries: one row per job (its overrides and its stages' metrics) and a plot.

Columns: ``job``, ``status`` (``ok``, ``failed``, or ``unfinished`` for a job that left
neither record, e.g. killed), ``exit_code`` and ``error`` (the one-line error of a failed
job), one per override key (``relay_explorer.k_r_hat``), and one per stage metric named
``<stage>/<metric>`` (plus ``<stage>/cached``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pandas as pd
import yaml

from pipeline import plotting
from pipeline.runner import JOB_ERROR, RUN_RECORD

SUMMARY = "sweep_summary.csv"
STATUS_COLUMNS = ("job", "status", "exit_code", "error")


def _parse(value: str):
    try:
        return yaml.safe_load(value)
    except yaml.YAMLError:
        return value


def collect(sweep_dir: Path) -> pd.DataFrame:
    """One row per job dir under ``sweep_dir`` (a dir Hydra wrote overrides into)."""
    rows = []
    for job in sorted((p for p in sweep_dir.iterdir() if p.is_dir()), key=lambda p: (len(p.name), p.name)):
        record_file, overrides_file = job / RUN_RECORD, job / ".hydra" / "overrides.yaml"
        if not overrides_file.exists():
            continue
        row: dict = {"job": job.name, "status": "unfinished", "exit_code": None, "error": ""}
        for item in yaml.safe_load(overrides_file.read_text()) or []:
            key, _, value = str(item).lstrip("+~").partition("=")
            row[key] = _parse(value)
        if record_file.exists():
            row.update(status="ok", exit_code=0)
            for stage, rec in json.loads(record_file.read_text()).items():
                row[f"{stage}/cached"] = rec["cached"]
                row.update({f"{stage}/{m}": v for m, v in rec["metrics"].items()})
        elif (job / JOB_ERROR).exists():
            failure = json.loads((job / JOB_ERROR).read_text())
            row.update(status="failed", exit_code=failure["exit_code"], error=failure["error"])
        rows.append(row)
    return pd.DataFrame(rows)


def swept_keys(df: pd.DataFrame) -> list[str]:
    """Override columns whose value differs between jobs (metric columns are ``stage/name``)."""
    return [c for c in df.columns
            if c not in STATUS_COLUMNS and "/" not in c and df[c].astype(str).nunique() > 1]


def plot(df: pd.DataFrame, metrics: Sequence[str], x: str | None, path: Path) -> Path | None:
    """Each metric against swept key ``x`` (default: the first swept key), one line per
    combination of the other swept keys. Returns the PNG path, or None if nothing varies."""
    keys = swept_keys(df)
    if not keys or not metrics:
        return None
    x = x or keys[0]
    for name in [x, *metrics]:
        if name not in df.columns:
            raise KeyError(f"sweep: no column {name!r} in {SUMMARY} (have: {', '.join(df.columns)})")
    others = [k for k in keys if k != x]
    df = df.assign(**{x: df[x].map(_axis_value)})
    fig, ax = plotting.figure(size=(6.4, 4.2))
    groups = df.groupby(others, dropna=False) if others else [((), df)]
    styles = ["-", "--", ":", "-."]
    for g, (label, group) in enumerate(groups):
        group = group.sort_values(x)
        values = label if isinstance(label, tuple) else (label,)
        suffix = ", ".join(f"{k}={v}" for k, v in zip(others, values))
        for m, metric in enumerate(metrics):  # colour: group of other keys; line style: metric
            ax.plot(group[x], group[metric], marker="o", color=f"C{g % 10}", ls=styles[m % len(styles)],
                    label=metric + (f" ({suffix})" if suffix else ""))
    ax.set_xlabel(x)
    ax.set_ylabel(metrics[0] if len(metrics) == 1 else "metric value (see legend)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return plotting.save(fig, path)[0]


def _axis_value(value):
    """A swept list of equal numbers (a vector swept along its diagonal, ``[d, d, d]``) plots as
    that number; any other list as its text."""
    if isinstance(value, list):
        return value[0] if value and all(v == value[0] for v in value) else str(value)
    return value


def default_metrics(df: pd.DataFrame) -> list[str]:
    """The first numeric stage metric (excluding cache flags), if any."""
    for c in df.columns:
        if "/" in c and not c.endswith("/cached") and pd.api.types.is_numeric_dtype(df[c]):
            return [c]
    return []
