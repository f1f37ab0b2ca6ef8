"""Stage `landmarks`: rendering throughput with 1 and 2 worker processes, side by side.

Renders the same frames of the paper preset (default 96x96 camera, every set's appearance
model) through :class:`pipeline.vision.world.FramePool` with 1 and then 2 workers,
alternating, and prints frames/s for each, the 2-worker speed-up, frames per CPU-second
(the figure to trust on a shared machine) and what that implies for the paper preset's
frame count. It also checks that the bytes do not depend on the worker count.

    .venv/bin/python bench/bench_landmarks.py [frames] [repeats]
"""

from __future__ import annotations

import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir

from pipeline.config import validate
from pipeline.stages.landmarks import plan
from pipeline.stages.landmarks.compute import frame_appearance
from pipeline.stages.landmarks.schema import LandmarksConfig
from pipeline.vision.world import FramePool

CONF = Path(__file__).resolve().parents[1] / "conf"


def cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(frames: int = 1024, repeats: int = 2) -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = validate(LandmarksConfig, compose("config").landmarks, "landmarks")
    world, planned = plan.world(cfg), plan.plan_frames(cfg)
    draws = frame_appearance(cfg, world, planned)
    rows = np.linspace(0, len(planned.t) - 1, frames).round().astype(int)  # every set and landmark
    q, d = planned.q[rows], draws.take(rows)
    images = np.empty((len(q), world.camera.height, world.camera.width, 3), np.uint8)
    rates: dict[int, list[float]] = {1: [], 2: []}
    cpu_rates: dict[int, list[float]] = {1: [], 2: []}
    reference = None
    for _ in range(repeats):
        for workers in (1, 2):
            c0, t0 = cpu_seconds(), time.perf_counter()
            with FramePool(world, workers) as pool:
                pool.render_into(images, q, d)
            rates[workers].append(len(q) / (time.perf_counter() - t0))
            cpu_rates[workers].append(len(q) / (cpu_seconds() - c0))
            reference = images.copy() if reference is None else reference
            assert np.array_equal(images, reference), "output depends on the worker count"
    best = {w: max(v) for w, v in rates.items()}
    per_cpu = {w: max(v) for w, v in cpu_rates.items()}
    total = len(planned.t)
    print(f"landmarks render, {len(q)} of the paper preset's {total} frames at {world.camera.width}x"
          f"{world.camera.height}, best of {repeats} (worker start-up and world building included)")
    for w in (1, 2):
        print(f"  workers={w}: {best[w]:7.1f} frames/s   (runs: {', '.join(f'{r:.0f}' for r in rates[w])})")
    print(f"  speed-up 2 vs 1: {best[2] / best[1]:.2f}x; frames per CPU-second: 1 worker {per_cpu[1]:.0f}, "
          f"2 workers {per_cpu[2]:.0f}")
    print(f"  paper preset: {total / best[2]:.0f} s wall at this rate, {total / per_cpu[2]:.0f} CPU-s "
          f"(~{total / per_cpu[2] / 2:.0f} s on 2 idle cores); load average now "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} (other processes share the cores)")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
