"""Stage ``landmarks``: render the Section 3.4 pose dataset (PyBullet, TinyRenderer).

Every set of ``cfg.sets`` is one trajectory family about each landmark
(:mod:`pipeline.stages.landmarks.plan`), rendered under its appearance model; frames are
stored with the true world-frame pose, the landmark id, the visible fraction of the
landmark (segmentation mask) and ``in_view`` (:mod:`pipeline.vision.dataset` format).
``world.json`` holds the world, the camera and the appearance model of every condition
(:func:`pipeline.vision.world.load_world`), so that other stages render frames exactly
as the dataset did.

Frames are rendered in blocks by ``ctx.runtime.workers`` processes, each holding an
identical world; a block's pixels depend only on its poses and per-frame appearance
draws, which this process draws, so the bytes do not depend on the number of workers.
"""

from __future__ import annotations

import json
import time
import zlib

import numpy as np
import pandas as pd

from pipeline.stage import StageContext
from pipeline.stages.landmarks import plan
from pipeline.stages.landmarks.schema import LandmarksConfig
from pipeline.vision import dataset as ds
from pipeline.vision.appearance import AppearanceDraws, draw_appearance
from pipeline.vision.world import World, save_world

SEQUENCES = "sequences.parquet"
METRICS = "metrics.json"


def frame_appearance(cfg: LandmarksConfig, world: World, frames: plan.FramePlan) -> AppearanceDraws:
    """Each set's frames draw from the set's appearance model with the set's own seed."""
    parts = []
    for k, (name, s) in enumerate(cfg.sets.items()):
        seed = int(np.random.SeedSequence([cfg.seed, zlib.crc32(name.encode()), 7]).generate_state(1)[0])
        count = int((frames.set_index == k).sum())
        parts.append(draw_appearance(world.appearances[s.appearance], seed, count))
    return AppearanceDraws.concat(parts)


def frame_index(cfg: LandmarksConfig, frames: plan.FramePlan, draws: AppearanceDraws,
                visible: np.ndarray) -> pd.DataFrame:
    """The dataset index (:data:`pipeline.vision.dataset.INDEX_COLUMNS`)."""
    sets = list(cfg.sets.values())
    col = lambda attr: np.array([getattr(s, attr) for s in sets], dtype=object)[frames.set_index]  # noqa: E731
    split = col("split")
    return pd.DataFrame({
        "frame": np.arange(len(frames.t)), "split": split,
        "condition": np.where(col("condition") == "", split, col("condition")),
        "set": np.array(list(cfg.sets), dtype=object)[frames.set_index], "family": col("family"),
        "landmark": frames.landmark, "sequence": frames.sequence, "t": frames.t,
        "x": frames.q[:, 0], "y": frames.q[:, 1], "theta": frames.q[:, 2], "decor": draws.decor,
        "visible": visible, "in_view": visible >= cfg.in_view_fraction})


def sequence_table(index: pd.DataFrame, centres: np.ndarray) -> pd.DataFrame:
    """Per sequence: set, split, condition, family, landmark, frames, in-view frames, and
    the distance range to the landmark and (circles) the lap frequency actually driven."""
    d = np.hypot(index["x"] - centres[index["landmark"], 0], index["y"] - centres[index["landmark"], 1])
    polar = np.arctan2(index["y"] - centres[index["landmark"], 1], index["x"] - centres[index["landmark"], 0])
    rows = []
    for seq, part in index.assign(distance=d, polar=polar).groupby("sequence", sort=True):
        first = part.iloc[0]
        rate = np.nan
        if first["family"] == "circle" and len(part) > 1:
            rate = np.polyfit(part["t"], np.unwrap(part["polar"].to_numpy()), 1)[0] / (2 * np.pi)
        rows.append({"sequence": seq, "set": first["set"], "split": first["split"],
                     "condition": first["condition"], "family": first["family"],
                     "landmark": first["landmark"],
                     "frames": len(part), "in_view_frames": int(part["in_view"].sum()),
                     "distance_min_m": part["distance"].min(), "distance_mean_m": part["distance"].mean(),
                     "distance_max_m": part["distance"].max(), "f_hz": rate})
    return pd.DataFrame(rows)


def run(cfg: LandmarksConfig, ctx: StageContext) -> dict[str, float]:
    from pipeline.vision.world import FramePool

    world = plan.world(cfg)
    frames = plan.plan_frames(cfg)
    draws = frame_appearance(cfg, world, frames)
    cam, n = world.camera, len(frames.t)
    workers = ctx.runtime.workers_for(n) if ctx.runtime else 1
    ctx.log.info("rendering %d frames (%d sets, %d sequences) at %dx%d with %d worker(s)", n, len(cfg.sets),
                 int(frames.sequence.max()) + 1, cam.width, cam.height, workers)
    images = ds.allocate_images(ctx.out, n, cam.height, cam.width)
    t0 = time.perf_counter()
    bar = ctx.progress(total=n, desc="render frames", unit="frame")
    try:
        with FramePool(world, workers) as pool:
            visible = pool.render_into(images, frames.q, draws, progress=bar.update)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    del images
    index = frame_index(cfg, frames, draws, visible)
    ds.finalize(ctx.out, index, world.intrinsics(), world.landmarks)
    save_world(world, ctx.out)
    seqs = sequence_table(index, world.landmarks)
    seqs.to_parquet(ctx.out / SEQUENCES, index=False)
    metrics = {"frames": float(n), "sequences": float(len(seqs)), "render_s": wall, "frames_per_s": n / wall,
               "in_view_fraction": float(index["in_view"].mean())}
    for key, part in index.groupby("condition"):
        metrics[f"frames_{key}"] = float(len(part))
        metrics[f"in_view_{key}"] = float(part["in_view"].mean())
    (ctx.out / METRICS).write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics
