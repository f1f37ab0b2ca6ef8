"""Report section of stage ``localizer``: Table 3-1, the generalisation table, the verdicts
(does a CNN beat the pixel lookup; does attention help beyond the seed spread) and the
figures (Figures 3-2 to 3-4, training curves, saliency, generalisation, error vs novelty)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.ticker import MaxNLocator

from pipeline import plotting
from pipeline.artifacts import load_npz, read_csv, read_json, read_parquet
from pipeline.stage import Section
from pipeline.stages.localizer.schema import VARIANTS, LocalizerConfig

FIGURES = ("fig_3_2b", "fig_3_3a", "fig_3_3b", "fig_3_4a", "fig_3_4b")   # landmarks 1..5
CONDITION_ORDER = ("iid", "held_out_trajectory", "held_out_appearance", "tour")
METHOD_ORDER = ("atloc", "posenet", "pixel_knn", "mean_pose", "pose_oracle")
STYLE = {"atloc": "tab:red", "posenet": "tab:blue", "pixel_knn": "tab:gray", "mean_pose": "tab:olive",
         "pose_oracle": "k"}
KNN_FACTOR = 2.0   # issue 10: a CNN should beat the pixel lookup by this factor off iid
T31 = ("method", "source", "median_position_m", "median_orientation_deg", "mean_position_m",
       "mean_orientation_deg", "condition", "seeds", "median_position_m_sd", "median_orientation_deg_sd",
       "kind")
GOALS = tuple((c, stat, bound) for c in ("held_out_trajectory", "tour")   # issue 10, AtLoc-style
              for stat, bound in (("median_position_m", 0.10), ("median_orientation_deg", 3.0),
                                  ("p90_position_m", 0.30), ("wrong_landmark_rate", 0.01))) + (
    ("held_out_appearance", "median_position_m", 0.15),
    ("held_out_appearance", "median_orientation_deg", 4.0))


def _label(method: str, cfg: LocalizerConfig) -> str:
    return VARIANTS[method][1] if method in VARIANTS else {
        "pixel_knn": f"pixel {cfg.knn}-NN lookup (no training)",
        "mean_pose": "mean training pose (ignores the image)",
        "pose_oracle": "pose oracle (nearest training pose)"}[method]


def _ordered(table: pd.DataFrame) -> pd.DataFrame:
    rank = {c: i for i, c in enumerate(CONDITION_ORDER)}
    mrank = {m: i for i, m in enumerate(METHOD_ORDER)}
    key = table["condition"].map(lambda c: rank.get(c, len(rank))) * 10 + table["method"].map(mrank)
    return table.assign(_k=key).sort_values("_k", kind="stable").drop(columns="_k").reset_index(drop=True)


def table_3_1(gen: pd.DataFrame, paper: dict[str, Any], cfg: LocalizerConfig) -> pd.DataFrame:
    """Table 3-1: the dissertation's two results, then ours on the ``iid`` condition (mean and
    spread over seeds; the baselines beside them)."""
    cited = paper["ch3"]["table_3_1"]
    rows = [{"method": "AtLoc (Wang et al. 2020, as cited)", "source": "paper", "kind": "input",
             **cited["AtLoc"]},
            {"method": "Dissertation (tested AtLoc model)", "source": "paper", "kind": "input",
             **cited["dissertation"]}]
    for r in _ordered(gen[gen["condition"] == "iid"]).itertuples():
        rows.append({"method": _label(r.method, cfg), "source": "ours", "kind": "measured",
                     **{c: getattr(r, c) for c in T31[2:-1]}})
    return pd.DataFrame(rows).reindex(columns=list(T31))


def generalisation_table(gen: pd.DataFrame) -> pd.DataFrame:
    cols = ["condition", "method", "median_position_m", "median_position_m_sd", "p75_position_m",
            "p90_position_m", "p90_position_m_sd", "median_orientation_deg", "median_orientation_deg_sd",
            "p75_orientation_deg", "p90_orientation_deg", "wrong_landmark_rate", "wrong_landmark_rate_sd",
            "seeds", "frames"]
    return _ordered(gen)[cols]


def verdicts(gen: pd.DataFrame, variants: list[str]) -> pd.DataFrame:
    """Per condition and CNN: its median position error against the pixel lookup (ratio
    kNN / CNN) and, for the attention variant, the difference to the baseline CNN in units
    of the standard error of that difference over seeds."""
    g = gen.set_index(["condition", "method"])
    rows = []
    for cond in [c for c in CONDITION_ORDER if c in g.index.get_level_values(0)]:
        knn = g.loc[(cond, "pixel_knn"), "median_position_m"] if (cond, "pixel_knn") in g.index else np.nan
        for v in variants:
            r = g.loc[(cond, v)]
            row = {"condition": cond, "method": v, "median_position_m": r["median_position_m"],
                   "pixel_knn_median_position_m": knn, "knn_over_cnn": knn / r["median_position_m"]}
            row["beats_pixel_knn"] = bool(row["knn_over_cnn"] > 1.0)
            row["beats_pixel_knn_2x"] = bool(row["knn_over_cnn"] >= KNN_FACTOR)
            if v == "atloc" and "posenet" in variants:
                b = g.loc[(cond, "posenet")]
                se = np.sqrt(np.nansum([r["median_position_m_sd"] ** 2 / r["seeds"],
                                        b["median_position_m_sd"] ** 2 / b["seeds"]]))
                diff = r["median_position_m"] - b["median_position_m"]
                row["attention_minus_baseline_m"] = diff
                row["difference_in_se"] = diff / se if se > 0 else np.nan
                row["attention"] = ("helps" if diff < -2 * se else "hurts" if diff > 2 * se
                                    else "within the seed spread") if se > 0 else "one seed: undecided"
            rows.append(row)
    return pd.DataFrame(rows)


def goals(gen: pd.DataFrame, ver: pd.DataFrame) -> pd.DataFrame:
    """The issue-10 accuracy goals of the AtLoc-style model, measured."""
    g = gen.set_index(["condition", "method"])
    rows = []
    for cond, stat, bound in GOALS:
        if (cond, "atloc") in g.index:
            value = g.loc[(cond, "atloc"), stat]
            rows.append({"goal": f"AtLoc-style {cond} {stat} <= {bound:g}", "value": value, "bound": bound,
                         "met": bool(value <= bound)})
    for r in ver[ver["condition"] != "iid"].itertuples():
        rows.append({"goal": f"{r.method} {r.condition}: pixel-kNN / CNN median position >= {KNN_FACTOR:g}",
                     "value": r.knn_over_cnn, "bound": KNN_FACTOR, "met": bool(r.beats_pixel_knn_2x)})
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------------- figures
def _broken(values: np.ndarray, breaks: np.ndarray) -> np.ndarray:
    """``values`` with NaN where ``breaks`` is true (so a plotted line is not drawn there)."""
    return np.where(breaks, np.nan, values)


def _landmark_figure(pred: pd.DataFrame, landmark: int, variants: list[str]):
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


def _xy_figure(pred: pd.DataFrame, variant: str, landmarks: np.ndarray):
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


def _train_figure(curves: dict[str, pd.DataFrame]):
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


def _saliency_figure(sal: dict[str, np.ndarray], variants: list[str], frames_landmark: list[int]):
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


def _generalisation_figure(gen: pd.DataFrame, cfg: LocalizerConfig):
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
            ax.bar(x, vals, width, color=STYLE[m], label=_label(m, cfg), alpha=0.85,
                   yerr=np.nan_to_num(sds), capsize=2, error_kw={"lw": 0.8})
        ax.set_xticks(np.arange(len(conds)), [c.replace("_", "\n") for c in conds], fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(f"median error [{unit}] (log)")
        ax.set_xlabel("test condition")
    axes[0].set_title("position")
    axes[1].set_title("heading")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def _novelty_figure(pred: pd.DataFrame, cfg: LocalizerConfig, bins: int = 8):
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
        ax.plot(centre.to_numpy(), med.to_numpy(), "o-", color=STYLE[m], label=_label(m, cfg), ms=4)
    if centre is not None:
        lim = [0, float(pred["novelty_m"].quantile(0.99))]
        ax.plot(lim, lim, ":", color="k", lw=0.8, label="error = novelty")
    ax.set_xlabel("novelty: distance to the nearest training pose [m] (+0.8 m per rad of heading)")
    ax.set_ylabel("median position error [m]")
    ax.set_yscale("log")
    ax.set_title("Error against distance to the training set (all test conditions)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


# ----------------------------------------------------------------------------------- section
def _prose(cfg: LocalizerConfig, timing: dict, gen: pd.DataFrame, ver: pd.DataFrame) -> str:
    schedule = ", cosine decay" if cfg.lr_schedule == "cosine" else ""
    lines = [f"Both localizers are trained on {timing['train_frames']} rendered frames that show their "
             f"landmark (validation {timing['val_frames']}), {len(cfg.seeds)} seed(s) each, with the "
             "Section 3.4 loss "
             f"(alpha, beta, gamma learned from {cfg.loss_init.alpha:g}, {cfg.loss_init.beta:g}, "
             f"{cfg.loss_init.gamma:g}; Adam, learning rate {cfg.learning_rate:g}{schedule}), and scored on "
             f"{timing['test_frames']} test frames in four conditions: held-out sequences of the training "
             "families (iid), trajectory families never trained on, held-out lighting and decor, and the "
             "chapter-3 exploration tour. Beside them: a pixel lookup with no training and the pose oracle "
             "(the nearest training pose: the floor of any lookup of the training set). Numbers are the mean "
             "over seeds, with the standard deviation over seeds. The dissertation's rows come from real "
             "images of its lab and AtLoc's from its own benchmark: Table 3-1 compares methods on different "
             "data, not a re-measurement of the dissertation's model.", ""]
    for r in ver.itertuples():
        name = VARIANTS[r.method][1]
        if not r.beats_pixel_knn:
            lines.append(f"- **{r.condition}: the {name} does not beat the pixel lookup** "
                         f"({r.median_position_m:.3f} m vs {r.pixel_knn_median_position_m:.3f} m median).")
        elif not r.beats_pixel_knn_2x and r.condition != "iid":
            lines.append(f"- {r.condition}: the {name} beats the pixel lookup by less than {KNN_FACTOR:g}x "
                         f"({r.median_position_m:.3f} m vs {r.pixel_knn_median_position_m:.3f} m).")
    for r in ver[ver["method"] == "atloc"].itertuples():
        if hasattr(r, "attention"):
            lines.append(f"- {r.condition}: attention {r.attention} (AtLoc-style minus PoseNet-style "
                         f"median position {r.attention_minus_baseline_m:+.3f} m, {r.difference_in_se:+.1f} "
                         "standard errors over seeds).")
    return "\n".join(lines)


def report(cfg: LocalizerConfig, artifact: Path, paper: dict[str, Any]) -> Section:
    variants = list(cfg.variants)
    gen = read_csv(artifact / "generalisation.csv")
    pred = read_parquet(artifact / "predictions.parquet")
    timing = read_json(artifact / "timing.json")
    sal = load_npz(artifact / "saliency.npz")
    per_landmark = read_csv(artifact / "per_landmark.csv")
    curves = {f"{v}_seed{s}": read_csv(artifact / f"curves_{v}_seed{s}.csv") for v, s in cfg.runs()}
    landmarks = np.asarray(read_json(artifact / "checkpoints.json")["landmarks"], float)
    t31 = table_3_1(gen, paper, cfg)
    ver = verdicts(gen, variants)
    goal = goals(gen, ver)
    g = gen.set_index(["condition", "method"])
    cited = paper["ch3"]["table_3_1"]["dissertation"]
    pvo = []
    if ("iid", "atloc") in g.index:
        pvo = [{"quantity": "Table 3-1: median position error (m), AtLoc-style (iid)",
                "paper": cited["median_position_m"], "ours": g.loc[("iid", "atloc"), "median_position_m"],
                "kind": "measured"},
               {"quantity": "Table 3-1: median orientation error (deg), AtLoc-style (iid)",
                "paper": cited["median_orientation_deg"],
                "ours": g.loc[("iid", "atloc"), "median_orientation_deg"], "kind": "measured"}]
    first = {v: min(cfg.seeds) for v in variants}
    shown = pred[(pred["condition"] == "iid") & (pred["family"] == "circle")
                 & pred["method"].isin(variants) & (pred["seed"] == pred["method"].map(first))]
    figures = {"fig_3_2a": _xy_figure(shown, variants[0], landmarks)}
    lm_ids = sorted(int(j) for j in shown["landmark"].unique())
    for name, j in zip(FIGURES, lm_ids):
        figures[name] = _landmark_figure(shown, j, variants)
    figures["fig_3_train"] = _train_figure(curves)
    by_frame = pred.drop_duplicates("frame").set_index("frame")
    frame_lm = by_frame.loc[sal["frames"], "landmark"].astype(int).tolist()
    figures["fig_3_attention"] = _saliency_figure(sal, variants, frame_lm)
    figures["fig_3_generalisation"] = _generalisation_figure(gen, cfg)
    figures["fig_3_error_vs_novelty"] = _novelty_figure(pred, cfg)
    summary: dict[str, Any] = {f"{r.condition}_{r.method}_{q}": float(getattr(r, q)) for r in gen.itertuples()
                               for q in ("median_position_m", "median_orientation_deg")}
    summary["goals_met"] = int(goal["met"].sum())
    summary["goals"] = len(goal)
    captions = {
        "table_3_1": "Median test errors: the dissertation's two rows (as printed) beside ours on the iid "
                     "condition (mean over seeds; _sd: standard deviation over seeds) and the two baselines.",
        "localizer_generalisation": "Per test condition and method: error statistics, mean over seeds "
                                    "(_sd: standard deviation over seeds); wrong_landmark_rate: the "
                                    "prediction lies closer to another landmark.",
        "localizer_verdicts": "Does each CNN beat the pixel lookup (ratio of medians), and does attention "
                              "help beyond the seed spread (difference in standard errors over seeds)?",
        "localizer_goals": "The issue-10 goals of the AtLoc-style model, measured.",
        "localizer_per_landmark": "iid errors per landmark (0-based) and method, mean over seeds.",
        "fig_3_2a": f"{VARIANTS[variants[0]][1]} position estimates vs ground truth, iid circles "
                    "(cf. Fig. 3-2a).",
        "fig_3_train": "Training: the Sec. 3.4 loss (train and validation) and the learned alpha, beta, "
                       "gamma, every seed.",
        "fig_3_attention": "Gradient saliency |d ||head outputs||_1 / d pixel| (max over colour, Gaussian "
                           "smoothed, sigma 2 px) on one iid frame per landmark, over the grey frame.",
        "fig_3_generalisation": "Median position and heading errors per condition and method (bars: mean "
                                "over seeds, whiskers: one standard deviation over seeds; log scale).",
        "fig_3_error_vs_novelty": "Median position error against distance to the nearest training pose "
                                  "(binned by quantiles; CNN seeds pooled).",
    }
    for name, j in zip(FIGURES, lm_ids):
        captions[name] = (f"Landmark {j + 1}: x, y, heading estimated vs true over time "
                          "(cf. Figs. 3-2b to 3-4b).")
    return Section(chapter=3, order=2, title="Camera localization (Section 3.4, Table 3-1)",
                   markdown=_prose(cfg, timing, gen, ver),
                   tables={"table_3_1": t31, "localizer_generalisation": generalisation_table(gen),
                           "localizer_verdicts": ver, "localizer_goals": goal,
                           "localizer_per_landmark": per_landmark},
                   figures=figures, captions=captions,
                   paper_vs_ours=pd.DataFrame(pvo, columns=["quantity", "paper", "ours", "kind"]),
                   summary=summary, deviations=("ch3_localizer.md",))
