"""Stage ``localizer``: train the AtLoc-style localizer and its PoseNet-style baseline on the
rendered landmark dataset (several seeds each) and score them, beside a pixel-kNN lookup and
the pose-oracle floor, on every test condition (Table 3-1, issue 10).

Only frames that show their landmark (``in_view``) are trained on and scored. Artifacts
(``ctx.out``):

- ``<variant>_seed<k>.npz|json``: the best checkpoint of each training
  (:func:`models.localizer.load_localizer`), listed with its validation errors, the
  landmarks artifact key, the image size, intrinsics and landmark layout in
  ``checkpoints.json``;
- ``predictions.parquet``: per scored test frame and method (and seed): the true and
  predicted pose, the errors, ``wrong_landmark`` and ``novelty_m`` (distance to the nearest
  training pose);
- ``generalisation_seeds.csv``: statistics per condition, method and seed;
  ``generalisation.csv``: their mean and spread over seeds; ``per_landmark.csv``: the same
  per landmark on the ``iid`` condition;
- ``curves_<variant>_seed<k>.csv``: per-epoch train/val loss, validation errors, alpha,
  beta, gamma; ``lightning_logs/``: Lightning's CSV logger;
- ``saliency.npz``: a few iid test frames per landmark with each variant's gradient saliency;
- ``timing.json``: wall times, training images/s, inference frames/s (kept out of the
  tables so that a rerun gives byte-identical tables).

Each training runs in its own process (``ctx.runtime.workers`` of them, spawned) with one
torch thread, so results do not depend on the number of workers or threads; on a GPU
(``runtime.device``) the floating-point rounding, and hence the last digits, differ.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from queue import Empty
from typing import Any

import numpy as np
import pandas as pd
import torch

from models.localizer import LocalizerSpec, predict_with_confidence, saliency, save_localizer
from pipeline.errors import DataError
from pipeline.runtime import die_with_parent, torch_device
from pipeline.stage import StageContext
from pipeline.stages.localizer.schema import VARIANTS, LocalizerConfig
from pipeline.vision import evaluation as ev
from pipeline.vision.dataset import LandmarkDataset

EVAL_BATCH = 256     # frames per forward pass when scoring (fixed: the rounding must not vary)
# Below this many training images per job (frames x epochs, tens of seconds of training),
# jobs run in this process: a spawned process first spends seconds importing torch and Lightning.
SPAWN_MIN_IMAGES = 20_000
POSE = ["x", "y", "theta"]


def in_view_rows(ds: LandmarkDataset, split: str) -> pd.DataFrame:
    rows = ds.split(split, in_view=True).sort_values("frame")
    if rows.empty:
        raise DataError(f"{ds.root}: the {split!r} split has no frame with its landmark in view")
    return rows


@dataclass(frozen=True)
class Job:
    """One training: a variant and a seed, and what it needs to run in any process."""

    index: int
    variant: str
    seed: int
    cfg: LocalizerConfig
    dataset: Path
    out: Path
    saliency_frames: tuple[int, ...]
    accelerator: str
    tracking: Any  # pipeline.vision.training.Tracking | None
    scored: tuple[str, ...] = ("val", "test")  # splits predicted after training (tuning: val only)
    train_stride: int = 1                       # every n-th training frame (quick tuning runs)

    @property
    def name(self) -> str:
        return f"{self.variant}_seed{self.seed}"


_TICKS = None  # a worker process's queue for epoch ticks (set by its initializer)


def _init_worker(queue) -> None:
    global _TICKS
    die_with_parent()
    _TICKS = queue


def train_job(job: Job, tick=None) -> dict[str, Any]:
    """Train, save and score one (variant, seed) (in-process or in a worker process).

    Writes ``out/<name>.npz|json`` and ``out/curves_<name>.csv``; returns the poses of the
    in-view frames of ``job.scored``, the saliency of ``saliency_frames`` and the timings.
    """
    # Lightning is imported only to train: it adds seconds to every run's start-up otherwise
    from pipeline.vision.training import Augmentation, PoseDataModule, TrainSettings, fit_localizer

    if tick is None and _TICKS is not None:
        tick = lambda n, q=_TICKS, i=job.index: q.put((i, n))  # noqa: E731
    cfg = job.cfg
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ds = LandmarkDataset.open(job.dataset, verify=False)   # run() verified it
        images = ds.images()
        rows = {s: in_view_rows(ds, s) for s in ("train", *job.scored)}
        rows["train"] = rows["train"].iloc[::job.train_stride]
        split = {s: (images[r["frame"].to_numpy()], r[POSE].to_numpy(np.float64)) for s, r in rows.items()}
        data = PoseDataModule(split["train"], split["val"], cfg.batch_size, job.seed)
        mean, scale = data.xy_stats()
        a = cfg.augment
        settings = TrainSettings(
            loss_init=(cfg.loss_init.alpha, cfg.loss_init.beta, cfg.loss_init.gamma),
            learning_rate=cfg.learning_rate, lr_schedule=cfg.lr_schedule, weight_decay=cfg.weight_decay,
            batch_size=cfg.batch_size, max_epochs=cfg.max_epochs, patience=cfg.patience,
            heading_length_m=cfg.heading_length_m, landmark_weight=cfg.landmark_weight,
            augmentation=Augmentation(a.brightness, a.contrast, a.colour, a.shift_px, a.noise_std),
            focal_px=float(ds.intrinsics["fx"]), seed=job.seed)
        m = cfg.model
        anchors = {}
        if m.anchors:  # the offsets' scale: their spread about the landmark each frame shows
            offsets = split["train"][1][:, :2] - ds.landmarks[rows["train"]["landmark"].to_numpy()]
            anchors = {"anchors": tuple(map(tuple, ds.landmarks.tolist())),
                       "offset_scale": float(offsets.std())}
        spec = LocalizerSpec(attention=VARIANTS[job.variant][0], widths=tuple(m.widths), blocks=m.blocks,
                             feat_dim=m.feat_dim, pool_grid=m.pool_grid, dropout=m.dropout, stem=m.stem,
                             input_norm=m.input_norm,
                             xy_mean=mean, xy_scale=scale, **anchors)
        fit = fit_localizer(spec, data, settings, job.out / "lightning_logs", job.name, tick=tick,
                            tracking=job.tracking, accelerator=job.accelerator,
                            progress_bar=False if _TICKS is not None else None)
        save_localizer(fit.model, job.out / job.name)
        fit.history.to_csv(job.out / f"curves_{job.name}.csv", index=False)
        t0 = time.perf_counter()
        predicted = {s: predict_with_confidence(fit.model, split[s][0], EVAL_BATCH) for s in job.scored}
        poses, confidence = ({s: p[k] for s, p in predicted.items()} for k in (0, 1))
        infer_s = time.perf_counter() - t0
        frames = np.asarray(job.saliency_frames, int)
        sal = saliency(fit.model, images[frames]) if len(frames) else np.zeros((0, *images.shape[1:3]))
    finally:
        torch.set_num_threads(threads)
    return {"poses": poses, "confidence": confidence, "saliency": sal,
            "timing": {"train_s": fit.train_s, "epochs": len(fit.history), "best_epoch": fit.best_epoch,
                       "train_images_per_s": fit.train_images_per_s,
                       "inference_frames_per_s": sum(map(len, poses.values())) / max(infer_s, 1e-9)}}


def train_all(jobs: list[Job], ctx: StageContext, train_frames: int) -> list[dict[str, Any]]:
    """Every job, in ``ctx.runtime.workers`` spawned processes (or in this one when the
    jobs are short), with one progress bar over all epochs."""
    workers = ctx.runtime.workers_for(len(jobs)) if ctx.runtime else 1
    if train_frames * max(j.cfg.max_epochs for j in jobs) < SPAWN_MIN_IMAGES:
        workers = 1
    ctx.log.info("training %d model(s) (%s) in %d process(es)", len(jobs),
                 ", ".join(sorted({j.variant for j in jobs})), workers)
    budget = {j.index: j.cfg.max_epochs for j in jobs}
    bar = ctx.progress(total=sum(budget.values()), desc="train localizers", unit="epoch")

    def ticked(index: int, n: int) -> None:
        budget[index] -= n
        bar.update(n)

    try:
        if workers == 1:
            results = []
            for job in jobs:
                results.append(train_job(job, tick=lambda n, i=job.index: ticked(i, n)))
                ticked(job.index, budget[job.index])  # epochs early stopping skipped
            return results
        mp = get_context("spawn")
        queue = mp.Queue()
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp, initializer=_init_worker,
                                 initargs=(queue,)) as pool:
            futures = {pool.submit(train_job, job): job for job in jobs}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_EXCEPTION)
                while True:
                    try:
                        ticked(*queue.get_nowait())
                    except Empty:
                        break
                for f in done:
                    if f.exception() is not None:
                        for other in pending:
                            other.cancel()
                        raise f.exception()
                    ticked(futures[f].index, budget[futures[f].index])
            return [f.result() for f in futures]
    finally:
        bar.close()


def baselines(cfg: LocalizerConfig, images: np.ndarray, train: pd.DataFrame, test: pd.DataFrame
              ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Pixel-kNN, mean-pose and pose-oracle poses of the test frames, and each frame's
    novelty (m)."""
    train_poses, test_poses = train[POSE].to_numpy(), test[POSE].to_numpy()
    feats = {name: ev.pixel_features(images, cfg.knn_size, rows["frame"].to_numpy())
             for name, rows in (("train", train), ("test", test))}
    knn = ev.pixel_knn(feats["train"], train_poses, feats["test"], cfg.knn)
    oracle, novelty = ev.pose_oracle(train_poses, test_poses, cfg.heading_length_m)
    mean = ev.mean_pose(train_poses, len(test))
    return {"pixel_knn": knn, "mean_pose": mean, "pose_oracle": oracle}, novelty


def score(test: pd.DataFrame, method: str, seed: int | None, pred: np.ndarray, centres: np.ndarray,
          novelty: np.ndarray, confidence: np.ndarray | None = None) -> pd.DataFrame:
    """The predictions table's rows of one method (and seed) on the test frames, with the
    CNN's landmark confidence (blank for the baselines)."""
    pos, rot = ev.pose_errors(pred, test[POSE].to_numpy())
    out = test[["frame", "condition", "set", "family", "landmark", "sequence", "t", *POSE]]
    out = out.reset_index(drop=True)
    return out.assign(novelty_m=novelty, method=method, seed=pd.array([seed] * len(out), dtype="Int64"),
                      pred_x=pred[:, 0], pred_y=pred[:, 1], pred_theta=pred[:, 2], position_m=pos,
                      orientation_deg=rot, wrong_landmark=ev.wrong_landmark(pred, test["landmark"], centres),
                      confidence=np.full(len(out), np.nan) if confidence is None else confidence)


def run(cfg: LocalizerConfig, ctx: StageContext) -> dict[str, float]:
    t_start = time.perf_counter()
    source = Path(ctx.inputs["landmarks"])
    ds = LandmarkDataset.open(source)
    if (ds.intrinsics["width"], ds.intrinsics["height"]) != (cfg.data.width, cfg.data.height):
        raise DataError(f"{source / 'intrinsics.json'}: frames are {ds.intrinsics['width']}x"
                        f"{ds.intrinsics['height']}, localizer.data expects "
                        f"{cfg.data.width}x{cfg.data.height}")
    images = ds.images()
    train, val, test = (in_view_rows(ds, s) for s in ("train", "val", "test"))
    if len(train) < cfg.batch_size:
        raise DataError(f"{source}: {len(train)} in-view training frames, fewer than localizer.batch_size "
                        f"= {cfg.batch_size}")
    test = test.reset_index(drop=True)
    iid = test[test["condition"] == "iid"] if (test["condition"] == "iid").any() else test
    sal_frames = tuple(int(f) for j in sorted(iid["landmark"].unique())
                       for f in iid.loc[iid["landmark"] == j, "frame"].iloc[:cfg.saliency_per_landmark])
    t0 = time.perf_counter()
    base, novelty = baselines(cfg, images, train, test)
    baseline_s = time.perf_counter() - t0
    tracking = None
    if getattr(ctx.tracking, "uri", None):
        from pipeline.vision.training import Tracking

        tracking = lambda name: Tracking(ctx.tracking.uri, ctx.tracking.run_id, name)  # noqa: E731
    device = torch_device(ctx.runtime) if ctx.runtime else "cpu"
    jobs = [Job(i, v, s, cfg, source, ctx.out, sal_frames, "gpu" if device == "cuda" else "cpu",
                tracking(f"{v}_seed{s}") if tracking else None) for i, (v, s) in enumerate(cfg.runs())]
    results = train_all(jobs, ctx, len(train))

    parts = [score(test, m, None, p, ds.landmarks, novelty) for m, p in base.items()]
    checkpoints, timing = [], {"train_frames": len(train), "val_frames": len(val), "test_frames": len(test),
                               "baselines_s": baseline_s}
    val_true = val[POSE].to_numpy()
    in_dist = val["condition"].to_numpy() == "val"   # the training appearance (not shifted_appearance)
    if not in_dist.any():
        in_dist[:] = True
    for job, res in zip(jobs, results):
        parts.append(score(test, job.variant, job.seed, res["poses"]["test"], ds.landmarks, novelty,
                           res["confidence"]["test"]))
        pos, rot = ev.pose_errors(res["poses"]["val"], val_true)
        checkpoints.append({"variant": job.variant, "seed": job.seed, "file": f"{job.name}.npz",
                            "val_median_position_m": float(np.median(pos)),
                            "val_median_orientation_deg": float(np.median(rot)),
                            "confidence_threshold": float(np.quantile(res["confidence"]["val"][in_dist],
                                                                      cfg.confidence_quantile)),
                            "epochs": res["timing"]["epochs"], "best_epoch": res["timing"]["best_epoch"] + 1})
        timing[job.name] = res["timing"]
    pred = pd.concat(parts, ignore_index=True)
    pred.to_parquet(ctx.out / "predictions.parquet", index=False)
    per_seed = ev.error_statistics(pred, ["condition", "method", "seed"])
    per_seed.to_csv(ctx.out / "generalisation_seeds.csv", index=False)
    table = ev.over_seeds(per_seed, ["condition", "method"])
    table.to_csv(ctx.out / "generalisation.csv", index=False)
    landmark_stats = ev.error_statistics(pred[pred["condition"] == iid["condition"].iloc[0]],
                                         ["landmark", "method", "seed"])
    ev.over_seeds(landmark_stats, ["landmark", "method"]).to_csv(ctx.out / "per_landmark.csv", index=False)
    book = {"landmarks_key": source.name, "image": {"width": cfg.data.width, "height": cfg.data.height},
            "intrinsics": ds.intrinsics, "landmarks": ds.landmarks.tolist(), "checkpoints": checkpoints}
    (ctx.out / "checkpoints.json").write_text(json.dumps(book, indent=2))
    sal = {"frames": np.asarray(sal_frames, int), "images": images[np.asarray(sal_frames, int)]}
    for v in cfg.variants:
        sal[v] = next(res["saliency"] for job, res in zip(jobs, results) if job.variant == v)
    np.savez_compressed(ctx.out / "saliency.npz", **sal)
    timing["stage_s"] = time.perf_counter() - t_start
    (ctx.out / "timing.json").write_text(json.dumps(timing, indent=2))
    metrics = {f"{r.condition}/{r.method}/median_position_m": r.median_position_m for r in table.itertuples()}
    metrics |= {f"{r.condition}/{r.method}/median_orientation_deg": r.median_orientation_deg
                for r in table.itertuples()}
    return {**metrics, "stage_s": timing["stage_s"]}
