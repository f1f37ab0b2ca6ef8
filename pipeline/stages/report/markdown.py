"""GitHub-flavoured markdown tables that render on GitHub whatever the cells hold.

A ``|`` inside a cell (a norm ``||e||``, an absolute value) ends the cell in GFM unless it
is escaped, which shifts every later cell of the row; a newline ends the row. Missing
values are blank, not ``nan``. Stdlib only (a DataFrame is read through its rows).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from numbers import Integral, Real
from typing import Any

MISSING = ("nan", "<NA>", "NaT", "None")


def _is_missing(value: Any) -> bool:
    if value is None:
        return True
    if isinstance(value, float):
        return math.isnan(value)
    return str(value) in MISSING


def _is_number(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


def cell(value: Any) -> str:
    """One cell: blank if missing, an integer as is, any other number to 4 significant
    digits, ``|`` escaped, line breaks as ``<br>``."""
    if _is_missing(value):
        return ""
    if isinstance(value, Integral) and not isinstance(value, bool):
        text = str(int(value))
    elif _is_number(value):
        text = f"{float(value):.4g}"
    else:
        text = str(value)
    return text.replace("|", "\\|").replace("\r\n", "<br>").replace("\n", "<br>")


def table(columns: Sequence[Any], rows: Iterable[Sequence[Any]]) -> str:
    """A GFM table; columns whose every present value is a number are right-aligned."""
    rows = [list(r) for r in rows]
    numeric = [all(_is_number(r[i]) for r in rows if not _is_missing(r[i])) and any(
        not _is_missing(r[i]) for r in rows) for i in range(len(columns))]
    lines = ["| " + " | ".join(cell(c) for c in columns) + " |",
             "|" + "|".join("---:" if n else "---" for n in numeric) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def frame(df: Any) -> str:
    """:func:`table` of a DataFrame (index dropped)."""
    return table(list(df.columns), df.itertuples(index=False, name=None))
