"""Today's ``landmarks`` / ``localizer`` artifacts in the shape of the vision contract.

Temporary: the ``vision`` work (issue 10) is adding ``world.json``,
``pipeline.vision.world.load_world`` / ``FramePool``, ``checkpoints.json`` and a long
``predictions.parquet`` with a ``tour`` condition. Until those land, this module reads
what the artifacts hold today (the landmarks manifest's config, ``<variant>.npz``, the
test split's wide predictions, standing in for the tour condition) behind the same
names, and is deleted when they do.
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.artifacts import read_csv, read_json, read_parquet
from pipeline.config import validate
from pipeline.vision import render as r
from pipeline.vision import world as lw


@dataclass(frozen=True)
class World:
    """The rendered world and camera of a ``landmarks`` artifact."""

    spec: lw.WorldSpec
    camera: r.Camera
    mount: lw.Mount
    in_view_fraction: float = 0.02  # least image fraction showing the landmark (the vision contract's)

    def intrinsics(self) -> dict:
        return {**self.camera.intrinsics(), "mount_height": self.mount.height, "mount_yaw": self.mount.yaw}

    def draw_appearance(self, seed: int, n: int, condition: str) -> lw.Augment:
        """Per-frame appearance draws of ``condition`` (today's test frames: no randomisation)."""
        return lw.augmentation(seed, np.zeros(n, bool), 0.0, (0.6, 0.6), (1.0, 1.0), 0.0)


def load_world(artifact_dir: Path) -> World:
    from pipeline.stages import landmarks as stage

    cfg = validate(stage.LandmarksConfig, read_json(artifact_dir / "manifest.json")["config"], "landmarks")
    cam, mount = stage.camera(cfg)
    return World(stage.world_spec(cfg), cam, mount)


def _render(task: tuple[int, np.ndarray, lw.Augment]) -> tuple[int, np.ndarray]:
    return lw.render_block(*task)


class FramePool:
    """``workers`` forked renderers of ``world``; ``render(q, appearance)`` -> uint8 frames."""

    def __init__(self, world: World, workers: int):
        self.world, self.workers = world, workers
        self.pool = self.local = None

    def __enter__(self) -> FramePool:
        w = self.world
        if self.workers == 1:
            self.local = lw.Renderer(w.spec, w.camera, w.mount)
        else:
            self.pool = mp.get_context("fork").Pool(self.workers, initializer=lw.init_worker,
                                                    initargs=(w.spec, w.camera, w.mount))
        return self

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool.join()
        if self.local is not None:
            self.local.close()

    def render(self, q: np.ndarray, appearance: lw.Augment) -> np.ndarray:
        if self.local is not None:
            return self.local.frames(q, appearance)
        out = np.empty((len(q), self.world.camera.height, self.world.camera.width, 3), np.uint8)
        size = -(-len(q) // self.workers)
        tasks = [(s, q[s:s + size], appearance.take(slice(s, s + size))) for s in range(0, len(q), size)]
        for start, block in self.pool.imap_unordered(_render, tasks):
            out[start:start + len(block)] = block
        return out


def load_checkpoints(artifact_dir: Path) -> dict:
    """``checkpoints.json``'s content: one seed-0 entry per trained variant, with its best
    validation position error, and the landmark layout it was trained on."""
    entries = []
    for path in sorted(artifact_dir.glob("curves_*.csv")):
        v = path.stem.removeprefix("curves_")
        entries.append({"variant": v, "seed": 0, "file": f"{v}.npz",
                        "val_median_position_m": float(read_csv(path)["val_position_m"].min())})
    lm = read_csv(artifact_dir / "landmarks.csv")
    return {"checkpoints": entries, "landmarks": lm[["x", "y"]].to_numpy().tolist(), "intrinsics": None}


def load_predictions(artifact_dir: Path) -> pd.DataFrame:
    """Long predictions: condition, method, seed, true and predicted x, y, theta."""
    wide = read_parquet(artifact_dir / "predictions.parquet")
    parts = []
    for v in sorted({c.rsplit("_", 1)[0] for c in wide.columns if c.endswith("_theta") and c != "theta"}):
        parts.append(pd.DataFrame({"condition": "tour", "method": v, "seed": 0, "landmark": wide["landmark"],
                                   "x": wide["x"], "y": wide["y"], "theta": wide["theta"],
                                   "pred_x": wide[f"{v}_x"], "pred_y": wide[f"{v}_y"],
                                   "pred_theta": wide[f"{v}_theta"]}))
    return pd.concat(parts, ignore_index=True)
