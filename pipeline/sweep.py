"""Multirun summaries: one row per job (its overrides and its stages' metrics) and a plot.

Columns: ``job``, one per override key (``relay_explorer.k_r_hat``), and one per stage
metric named ``<stage>/<metric>`` (plus ``<stage>/cached``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pandas as pd
import yaml

from pipeline import plotting
from pipeline.runner import RUN_RECORD

SUMMARY = "sweep_summary.csv"


def _parse(value: str):
    try:
        return yaml.safe_load(value)
    except yaml.YAMLError:
        return value


def collect(sweep_dir: Path) -> pd.DataFrame:
    """Rows for every job dir under ``sweep_dir`` that finished (has a run record)."""
    rows = []
    for job in sorted((p for p in sweep_dir.iterdir() if p.is_dir()), key=lambda p: p.name):
        record_file, overrides_file = job / RUN_RECORD, job / ".hydra" / "overrides.yaml"
        if not record_file.exists() or not overrides_file.exists():
            continue
        row: dict = {"job": job.name}
        for item in yaml.safe_load(overrides_file.read_text()) or []:
            key, _, value = str(item).lstrip("+~").partition("=")
            row[key] = _parse(value)
        for stage, rec in json.loads(record_file.read_text()).items():
            row[f"{stage}/cached"] = rec["cached"]
            row.update({f"{stage}/{m}": v for m, v in rec["metrics"].items()})
        rows.append(row)
    return pd.DataFrame(rows)


def swept_keys(df: pd.DataFrame) -> list[str]:
    """Override columns whose value differs between jobs (metric columns are ``stage/name``)."""
    return [c for c in df.columns if c != "job" and "/" not in c and df[c].astype(str).nunique() > 1]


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


def default_metrics(df: pd.DataFrame) -> list[str]:
    """The first numeric stage metric (excluding cache flags), if any."""
    for c in df.columns:
        if "/" in c and not c.endswith("/cached") and pd.api.types.is_numeric_dtype(df[c]):
            return [c]
    return []
