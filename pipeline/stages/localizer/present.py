"""Report section of stage ``localizer``: Table 3-1, the generalisation table, the verdicts
(does a CNN beat the pixel lookup; does attention help beyond the seed spread) and the
figures (Figures 3-2 to 3-4, training curves, saliency, generalisation, error vs novelty)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.artifacts import load_npz, read_csv, read_json, read_parquet
from pipeline.stage import Section
from pipeline.stages.localizer.figures import (
    CONDITION_ORDER,
    METHOD_ORDER,
    generalisation_figure,
    landmark_figure,
    method_label,
    novelty_figure,
    saliency_figure,
    train_figure,
    xy_figure,
)
from pipeline.stages.localizer.schema import VARIANTS, LocalizerConfig
from pipeline.vision import evaluation as ev

FIGURES = ("fig_3_2b", "fig_3_3a", "fig_3_3b", "fig_3_4a", "fig_3_4b")   # landmarks 1..5
KNN_FACTOR = 2.0   # issue 10: a CNN should beat the pixel lookup by this factor off iid
T31 = ("method", "source", "median_position_m", "median_orientation_deg", "mean_position_m",
       "mean_orientation_deg", "condition", "seeds", "median_position_m_sd", "median_orientation_deg_sd",
       "kind")
GOALS = tuple((c, stat, bound) for c in ("held_out_trajectory", "tour")   # issue 10, AtLoc-style
              for stat, bound in (("median_position_m", 0.10), ("median_orientation_deg", 3.0),
                                  ("p90_position_m", 0.30), ("wrong_landmark_rate", 0.01))) + (
    ("held_out_appearance", "median_position_m", 0.15),
    ("held_out_appearance", "median_orientation_deg", 4.0))


def _ordered(table: pd.DataFrame) -> pd.DataFrame:
    rank = {c: i for i, c in enumerate(CONDITION_ORDER)}
    mrank = {m: i for i, m in enumerate(METHOD_ORDER)}
    key = table["condition"].map(lambda c: rank.get(c, len(rank))) * 10 + table["method"].map(mrank)
    return table.assign(_k=key).sort_values("_k", kind="stable").drop(columns="_k").reset_index(drop=True)


def confident_table(pred: pd.DataFrame, checkpoints: list[dict]) -> pd.DataFrame:
    """Per condition and CNN variant, the frames whose landmark confidence reaches their
    checkpoint's val-calibrated threshold (what the vision loop's confidence gate keeps):
    the fraction kept and their error statistics, mean and sd over seeds."""
    need = {(e["variant"], e["seed"]): e["confidence_threshold"] for e in checkpoints
            if "confidence_threshold" in e}
    if "confidence" not in pred or not need:
        return pd.DataFrame()
    cnn = pred[pred["confidence"].notna()]
    by = ["condition", "method", "seed"]
    kept = cnn["confidence"].to_numpy() >= np.array([need.get((m, s), np.inf)
                                                     for m, s in zip(cnn["method"], cnn["seed"])])
    per_seed = cnn.assign(kept_fraction=kept).groupby(by, sort=False)["kept_fraction"].mean().reset_index()
    per_seed = per_seed.merge(ev.error_statistics(cnn[kept], by), on=by, how="left")
    g = per_seed.groupby(["condition", "method"], sort=False)
    cols = ["kept_fraction", "median_position_m", "p90_position_m", "median_orientation_deg",
            "wrong_landmark_rate"]
    out = pd.concat([g[cols].mean(), g[cols].std(ddof=1).add_suffix("_sd")], axis=1)
    out["seeds"] = g.size()
    return _ordered(out.reset_index())


def table_3_1(gen: pd.DataFrame, paper: dict[str, Any], cfg: LocalizerConfig) -> pd.DataFrame:
    """Table 3-1: the dissertation's two results, then ours on the ``iid`` condition (mean and
    spread over seeds; the baselines beside them)."""
    cited = paper["ch3"]["table_3_1"]
    rows = [{"method": "AtLoc (Wang et al. 2020, as cited)", "source": "paper", "kind": "input",
             **cited["AtLoc"]},
            {"method": "Dissertation (tested AtLoc model)", "source": "paper", "kind": "input",
             **cited["dissertation"]}]
    for r in _ordered(gen[gen["condition"] == "iid"]).itertuples():
        rows.append({"method": method_label(r.method, cfg), "source": "ours", "kind": "measured",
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
    book = read_json(artifact / "checkpoints.json")
    confident = confident_table(pred, book["checkpoints"])
    landmarks = np.asarray(book["landmarks"], float)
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
    figures = {"fig_3_2a": xy_figure(shown, variants[0], landmarks)}
    lm_ids = sorted(int(j) for j in shown["landmark"].unique())
    for name, j in zip(FIGURES, lm_ids):
        figures[name] = landmark_figure(shown, j, variants)
    figures["fig_3_train"] = train_figure(curves)
    by_frame = pred.drop_duplicates("frame").set_index("frame")
    frame_lm = by_frame.loc[sal["frames"], "landmark"].astype(int).tolist()
    figures["fig_3_attention"] = saliency_figure(sal, variants, frame_lm)
    figures["fig_3_generalisation"] = generalisation_figure(gen, cfg)
    figures["fig_3_error_vs_novelty"] = novelty_figure(pred, cfg)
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
        "localizer_confident": "Frames whose landmark confidence (the largest mixture weight) reaches the "
                               "threshold calibrated on val (1 % of val frames below it): the fraction "
                               "kept and their errors, mean over seeds; the measurements the vision loop's "
                               "confidence gate keeps.",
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
                           "localizer_per_landmark": per_landmark,
                           **({"localizer_confident": confident} if len(confident) else {})},
                   figures=figures, captions=captions,
                   paper_vs_ours=pd.DataFrame(pvo, columns=["quantity", "paper", "ours", "kind"]),
                   summary=summary, deviations=("ch3_localizer.md",))
