"""Figure helpers shared by every report section (no pyplot global state)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

DPI = 150


def figure(nrows: int = 1, ncols: int = 1, size: tuple[float, float] = (6.4, 4.0),
           **subplot_kw: Any) -> tuple[Figure, Any]:
    """A new Figure with a grid of axes (``squeeze`` as in matplotlib)."""
    fig = Figure(figsize=size, layout="constrained")
    return fig, fig.subplots(nrows, ncols, **subplot_kw)


def event_lines(ax: Any, times: Iterable[float], *, color: str = "k", label: str | None = None,
                style: str = "--", lw: float = 0.8) -> None:
    """Vertical dashed lines at event times (switches, resets, retrainings); one legend entry."""
    for i, t in enumerate(times):
        ax.axvline(float(t), color=color, ls=style, lw=lw, label=label if i == 0 else None)


def save(fig: Figure, base: Path, formats: Iterable[str] = ("png", "pdf")) -> list[Path]:
    """Write ``base``.<format> for each of ``formats``; return the paths."""
    base.parent.mkdir(parents=True, exist_ok=True)
    paths = [base.with_suffix(f".{fmt}") for fmt in formats]
    for p in paths:
        fig.savefig(p, dpi=DPI)
    return paths
