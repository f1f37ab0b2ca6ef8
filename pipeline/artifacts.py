"""Readers of stage artifacts that fail with one line naming the file.

A stage reads its inputs' artifacts (and the report reads every stage's) through these
functions. A missing, truncated or undecodable file becomes a
:class:`~pipeline.errors.DataError` that names the file and the stage to recompute
(``force=[<stage>]``), instead of a library traceback (``ArrowInvalid``,
``BadZipFile``, ``JSONDecodeError``...). For a file of a store entry the message also
says whether the file still matches its manifest checksum (damaged on disk, or written
so by the stage). The store verifies hits before they are served
(:mod:`pipeline.store`), so these errors are the second line of defence. Heavy libraries
are imported on use.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from pipeline.errors import DataError
from pipeline.store import MANIFEST, check_files

T = TypeVar("T")


def _entry(path: Path) -> Path | None:
    """The store entry directory holding ``path`` (``<root>/<stage>/<key>/...``), if any."""
    for parent in [path, *path.parents]:
        if (parent / MANIFEST).is_file():
            return parent
    return None


def _damage(path: Path, entry: Path) -> str:
    """Whether ``path`` still holds what its entry's manifest recorded (a decoder failing
    on an intact file means the stage wrote it so)."""
    rel = path.relative_to(entry).as_posix()
    try:
        want = json.loads((entry / MANIFEST).read_text())["files"][rel]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    if check_files(entry, {rel: want}, "full") is None:
        return " (the file matches its manifest checksum: the stage wrote it so)"
    return " (the file no longer matches its manifest checksum: it was damaged after it was written)"


def _read(path: Path | str, what: str, reader: Callable[[Path], T]) -> T:
    path = Path(path)
    try:
        return reader(path)
    except FileNotFoundError:
        problem = "missing"
    except Exception as err:  # noqa: BLE001 - every decoder has its own error types
        detail = (str(err).splitlines() or [""])[0]
        problem = f"cannot be read as {what} ({type(err).__name__}: {detail})"
    entry = _entry(path)
    if entry is not None:
        problem += _damage(path, entry) if problem != "missing" else ""
        problem += f"; recompute it with force=[{entry.parent.name}]"
    raise DataError(f"{path}: {problem}") from None


def read_text(path: Path | str) -> str:
    return _read(path, "UTF-8 text", lambda p: p.read_text(encoding="utf-8"))


def read_json(path: Path | str) -> Any:
    return _read(path, "JSON", lambda p: json.loads(p.read_text()))


def read_csv(path: Path | str, **kwargs: Any):
    import pandas as pd

    return _read(path, "CSV", lambda p: pd.read_csv(p, **kwargs))


def read_parquet(path: Path | str, **kwargs: Any):
    import pandas as pd

    return _read(path, "Parquet", lambda p: pd.read_parquet(p, **kwargs))


def load_npz(path: Path | str) -> dict[str, Any]:
    """Every array of an ``.npz`` file, loaded eagerly (a lazy NpzFile would fail later)."""
    import numpy as np

    def load(p: Path) -> dict[str, Any]:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    return _read(path, "an .npz archive", load)


def load_npy(path: Path | str, mmap_mode: str | None = None):
    import numpy as np

    return _read(path, "an .npy array", lambda p: np.load(p, mmap_mode=mmap_mode, allow_pickle=False))
