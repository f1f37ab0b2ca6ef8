"""Stage ``nonholonomic``, presentation side: the chapter-3 simulation's report section
(dwell-time and error-bound tables, Monte Carlo, theory audit, figures)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import plotting
from pipeline.artifacts import load_npz, read_json, read_parquet
from pipeline.sim import bounds_ch3 as bnd
from pipeline.sim.tour import region_membership
from pipeline.sim.unicycle import circle_errors
from pipeline.stage import Section
from pipeline.stages.nonholonomic.compute import (
    HOLD_TOL,
    MC_LABELS,
    NOT_CERTIFIABLE,
    draw_ratios,
    dwell_table,
    montecarlo_table,
)
from pipeline.stages.nonholonomic.params import bound_params
from pipeline.stages.nonholonomic.schema import NonholonomicConfig, SwitchedLoopConfig


def error_rows(
    trace: dict[str, np.ndarray], q_d: np.ndarray, t: np.ndarray, events: pd.DataFrame, bp: bnd.BoundParams
) -> pd.DataFrame:
    """Each theorem's bound against the recorded draw (bound at the worst ratio's time)."""
    q, qh, fb = trace["q"], trace["q_hat"], trace["phi"]
    e = np.linalg.norm(q - q_d, axis=1)
    eh = np.linalg.norm(qh - q_d, axis=1)
    et = np.linalg.norm(q - qh, axis=1)
    moved = np.ones(len(t), dtype=bool)
    moved[events["step"].to_numpy(int)] = False  # (3-59), (3-68) are equalities at the switch
    rows = []
    for quantity, eq, obs, bound, on in (
        ("||rho_e|| while phi = a", "(3-59)", trace["rho"], trace["bound_rho"], fb & moved),
        ("||rho_e^|| while phi = u", "(3-68)", trace["rho"], trace["bound_rho"], ~fb & moved),
        ("||e|| while phi = a", "(3-54)", e, trace["bound_e"], fb),
        ("||e^|| while phi = u", "(3-63)", eh, trace["bound_ehat"], ~fb),
        ("||e~|| while phi = u", "(3-76)", et, trace["bound_etilde"], ~fb),
        (
            "||e|| while phi = u",
            "(3-77) = (3-63) + (3-76)",
            e,
            trace["bound_ehat"] + trace["bound_etilde"],
            ~fb,
        ),
    ):
        if not on.any():
            continue
        ratio = np.where(on & (bound > 0), obs / np.where(bound > 0, bound, 1.0), 0.0)
        k = int(np.flatnonzero(on)[ratio[on].argmax()])
        rows.append(
            {
                "quantity": quantity,
                "equation": eq,
                "bound": float(bound[k]),
                "observed_max": float(obs[on].max()),
                "holds": bool(ratio.max() <= 1.0 + HOLD_TOL),
                "observed_at_worst": float(obs[k]),
                "worst_ratio": float(ratio.max()),
                "t_worst_s": float(t[k]),
            }
        )
    arr, dep = events[events["arrival"] & (events["t"] > 0)], events[~events["arrival"]]
    for quantity, eq, sel, bound in (
        ("||e(t_i^a)|| at arrivals", "(3-72)/(3-77): e_M", arr, bp.e_M),
        ("||e(t_i^u)|| at departures", "(3-78)/(3-79): e_T", dep, bp.e_T),
    ):
        if len(sel):
            m = float(sel["e_norm"].max())
            rows.append(
                {
                    "quantity": quantity,
                    "equation": eq,
                    "bound": bound,
                    "observed_max": m,
                    "holds": m <= bound,
                    "observed_at_worst": m,
                    "worst_ratio": m / bound,
                    "t_worst_s": float(sel["t"].iloc[int(sel["e_norm"].argmax())]),
                }
            )
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- report
def audit_rows(
    cfg: NonholonomicConfig, trace: dict[str, np.ndarray], per_draw: pd.DataFrame, dwell: pd.DataFrame
) -> pd.DataFrame:
    """Every precondition of Theorems 3.1-3.4 on the parameters and the run actually used."""
    bp, d = bound_params(cfg), cfg.disturbance
    centers = np.asarray(cfg.landmarks, float)
    gaps = np.linalg.norm(centers[:, None] - centers[None], axis=-1)[np.triu_indices(len(centers), 1)]
    min_gap = float(gaps.min()) if gaps.size else float("inf")
    q0 = trace["q"][0]
    start_in, _ = region_membership(q0[0], q0[1], centers, cfg.region_radius)
    broken = dwell[dwell["status"] == "violated"]
    uncert = dwell[dwell["status"] == NOT_CERTIFIABLE]
    loss_bad = broken[broken["equation"].str.startswith("(3-72)")]
    fb_bad = broken[broken["equation"].str.startswith("(3-78)")]

    def listing(rows: pd.DataFrame) -> str:
        return "; ".join(rows["interval"]) if len(rows) else ""

    rows = [
        (
            "d-bar_4 > d-bar_1 + d-bar_2",
            "Assumption 3.1, (3-48)",
            d.dbar4,
            f"> {d.dbar[0] + d.dbar[1]:g}",
            d.dbar4 > d.dbar[0] + d.dbar[1],
            "",
        ),
        (
            "max ||d|| bound over draws <= d-bar",
            "Assumption 3.1",
            float(trace["d_bound"].max()),
            f"<= {bp.dbar:.4g}",
            float(trace["d_bound"].max()) <= bp.dbar + 1e-12,
            "sum-of-sinusoids, per-axis bounds",
        ),
        (
            "q(t_0) in a feedback region",
            "Assumption 3.3",
            float(np.hypot(*(q0[:2] - centers[0]))),
            "inside F_j",
            bool(start_in),
            "",
        ),
        (
            "regions disjoint: min centre distance",
            "Assumption 3.4",
            min_gap,
            f"> {2 * cfg.region_radius:g} m",
            min_gap > 2 * cfg.region_radius,
            "",
        ),
        (
            "max ||v_d||, ||v_d'||",
            "Assumption 3.5",
            float(np.linalg.norm(trace["v_d"], axis=1).max()),
            "finite",
            bool(np.isfinite(trace["v_d"]).all() and np.isfinite(trace["dv_d"]).all()),
            f"||v_d'|| <= {float(np.linalg.norm(trace['dv_d'], axis=1).max()):.3g}",
        ),
        (
            "max |v_1| while phi = u (all draws)",
            "Assumption 3.6, (3-74)",
            float(per_draw["v1_max_u"].max()),
            f"<= c = {bp.c:g}",
            float(per_draw["v1_max_u"].max()) <= bp.c,
            "c enters lambda_u = 2c + 1",
        ),
        (
            "max | ||z_d|| - delta_d | (all draws)",
            "(3-40)/(3-41)",
            float(per_draw["zd_norm_dev"].max()),
            "<= 1e-4",
            float(per_draw["zd_norm_dev"].max()) <= 1e-4,
            "RK4 integration tolerance",
        ),
        (
            "projection weight (all draws)",
            "(3-11), (3-52)",
            float(per_draw["proj_max"].max()),
            "= 0 (inactive)",
            float(per_draw["proj_max"].max()) == 0.0,
            "Theorem 3.2 assumes q^' = S(q^)v",
        ),
        (
            "steps with q outside the projection set",
            "(3-76)",
            float(per_draw["outside_box_steps"].max()),
            "= 0",
            int(per_draw["outside_box_steps"].max()) == 0,
            "keeps e~^T(S(q)v - proj) <= c ||e~||^2",
        ),
        (
            "e_T > sqrt(3)(sqrt(beta_1) + beta_3)",
            "Theorem 3.4, (3-78)",
            bp.e_T,
            f"> {bp.ultimate_ball:.4g}",
            bp.e_T > bp.ultimate_ball,
            "else (3-78) is not certifiable",
        ),
        ("e_M > e_T", "Theorem 3.3", bp.e_M, f"> {bp.e_T:g}", bp.e_M > bp.e_T, ""),
        (
            "loss-of-feedback intervals breaking (3-72)",
            "(3-72)",
            float(len(loss_bad)),
            "= 0",
            len(loss_bad) == 0,
            listing(loss_bad),
        ),
        (
            "feedback intervals breaking (3-78)",
            "(3-78)",
            float(len(fb_bad)),
            "= 0",
            len(fb_bad) == 0,
            listing(fb_bad),
        ),
        (
            "intervals whose dwell bound is not certifiable",
            "(3-72), (3-78)",
            float(len(uncert)),
            "= 0",
            len(uncert) == 0,
            listing(uncert),
        ),
    ]
    return pd.DataFrame(
        [dict(zip(("check", "equation", "value", "requirement", "holds", "note"), r)) for r in rows]
    )


def draw_regions(ax, cfg: SwitchedLoopConfig) -> None:
    """The feedback discs F_j and their landmarks, numbered from 1."""
    th = np.linspace(0, 2 * np.pi, 200)
    for j, (x, y) in enumerate(cfg.landmarks):
        ax.fill(
            x + cfg.region_radius * np.cos(th),
            y + cfg.region_radius * np.sin(th),
            color="tab:green",
            alpha=0.15,
            label="feedback region $\\mathcal{F}_j$" if j == 0 else None,
        )
        ax.plot(x, y, "ks", ms=4, label="landmark" if j == 0 else None)
        ax.annotate(f"{j + 1}", (x, y), xytext=(5, 5), textcoords="offset points", fontsize=8)


def fig_traj(cfg: SwitchedLoopConfig, tr: dict[str, np.ndarray]):
    fig, ax = plotting.figure(size=(7.0, 4.2))
    draw_regions(ax, cfg)
    ax.plot(tr["q_d"][:, 0], tr["q_d"][:, 1], "k--", lw=1.0, label="desired $q_d$")
    ax.plot(tr["q"][:, 0], tr["q"][:, 1], "tab:blue", lw=1.2, label="actual $q$")
    qh = np.where(tr["phi"][:, None], np.nan, tr["q_hat"])
    ax.plot(qh[:, 0], qh[:, 1], color="tab:red", lw=1.0, ls=":", label="estimate $\\hat q$ ($\\phi = u$)")
    ax.plot(*tr["q"][0, :2], "o", color="tab:blue", ms=5, label="start")
    ax.set_aspect("equal")
    lo, hi = np.min(cfg.landmarks, axis=0), np.max(cfg.landmarks, axis=0)
    ax.set_xlim(lo[0] - 1.2, hi[0] + 1.2)
    ax.set_ylim(lo[1] - 1.0, hi[1] + 2.0)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Exploration with intermittent feedback (draw 0)")
    ax.legend(fontsize=7, loc="upper center", ncols=3)
    return fig


def fig_errors(tr: dict[str, np.ndarray], switches: np.ndarray):
    t, q, qh, qd = tr["t"], tr["q"], tr["q_hat"], tr["q_d"]
    fig, axes = plotting.figure(3, 1, size=(9.0, 6.5), sharex=True)
    panels = (
        (
            np.linalg.norm(q - qd, axis=1),
            "$\\|e\\|$",
            tr["bound_e"],
            "(3-54), $\\phi = a$",
            tr["bound_ehat"] + tr["bound_etilde"],
            "(3-63) + (3-76), $\\phi = u$",
        ),
        (np.linalg.norm(qh - qd, axis=1), "$\\|\\hat e\\|$", tr["bound_ehat"], "(3-63)", None, None),
        (np.linalg.norm(q - qh, axis=1), "$\\|\\tilde e\\|$", tr["bound_etilde"], "(3-76)", None, None),
    )
    for ax, (obs, name, b1, l1, b2, l2) in zip(axes, panels):
        ax.plot(t, obs, "tab:blue", lw=1.0, label=name)
        ax.plot(t, b1, "tab:red", lw=1.0, label=f"bound {l1}")
        if b2 is not None:
            ax.plot(t, b2, "tab:orange", lw=1.0, label=f"bound {l2}")
        plotting.event_lines(ax, switches, color="0.4", label="switch")
        ax.set_yscale("log")
        ax.set_ylabel(f"{name} (m, rad)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("Errors and their bounds (draw 0)")
    return fig


def fig_montecarlo(ratios: dict[str, tuple[np.ndarray, np.ndarray]]):
    fig, axes = plotting.figure(2, 5, size=(13.5, 5.0))
    for ax, (name, (quantity, eq)) in zip(axes.ravel(), MC_LABELS.items()):
        r, ok = ratios[name]
        v = r[ok]
        if v.size:
            bins = np.linspace(0.0, max(1.05, 1.05 * float(v.max())), 85)
            ax.hist(v, bins=bins, color="tab:blue", alpha=0.8)
        ax.axvline(1.0, color="tab:red", ls="--", lw=1.0, label="bound")
        ax.set_title(f"{eq}", fontsize=8)
        ax.set_xlabel(quantity, fontsize=7)
        ax.set_ylabel("draws")
        ax.set_xlim(left=0)
    axes[0, 0].legend(fontsize=7)
    return fig


def circle_table(cfg: NonholonomicConfig, c: dict[str, np.ndarray]) -> pd.DataFrame:
    err = circle_errors(c["q"], c["q_d"])
    pos = np.hypot(err[:, 0], err[:, 1])
    tail = c["t"] >= cfg.circle.settle_s
    rows = [
        ("max position error after settle_s", float(pos[tail].max()), cfg.circle.tolerance_m),
        ("max |heading error| after settle_s", float(np.abs(err[tail, 2]).max()), np.nan),
        ("initial position error", float(pos[0]), np.nan),
    ]
    return pd.DataFrame(
        [
            {
                "quantity": n,
                "value": v,
                "tolerance": "" if np.isnan(tol) else tol,
                "holds": bool(v <= tol) if not np.isnan(tol) else True,
            }
            for n, v, tol in rows
        ]
    )


def fig_circle(cfg: NonholonomicConfig, c: dict[str, np.ndarray]):
    fig, (ax, ax_e) = plotting.figure(1, 2, size=(10.0, 4.0))
    draw_regions(ax, cfg)
    ax.plot(c["q_d"][:, 0], c["q_d"][:, 1], "k--", lw=1.0, label="desired circle")
    ax.plot(c["q"][:, 0], c["q"][:, 1], "tab:blue", lw=1.0, label="actual (3-80)")
    m = c["center"]
    ax.set_xlim(m[0] - 1.5, m[0] + 1.5)
    ax.set_ylim(m[1] - 1.5, m[1] + 1.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="upper right")
    err = circle_errors(c["q"], c["q_d"])
    ax_e.plot(c["t"], np.hypot(err[:, 0], err[:, 1]), label="position error (m)")
    ax_e.plot(c["t"], np.abs(err[:, 2]), label="|heading error| (rad)")
    ax_e.axhline(cfg.circle.tolerance_m, color="tab:red", ls="--", lw=0.8, label="tolerance")
    ax_e.set_yscale("log")
    ax_e.set_xlabel("t (s)")
    ax_e.set_ylabel("error")
    ax_e.legend(fontsize=7)
    ax_e.set_title(
        f"(3-80), k1 = {cfg.circle.k1:g}, k2 = {cfg.circle.k2:g}, r = {cfg.circle.r:g} m, "
        f"f = {cfg.circle.f:g} Hz",
        fontsize=8,
    )
    return fig


def report(cfg: NonholonomicConfig, artifact_dir: Path, paper: dict) -> Section:
    tr = load_npz(artifact_dir / "trace.npz")
    events = read_parquet(artifact_dir / "events.parquet")
    per_draw = read_parquet(artifact_dir / "draws.parquet")
    metrics = read_json(artifact_dir / "metrics.json")
    bp = bound_params(cfg)
    t_end = float(tr["t"][-1])
    ev0 = events[events["draw"] == 0]
    dwell = dwell_table(ev0, t_end)
    errors = error_rows(tr, tr["q_d"], tr["t"], ev0, bp)
    ratios = draw_ratios(events, per_draw, cfg.montecarlo.draws, t_end, bp)
    sec = Section(
        chapter=3,
        title="Nonholonomic exploration with intermittent feedback (simulation)",
        deviations=("ch3.md",),
    )
    sec.tables = {
        "ch3_dwell_times": dwell,
        "ch3_error_bounds": errors,
        "ch3_montecarlo": montecarlo_table(ratios),
    }
    switches = ev0["t"].to_numpy()[1:]
    sec.figures = {
        "fig_3_sim_traj": fig_traj(cfg, tr),
        "fig_3_sim_errors": fig_errors(tr, switches),
        "fig_3_montecarlo": fig_montecarlo(ratios),
    }
    sec.audit = audit_rows(cfg, tr, per_draw, dwell)
    ch3 = paper.get("ch3", {})
    pvo = []
    if cfg.circle.enabled:
        circ = load_npz(artifact_dir / "circle.npz")
        sec.tables["ch3_circle_tracking"] = circle_table(cfg, circ)
        sec.figures["fig_3_circle"] = fig_circle(cfg, circ)
        circle_paper = ch3.get("circle", {})
        gains = ch3.get("controller_3_80", {})
        pvo = [
            ("(3-80) k_1", gains.get("k1"), cfg.circle.k1),
            ("(3-80) k_2", gains.get("k2"), cfg.circle.k2),
            ("(3-80) circle radius r (m)", circle_paper.get("r"), cfg.circle.r),
            ("(3-80) circle frequency f (Hz)", circle_paper.get("f"), cfg.circle.f),
        ]
    pvo.append(("feedback region radius (m)", ch3.get("feedback_region_radius"), cfg.region_radius))
    sec.paper_vs_ours = pd.DataFrame(
        [{"quantity": q, "paper": p, "ours": o} for q, p, o in pvo if p is not None]
    )
    closed = dwell[dwell["status"] != "open at end"]
    sec.summary = {
        **{k: v for k, v in metrics.items() if k not in ("wall_s", "realtime_factor_batch")},  # deterministic
        "ultimate_ball_3_54": bp.ultimate_ball,
        "lambda_u": bp.lambda_u,
        "dwell_rows": int(len(dwell)),
        "dwell_violated": int((closed["status"] == "violated").sum()),
    }
    sec.captions = {
        "ch3_dwell_times": "Draw 0: each feedback interval against its (3-78) minimum and each loss of "
        "feedback against its (3-72) maximum (computed at the interval's start).",
        "ch3_error_bounds": "Draw 0: each theorem's bound against the observed maximum; the bounds vary in "
        "time, so `bound` and `observed_at_worst` are taken at `t_worst_s`, where "
        "observed/bound is largest (`holds` means observed <= bound at every step).",
        "ch3_montecarlo": f"{cfg.montecarlo.draws} disturbance draws in one vectorised batch: "
        "distribution of the per-draw worst observed/bound (<= 1 means the bound holds).",
        "fig_3_sim_traj": "Regions, desired and actual paths, dead-reckoned estimate between regions.",
        "fig_3_sim_errors": "Error norms with the bounds of Theorems 3.1-3.3; dashed lines are switches.",
        "fig_3_montecarlo": "Per-draw worst observed/bound for each bound; the dashed line is the bound.",
        "ch3_circle_tracking": "(3-80) circle tracking about one landmark under the same disturbance class.",
        "fig_3_circle": "(3-80) circle tracking: path and errors.",
    }
    n_closed = len(closed)

    def tight(name: str) -> str:
        r, ok = ratios[name]
        return f"{r[ok].max():.3g}" if ok.any() else NOT_CERTIFIABLE

    sec.markdown = (
        "The dissertation proves the chapter-3 controller but only reports hardware; here the unicycle "
        "(3-1) explores the five feedback regions of Section 3.4 with the Section 3.2 controller, the "
        "predictor (3-11) between regions and the reset map on arrival, and every bound of Theorems "
        f"3.1-3.4 is evaluated along the run. Draw 0 has {n_closed} judged intervals, "
        f"{int((closed['status'] == 'violated').sum())} of which break their dwell-time condition; "
        f"across {cfg.montecarlo.draws} draws the worst observed/bound ratio of the error and dwell-time "
        "bounds is "
        f"{metrics['worst_ratio']:.3g}. The Lyapunov-level bounds are nearly attained (worst "
        f"||rho||/bound: (3-59) {tight('rho_3_59')}, (3-68) {tight('rhohat_3_68')}), while the "
        f"error-level bounds derived from them are loose (worst ||e||/bound (3-54) {tight('e_3_54')}, "
        f"||e^||/bound (3-63) {tight('ehat_3_63')}): the slack comes from converting rho to e through "
        "(3-61)/(3-70) and the sqrt(3) norm step. "
        f"Parameters: lambda_e = {bp.lambda_e:g}, lambda_e^ = {bp.lambda_hat:g}, c = {bp.c:g} "
        f"(lambda_u = {bp.lambda_u:g}), e_M = {bp.e_M:g}, e_T = {bp.e_T:g} (ultimate (3-54) ball "
        f"{bp.ultimate_ball:.3g})."
    )
    return sec


