"""Localizer throughput on CPU: inference frames/s and training images/s, both variants.

The paper preset's model (conf/localizer/paper.yaml: widths, stem, grid, anchored head,
input normalisation) at the paper camera's resolution (conf/landmarks/paper.yaml, 96 x 96),
with the stage's own scoring batch. A training step is what the stage's loop runs per batch:
the in-loop augmentation (``augment_batch``, the preset's strengths), forward, the Sec. 3.4
loss, backward and the fused Adam step, at the preset's batch size (``--batch`` to try
another). ``--against DIR`` times another checkout's code in the same rounds (each
checkout in its own process, rounds interleaved), so before/after ratios are side by side.
Goal (issue 10): inference >= 1000 frames/s on CPU at the default resolution.

    .venv/bin/python bench/bench_localizer.py [--threads 1] [--rounds 3] [--against DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def best_rate(fn, items: int, repeats: int, blocks: int = 3) -> float:
    """Items per second over ``repeats`` consecutive calls, the fastest of ``blocks`` such
    blocks (after one warm-up): a steady-state rate, with the memory churn between calls
    in it (a single call timed alone hides it)."""
    fn()
    times = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        times.append(time.perf_counter() - t0)
    return items * repeats / min(times)


def measure(threads: int, repeats: int, batch: int | None) -> dict:
    """Rows of the code importable here (this checkout or ``--against``'s)."""
    import numpy as np
    import torch
    from omegaconf import OmegaConf

    from models.localizer import Localizer, LocalizerSpec, predict_poses
    from models.pose_loss import LearnedWeightPoseLoss
    from pipeline.vision.training import Augmentation, augment_batch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    loc = OmegaConf.load(ROOT / "conf" / "localizer" / "paper.yaml")
    lm = OmegaConf.load(ROOT / "conf" / "landmarks" / "paper.yaml")
    side, m, a = int(lm.camera.width), loc.model, loc.augment
    world = OmegaConf.load(ROOT / "conf" / "world" / "default.yaml")
    anchors = tuple(tuple(map(float, p)) for p in world.landmarks) if m.anchors else ()
    batch = batch or int(loc.batch_size)
    aug = Augmentation(float(a.brightness), float(a.contrast), float(a.colour), int(a.shift_px),
                       float(a.noise_std))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(1024, side, side, 3), dtype=np.uint8)
    images, poses = torch.from_numpy(frames[:batch]), torch.from_numpy(rng.uniform(0, 3, (batch, 3))).float()
    rows = {}
    for attention in (True, False):
        spec = LocalizerSpec(attention=attention, widths=tuple(m.widths), blocks=int(m.blocks),
                             feat_dim=int(m.feat_dim), pool_grid=int(m.pool_grid), dropout=float(m.dropout),
                             stem=str(m.stem), anchors=anchors, input_norm=str(m.input_norm))
        model, loss_fn = Localizer(spec), LearnedWeightPoseLoss()
        opt = torch.optim.Adam([*model.parameters(), *loss_fn.parameters()], lr=1e-3, fused=True)
        gen = torch.Generator().manual_seed(0)

        spent = [0.0, 0]   # seconds in augment_batch, steps: as the loop runs it, after a backward

        def step(model=model, loss_fn=loss_fn, opt=opt, gen=gen, spent=spent) -> None:
            t0 = time.perf_counter()
            x, p = augment_batch(images, poses, aug, 83.1, gen)
            spent[0] += time.perf_counter() - t0
            spent[1] += 1
            opt.zero_grad()
            loss_fn(model(x), p).backward()
            opt.step()

        model.train()
        train = best_rate(step, batch, repeats)
        rows["atloc" if attention else "posenet"] = {
            "params": sum(p.numel() for p in model.parameters()),
            "infer": best_rate(lambda model=model: predict_poses(model, frames, 256), len(frames),
                               max(repeats // 3, 2)),
            "augment_ms": 1e3 * spent[0] / spent[1], "train": train}
    return {"batch": batch, "side": side, "rows": rows}


def run_in(checkout: Path, args) -> dict:
    """``measure`` in a fresh process that imports ``checkout``'s code."""
    cmd = [sys.executable, __file__, "--json", "--threads", str(args.threads), "--repeats", str(args.repeats)]
    if args.batch:
        cmd += ["--batch", str(args.batch)]
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    return json.loads(subprocess.run(cmd, env=env, cwd=checkout, check=True, capture_output=True,
                                     text=True).stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the stage: 1 a process)")
    ap.add_argument("--repeats", type=int, default=20, help="calls per timed block")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=None, help="training batch (default: the preset's)")
    ap.add_argument("--against", type=Path, default=None, help="another checkout, timed in the same rounds")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.json:
        print(json.dumps(measure(args.threads, args.repeats, args.batch)))
        return
    checkouts = {"this": ROOT, **({"against": args.against.resolve()} if args.against else {})}
    results: dict[str, list[dict]] = {k: [] for k in checkouts}
    for _ in range(args.rounds):
        for name, path in checkouts.items():
            results[name].append(run_in(path, args))
    first = results["this"][0]
    print(f"threads={args.threads} frames={first['side']}x{first['side']} training batch={first['batch']} "
          f"rounds={args.rounds} (best of each round, median over rounds) load={os.getloadavg()[0]:.2f}")
    print(f"{'checkout':8s} {'model':8s} {'params':>8s} {'infer frames/s':>15s} {'augment ms':>11s} "
          f"{'train images/s':>15s}")
    for name, runs in results.items():
        for model in first["rows"]:
            col = {k: sorted(r["rows"][model][k] for r in runs)[len(runs) // 2]
                   for k in ("infer", "augment_ms", "train")}
            print(f"{name:8s} {model:8s} {runs[0]['rows'][model]['params']:8d} {col['infer']:15.0f} "
                  f"{col['augment_ms']:11.2f} {col['train']:15.0f}")
    print("goal: inference >= 1000 frames/s (default model and resolution)")


if __name__ == "__main__":
    main()
