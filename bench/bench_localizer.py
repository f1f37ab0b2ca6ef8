"""Localizer throughput on CPU: inference frames/s at batch 64 and training images/s.

Both variants (AtLoc-style and the PoseNet-style baseline) at the paper preset's size
(conf/localizer/paper.yaml) and the dataset's default 96 x 96 frames, measured side by side
in one run. Goal: inference >= 500 frames/s at batch 64.

    .venv/bin/python bench/bench_localizer.py [--threads 2] [--size 96] [--repeats 20]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from omegaconf import OmegaConf

from models.localizer import Localizer, LocalizerSpec, predict_poses, to_input
from models.pose_loss import LearnedWeightPoseLoss

CONF = os.path.join(os.path.dirname(__file__), "..", "conf", "localizer", "paper.yaml")


def paper_model_size() -> dict:
    model = OmegaConf.load(CONF).model
    return {"widths": tuple(model.widths), "blocks": int(model.blocks), "feat_dim": int(model.feat_dim),
            "dropout": float(model.dropout)}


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
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    shape = (args.batch, args.size, args.size, 3)
    frames = np.random.default_rng(0).integers(0, 256, size=shape, dtype=np.uint8)
    poses = torch.zeros(args.batch, 3)
    size = paper_model_size()
    print(f"threads={args.threads} frames={args.size}x{args.size} batch={args.batch} model={size} "
          f"load={os.getloadavg()[0]:.2f}")
    print(f"{'variant':10s} {'params':>9s} {'infer frames/s':>15s} {'train images/s':>15s}")
    for name, attention in (("atloc", True), ("posenet", False)):
        model = Localizer(LocalizerSpec(attention=attention, **size))
        loss_fn = LearnedWeightPoseLoss()
        opt = torch.optim.Adam([*model.parameters(), *loss_fn.parameters()], lr=1e-3)
        x = to_input(torch.from_numpy(frames))

        def step(model=model, loss_fn=loss_fn, opt=opt, x=x) -> None:
            opt.zero_grad()
            loss_fn(model(x), poses).backward()
            opt.step()

        model.train()
        train = best_rate(step, args.batch, max(args.repeats // 4, 3))
        infer = best_rate(lambda model=model: predict_poses(model, frames, args.batch), args.batch,
                          args.repeats)
        params = sum(p.numel() for p in model.parameters())
        print(f"{name:10s} {params:9d} {infer:15.0f} {train:15.0f}")


if __name__ == "__main__":
    main()
