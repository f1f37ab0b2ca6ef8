"""Stage ``localizer``: train the AtLoc-style localizer and its PoseNet-style baseline on the
rendered landmark dataset, evaluate both on the test split (Table 3-1, Figures 3-2 to 3-4).

Artifacts (``ctx.out``):

- ``<variant>.npz`` + ``<variant>.json``: the best checkpoint of each model
  (:func:`models.localizer.load_localizer` reads them);
- ``predictions.parquet``: the test index with every variant's ``<variant>_x/_y/_theta``;
- ``metrics.csv``: per variant and landmark (and ``all``), median/mean position and
  orientation errors;
- ``curves_<variant>.csv``: per-epoch train/val loss, validation errors, alpha, beta, gamma;
- ``landmarks.csv``: the landmark centres (1-based id, x, y in m);
- ``saliency.npz``: a few test frames per landmark with each variant's gradient saliency;
- ``timing.json``: wall time, training images/s, inference frames/s (kept out of the tables
  so that a rerun gives byte-identical tables);
- ``lightning_logs/<variant>/metrics.csv``: Lightning's CSV logger.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from matplotlib.ticker import MaxNLocator
from scipy.ndimage import gaussian_filter

from models.localizer import LocalizerSpec, predict_poses, saliency, save_localizer
from models.pose_loss import orientation_error_deg, position_error
from pipeline import plotting
from pipeline.config import param
from pipeline.errors import DataError
from pipeline.stage import Section, Stage, StageContext, register
from pipeline.vision.dataset import LandmarkDataset

# variant name -> (uses the attention block, label in Table 3-1)
VARIANTS = {"atloc": (True, "Dwell AtLoc-style"), "posenet": (False, "Dwell PoseNet-style baseline")}
FIGURES = ("fig_3_2b", "fig_3_3a", "fig_3_3b", "fig_3_4a", "fig_3_4b")   # landmarks 1..5


@dataclass
class ModelConfig:
    widths: list[int] = param([16, 32, 64, 128], ge=1, doc="encoder channels per stage")
    blocks: int = param(1, ge=1, doc="residual blocks per stage")
    feat_dim: int = param(256, ge=8, doc="pooled feature vector size (AtLoc: 2048)")
    pool_grid: int = param(1, ge=1, doc="1: global average pooling (AtLoc); g: g x g average grid")
    dropout: float = param(0.5, ge=0.0, lt=1.0, doc="AtLoc's dropout rate")


@dataclass
class LossInit:
    alpha: float = param(0.0, doc="Sec. 3.4: alpha_0")
    beta: float = param(0.0, doc="Sec. 3.4: beta_0")
    gamma: float = param(-2.0, doc="Sec. 3.4: gamma_0")


@dataclass
class LocalizerConfig:
    seed: int = 0
    threads: int = param(1, ge=1, doc="torch intra-op threads per training process")
    workers: int = param(1, ge=1, doc="variants trained in parallel (spawned processes)")
    variants: list[str] = field(default_factory=lambda: ["atloc", "posenet"])
    model: ModelConfig = field(default_factory=ModelConfig)
    loss_init: LossInit = field(default_factory=LossInit)
    learning_rate: float = param(1e-3, gt=0.0, doc="Sec. 3.4")
    lr_schedule: str = "constant"   # constant (Sec. 3.4) or cosine (decay to 0 over max_epochs)
    weight_decay: float = param(0.0, ge=0.0)
    batch_size: int = param(64, ge=2)
    max_epochs: int = param(30, ge=1)
    patience: int = param(6, ge=1, doc="early stopping on the validation error")
    heading_length_m: float = param(0.8, gt=0.0, doc="m per rad of heading in the validation error")
    eval_batch_size: int = param(64, ge=1)
    saliency_per_landmark: int = param(1, ge=1, le=8)

    def problems(self):
        if not self.variants or len(set(self.variants)) != len(self.variants):
            yield "variants", f"must be a non-empty list of distinct names from {sorted(VARIANTS)}"
        for v in self.variants:
            if v not in VARIANTS:
                yield "variants", f"unknown variant {v!r} (known: {sorted(VARIANTS)})"
        if self.lr_schedule not in ("constant", "cosine"):
            yield "lr_schedule", f"must be constant or cosine (got {self.lr_schedule!r})"
        if len(self.model.widths) < 2:
            yield "model.widths", "needs at least two stages"


def _errors(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, t = torch.tensor(np.asarray(pred, float)), torch.tensor(np.asarray(true, float))
    return position_error(p, t).numpy(), orientation_error_deg(p, t).numpy()


def error_table(pred: pd.DataFrame, variants: list[str]) -> pd.DataFrame:
    """Median and mean position (m) / orientation (deg) errors per variant and landmark."""
    true = pred[["x", "y", "theta"]].to_numpy()
    rows = []
    for v in variants:
        pos, rot = _errors(pred[[f"{v}_x", f"{v}_y", f"{v}_theta"]].to_numpy(), true)
        groups = [("all", np.ones(len(pred), bool))]
        groups += [(str(int(j) + 1), (pred["landmark"] == j).to_numpy())
                   for j in sorted(pred["landmark"].unique())]
        for name, m in groups:
            rows.append({"variant": v, "method": VARIANTS[v][1], "landmark": name, "frames": int(m.sum()),
                         "median_position_m": float(np.median(pos[m])),
                         "mean_position_m": float(pos[m].mean()),
                         "median_orientation_deg": float(np.median(rot[m])),
                         "mean_orientation_deg": float(rot[m].mean())})
    return pd.DataFrame(rows)


def _rows(ds: LandmarkDataset, name: str) -> pd.DataFrame:
    rows = ds.split(name).sort_values("frame")
    if rows.empty:
        raise DataError(f"{ds.root}: the {name!r} split is empty")
    return rows


def _split(ds: LandmarkDataset, images: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Frames (in memory) and poses (N, 3) of one split, in frame order."""
    rows = _rows(ds, name)
    return images[rows["frame"].to_numpy()], rows[["x", "y", "theta"]].to_numpy(np.float64)


def train_variant(cfg: LocalizerConfig, variant: str, dataset: Path, out: Path,
                  saliency_rows: np.ndarray) -> dict[str, Any]:
    """Train, save and evaluate one variant (runs in-process or in a worker process).

    Writes ``out/<variant>.npz|json`` and ``out/curves_<variant>.csv``; returns the test
    poses (N, 3), the saliency maps of test rows ``saliency_rows`` and the timings.
    """
    # Lightning is imported only to train: it adds seconds to every run's start-up otherwise
    from pipeline.vision.training import PoseDataModule, TrainSettings, fit_localizer

    torch.set_num_threads(cfg.threads)
    ds = LandmarkDataset.open(dataset, verify=False)   # run() verified it
    images = ds.images()
    (tr_img, tr_pose), (va_img, va_pose), (te_img, _) = (_split(ds, images, s)
                                                         for s in ("train", "val", "test"))
    data = PoseDataModule((tr_img, tr_pose), (va_img, va_pose), cfg.batch_size, cfg.seed)
    mean, scale = data.xy_stats()
    settings = TrainSettings(loss_init=(cfg.loss_init.alpha, cfg.loss_init.beta, cfg.loss_init.gamma),
                             learning_rate=cfg.learning_rate, lr_schedule=cfg.lr_schedule,
                             weight_decay=cfg.weight_decay, batch_size=cfg.batch_size,
                             max_epochs=cfg.max_epochs, patience=cfg.patience,
                             heading_length_m=cfg.heading_length_m, seed=cfg.seed)
    spec = LocalizerSpec(attention=VARIANTS[variant][0], widths=tuple(cfg.model.widths),
                         blocks=cfg.model.blocks, feat_dim=cfg.model.feat_dim, pool_grid=cfg.model.pool_grid,
                         dropout=cfg.model.dropout, xy_mean=mean, xy_scale=scale)
    fit = fit_localizer(spec, data, settings, out / "lightning_logs", variant)
    save_localizer(fit.model, out / variant)
    fit.history.to_csv(out / f"curves_{variant}.csv", index=False)
    t0 = time.perf_counter()
    poses = predict_poses(fit.model, te_img, cfg.eval_batch_size)
    infer_s = time.perf_counter() - t0
    return {"poses": poses, "saliency": saliency(fit.model, te_img[saliency_rows]),
            "timing": {"train_s": fit.train_s, "epochs": len(fit.history), "best_epoch": fit.best_epoch,
                       "train_images_per_s": fit.train_images_per_s,
                       "inference_frames_per_s": len(te_img) / max(infer_s, 1e-9)}}


def _train_all(cfg: LocalizerConfig, ctx: StageContext, saliency_rows: np.ndarray) -> dict[str, dict]:
    """Every variant, in ``cfg.workers`` spawned processes (one torch pool each) or in-process."""
    args = [(cfg, v, ctx.inputs["landmarks"], ctx.out, saliency_rows) for v in cfg.variants]
    workers = min(cfg.workers, len(args))
    ctx.log.info("training %s (%d process(es) x %d thread(s))", ", ".join(cfg.variants), workers, cfg.threads)
    if workers == 1:
        return {a[1]: train_variant(*a) for a in args}
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = {a[1]: pool.submit(train_variant, *a) for a in args}
        return {v: f.result() for v, f in futures.items()}


def run(cfg: LocalizerConfig, ctx: StageContext) -> dict[str, float]:
    torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    ds = LandmarkDataset.open(ctx.inputs["landmarks"])
    images = ds.images()
    n_split = {s: len(_rows(ds, s)) for s in ("train", "val", "test")}
    pred = _rows(ds, "test").reset_index(drop=True)
    chosen = np.concatenate([np.flatnonzero(pred["landmark"].to_numpy() == j)[:cfg.saliency_per_landmark]
                             for j in sorted(pred["landmark"].unique())])
    results = _train_all(cfg, ctx, chosen)
    frames = pred["frame"].to_numpy()[chosen]
    sal: dict[str, np.ndarray] = {"frames": frames, "images": images[frames]}
    timing: dict[str, Any] = {f"{s}_frames": n for s, n in n_split.items()}
    metrics: dict[str, float] = {}
    for v, res in results.items():
        pred[[f"{v}_x", f"{v}_y", f"{v}_theta"]] = res["poses"]
        sal[v] = res["saliency"]
        timing[v] = res["timing"]
        metrics.update({f"{v}_train_s": res["timing"]["train_s"],
                        f"{v}_epochs": float(res["timing"]["epochs"])})
    pred.to_parquet(ctx.out / "predictions.parquet", index=False)
    pd.DataFrame({"landmark": np.arange(1, len(ds.landmarks) + 1), "x": ds.landmarks[:, 0],
                  "y": ds.landmarks[:, 1]}).to_csv(ctx.out / "landmarks.csv", index=False)
    table = error_table(pred, list(cfg.variants))
    table.to_csv(ctx.out / "metrics.csv", index=False)
    np.savez_compressed(ctx.out / "saliency.npz", **sal)
    timing["stage_s"] = time.perf_counter() - t_start
    (ctx.out / "timing.json").write_text(json.dumps(timing, indent=2))
    for r in table[table["landmark"] == "all"].itertuples():
        metrics.update({f"{r.variant}_median_position_m": r.median_position_m,
                        f"{r.variant}_median_orientation_deg": r.median_orientation_deg,
                        f"{r.variant}_mean_position_m": r.mean_position_m,
                        f"{r.variant}_mean_orientation_deg": r.mean_orientation_deg})
    metrics["stage_s"] = timing["stage_s"]
    return metrics


# ----------------------------------------------------------------------------------- report

def table_3_1(metrics: pd.DataFrame, paper: dict[str, Any]) -> pd.DataFrame:
    """Table 3-1: the two results the dissertation prints, then ours (overall test medians)."""
    cited = paper["ch3"]["table_3_1"]
    rows = [{"method": "AtLoc (Wang et al. 2020, as cited)", "source": "paper", **cited["AtLoc"]},
            {"method": "Dissertation (tested AtLoc model)", "source": "paper", **cited["dissertation"]}]
    for r in metrics[metrics["landmark"] == "all"].itertuples():
        rows.append({"method": r.method, "source": "ours", "median_position_m": r.median_position_m,
                     "median_orientation_deg": r.median_orientation_deg, "mean_position_m": r.mean_position_m,
                     "mean_orientation_deg": r.mean_orientation_deg})
    cols = ["method", "source", "median_position_m", "median_orientation_deg", "mean_position_m",
            "mean_orientation_deg"]
    return pd.DataFrame(rows).reindex(columns=cols)


def _broken(values: np.ndarray, breaks: np.ndarray) -> np.ndarray:
    """``values`` with NaN where ``breaks`` is true (so a plotted line is not drawn there)."""
    return np.where(breaks, np.nan, values)


def _landmark_figure(pred: pd.DataFrame, landmark: int, variants: list[str]):
    """x, y (m) and heading (deg, wrapped) vs time, every test sequence of one landmark."""
    rows = pred[pred["landmark"] == landmark].sort_values(["sequence", "t"])
    fig, axes = plotting.figure(3, 1, size=(6.4, 6.4), sharex=True)
    offset, starts, time_axis = 0.0, [], np.zeros(len(rows))
    seq = rows["sequence"].to_numpy()
    for k in np.unique(seq):
        m = seq == k
        ts = rows["t"].to_numpy()[m]
        time_axis[m] = ts - ts[0] + offset
        starts.append(offset)
        offset = time_axis[m][-1] + (ts[1] - ts[0] if len(ts) > 1 else 1.0)
    new_seq = np.r_[False, seq[1:] != seq[:-1]]
    styles = {"atloc": dict(color="tab:red", ls="", marker=".", ms=3),
              "posenet": dict(color="tab:blue", ls="", marker="x", ms=3)}
    for ax, q in zip(axes, ("x", "y", "theta")):
        true = rows[q].to_numpy()
        ests = {v: rows[f"{v}_{q}"].to_numpy() for v in variants}
        breaks = new_seq
        if q == "theta":   # wrapped heading in degrees; the true line breaks at the +-180 cut
            true, ests = np.degrees(true), {v: np.degrees(e) for v, e in ests.items()}
            breaks = new_seq | (np.abs(np.r_[0.0, np.diff(true)]) > 180.0)
        ax.plot(time_axis, _broken(true, breaks), "k-", lw=1.2, label="true (ground truth)")
        for v in variants:
            ax.plot(time_axis, ests[v], label=VARIANTS[v][1], **styles[v])
        plotting.event_lines(ax, starts[1:], label="new test sequence" if len(starts) > 1 else None)
        ax.set_ylabel({"x": "x [m]", "y": "y [m]", "theta": "heading θ [deg]"}[q])
    axes[2].set_ylim(-185, 185)
    axes[2].set_yticks([-180, -90, 0, 90, 180])
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("time along the landmark's test sequences [s]")
    axes[0].set_title(f"Landmark {landmark + 1}: estimated vs true pose (test split)")
    return fig


def _xy_figure(pred: pd.DataFrame, variant: str, landmarks: np.ndarray):
    fig, ax = plotting.figure(size=(7.0, 4.6))
    for j in sorted(pred["landmark"].unique()):
        rows = pred[pred["landmark"] == j].sort_values(["sequence", "t"])
        for k, (_, seq) in enumerate(rows.groupby("sequence", sort=True)):
            ax.plot(seq["x"], seq["y"], "k-", lw=0.8, label="true" if j == 0 and k == 0 else None)
        ax.plot(rows[f"{variant}_x"], rows[f"{variant}_y"], ".", ms=2.5, color=f"C{j}",
                label=f"estimate, landmark {j + 1}")
    ax.plot(landmarks[:, 0], landmarks[:, 1], "k*", ms=9, label="landmarks")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{VARIANTS[variant][1]}: estimated vs true position, all landmarks (test)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def _train_figure(curves: dict[str, pd.DataFrame]):
    fig, (ax_l, ax_w) = plotting.figure(1, 2, size=(9.0, 3.6))
    for i, (v, c) in enumerate(curves.items()):
        ax_l.plot(c["epoch"] + 1, c["train_loss"], "-", color=f"C{i}", label=f"{VARIANTS[v][1]}: train")
        ax_l.plot(c["epoch"] + 1, c["val_loss"], "--", color=f"C{i}", label=f"{VARIANTS[v][1]}: val")
        for w, sym, ls in (("alpha", "α", "-"), ("beta", "β", "--"), ("gamma", "γ", ":")):
            ax_w.plot(c["epoch"] + 1, c[w], ls, color=f"C{i}", label=f"{sym} ({v})")
    ax_l.set_xlabel("epoch")
    ax_l.set_ylabel("loss L (Sec. 3.4) [-]")
    ax_l.legend(fontsize=7)
    ax_w.set_xlabel("epoch")
    ax_w.set_ylabel("learned loss weight [-]")
    for ax in (ax_l, ax_w):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_w.legend(fontsize=7, ncol=2)
    return fig


def _saliency_figure(sal: dict[str, np.ndarray], variants: list[str], frames_landmark: list[int]):
    """Each test frame, then each variant's gradient saliency (Gaussian-smoothed) over it."""
    n, cols = len(sal["frames"]), 1 + len(variants)
    fig, axes = plotting.figure(n, cols, size=(2.0 * cols, 2.0 * n), squeeze=False)
    for i in range(n):
        image = sal["images"][i]
        axes[i, 0].imshow(image)
        axes[i, 0].set_ylabel(f"landmark {frames_landmark[i] + 1}\nframe {int(sal['frames'][i])}", fontsize=7)
        grey = image.mean(axis=2) / 255.0
        for k, v in enumerate(variants):
            m = gaussian_filter(sal[v][i].astype(float), sigma=2.0)
            axes[i, k + 1].imshow(grey, cmap="gray", vmin=0, vmax=1)
            axes[i, k + 1].imshow(m / max(float(np.percentile(m, 99.5)), 1e-12), cmap="inferno", vmin=0,
                                  vmax=1, alpha=0.7)
            if i == 0:
                axes[i, k + 1].set_title(f"{VARIANTS[v][1]}\ngradient saliency", fontsize=7)
        if i == 0:
            axes[i, 0].set_title("test frame", fontsize=7)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    return fig


def report(cfg: LocalizerConfig, artifact: Path, paper: dict[str, Any]) -> Section:
    variants = list(cfg.variants)
    metrics = pd.read_csv(artifact / "metrics.csv", dtype={"landmark": str})
    pred = pd.read_parquet(artifact / "predictions.parquet")
    curves = {v: pd.read_csv(artifact / f"curves_{v}.csv") for v in variants}
    timing = json.loads((artifact / "timing.json").read_text())
    with np.load(artifact / "saliency.npz") as z:
        sal = {k: z[k] for k in z.files}
    landmarks = pd.read_csv(artifact / "landmarks.csv")[["x", "y"]].to_numpy()
    t31 = table_3_1(metrics, paper)
    overall = metrics[metrics["landmark"] == "all"].set_index("variant")
    cited = paper["ch3"]["table_3_1"]["dissertation"]
    pvo = []
    if "atloc" in overall.index:
        pvo = [{"quantity": "Table 3-1: median position error (m), AtLoc-style",
                "paper": cited["median_position_m"], "ours": overall.loc["atloc", "median_position_m"]},
               {"quantity": "Table 3-1: median orientation error (deg), AtLoc-style",
                "paper": cited["median_orientation_deg"],
                "ours": overall.loc["atloc", "median_orientation_deg"]}]
    figures = {"fig_3_2a": _xy_figure(pred, variants[0], landmarks)}
    lm_ids = sorted(int(j) for j in pred["landmark"].unique())
    for name, j in zip(FIGURES, lm_ids):
        figures[name] = _landmark_figure(pred, j, variants)
    figures["fig_3_train"] = _train_figure(curves)
    frame_lm = pred.set_index("frame").loc[sal["frames"], "landmark"].astype(int).tolist()
    figures["fig_3_attention"] = _saliency_figure(sal, variants, frame_lm)
    summary: dict[str, Any] = {f"{v}_{q}": float(overall.loc[v, q]) for v in variants
                               for q in ("median_position_m", "median_orientation_deg")}
    schedule = ", cosine decay" if cfg.lr_schedule == "cosine" else ""
    lines = [f"Both localizers are trained on {timing['train_frames']} rendered frames "
             f"(validation {timing['val_frames']}, test {timing['test_frames']}, held-out sequences) with "
             f"the Section 3.4 loss (alpha, beta, gamma learned from {cfg.loss_init.alpha:g}, "
             f"{cfg.loss_init.beta:g}, {cfg.loss_init.gamma:g}; Adam, learning rate {cfg.learning_rate:g}"
             f"{schedule}). The dissertation's rows come from real images of its lab and AtLoc's from "
             "its own benchmark; ours from the rendered world, so Table 3-1 compares methods on different "
             "data, not a re-measurement of the dissertation's model.", ""]
    for v in variants:
        tv = timing[v]
        lines.append(f"- {VARIANTS[v][1]}: median error {overall.loc[v, 'median_position_m']:.3f} m / "
                     f"{overall.loc[v, 'median_orientation_deg']:.2f} deg; {tv['epochs']} epochs "
                     f"(best {tv['best_epoch'] + 1}) in {tv['train_s']:.0f} s "
                     f"({tv['train_images_per_s']:.0f} training images/s).")
    if {"atloc", "posenet"} <= set(variants):
        a, b = overall.loc["atloc"], overall.loc["posenet"]
        better = (a["median_position_m"] < b["median_position_m"],
                  a["median_orientation_deg"] < b["median_orientation_deg"])
        summary["attention_beats_baseline_position"] = bool(better[0])
        summary["attention_beats_baseline_orientation"] = bool(better[1])
        verdict = {(True, True): "beats the baseline in both position and orientation",
                   (False, False): "does not beat the baseline in either position or orientation",
                   (True, False): "beats the baseline in position but not in orientation",
                   (False, True): "beats the baseline in orientation but not in position"}[better]
        lines += ["", f"On this data, with one training seed per variant, the attention block {verdict}."]
    captions = {
        "table_3_1": "Median test errors: the dissertation's two rows (as printed) beside ours.",
        "localizer_per_landmark": "Test errors per landmark (1-5) and overall, both variants.",
        "fig_3_2a": f"{VARIANTS[variants[0]][1]} position estimates vs ground truth, all landmarks "
                    "(cf. Fig. 3-2a).",
        "fig_3_train": "Training: the Sec. 3.4 loss (train and validation) and the learned alpha, beta, "
                       "gamma.",
        "fig_3_attention": "Gradient saliency |d ||head outputs||_1 / d pixel| (max over colour, Gaussian "
                           "smoothed, sigma 2 px) on one test frame per landmark, over the grey frame.",
    }
    for name, j in zip(FIGURES, lm_ids):
        captions[name] = (f"Landmark {j + 1}: x, y, heading estimated vs true over time "
                          "(cf. Figs. 3-2b to 3-4b).")
    return Section(chapter=3, order=2, title="Camera localization (Section 3.4, Table 3-1)",
                   markdown="\n".join(lines),
                   tables={"table_3_1": t31, "localizer_per_landmark": metrics.drop(columns=["method"])},
                   figures=figures, captions=captions,
                   paper_vs_ours=pd.DataFrame(pvo, columns=["quantity", "paper", "ours"]),
                   summary=summary, deviations=("ch3_localizer.md",))


STAGE = register(Stage(name="localizer", schema=LocalizerConfig, run=run, inputs=("landmarks",),
                       version="1", report=report, report_version="4",
                       description="AtLoc-style localizer vs PoseNet-style baseline (Table 3-1)"))
