"""Tune the localizer on the validation split only: train candidate configs (tuning seeds)
on a rendered ``landmarks`` artifact and print their validation errors per validation
condition (``val``; ``shifted_appearance``), never a test number.

    .venv/bin/python -m pipeline.stages.localizer.tune DATA_DIR [--stride 2] [--workers 2] \
        --candidate base= --candidate grid3=model.pool_grid=3 --candidate noaug=augment.noise_std=0+...

Each candidate is a "+"-separated list of ``localizer`` overrides on the paper preset;
every candidate trains the variants given with every seed of ``localizer.tuning_seeds``.
The non-paper defaults in ``conf/localizer/paper.yaml`` were chosen with it
(docs/deviations/ch3_localizer.md, "Tuning").
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np
from hydra import compose, initialize_config_dir
from tqdm import tqdm

from pipeline.config import validate
from pipeline.runtime import Runtime
from pipeline.stage import StageContext
from pipeline.stages.localizer.compute import POSE, Job, in_view_rows, train_all
from pipeline.stages.localizer.schema import LocalizerConfig
from pipeline.vision import evaluation as ev
from pipeline.vision.dataset import LandmarkDataset

CONF = Path(__file__).resolve().parents[3] / "conf"


def candidate_config(overrides: list[str], epochs: int | None) -> LocalizerConfig:
    extra = [f"localizer.{o}" for o in overrides if o]
    if epochs:
        extra.append(f"localizer.max_epochs={epochs}")
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=extra)
    return validate(LocalizerConfig, cfg.localizer, "localizer")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="a landmarks artifact directory")
    ap.add_argument("--candidate", action="append", required=True, help="name=override+override+...")
    ap.add_argument("--variants", default="atloc")
    ap.add_argument("--stride", type=int, default=1, help="every n-th training frame")
    ap.add_argument("--epochs", type=int, default=None, help="override max_epochs")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    ds = LandmarkDataset.open(args.data, verify=False)
    rows = in_view_rows(ds, "val")
    val, conditions = rows[POSE].to_numpy(), rows["condition"].to_numpy()
    landmark = rows["landmark"].to_numpy()
    jobs, names = [], []
    for spec in args.candidate:
        name, _, over = spec.partition("=")
        cfg = candidate_config(over.split("+"), args.epochs)
        for variant in args.variants.split(","):
            for seed in cfg.tuning_seeds:
                out = Path(f"/tmp/tune-{name}")
                jobs.append(Job(len(jobs), variant, seed, cfg, args.data, out, (), "cpu", None,
                                scored=("val",), train_stride=args.stride))
                names.append(name)
                jobs[-1].out.mkdir(parents=True, exist_ok=True)
    ctx = StageContext(out=Path("/tmp"), inputs={}, log=logging.getLogger("tune"),
                       progress=lambda it=None, **kw: tqdm(it, **kw),
                       runtime=Runtime(workers=args.workers, threads=1, device="cpu", inference_batch=256))
    t0 = time.perf_counter()
    results = train_all(jobs, ctx, len(in_view_rows(ds, "train")) // args.stride)
    print(f"{len(jobs)} trainings in {time.perf_counter() - t0:.0f} s (load {os.getloadavg()[0]:.1f}); "
          f"val frames {len(val)}, training stride {args.stride}")
    print(f"{'candidate':14s} {'variant':8s} {'seed':>4s} {'epochs':>6s} {'val condition':18s} "
          f"{'frames':>6s} {'med m':>7s} {'p90 m':>7s} {'med deg':>7s} {'wrong %':>7s} {'img/s':>6s}")
    for name, job, res in zip(names, jobs, results):
        pos, rot = ev.pose_errors(res["poses"]["val"], val)
        wrong = ev.wrong_landmark(res["poses"]["val"], landmark, ds.landmarks)
        t = res["timing"]
        for cond in sorted(set(conditions)):  # val, and the validation conditions (shifted_appearance)
            on = conditions == cond
            print(f"{name:14s} {job.variant:8s} {job.seed:4d} {t['epochs']:6d} {cond:18s} {on.sum():6d} "
                  f"{np.median(pos[on]):7.4f} {np.quantile(pos[on], 0.9):7.4f} {np.median(rot[on]):7.3f} "
                  f"{100 * wrong[on].mean():7.2f} {t['train_images_per_s']:6.0f}")


if __name__ == "__main__":
    main()
