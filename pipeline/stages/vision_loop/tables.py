"""Stage ``vision_loop``: the result tables, from the batch's events, per-row statistics
and measurement log (pure pandas/numpy; written by ``compute.run``).

``ch3_vision_loop``: one row per combination (variant x estimator, checkpoints pooled);
``ch3_vision_budget``: the error budget eps* of each interval of the tour (ours,
docs/deviations/ch3.md) with each combination's in-loop error beside it.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.sim import bounds_ch3 as bnd
from pipeline.stages.nonholonomic.compute import HOLD_TOL, draw_ratios
from pipeline.stages.vision_loop.measure import Combo

# the bounds judged per draw: name in draw_ratios -> equation
BOUNDS = {"dwell_3_72": "(3-72)", "dwell_3_78": "(3-78)", "e_3_54": "(3-54)", "ehat_3_63": "(3-63)",
          "etilde_3_76": "(3-76)", "e_3_77": "(3-77)"}


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


def interval_ordinals(events: pd.DataFrame, t_end: float) -> pd.DataFrame:
    """``events`` sorted by row and time, with each switch's interval: ``kind`` (feedback after
    an arrival, loss after a departure), its ordinal within the row, duration and whether
    it closed before the horizon."""
    ev = events.sort_values(["draw", "t"]).reset_index(drop=True)
    nxt = ev.groupby("draw")["t"].shift(-1)
    ev["closed"] = nxt.notna()
    ev["duration"] = nxt.fillna(t_end) - ev["t"]
    ev["kind"] = np.where(ev["arrival"], "feedback", "loss")
    ev["ordinal"] = ev.groupby(["draw", "kind"]).cumcount() + 1
    return ev


def budget_table(ev: pd.DataFrame, rows: np.ndarray, h: float, bp: bnd.BoundParams) -> pd.DataFrame:
    """eps* per closed interval of ``rows`` (the reference combination): the largest
    measurement error for which its dwell condition still holds over the observed duration
    ((3-78): ``||e(t_i^u)|| <= e_T``; (3-72): ``||e(t_{i+1}^a)|| <= e_M``), min over the draws."""
    sel = ev[ev["draw"].isin(rows) & ev["closed"]].copy()
    arr = sel["arrival"].to_numpy()
    room = np.where(arr, bnd.arrival_budget(sel["rho_sq"].to_numpy(), sel["duration"].to_numpy(), bp),
                    bnd.departure_budget(sel["rho_sq"].to_numpy(), sel["duration"].to_numpy(), bp))
    sel["etilde_budget"] = room
    sel["eps_star"] = bnd.measurement_budget(room, h, bp)
    out = (sel.groupby(["kind", "ordinal"], sort=False)
           .agg(region=("region", lambda r: int(r.mode().iloc[0]) + 1), t_start_s=("t", "median"),
                duration_s=("duration", "median"), etilde_budget=("etilde_budget", "min"),
                eps_star=("eps_star", "min"), draws=("draw", "size"))
           .reset_index().sort_values("t_start_s", kind="stable").reset_index(drop=True))
    out["interval"] = [f"feedback {o} (region {r})" if k == "feedback" else f"loss of feedback {o}"
                       for k, o, r in zip(out["kind"], out["ordinal"], out["region"])]
    out["equation"] = np.where(out["kind"] == "feedback", "(3-78)/(3-79) with e~", "(3-72)/(3-77) with e~")
    return out


def in_loop_errors(ev: pd.DataFrame, meas: pd.DataFrame, every: int) -> pd.DataFrame:
    """Per row and interval: the largest ||e~|| left by a correction in a feedback interval,
    and ||e~(t_i^u)|| starting a loss interval (what the budget bounds)."""
    post = meas[meas["used"]]
    parts = []
    arrivals = ev[ev["arrival"]]
    for row, group in post.groupby("row", sort=False):
        a = arrivals[arrivals["draw"] == row]
        k = np.searchsorted(a["step"].to_numpy(), group["instant"].to_numpy() * every, side="right")
        parts.append(pd.DataFrame({"draw": row, "kind": "feedback", "ordinal": a["ordinal"].to_numpy()[k - 1],
                                   "error": group["post"].to_numpy()}))
    loss = ev[~ev["arrival"]]
    parts.append(pd.DataFrame({"draw": loss["draw"], "kind": "loss", "ordinal": loss["ordinal"],
                               "error": loss["etilde"]}))
    both = pd.concat(parts, ignore_index=True)
    return both.groupby(["draw", "kind", "ordinal"], as_index=False)["error"].max()


def lost(per_draw: pd.DataFrame, e_M: float) -> np.ndarray:
    """Draws that left the world (frozen at the walls) or lost the tour (||e|| above e_M)."""
    return ((per_draw["lost_step"] >= 0) | (per_draw["e_max"] > e_M)).to_numpy()


def loop_table(combos: list[Combo], draws: int, ev: pd.DataFrame, per_row: pd.DataFrame, meas: pd.DataFrame,
               t_end: float, steps: int, bp: bnd.BoundParams, eps_star: float) -> pd.DataFrame:
    """ch3_vision_loop: per combination, tracking, estimation, measurement and bound figures
    over its draws (violations count draws breaking a bound; not certifiable: draws with an
    interval whose dwell bound does not exist)."""
    ratios = draw_ratios(ev, per_row, len(per_row), t_end, bp)
    rows = []
    for c, combo in enumerate(combos):
        r = slice(c * draws, (c + 1) * draws)
        pr = per_row.iloc[r]
        m = meas[meas["row"].between(c * draws, (c + 1) * draws - 1)]
        used = m[m["used"]]
        rmse = np.sqrt(pr["e_sq_sum"].to_numpy() / (steps + 1))
        row = {"variant": combo.variant, "estimator": combo.estimator, "checkpoints": combo.checkpoint,
               "seeds": 1, "draws": draws, "rmse_e": float(rmse.mean()), "rmse_e_sd": float(rmse.std()),
               "max_e": float(pr["e_max"].max()), "max_etilde": float(pr["etilde_max"].max()),
               "post_reset_etilde_p50": _pct(used["post"].to_numpy(), 50),
               "post_reset_etilde_p90": _pct(used["post"].to_numpy(), 90),
               "post_reset_etilde_max": float(used["post"].max()) if len(used) else float("nan"),
               "measurement_error_p50": _pct(m["error"].to_numpy(), 50),
               "measurement_error_p90": _pct(m["error"].to_numpy(), 90),
               "measurement_error_max": float(m["error"].max()) if len(m) else float("nan"),
               "median_position_m": _pct(m["error_xy"].to_numpy(), 50),
               "median_orientation_deg": float(np.degrees(_pct(m["error_theta"].to_numpy(), 50))),
               "measurements_used": len(used) / draws, "measurements_rejected": (len(m) - len(used)) / draws,
               "feedback_fraction": float((pr["fb_steps"] / (steps + 1)).mean())}
        worst = 0.0
        for name, eq in BOUNDS.items():
            ratio, ok = ratios[name][0][r], ratios[name][1][r]
            row[f"violations_{eq}"] = int((ratio[ok] > 1 + HOLD_TOL).sum())
            if name.startswith("dwell"):
                row[f"not_certifiable_{eq}"] = int((~ok).sum())
            worst = max(worst, float(ratio[ok].max(initial=0.0)))
        row["worst_ratio"] = worst
        row["lost_draws"] = int(lost(pr, bp.e_M).sum())
        row["eps_star"] = eps_star
        row["within_budget"] = bool(row["post_reset_etilde_p90"] <= eps_star)
        rows.append(row)
    table = seed_means(pd.DataFrame(rows))
    truth = table[table["variant"] == "truth"].set_index("estimator")["rmse_e"]
    table["rmse_vs_truth"] = [r / truth[e] if e in truth else float("nan")
                              for r, e in zip(table["rmse_e"], table["estimator"])]
    return table


MEAN_ROW = "mean over seeds"   # the ``checkpoints`` value of a variant x estimator's mean row
SPREAD = ("rmse_e", "max_e", "post_reset_etilde_p90", "measurement_error_p50", "worst_ratio")


def seed_means(table: pd.DataFrame) -> pd.DataFrame:
    """``table`` plus, for each variant x estimator run with several checkpoints (seeds), a row
    ``checkpoints = "mean over seeds"`` with the mean of every number, the seeds count and the
    spread across seeds (``<column>_sd``) of the headline columns."""
    extra = []
    for _, group in table.groupby(["variant", "estimator"], sort=False):
        if len(group) < 2:
            continue
        mean = group.mean(numeric_only=True)
        row = {**group.iloc[0].to_dict(), **mean.to_dict(), "checkpoints": MEAN_ROW,
               "seeds": len(group), "draws": int(group["draws"].sum()),
               "within_budget": bool(group["within_budget"].all())}
        row.update({f"{c}_sd": float(group[c].std()) for c in SPREAD})
        extra.append(row)
    return pd.concat([table, pd.DataFrame(extra)], ignore_index=True) if extra else table
