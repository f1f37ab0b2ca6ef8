"""Stage ``nonholonomic``, compute side: build the chapter-3 switched loop from the config,
run its Monte Carlo batch and the (3-80) circle mode, and the dwell-time tables.

The builders (:mod:`.params`: :func:`controller_params`, :func:`bound_params`,
:func:`plant`; here :func:`desired_reference`, :func:`disturbances`), :func:`simulate` and the
table builders
(:func:`dwell_table`, :func:`draw_ratios`, :func:`montecarlo_table`) are also what the
``planner`` and ``vision_loop`` stages call. Artifacts: ``trace.npz`` (draw 0's signals),
``events.parquet`` (every switch of every draw, with its dwell-time bound),
``draws.parquet`` (per-draw worst observed/bound and audit extremes), ``circle.npz``,
``metrics.json``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.artifacts import load_npz
from pipeline.errors import DataError
from pipeline.sim import bounds_ch3 as bnd
from pipeline.sim import nonholonomic as nh
from pipeline.sim.disturbance import SinusoidDisturbance, spawned_disturbance
from pipeline.sim.tour import Reference, region_membership, tour_reference
from pipeline.sim.unicycle import circle_reference, simulate_circle_tracking
from pipeline.stage import StageContext
from pipeline.stages.nonholonomic.params import bound_params, controller_params, plant
from pipeline.stages.nonholonomic.schema import NonholonomicConfig, SwitchedLoopConfig

NOT_CERTIFIABLE = "not certifiable"
HOLD_TOL = 1e-4  # observed/bound may exceed 1 by this much (RK4 error where a bound is an equality)
PLAN = "plan.npz"  # the planner stage's reference (PLANNER_CONTRACT: the fields of Reference)


# ----------------------------------------------------------------------------- build
def desired_reference(cfg: SwitchedLoopConfig, dt: float | None = None, plan: Path | None = None
                      ) -> Reference:
    """The desired trajectory (3-6) on the loop's RK4 half-step grid: the landmark tour of
    ``cfg.reference``, or (``source: planned``) the planner's ``plan`` file."""
    h = (dt or cfg.dt) / 2
    if cfg.reference.source == "planned":
        if plan is None:
            raise ValueError("reference.source = planned needs the planner's plan.npz")
        return planned_reference(plan, h, cfg)
    r = cfg.reference
    return tour_reference(np.asarray(cfg.landmarks, float), order=r.order, pass_offset_m=r.pass_offset_m,
                          speed=r.speed, omega_peak=r.omega_peak, alpha_peak=r.alpha_peak, laps=r.laps,
                          h=h)


def planned_reference(path: Path, h: float, cfg: SwitchedLoopConfig) -> Reference:
    """The planner's Reference (``t, q_d, v_d, dv_d, h``); its step must be the loop's half step
    and its path must start in a feedback region (Assumption 3.3) and visit another."""
    z = load_npz(path)
    missing = [k for k in ("t", "q_d", "v_d", "dv_d", "h") if k not in z]
    if missing:
        raise DataError(f"{path}: lacks {', '.join(missing)}; recompute it with force=[planner]")
    if not np.isclose(float(z["h"]), h, rtol=1e-9, atol=0.0):
        raise DataError(f"{path}: step h = {float(z['h']):g} s, but the loop needs dt / 2 = {h:g} s "
                        "(interpolate nonholonomic.dt into the planner)")
    ref = Reference(t=z["t"], q_d=z["q_d"], v_d=z["v_d"], dv_d=z["dv_d"], h=float(z["h"]))
    inside, _ = region_membership(ref.q_d[:, 0], ref.q_d[:, 1], np.asarray(cfg.landmarks, float),
                                  cfg.region_radius)
    if not inside[0] or np.count_nonzero(np.diff(inside.astype(np.int8)) == 1) == 0:
        raise DataError(f"{path}: the planned path must start in a feedback region and enter another")
    return ref


def disturbances(cfg: SwitchedLoopConfig, draws: int) -> SinusoidDisturbance:
    """Draw n gets its own seed (``seed`` spawned), so draw 0 is the same for any batch size."""
    d = cfg.disturbance
    return spawned_disturbance(np.random.SeedSequence(cfg.seed).spawn(draws), 3, np.asarray(d.dbar, float),
                               terms=d.terms, freq_hz=tuple(d.freq_hz), fill=d.fill)


def simulate(
    cfg: SwitchedLoopConfig,
    draws: int,
    dt: float | None = None,
    record: int | None = 0,
    progress=lambda it: it,
    reference: Reference | None = None,
) -> tuple[Reference, nh.LoopResult, SinusoidDisturbance]:
    """The switched loop for ``draws`` disturbance draws (all starting from the same q(t_0)).

    ``reference`` replaces the config's tour (the planner certifies its plans this way); it
    must be on the grid of step ``(dt or cfg.dt) / 2``.
    """
    ref = reference if reference is not None else desired_reference(cfg, dt)
    dist = disturbances(cfg, draws)
    q0 = np.tile(ref.q_d[0] + np.asarray(cfg.initial_error, float), (draws, 1))
    res = nh.simulate(
        ref, q0, controller_params(cfg), bound_params(cfg), plant(cfg), dist, record=record, progress=progress
    )
    return ref, res, dist


def circle_run(cfg: NonholonomicConfig) -> dict[str, np.ndarray]:
    c = cfg.circle
    center = np.asarray(cfg.landmarks[c.landmark], float)
    t = np.arange(int(round(c.duration_s / c.dt)) + 1) * c.dt
    dist = disturbances(cfg, 1)
    q0 = circle_reference(0.0, center, c.r, c.f)[0] + np.asarray(c.initial_error, float)
    q, q_d, v = simulate_circle_tracking(
        q0, t, center, c.r, c.f, c.k1, c.k2, disturbance=lambda tk: dist(tk)[0]
    )
    return {"t": t, "q": q, "q_d": q_d, "v": v, "center": center}


# ----------------------------------------------------------------------------- tables
def dwell_table(events: pd.DataFrame, t_end: float) -> pd.DataFrame:
    """One row per feedback interval (its (3-78) minimum) and per loss-of-feedback interval
    (its (3-72) maximum) of one draw. ``holds`` is judged on closed intervals; an interval
    still open at the end holds if it already satisfies its condition, else it is open."""
    ev = events.sort_values("t").reset_index(drop=True)
    rows, n_a, n_u = [], 0, 0
    for i, e in ev.iterrows():
        end = float(ev["t"].iloc[i + 1]) if i + 1 < len(ev) else t_end
        closed = i + 1 < len(ev)
        observed = end - float(e["t"])
        if e["arrival"]:
            n_a += 1
            name, eq, ok = (
                f"feedback {n_a} (region {int(e['region']) + 1})",
                "(3-78) min",
                observed > e["bound"],
            )
        else:
            n_u += 1
            name, eq, ok = f"loss of feedback {n_u}", "(3-72) max", observed <= e["bound"]
        cert = bool(e["certifiable"])
        if not cert:
            status = NOT_CERTIFIABLE
        elif closed or (ok if e["arrival"] else not ok):
            status = "holds" if ok else "violated"
        else:
            status = "open at end"
        rows.append(
            {
                "interval": name,
                "equation": eq,
                "start_s": float(e["t"]),
                "end_s": end,
                "bound_s": float(e["bound"]) if cert else NOT_CERTIFIABLE,
                "observed_s": observed,
                "holds": status == "holds" if status != "open at end" else True,
                "status": status,
            }
        )
    return pd.DataFrame(rows)


def draw_ratios(
    events: pd.DataFrame, worst: pd.DataFrame, draws: int, t_end: float, bp: bnd.BoundParams
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-draw worst observed/bound for every bound, with a per-draw certifiable mask.

    Dwell times: (3-72) uses observed/maximum over closed loss-of-feedback intervals;
    (3-78) uses minimum/observed over closed feedback intervals (so <= 1 means it holds).
    A draw is certifiable for a dwell condition when all its intervals' bounds exist.
    """
    out = {name: (worst[name].to_numpy(), np.ones(draws, dtype=bool)) for name in nh.WORST_FIELDS}
    ev = events.sort_values(["draw", "t"]).reset_index(drop=True)
    nxt_t = ev.groupby("draw")["t"].shift(-1)
    closed = nxt_t.notna().to_numpy()
    dur = (nxt_t.fillna(t_end) - ev["t"]).to_numpy()
    arrival = ev["arrival"].to_numpy(bool)
    cert = ev["certifiable"].to_numpy(bool)
    bound = ev["bound"].to_numpy(float)
    draw = ev["draw"].to_numpy(int)
    for name, sel, ratio in (
        ("dwell_3_72", ~arrival, np.divide(dur, bound, out=np.full(len(dur), np.inf), where=bound > 0)),
        ("dwell_3_78", arrival, np.where(cert, bound, 0.0) / np.maximum(dur, 1e-12)),
    ):
        r = np.zeros(draws)
        ok = np.ones(draws, dtype=bool)
        use = sel & closed & cert
        np.maximum.at(r, draw[use], ratio[use])
        np.logical_and.at(ok, draw[sel & ~cert], False)
        out[name] = (r, ok)
    for name, sel, lim in (
        ("e_at_arrival", arrival & (ev["t"].to_numpy() > 0), bp.e_M),
        ("e_at_departure", ~arrival, bp.e_T),
    ):
        r = np.zeros(draws)
        np.maximum.at(r, draw[sel], ev["e_norm"].to_numpy()[sel] / lim)
        out[name] = (r, np.ones(draws, dtype=bool))
    return out


MC_LABELS = {
    "rho_3_59": ("||rho_e||/bound while phi = a", "(3-59)"),
    "rhohat_3_68": ("||rho_e^||/bound while phi = u", "(3-68)"),
    "e_3_54": ("||e||/bound while phi = a", "(3-54)"),
    "ehat_3_63": ("||e^||/bound while phi = u", "(3-63)"),
    "etilde_3_76": ("||e~||/bound while phi = u", "(3-76)"),
    "e_3_77": ("||e||/bound while phi = u", "(3-77)"),
    "e_at_arrival": ("||e(t_i^a)||/e_M", "(3-72)/(3-77)"),
    "e_at_departure": ("||e(t_i^u)||/e_T", "(3-78)/(3-79)"),
    "dwell_3_72": ("observed/maximum loss-of-feedback time", "(3-72)"),
    "dwell_3_78": ("minimum/observed feedback time", "(3-78)"),
}


def montecarlo_table(ratios: dict[str, tuple[np.ndarray, np.ndarray]]) -> pd.DataFrame:
    rows = []
    for name, (quantity, eq) in MC_LABELS.items():
        r, ok = ratios[name]
        v = r[ok]
        stats = (
            {
                "ratio_min": float(v.min()),
                "ratio_median": float(np.median(v)),
                "ratio_p99": float(np.percentile(v, 99)),
                "ratio_max": float(v.max()),
            }
            if v.size
            else dict.fromkeys(("ratio_min", "ratio_median", "ratio_p99", "ratio_max"), NOT_CERTIFIABLE)
        )
        rows.append(
            {
                "quantity": quantity,
                "equation": eq,
                "draws": int(r.size),
                "certifiable_draws": int(ok.sum()),
                **stats,
                "violating_draws": int((v > 1.0 + HOLD_TOL).sum()),
            }
        )
    return pd.DataFrame(rows)


def run(cfg: NonholonomicConfig, ctx: StageContext) -> dict[str, float]:
    draws = cfg.montecarlo.draws
    ctx.log.info("switched loop: %d draws, dt = %g s", draws, cfg.dt)
    plan = ctx.inputs["planner"] / PLAN if cfg.reference.source == "planned" else None
    t0 = time.perf_counter()
    ref, res, dist = simulate(cfg, draws, progress=lambda it: ctx.progress(it, desc="nonholonomic"),
                              reference=desired_reference(cfg, plan=plan))
    wall = time.perf_counter() - t0
    np.savez(
        ctx.out / "trace.npz",
        t=res.t,
        q_d=ref.q_d[::2],
        v_d=ref.v_d[::2],
        dv_d=ref.dv_d[::2],
        d_bound=dist.bound,
        **res.trace,
    )
    events = pd.DataFrame({f: res.events[f] for f in nh.EVENT_FIELDS}).astype(
        {"draw": int, "step": int, "arrival": bool, "region": int, "certifiable": bool}
    )
    events.to_parquet(ctx.out / "events.parquet", index=False)
    per_draw = pd.DataFrame({**res.worst, **res.stats})
    per_draw.to_parquet(ctx.out / "draws.parquet", index=False)
    if cfg.circle.enabled:
        np.savez(ctx.out / "circle.npz", **circle_run(cfg))
    bp = bound_params(cfg)
    t_end = float(res.t[-1])
    dwell = dwell_table(events[events["draw"] == 0], t_end)
    ratios = draw_ratios(events, per_draw, draws, t_end, bp)
    closed = dwell[dwell["status"] != "open at end"]
    metrics = {
        "wall_s": wall,
        "realtime_factor_batch": t_end / wall,
        "draws": float(draws),
        "visits": float((events[events["draw"] == 0]["arrival"]).sum() - 1),
        "intervals": float(len(closed)),
        "certifiable_intervals": float((closed["status"] != NOT_CERTIFIABLE).sum()),
        "dwell_violations": float((closed["status"] == "violated").sum()),
        # theorems' error and dwell-time bounds; the Lyapunov-level (3-59)/(3-68) are reported apart
        "worst_ratio": float(
            max(r[ok].max(initial=0.0) for n, (r, ok) in ratios.items() if not n.startswith("rho"))
        ),
        "worst_ratio_rho": float(max(ratios[n][0].max() for n in ("rho_3_59", "rhohat_3_68"))),
        "mc_violations": float(sum(int((r[ok] > 1 + HOLD_TOL).sum()) for r, ok in ratios.values())),
    }
    (ctx.out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


