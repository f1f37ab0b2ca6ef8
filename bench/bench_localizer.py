"""Localizer throughput on CPU: inference frames/s and training images/s, both variants.

The paper preset's model (conf/localizer/paper.yaml) at the paper camera's resolution
(conf/landmarks/paper.yaml, 96 x 96), measured side by side in one run, with the stage's
own scoring batch; also the stem the defaults replaced (``pool``) for comparison.
Goal (issue 10): inference >= 1000 frames/s on CPU at the default resolution.

    .venv/bin/python bench/bench_localizer.py [--threads 2] [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from models.localizer import Localizer, LocalizerSpec, predict_poses, to_input
from models.pose_loss import LearnedWeightPoseLoss
from pipeline.stages.localizer.compute import EVAL_BATCH

CONF = Path(__file__).resolve().parents[1] / "conf"


def paper_spec() -> tuple[LocalizerSpec, int, int]:
    """The paper preset's model, training batch and image side."""
    loc = OmegaConf.load(CONF / "localizer" / "paper.yaml")
    side = int(OmegaConf.load(CONF / "landmarks" / "paper.yaml").camera.width)
    m = loc.model
    spec = LocalizerSpec(widths=tuple(m.widths), blocks=int(m.blocks), feat_dim=int(m.feat_dim),
                         pool_grid=int(m.pool_grid), dropout=float(m.dropout), stem=str(m.stem))
    return spec, int(loc.batch_size), side


def best_rate(fn, items: int, repeats: int) -> float:
    """Items per second of the fastest of ``repeats`` calls (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return items / min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    spec, batch, side = paper_spec()
    frames = np.random.default_rng(0).integers(0, 256, size=(4 * EVAL_BATCH, side, side, 3), dtype=np.uint8)
    print(f"threads={args.threads} frames={side}x{side} inference batch={EVAL_BATCH} training batch={batch} "
          f"load={os.getloadavg()[0]:.2f}")
    print(f"{'model':22s} {'params':>9s} {'infer frames/s':>15s} {'train images/s':>15s}")
    for stem in (spec.stem, "pool" if spec.stem != "pool" else "stride4"):
        for attention in (True, False):
            s = replace(spec, attention=attention, stem=stem)
            model = Localizer(s)
            loss_fn = LearnedWeightPoseLoss()
            opt = torch.optim.Adam([*model.parameters(), *loss_fn.parameters()], lr=1e-3)
            x = to_input(torch.from_numpy(frames[:batch]))
            poses = torch.zeros(batch, 3)

            def step(model=model, loss_fn=loss_fn, opt=opt, x=x, poses=poses) -> None:
                opt.zero_grad()
                loss_fn(model(x), poses).backward()
                opt.step()

            model.train()
            train = best_rate(step, batch, args.repeats)
            infer = best_rate(lambda model=model: predict_poses(model, frames, EVAL_BATCH), len(frames),
                              max(args.repeats // 3, 2))
            name = f"{'atloc' if attention else 'posenet'} ({stem}{', default' if stem == spec.stem else ''})"
            params = sum(p.numel() for p in model.parameters())
            print(f"{name:22s} {params:9d} {infer:15.0f} {train:15.0f}")
    print("goal: inference >= 1000 frames/s (default model and resolution)")


if __name__ == "__main__":
    main()
