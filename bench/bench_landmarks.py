"""Stage `landmarks`: rendering throughput with 1 and 2 worker processes, side by side.

Renders the same block of paper-preset frames (default 96x96 camera, augmentation as in
training) with 1 and then 2 workers, alternating, and prints frames/s for each, the
2-worker speed-up and the parallel efficiency. Goals (issue 4): >= 1.8x, >= 800 frames/s.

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
from pipeline.stages import landmarks as stage

CONF = Path(__file__).resolve().parents[1] / "conf"


def cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(frames: int = 2048, repeats: int = 2) -> None:
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = validate(stage.LandmarksConfig, compose("config").landmarks, "landmarks")
    seqs = stage.sequence_table(cfg)
    index = stage.trajectories(cfg, seqs)
    rows = np.linspace(0, len(index) - 1, frames).round().astype(int)  # every landmark and split
    index = index.iloc[rows].reset_index(drop=True)
    aug = stage.frame_augmentation(cfg, index, seqs)
    q = index[["x", "y", "theta"]].to_numpy()
    spec, (cam, mount) = stage.world_spec(cfg), stage.camera(cfg)
    images = np.empty((len(q), cam.height, cam.width, 3), np.uint8)
    rates: dict[int, list[float]] = {1: [], 2: []}
    cpu_rates: dict[int, list[float]] = {1: [], 2: []}
    reference = None
    for _ in range(repeats):
        for workers in (1, 2):
            c0, t0 = cpu_seconds(), time.perf_counter()
            stage.render_into(images, q, aug, spec, cam, mount, workers, cfg.chunk_frames)
            rates[workers].append(len(q) / (time.perf_counter() - t0))
            cpu_rates[workers].append(len(q) / (cpu_seconds() - c0))
            reference = images.copy() if reference is None else reference
            assert np.array_equal(images, reference), "output depends on the worker count"
    best = {w: max(v) for w, v in rates.items()}
    per_cpu = {w: max(v) for w, v in cpu_rates.items()}
    print(f"landmarks render, {len(q)} frames at {cam.width}x{cam.height}, chunk {cfg.chunk_frames}, "
          f"best of {repeats} (worker start-up and world building included)")
    for w in (1, 2):
        print(f"  workers={w}: {best[w]:7.1f} frames/s   (runs: {', '.join(f'{r:.0f}' for r in rates[w])})")
    print(f"  speed-up 2 vs 1: {best[2] / best[1]:.2f}x (goal >= 1.8x); "
          f"2 workers {best[2]:.0f} frames/s (goal >= 800)")
    print(f"  frames per CPU-second (parent + workers): 1 worker {per_cpu[1]:.0f}, "
          f"2 workers {per_cpu[2]:.0f} "
          f"-> on 2 idle cores at most {2 * per_cpu[2]:.0f} frames/s; load average now "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} (other processes share the cores)")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
