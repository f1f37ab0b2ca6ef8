"""Presentation half of stage ``relay_explorer``: chapter 2's report section.

Tables ``table_2_1``, ``ch2_dwell_times``, ``ch2_events``, ``ch2_error_bounds``,
``ch2_montecarlo``, ``ch2_calibration``; figures ``fig_2_1`` .. ``fig_2_7``,
``fig_2_literal_drift``, ``fig_2_montecarlo``; the theory audit and paper-vs-ours rows.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

from pipeline import artifacts, plotting
from pipeline.sim import relay_explorer as rx
from pipeline.stage import AUDIT_COLUMNS, Section
from pipeline.stages.relay_explorer.compute import CALIBRATED as CALIBRATED_KEYS
from pipeline.stages.relay_explorer.compute import events_by_draw
from pipeline.stages.relay_explorer.schema import RelayExplorerConfig
from pipeline.vision import render as pbr

CHECK_KEYS = ["check", "agent", "quantity", "equation"]
# our event names -> the paper's (conf/paper: ch2.events, Figure 2-3's caption)
PAPER_EVENTS = {"feedback_region_entry": "feedback_region_entries_s", "service": "services_s"}


def montecarlo_table(mc: pd.DataFrame) -> pd.DataFrame:
    """Distribution of observed/bound per check over the draws (NaN draws: event not reached)."""
    rows = []
    for (_, agent, quantity, equation), g in mc.groupby(CHECK_KEYS, sort=True):
        r = g["ratio"].to_numpy(float)
        seen = r[~np.isnan(r)]
        finite = seen[np.isfinite(seen)]
        q = np.quantile(finite, [0.0, 0.5, 0.99, 1.0]) if finite.size else [math.nan] * 4
        rows.append({"agent": agent, "quantity": quantity, "equation": equation,
                     "bound_median": float(g["bound"].median()), "ratio_min": q[0], "ratio_median": q[1],
                     "ratio_p99": q[2], "ratio_max": float(seen.max()) if seen.size else math.nan,
                     "violations": int((~g["holds"]).sum()), "draws": int(len(g)),
                     "draws_observed": int(seen.size)})
    return pd.DataFrame(rows)


def paper_events(ch2: Mapping[str, Any]) -> dict[str, list[float]]:
    """Figure 2-3's event times under our event names."""
    return {ours: [float(t) for t in ch2["events"][theirs]] for ours, theirs in PAPER_EVENTS.items()}


def event_rows(events: Mapping[str, Sequence[float]], paper: Mapping[str, Sequence[float]]) -> pd.DataFrame:
    rows = []
    for name, theirs in paper.items():
        ours = events[name]
        for i in range(max(len(ours), len(theirs))):
            rows.append({"event": name, "index": i, "t_paper_s": theirs[i] if i < len(theirs) else math.nan,
                         "t_s": ours[i] if i < len(ours) else math.nan})
    return pd.DataFrame(rows)


def calibration_table(variants: list[dict], events: pd.DataFrame, mc_events: pd.DataFrame, draws: int,
                      paper: Mapping[str, Sequence[float]], horizon_s: float) -> pd.DataFrame:
    """``ch2_calibration``: the event-time MAE against Figure 2-3 (:func:`rx.event_time_mae`) and
    the event counts of each one-at-a-time variant, then of the configured point over the Monte
    Carlo disturbance draws (mean, sd, worst services). ``relay_returns``: the relay re-entered
    the feedback region after t_0."""
    rows = []
    for v, ev in zip(variants, events_by_draw(events, len(variants))):
        entries, services = len(ev["feedback_region_entry"]), len(ev["service"])
        rows.append({"parameter": v["parameter"], "value": v["value"],
                     "event_time_mae_s": rx.event_time_mae(ev, paper, horizon_s), "services": services,
                     "entries": entries, "relay_returns": entries > 1, "draws": 1,
                     "event_time_mae_sd_s": math.nan, "services_min": services,
                     "configured": v["parameter"] == "configured"
                     or all(v[k] == variants[0][k] for k in ("k_vrd", "turn_radius", "x_r_init"))})
    per_draw = events_by_draw(mc_events, draws)
    mae = np.array([rx.event_time_mae(ev, paper, horizon_s) for ev in per_draw])
    services = np.array([len(ev["service"]) for ev in per_draw])
    entries = np.array([len(ev["feedback_region_entry"]) for ev in per_draw])
    rows.append({"parameter": "disturbance draw", "value": f"{draws} Monte Carlo draws",
                 "event_time_mae_s": float(mae.mean()), "services": float(np.median(services)),
                 "entries": float(np.median(entries)), "relay_returns": bool((entries > 1).all()),
                 "draws": draws,
                 "event_time_mae_sd_s": float(mae.std(ddof=1)) if draws > 1 else math.nan,
                 "services_min": int(services.min()), "configured": True})
    return pd.DataFrame(rows)


def load_record(path: Path) -> rx.Ch2Record:
    z = artifacts.load_npz(path)
    return rx.Ch2Record(t=z["t"], x=z["x"][:, None], xh=z["xh"][:, None], xd=z["xd"][:, None], p=z["p"],
                        phi_r=z["phi_r"][:, None], phi_e=z["phi_e"][:, None], outbound=z["outbound"][:, None])


TABLE_2_1 = (  # parameter, symbol, unit, path in paper.ch2, source
    ("v_r_max", "v_r,max", "m/s", ("relay", "v_r_max"), "Table 2-1"),
    ("R_com", "R_com", "m", ("relay", "R_com"), "Table 2-1"),
    ("k_r", "k_r", "-", ("relay", "k_r"), "Table 2-1"),
    ("k_r_hat", "k_r^", "-", ("relay", "k_r_hat"), "Table 2-1"),
    ("d_r_bar", "d-bar_r", "m/s", ("relay", "d_r_bar"), "Table 2-1"),
    ("e_M_r", "e_M,r", "m", ("relay", "e_M_r"), "Table 2-1"),
    ("e_hat_M_r", "e^_M,r", "m", ("relay", "e_hat_M_r"), "Table 2-1"),
    ("e_tilde_M_r", "e~_M,r", "m", ("relay", "e_tilde_M_r"), "Table 2-1"),
    ("v_e_max", "v_e,max", "m/s", ("explorers", "v_e_max"), "Table 2-1"),
    ("k_e0_hat", "k_e,0^", "-", ("explorers", "k_e0_hat"), "Table 2-1"),
    ("k_ef_hat", "k_e,f^", "-", ("explorers", "k_ef_hat"), "Table 2-1"),
    ("e_hat_M_e", "e^_M,e", "m", ("explorers", "e_hat_M_e"), "Table 2-1"),
    ("e_tilde_M_e", "e~_M,e", "m", ("explorers", "e_tilde_M_e"), "Table 2-1"),
    ("e_tilde_m_e", "e~_m,e", "m", ("explorers", "e_tilde_m_e"), "Table 2-1"),
    ("region.radius", "feedback region radius", "m", ("relay", "feedback_region", "radius"), "Section 2.4.1"),
    ("a", "a", "m", ("explorers", "desired_circle", "a"), "Section 2.4"),
    ("omega", "omega", "rad/s", ("explorers", "desired_circle", "omega"), "Section 2.4"),
    ("horizon_s", "T", "s", ("horizon_s",), "Figure 2-3"),
)
CHOSEN = "ours (omitted by the paper; docs/deviations/ch2.md)"
CALIBRATED = "calibrated to Figure 2-3's event times (omitted by the paper; ch2_calibration)"
OURS = (  # parameters the paper omits: name, symbol, unit, source
    ("k_vrd", "k_vrd", "-", CALIBRATED), ("turn_radius", "turn radius", "m", CALIBRATED),
    ("d_0_bar", "d-bar_0", "m/s", CHOSEN), ("d_f_bar", "d-bar_i", "m/s", CHOSEN), ("c_r", "c_r", "-", CHOSEN),
    ("c_e", "c_e", "-", CHOSEN), ("c_1", "c_1", "-", CHOSEN), ("dt", "dt", "s", CHOSEN),
)


def _lookup(tree: Any, path: tuple[str, ...]) -> Any:
    for p in path:
        tree = tree[p]
    return tree


def table_2_1(cfg: RelayExplorerConfig, ch2: dict) -> pd.DataFrame:
    rows = [{"parameter": name, "symbol": sym, "paper_value": float(_lookup(ch2, path)),
             "value": float(functools.reduce(getattr, name.split("."), cfg)), "unit": unit, "source": src}
            for name, sym, unit, path, src in TABLE_2_1]
    rows += [{"parameter": name, "symbol": sym, "paper_value": math.nan, "value": float(getattr(cfg, name)),
              "unit": unit, "source": src} for name, sym, unit, src in OURS]
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- figures
def _legend_outside(ax: Any, **kw: Any) -> None:
    """The legend right of the axes, where it cannot cover data (constrained layout makes room)."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kw)


def _norms(rec: rx.Ch2Record) -> dict[str, np.ndarray]:
    return {k: np.linalg.norm(v[:, 0], axis=-1) for k, v in rec.errors().items()}  # (T, A)


def _error_figure(rec: rx.Ch2Record, agent: int, name: str, events: dict, relay: bool = False):
    n = _norms(rec)
    fig, ax = plotting.figure(size=(7.6, 3.6))
    sub = "r" if relay else str(agent - 1)
    ax.plot(rec.t, n["e"][:, agent], lw=3.0, alpha=0.6, label=f"$\\|e_{{{sub}}}\\|$")  # wide: may coincide
    ax.plot(rec.t, n["e_hat"][:, agent], label=f"$\\|\\hat e_{{{sub}}}\\|$")
    ax.plot(rec.t, n["e_tilde"][:, agent], label=f"$\\|\\tilde e_{{{sub}}}\\|$")
    if relay:
        plotting.event_lines(ax, events["feedback_region_entry"], color="c", label="feedback region entry")
    plotting.event_lines(ax, events["service"], color="k", label="service")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error norm (m)")
    ax.set_title(name)
    ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    _legend_outside(ax)
    return fig


def _circle(ax, center, radius, **kw) -> None:
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(center[0] + radius * np.cos(th), center[1] + radius * np.sin(th), **kw)


def _fig_2_2(cfg: RelayExplorerConfig, rec: rx.Ch2Record):
    fig, ax = plotting.figure(size=(7.4, 5.2))
    xh, xd = rec.xh[:, 0], rec.xd[:, 0]
    ax.plot(xd[:, 0, 0], xd[:, 0, 1], color="0.6", lw=4, alpha=0.6, label="relay desired $x_{rd}$")
    ax.plot(xh[:, 0, 0], xh[:, 0, 1], "b-", lw=1.0, label="relay estimate $\\hat x_r$")
    ax.plot(xh[:, 1, 0], xh[:, 1, 1], color="tab:orange", lw=0.8, label="leader estimate $\\hat x_0$")
    _circle(ax, cfg.region.center, cfg.region.radius, color="r", ls="--", label="feedback region")
    for k, i in enumerate(np.flatnonzero(rec.phi_e[:, 0] & ~np.r_[False, rec.phi_e[:-1, 0]])):
        ax.plot([xh[i, 0, 0], xh[i, 1, 0]], [xh[i, 0, 1], xh[i, 1, 1]], "g-", lw=2,
                label="communication" if k == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    _legend_outside(ax)
    return fig


def _fig_2_4(rec: rx.Ch2Record):
    fig, ax = plotting.figure(size=(7.8, 5.2))
    xh, xd = rec.xh[:, 0], rec.xd[:, 0]
    names = ("leader", "follower 1", "follower 2")
    for j, name in enumerate(names, start=1):
        line, = ax.plot(xh[:, j, 0], xh[:, j, 1], lw=1.0, label=f"{name} estimate")
        ax.plot(xd[:, j, 0], xd[:, j, 1], "--", color=line.get_color(), lw=0.8, label=f"{name} desired")
    last = len(rec.t) - 1
    ax.plot(*np.r_[xh[last, 1:], xh[last, 1:2]].T, "k:", lw=0.8, label="formation at the horizon")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    _legend_outside(ax)
    return fig


def _fig_literal(rec: rx.Ch2Record, alt: rx.Ch2Record, drift: str, alt_drift: str):
    fig, ax = plotting.figure(size=(6.4, 3.4))
    for r, label in ((rec, drift), (alt, alt_drift)):
        ax.semilogy(r.t, np.maximum(_norms(r)["e_tilde"][:, 1], 1e-7), label=f"plant_drift={label}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("$\\|\\tilde e_0\\|$ (m)")
    ax.set_title("Leader estimation error under the two readings of (2-2)")
    ax.legend(fontsize=8)
    return fig


def log_ticks(lo: float, hi: float, most: int = 6) -> list[float]:
    """Readable ticks for a log axis on [lo, hi]: the coarsest mantissa set giving at least
    three ticks (powers of ten over many decades, 1-1.5-2-3-5-7 within one), thinned to at
    most ``most``."""
    decades = range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
    for mantissas in ((1.0,), (1.0, 3.0), (1.0, 2.0, 5.0), (1.0, 1.5, 2.0, 3.0, 5.0, 7.0),
                      (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0)):
        ticks = [m * 10.0 ** e for e in decades for m in mantissas if lo <= m * 10.0 ** e <= hi]
        if len(ticks) >= 3:
            break
    return ticks[::-(-len(ticks) // most)]


def _tick_label(x: float, _pos: Any = None) -> str:
    return f"{x:g}" if 1e-3 <= x < 1e4 else f"$10^{{{round(math.log10(x))}}}$"


def _fig_montecarlo(mc: pd.DataFrame):
    groups = list(mc.groupby(CHECK_KEYS, sort=True))
    cols = 4
    rows = -(-len(groups) // cols)
    fig, axes = plotting.figure(rows, cols, size=(13.0, 2.3 * rows), squeeze=False)
    for ax, ((_, agent, quantity, equation), g) in zip(axes.flat, groups):
        r = g["ratio"].to_numpy(float)
        finite = r[np.isfinite(r) & (r > 0)]
        if finite.size:  # log-spaced bins spanning the data and the bound (ratio 1)
            lo, hi = min(finite.min(), 1.0) / 1.3, max(finite.max(), 1.0) * 1.3
            ax.hist(finite, bins=np.geomspace(lo, hi, 40), color="tab:blue")
            ax.set_xscale("log")
            ax.xaxis.set_major_locator(FixedLocator(log_ticks(lo, hi)))
            ax.xaxis.set_major_formatter(FuncFormatter(_tick_label))
            ax.xaxis.set_minor_locator(NullLocator())
            ax.tick_params(axis="x", labelsize=7)
            ax.axvline(1.0, color="r", ls="--", lw=0.8)
        else:
            ax.text(0.5, 0.5, "bound = 0: ratio infinite", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
        ax.set_title(f"{agent} {equation}\n{quantity}", fontsize=7)
        ax.set_xlabel("observed / bound")
        ax.set_ylabel("draws")
    for ax in list(axes.flat)[len(groups):]:
        ax.set_axis_off()
    return fig


def _render_world(cfg: RelayExplorerConfig, rec: rx.Ch2Record, k: int) -> np.ndarray:
    """PyBullet render of the world at step ``k``: relay quadrotor, three WMRs, region, circle."""
    cid = pbr.connect()
    try:
        pbr.add_floor(cid, half_size=9.0, rgba=(0.82, 0.82, 0.8, 1))
        pbr.add_cylinder(cid, cfg.region.radius, 0.004, (*cfg.region.center, 0.002),
                         rgba=(0.3, 0.75, 0.35, 1))
        pbr.add_ring(cid, (0.0, 0.0), cfg.a, width=0.04, rgba=(0.1, 0.1, 0.1, 1))
        x = rec.x[k, 0]
        arm = pbr.Part("box", (0.32, 0.025, 0.015), rgba=(0.15, 0.15, 0.15, 1))
        rotors = [pbr.Part("cylinder", (0.11, 0.01), (sx, sy, 0.02), (0.2, 0.4, 0.9, 1))
                  for sx, sy in ((0.3, 0), (-0.3, 0), (0, 0.3), (0, -0.3))]
        cross = pbr.Part("box", (0.025, 0.32, 0.015), rgba=(0.15, 0.15, 0.15, 1))
        pbr.add_compound(cid, [arm, cross, *rotors], (x[0, 0], x[0, 1], 1.0), yaw=np.pi / 4)
        heading = cfg.omega * rec.t[k] + np.sign(cfg.omega) * np.pi / 2
        for j, color in ((1, (0.85, 0.2, 0.15, 1)), (2, (0.95, 0.6, 0.1, 1)), (3, (0.95, 0.6, 0.1, 1))):
            chassis = pbr.Part("box", (0.2, 0.14, 0.06), rgba=color)
            wheels = [pbr.Part("cylinder", (0.07, 0.04), (dx, dy, -0.02), (0.1, 0.1, 0.1, 1),
                               (np.sin(np.pi / 4), 0, 0, np.cos(np.pi / 4)))
                      for dx in (-0.11, 0.11) for dy in (-0.16, 0.16)]
            pbr.add_compound(cid, [chassis, *wheels], (x[j, 0], x[j, 1], 0.09), yaw=heading)
        cam = pbr.Camera(800, 450, 42.0, 0.1, 60.0)
        return pbr.render(cid, cam, eye=(-2.5, -10.0, 6.5), target=(2.7, -2.4, 0.0), ambient=0.7, diffuse=0.3)
    finally:
        pbr.disconnect(cid)


def _fig_2_1(cfg: RelayExplorerConfig, rec: rx.Ch2Record):
    services = np.flatnonzero(rec.phi_e[:, 0])
    k = int(services[0]) if services.size else 0
    fig, ax = plotting.figure(size=(6.4, 4.0))
    ax.imshow(_render_world(cfg, rec, k))
    ax.set_axis_off()
    ax.set_title(f"PyBullet world at t = {rec.t[k]:.1f} s: relay (quadrotor), leader (red), followers, "
                 "feedback region (green), desired circle", fontsize=7)
    return fig


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _calibration_prose(cfg: RelayExplorerConfig, cal: pd.DataFrame) -> str:
    single = cal[cal["draws"] == 1]
    mc = cal.iloc[-1]
    spans = []
    for name in CALIBRATED_KEYS:
        g = single[single["parameter"] == name]
        if len(g):
            spans.append(f"{name} {_fmt(g['event_time_mae_s'].min())}-{_fmt(g['event_time_mae_s'].max())} s")
    lost = single[~single["relay_returns"]]
    failures = (" With " + " or ".join(f"{r.parameter} = {r.value}" for r in lost.itertuples())
                + " the relay never returns to the feedback region: it services the leader once (first "
                "contact at R_com) but never comes within turn_radius of it, settling instead on the (2-56) "
                "aim point (1 + 1/k_vrd) x^_0, ||x^_0|| / k_vrd from the leader, which it then follows "
                "(audit row '(2-56) aims within turn_radius of the leader')." if len(lost) else
                " Every listed value lets the relay return to the feedback region.")
    return (f"**Calibration.** The event times are *calibrated*, not reproduced: k_vrd = {cfg.k_vrd:g}, "
            f"turn_radius = {cfg.turn_radius:g} m and x_r(t_0) = {cfg.x_r_init}, which the paper omits, "
            "were chosen on a grid to minimise the event-time MAE against Figure 2-3's times on tuning "
            "disturbance draws (`python -m pipeline.stages.relay_explorer.calibrate`, "
            "docs/deviations/ch2.md). Varied one at a time (`ch2_calibration`) the MAE spans "
            f"{'; '.join(spans)} (configured: {_fmt(single.iloc[0]['event_time_mae_s'])} s).{failures} "
            f"Over {int(mc['draws'])} disturbance draws at the configured values the MAE is "
            f"{_fmt(mc['event_time_mae_s'])} +- {_fmt(mc['event_time_mae_sd_s'])} s with at least "
            f"{int(mc['services_min'])} services: robust to the disturbance, not to the calibrated values.")


def report(cfg: RelayExplorerConfig, artifact_dir: Path, paper: dict) -> Section:
    ch2 = paper["ch2"]
    result = artifacts.read_json(artifact_dir / "result.json")
    rec, alt = load_record(artifact_dir / "trajectory.npz"), load_record(artifact_dir / "alternative.npz")
    checks = artifacts.read_parquet(artifact_dir / "checks.parquet")
    mc = artifacts.read_parquet(artifact_dir / "montecarlo.parquet")
    events = result["events"]
    targets = paper_events(ch2)

    t21 = table_2_1(cfg, ch2)
    dwell = checks[checks["kind"] == "dwell"]
    dwell_times = pd.DataFrame({"agent": dwell["agent"], "equation": dwell["equation"],
                                "bound_s": dwell["bound"], "observed_max_s": dwell["observed"],
                                "holds": dwell["holds"], "quantity": dwell["quantity"]})
    err = checks[checks["kind"] == "error"]
    error_bounds = err[["agent", "quantity", "equation", "bound", "observed"]].rename(
        columns={"observed": "observed_max"}).assign(holds=err["holds"].to_numpy())
    ev = event_rows(events, targets)
    mc_table = montecarlo_table(mc)
    calibration = calibration_table(result["calibration"],
                                    artifacts.read_parquet(artifact_dir / "calibration_events.parquet"),
                                    artifacts.read_parquet(artifact_dir / "montecarlo_events.parquet"),
                                    cfg.montecarlo.draws, targets, cfg.horizon_s)
    audit = pd.DataFrame(result["audit"])[[*AUDIT_COLUMNS, "by_construction"]]

    pvo = [{"quantity": f"Table 2-1 {r.parameter}", "paper": r.paper_value, "ours": r.value, "kind": "input"}
           for r in t21.itertuples() if not math.isnan(r.paper_value)]
    pvo += [{"quantity": f"ch2 {r.event} {r.index} (s)", "paper": r.t_paper_s, "ours": r.t_s,
             "kind": "calibrated"} for r in ev.itertuples() if not math.isnan(r.t_paper_s)]
    mae = rx.event_time_mae(events, targets, cfg.horizon_s)

    m = result["metrics"]
    alt_drift = result["alternative_plant_drift"]
    main_is_literal = cfg.plant_drift == "literal"
    literal_m = m["leader_e_tilde_max_m" if main_is_literal else "alternative_leader_e_tilde_max_m"]
    literal_services = (events if main_is_literal else result["alternative_events"])["service"]
    first_literal = _fmt(literal_services[0]) if literal_services else "never"
    failing = [r["check"] for r in result["audit"] if not r["holds"] and not r["by_construction"]]
    label = mc_table["agent"] + " " + mc_table["equation"]
    always = label[mc_table["violations"] == mc_table["draws"]].tolist()
    sometimes = label[(mc_table["violations"] > 0) & (mc_table["violations"] < mc_table["draws"])].tolist()
    fixed = sum(bool(r["by_construction"]) for r in result["audit"])
    md = f"""
Section 2.4 rebuilt as a planar simulation: a relay (x_r' = v_r + d_r, controllers (2-13)/(2-14),
observer (2-6)) shuttles between the feedback region (centre {cfg.region.center}, radius
{cfg.region.radius:g} m) and an explorer leader that tracks a circle of radius {cfg.a:g} m with
(2-17)/(2-11); two followers keep the body-frame offsets p1, p2 with (2-19). Forward Euler,
dt = {cfg.dt:g} s over {cfg.horizon_s:g} s; disturbances are seeded sums of sinusoids with
||d|| <= d_bar.

**Leader plant.** This run uses `plant_drift={cfg.plant_drift}` (paper preset: `estimate`). With the
literal reading of (2-2) (`x_0' = x_0^2 + v_0 + d_0`) the estimation error obeys
e~_0' = (x_0 + x^_0) e~_0 + d_0: in that run max ||e~_0|| = {_fmt(literal_m)} m
(e~_M,e = {cfg.e_tilde_M_e:g} m) and the relay services the leader {len(literal_services)} times in
{cfg.horizon_s:g} s (paper: 4 in 64 s; first at {first_literal} s), because the true leader leaves the
estimate the relay steers to. See `fig_2_literal_drift` and docs/deviations/ch2.md.

**Events (calibrated).** Feedback-region entries at
{', '.join(_fmt(t) for t in events['feedback_region_entry'])} s (paper 0, 19, 34, 49) and services at
{', '.join(_fmt(t) for t in events['service'])} s (paper 8, 25, 40, 57); mean absolute difference
{_fmt(mae)} s over the paper's events.

{_calibration_prose(cfg, calibration)}

**Dwell times.** The longest loss-of-feedback interval of the relay is
{_fmt(m['dwell_observed_relay_s'])} s against the (2-31) bound {_fmt(m['dwell_bound_relay_s'])} s
((2-35) prefactor: {_fmt(m['dwell_bound_relay_derived_s'])} s); the leader goes
{_fmt(m['dwell_observed_leader_s'])} s without the relay against a (2-42) bound of
{_fmt(m['dwell_bound_leader_s'])} s (Table 2-1's e~_M,e = e~_m,e makes it 0). The paper's own
switching pattern (services 15-17 s apart) therefore violates both dwell conditions, while every
error stays far below its threshold: the bounds assume exponential growth of e~ where the drift-free
relay's error grows linearly.

**Audit.** {len(failing)} of {len(audit) - fixed} checks that can fail do ({fixed} more hold by
construction): {'; '.join(failing) if failing else 'none'}.

**Formation (2-50).** c_1 = {cfg.c_1:g} (drift-free followers), c_2 = {_fmt(m['c2'])} m/s (max ||N_d|| on
the run), Lambda_min = ||L x I|| = {_fmt(result['graph']['norm_L'])}: the printed bound is
{_fmt(result['guub']['paper']['ultimate'])} m while ||E^|| reaches {_fmt(m['formation_max_m'])} m;
re-derived with lambda_min(L + I) = {_fmt(result['graph']['mu_pinned'])} it is
{_fmt(result['guub']['pinned']['ultimate'])} m.

**Monte Carlo.** {cfg.montecarlo.draws} disturbance draws in one batch. Violated in every draw:
{', '.join(always) or 'none'}; in some draws: {', '.join(sometimes) or 'none'}; every other bound holds in
every draw (`ch2_montecarlo`, `fig_2_montecarlo`).
"""
    summary = {k: m[k] for k in ("dwell_bound_relay_s", "dwell_observed_relay_s", "dwell_bound_leader_s",
                                 "dwell_observed_leader_s", "leader_e_tilde_max_m", "formation_max_m",
                                 "mc_violations")}
    summary.update({"event_time_mae_s": mae, "event_time_kind": "calibrated (k_vrd, turn_radius, x_r_init)",
                    "event_time_mae_mc_mean_s": float(calibration.iloc[-1]["event_time_mae_s"]),
                    "plant_drift": cfg.plant_drift, "audit_failing": failing})
    figures = {"fig_2_1": _fig_2_1(cfg, rec), "fig_2_2": _fig_2_2(cfg, rec),
               "fig_2_3": _error_figure(rec, 0, "Relay agent", events, relay=True),
               "fig_2_4": _fig_2_4(rec),
               "fig_2_5": _error_figure(rec, 1, "Explorer leader", events),
               "fig_2_6": _error_figure(rec, 2, "Explorer follower 1", events),
               "fig_2_7": _error_figure(rec, 3, "Explorer follower 2", events),
               "fig_2_literal_drift": _fig_literal(rec, alt, cfg.plant_drift, alt_drift),
               "fig_2_montecarlo": _fig_montecarlo(mc)}
    captions = {
        "table_2_1": "Simulation parameters: Table 2-1 and Section 2.4 beside the values used; rows "
                     "without a paper value are our choices (k_vrd and the turn radius calibrated).",
        "ch2_dwell_times": "Maximum dwell-time bounds vs the longest observed interval without feedback "
                           "(relay) or without the relay (leader).",
        "ch2_events": "Feedback-region entries and services: Figure 2-3's times vs ours (calibrated: "
                      "k_vrd, turn radius and x_r(t_0) were fitted to these times).",
        "ch2_error_bounds": "Error thresholds of Section 2.3 vs the recorded run (maxima at the instants "
                            "named).",
        "ch2_montecarlo": "observed / bound over the Monte Carlo draws (draws_observed: draws where the "
                          "instant occurred; inf ratios are excluded from the quantiles, kept in ratio_max).",
        "ch2_calibration": "Sensitivity of the calibrated event times: k_vrd, turn radius and x_r(t_0) "
                           "varied one at a time (the recorded run's disturbance), then the configured "
                           "values over the Monte Carlo disturbance draws. event_time_mae_s: mean "
                           "|t - t_paper| over Figure 2-3's 8 events, a missing event counted as "
                           "(T - t_paper).",
        "fig_2_1": "The world (cf. Figure 2-1), rendered with PyBullet at the first service.",
        "fig_2_2": "Relay estimated and desired trajectories, feedback region, communication links "
                   "(cf. Figure 2-2).",
        "fig_2_3": "Relay errors; dashed cyan: feedback-region entries, dashed black: services "
                   "(cf. Figure 2-3).",
        "fig_2_4": "Explorer desired and estimated trajectories (cf. Figure 2-4).",
        "fig_2_5": "Leader errors; dashed black: services (cf. Figure 2-5).",
        "fig_2_6": "Follower 1 errors, e^ as (2-12) (cf. Figure 2-6).",
        "fig_2_7": "Follower 2 errors, e^ as (2-12) (cf. Figure 2-7).",
        "fig_2_literal_drift": "||e~_0|| with the true plant's drift evaluated at the estimate vs at "
                               "the true state (literal (2-2)).",
        "fig_2_montecarlo": "Histograms of observed / bound per check over the draws (red: bound).",
    }
    return Section(chapter=2, title="Relay-explorer exploration with intermittent feedback", markdown=md,
                   tables={"table_2_1": t21, "ch2_dwell_times": dwell_times, "ch2_events": ev,
                           "ch2_error_bounds": error_bounds, "ch2_montecarlo": mc_table,
                           "ch2_calibration": calibration},
                   figures=figures, captions=captions, audit=audit, paper_vs_ours=pd.DataFrame(pvo),
                   summary=summary, deviations=("ch2.md",))
