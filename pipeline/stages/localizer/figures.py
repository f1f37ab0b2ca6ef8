"""Figures of stage ``localizer``'s report: Figures 3-2 to 3-4 (estimates vs truth), the
training curves, saliency, the generalisation bars and error vs novelty."""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.ticker import MaxNLocator

from pipeline import plotting
from pipeline.stages.localizer.schema import VARIANTS, LocalizerConfig

CONDITION_ORDER = ("iid", "held_out_trajectory", "held_out_appearance", "tour")
METHOD_ORDER = ("atloc", "posenet", "pixel_knn", "mean_pose", "pose_oracle")
STYLE = {"atloc": "tab:red", "posenet": "tab:blue", "pixel_knn": "tab:gray", "mean_pose": "tab:olive",
         "pose_oracle": "k"}


def method_label(method: str, cfg: LocalizerConfig) -> str:
    """A method's name in tables and legends."""
    return VARIANTS[method][1] if method in VARIANTS else {
        "pixel_knn": f"pixel {cfg.knn}-NN lookup (no training)",
        "mean_pose": "mean training pose (ignores the image)",
        "pose_oracle": "pose oracle (nearest training pose)"}[method]


def _broken(values: np.ndarray, breaks: np.ndarray) -> np.ndarray:
    """``values`` with NaN where ``breaks`` is true (so a plotted line is not drawn there)."""
    return np.where(breaks, np.nan, values)


def landmark_figure(pred: pd.DataFrame, landmark: int, variants: list[str]):
    """x, y (m) and heading (deg, wrapped) vs time over the iid circle sequences of one
    landmark, true and estimated (first seed of each variant)."""
    rows = pred[pred["landmark"] == landmark].sort_values(["sequence", "t"])
    truth = rows[rows["method"] == variants[0]]
    fig, axes = plotting.figure(3, 1, size=(6.4, 6.4), sharex=True)
    offset, starts, time_axis = 0.0, [], np.zeros(len(truth))
    seq = truth["sequence"].to_numpy()
    for k in np.unique(seq):
        m = seq == k
        ts = truth["t"].to_numpy()[m]
        time_axis[m] = ts - ts[0] + offset
        starts.append(offset)
        offset = time_axis[m][-1] + (ts[1] - ts[0] if len(ts) > 1 else 1.0)
    new_seq = np.r_[False, seq[1:] != seq[:-1]]
    styles = {"atloc": dict(color="tab:red", ls="", marker=".", ms=3),
              "posenet": dict(color="tab:blue", ls="", marker="x", ms=3)}
    for ax, q in zip(axes, ("x", "y", "theta")):
        true = truth[q].to_numpy()
        ests = {v: rows.loc[rows["method"] == v, f"pred_{q}"].to_numpy() for v in variants}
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
    axes[-1].set_xlabel("time along the landmark's iid test circles [s]")
    axes[0].set_title(f"Landmark {landmark + 1}: estimated vs true pose (iid circles)")
    return fig


def xy_figure(pred: pd.DataFrame, variant: str, landmarks: np.ndarray):
    fig, ax = plotting.figure(size=(7.0, 4.6))
    rows = pred[pred["method"] == variant]
    for j in sorted(rows["landmark"].unique()):
        part = rows[rows["landmark"] == j].sort_values(["sequence", "t"])
        for k, (_, seq) in enumerate(part.groupby("sequence", sort=True)):
            ax.plot(seq["x"], seq["y"], "k-", lw=0.8, label="true" if j == 0 and k == 0 else None)
        ax.plot(part["pred_x"], part["pred_y"], ".", ms=2.5, color=f"C{j}",
                label=f"estimate, landmark {j + 1}")
    ax.plot(landmarks[:, 0], landmarks[:, 1], "k*", ms=9, label="landmarks")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{VARIANTS[variant][1]}: estimated vs true position (iid circles)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def train_figure(curves: dict[str, pd.DataFrame]):
    fig, (ax_l, ax_w) = plotting.figure(1, 2, size=(9.0, 3.6))
    for name, c in curves.items():
        variant = name.split("_seed")[0]
        color = STYLE[variant]
        first = name.endswith(f"seed{min(int(n.split('_seed')[1]) for n in curves if n.startswith(variant))}")
        ax_l.plot(c["epoch"] + 1, c["train_loss"], "-", color=color, lw=0.9,
                  label=f"{VARIANTS[variant][1]}: train" if first else None)
        ax_l.plot(c["epoch"] + 1, c["val_loss"], "--", color=color, lw=0.9,
                  label=f"{VARIANTS[variant][1]}: val" if first else None)
        for w, sym, ls in (("alpha", "α", "-"), ("beta", "β", "--"), ("gamma", "γ", ":")):
            ax_w.plot(c["epoch"] + 1, c[w], ls, color=color, lw=0.9,
                      label=f"{sym} ({variant})" if first else None)
    ax_l.set_xlabel("epoch")
    ax_l.set_ylabel("loss L (Sec. 3.4) [-]")
    ax_l.legend(fontsize=7)
    ax_w.set_xlabel("epoch")
    ax_w.set_ylabel("learned loss weight [-]")
    for ax in (ax_l, ax_w):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_w.legend(fontsize=7, ncol=2)
    return fig


def saliency_figure(sal: dict[str, np.ndarray], variants: list[str], frames_landmark: list[int]):
    """Each test frame, then each variant's gradient saliency (Gaussian-smoothed) over it."""
    from scipy.ndimage import gaussian_filter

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


def generalisation_figure(gen: pd.DataFrame, cfg: LocalizerConfig):
    """Median position and heading errors per condition and method; bars: mean over
    seeds, whiskers: one standard deviation over seeds (CNNs)."""
    conds = [c for c in CONDITION_ORDER if c in set(gen["condition"])]
    methods = [m for m in METHOD_ORDER if m in set(gen["method"])]
    g = gen.set_index(["condition", "method"])
    fig, axes = plotting.figure(1, 2, size=(10.0, 3.8))
    width = 0.8 / len(methods)
    for ax, stat, unit in ((axes[0], "median_position_m", "m"), (axes[1], "median_orientation_deg", "deg")):
        for k, m in enumerate(methods):
            x = np.arange(len(conds)) + (k - (len(methods) - 1) / 2) * width
            vals = [g.loc[(c, m), stat] if (c, m) in g.index else np.nan for c in conds]
            sds = [g.loc[(c, m), f"{stat}_sd"] if (c, m) in g.index else np.nan for c in conds]
            ax.bar(x, vals, width, color=STYLE[m], label=method_label(m, cfg), alpha=0.85,
                   yerr=np.nan_to_num(sds), capsize=2, error_kw={"lw": 0.8})
        ax.set_xticks(np.arange(len(conds)), [c.replace("_", "\n") for c in conds], fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(f"median error [{unit}] (log)")
        ax.set_xlabel("test condition")
    axes[0].set_title("position")
    axes[1].set_title("heading")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def novelty_figure(pred: pd.DataFrame, cfg: LocalizerConfig, bins: int = 8):
    """Median position error against novelty (distance to the nearest training pose),
    binned by novelty quantiles over all test frames, one line per method (CNNs: all
    seeds pooled)."""
    fig, ax = plotting.figure(size=(7.0, 4.0))
    edges = np.unique(np.quantile(pred["novelty_m"], np.linspace(0, 1, bins + 1)))
    centre = None
    for m in [m for m in METHOD_ORDER if m in set(pred["method"]) and m not in ("pose_oracle", "mean_pose")]:
        part = pred[pred["method"] == m]
        idx = np.clip(np.searchsorted(edges, part["novelty_m"], side="right") - 1, 0, len(edges) - 2)
        med = part.groupby(idx)["position_m"].median()
        centre = part.groupby(idx)["novelty_m"].median()
        ax.plot(centre.to_numpy(), med.to_numpy(), "o-", color=STYLE[m], label=method_label(m, cfg), ms=4)
    if centre is not None:
        lim = [0, float(pred["novelty_m"].quantile(0.99))]
        ax.plot(lim, lim, ":", color="k", lw=0.8, label="error = novelty")
    ax.set_xlabel("novelty: distance to the nearest training pose [m] (+0.8 m per rad of heading)")
    ax.set_ylabel("median position error [m]")
    ax.set_yscale("log")
    ax.set_title("Error against distance to the training set (all test conditions)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


