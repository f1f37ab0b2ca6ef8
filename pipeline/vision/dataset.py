"""On-disk format of the rendered landmark pose dataset (Section 3.4) and its loader.

A dataset directory holds:

- ``images.npy``: one uint8 array (N, H, W, 3), opened memory-mapped; row i is frame i.
- ``index.parquet``: one row per frame, columns :data:`INDEX_COLUMNS`: ``frame`` (the row
  number into ``images.npy``), ``split`` (train / val / test), ``condition`` (test frames:
  the generalisation condition; train and val frames: their split), ``set`` and
  ``family`` (the trajectory family), ``landmark`` (0-based, the nearest), ``sequence``,
  ``t``, the world-frame pose ``x, y, theta`` (``theta`` wrapped to (-pi, pi]), ``decor``
  (the wall/floor/clutter texture seed), ``visible`` (the fraction of the image showing
  the landmark, from the segmentation mask) and ``in_view`` (``visible`` large enough:
  only such frames are trained on and scored).
- ``intrinsics.json``: the pinhole camera (width, height, fov_deg, fx, fy, cx, cy, near,
  far) and its mounting on the robot (``mount_height``, ``mount_yaw``).
- ``dataset.json``: format version, frame count, image shape, the landmark centres
  (L, 2) and a SHA-256 of every other file, so truncation or corruption is caught at
  :meth:`LandmarkDataset.open` with a :class:`~pipeline.errors.DataError` naming the file.

Writers fill ``images.npy`` in place through :func:`allocate_images` (the renderer writes
blocks of rows into the memory map) and then call :func:`finalize`;
:func:`write_dataset` does both for arrays already in memory (tests, small fakes).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.artifacts import read_json, read_parquet
from pipeline.errors import DataError
from pipeline.store import file_sha256

FORMAT_VERSION = 2
IMAGES, INDEX, INTRINSICS, META = "images.npy", "index.parquet", "intrinsics.json", "dataset.json"
INDEX_COLUMNS = ("frame", "split", "condition", "set", "family", "landmark", "sequence", "t", "x", "y",
                 "theta", "decor", "visible", "in_view")
_DTYPES = {"frame": "int64", "split": "string", "condition": "string", "set": "string", "family": "string",
           "landmark": "int64", "sequence": "int64", "t": "float64", "x": "float64", "y": "float64",
           "theta": "float64", "decor": "int64", "visible": "float64", "in_view": "bool"}
SPLITS = ("train", "val", "test")
INTRINSICS_KEYS = ("width", "height", "fov_deg", "fx", "fy", "cx", "cy", "near", "far",
                   "mount_height", "mount_yaw")


def allocate_images(root: Path, n: int, height: int, width: int) -> np.memmap:
    """Create ``root/images.npy`` as a writable (n, height, width, 3) uint8 memory map."""
    root.mkdir(parents=True, exist_ok=True)
    return np.lib.format.open_memmap(root / IMAGES, mode="w+", dtype=np.uint8,
                                     shape=(n, height, width, 3))


def _check_index(index: pd.DataFrame, n: int, n_landmarks: int, where: str) -> None:
    missing = [c for c in INDEX_COLUMNS if c not in index.columns]
    if missing:
        raise DataError(f"{where}: missing columns {missing}")
    if len(index) != n or not np.array_equal(index["frame"].to_numpy(), np.arange(n)):
        raise DataError(f"{where}: column 'frame' must be 0..{n - 1} in order (got {len(index)} rows)")
    bad_split = sorted(map(str, set(index["split"]) - set(SPLITS)))
    if bad_split:
        raise DataError(f"{where}: unknown split values {bad_split}")
    lm = index["landmark"].to_numpy()
    if len(lm) and (lm.min() < 0 or lm.max() >= n_landmarks):
        raise DataError(f"{where}: landmark ids must lie in 0..{n_landmarks - 1}")
    theta = index["theta"].to_numpy()
    if not (np.all(theta > -np.pi) and np.all(theta <= np.pi)):
        raise DataError(f"{where}: theta must be wrapped to (-pi, pi]")


def finalize(root: Path, index: pd.DataFrame, intrinsics: Mapping[str, Any],
             landmarks: np.ndarray) -> None:
    """Write the index, intrinsics and checksummed ``dataset.json`` beside ``images.npy``."""
    root = Path(root)
    landmarks = np.asarray(landmarks, dtype=float).reshape(-1, 2)
    missing = [k for k in INTRINSICS_KEYS if k not in intrinsics]
    if missing:
        raise ValueError(f"intrinsics lacks {missing}")
    images = np.load(root / IMAGES, mmap_mode="r")
    _check_index(index, len(images), len(landmarks), "index")
    if isinstance(images, np.memmap):
        images.flush()
    del images
    index = index[list(INDEX_COLUMNS)].reset_index(drop=True).astype(_DTYPES)
    index.to_parquet(root / INDEX, index=False)
    (root / INTRINSICS).write_text(json.dumps(dict(intrinsics), indent=2, sort_keys=True))
    shape = list(np.load(root / IMAGES, mmap_mode="r").shape)
    meta = {"format_version": FORMAT_VERSION, "frames": shape[0], "image_shape": shape[1:],
            "landmarks": landmarks.tolist(),
            "sha256": {name: file_sha256(root / name) for name in (IMAGES, INDEX, INTRINSICS)}}
    (root / META).write_text(json.dumps(meta, indent=2, sort_keys=True))


def write_dataset(root: Path, images: np.ndarray, index: pd.DataFrame,
                  intrinsics: Mapping[str, Any], landmarks: np.ndarray) -> None:
    """Write a complete dataset from in-memory arrays (``images`` uint8 (N, H, W, 3))."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"images must be uint8 (N, H, W, 3), got {images.dtype} {images.shape}")
    out = allocate_images(Path(root), *images.shape[:3])
    out[...] = images
    out.flush()
    del out
    finalize(Path(root), index, intrinsics, landmarks)


def _read_object(path: Path) -> dict:
    value = read_json(path)
    if not isinstance(value, dict):
        raise DataError(f"{path}: expected a JSON object")
    return value


@dataclass(frozen=True)
class LandmarkDataset:
    """A rendered pose dataset: frames, world-frame pose labels, camera, landmark layout.

    ``index`` has one row per frame (:data:`INDEX_COLUMNS`); ``frame`` is the row into
    :meth:`images`. ``landmarks`` is (L, 2) in metres; ``index.landmark`` is 0-based.
    """

    root: Path
    index: pd.DataFrame
    intrinsics: dict
    landmarks: np.ndarray

    def images(self) -> np.ndarray:
        """All frames, uint8 (N, H, W, 3), memory-mapped read-only (row i = frame i)."""
        return np.load(self.root / IMAGES, mmap_mode="r")

    def split(self, name: str, in_view: bool = False) -> pd.DataFrame:
        """The index rows of one split (``train``, ``val`` or ``test``); ``in_view``: only
        the frames that show their landmark."""
        if name not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {name!r}")
        rows = self.index[self.index["split"] == name]
        return rows[rows["in_view"]] if in_view else rows

    @classmethod
    def open(cls, root: Path, verify: bool = True) -> LandmarkDataset:
        """Open and check a dataset directory; ``verify`` also checks every SHA-256.

        Raises :class:`DataError` naming the file that is missing, truncated or corrupt.
        """
        root = Path(root)
        meta = _read_object(root / META)
        try:
            sums = dict(meta["sha256"])
            frames = int(meta["frames"])
            shape = (frames, *map(int, meta["image_shape"]))
            landmarks = np.asarray(meta["landmarks"], dtype=float).reshape(-1, 2)
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"{root / META}: malformed ({err!r})") from None
        for name in (IMAGES, INDEX, INTRINSICS):
            path = root / name
            if not path.is_file():
                raise DataError(f"{path}: missing")
            if verify and file_sha256(path) != sums.get(name):
                raise DataError(f"{path}: checksum mismatch (corrupt or truncated file)")
        try:
            images = np.load(root / IMAGES, mmap_mode="r")
        except (OSError, ValueError) as err:
            raise DataError(f"{root / IMAGES}: cannot map ({err})") from None
        if images.dtype != np.uint8 or images.shape != shape:
            raise DataError(f"{root / IMAGES}: expected uint8 {shape}, found {images.dtype} {images.shape}")
        intrinsics = _read_object(root / INTRINSICS)
        missing = [k for k in INTRINSICS_KEYS if k not in intrinsics]
        if missing:
            raise DataError(f"{root / INTRINSICS}: missing keys {missing}")
        index = read_parquet(root / INDEX)
        _check_index(index, frames, len(landmarks), str(root / INDEX))
        for col in ("split", "condition", "set", "family"):
            index[col] = index[col].astype(str)
        return cls(root=root, index=index, intrinsics=intrinsics, landmarks=landmarks)
