"""Stage ``relay_explorer``: the chapter-2 relay-explorer simulation (Section 2.4).

One recorded run of the configured plant (the default preset: ``plant_drift=estimate``),
one recorded run of the other reading of (2-2) for comparison, and a Monte Carlo batch of
``montecarlo.draws`` disturbance draws simulated as one vectorised batch. Every bound of
Section 2.3 is checked against each draw.

Artifacts: ``trajectory.npz`` and ``alternative.npz`` (recorded runs, draw 0: states,
estimates, desired positions, errors e / e_hat / e_tilde, phi_r, phi_e),
``checks.parquet`` (every bound vs the recorded run), ``montecarlo.parquet`` (every bound
vs every draw), ``result.json`` (events, bounds, audit, metrics).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.ticker import NullFormatter

from pipeline import plotting
from pipeline.config import MonteCarloConfig, SinusoidConfig, param
from pipeline.sim import bounds_ch2 as bnd
from pipeline.sim import relay_explorer as rx
from pipeline.stage import AUDIT_COLUMNS, Section, Stage, StageContext, register
from pipeline.vision import render as pbr


@dataclass
class RegionConfig:
    center: list[float] = param([5.5, -5.5], doc="m, feedback region centre = x_goal of (2-57)")
    radius: float = param(1.5, gt=0, doc="m, Section 2.4.1")


@dataclass
class RelayExplorerConfig:
    seed: int = 0
    dt: float = param(0.01, gt=0, doc="s, forward-Euler step")
    horizon_s: float = param(64.0, gt=0, doc="s, Figure 2-3")
    plant_drift: str = param("estimate", doc="estimate | literal: the leader drift in the true plant (2-2)")
    v_r_max: float = param(0.75, gt=0, doc="m/s, Table 2-1")
    R_com: float = param(1.5, gt=0, doc="m, Table 2-1, Assumption 2.4")
    k_r: float = param(0.3, gt=0, doc="(2-13), Table 2-1")
    k_r_hat: float = param(0.5, gt=0, doc="(2-14), Table 2-1")
    d_r_bar: float = param(0.001, gt=0, doc="m/s, Table 2-1, Assumption 2.2")
    e_M_r: float = param(1.5, gt=0, doc="m, Table 2-1, (2-31)")
    e_hat_M_r: float = param(1.2, ge=0, doc="m, Table 2-1, Theorem 2.2")
    e_tilde_M_r: float = param(0.13, ge=0, doc="m, Table 2-1")
    region: RegionConfig = field(default_factory=RegionConfig)
    k_vrd: float = param(2.0, gt=0, doc="(2-56)/(2-57), omitted by the paper")
    turn_radius: float = param(0.8, gt=0, doc="m, relay turns back within this distance of the leader")
    x_r_init: list[float] = param([5.15, -5.15], doc="m, x_r(t_0) (Assumption 2.6)")
    c_r: float = param(0.0, ge=0, doc="Lipschitz constant of f_r, (2-31)")
    v_e_max: float = param(0.4, gt=0, doc="m/s, Table 2-1")
    k_e0_hat: float = param(0.2, gt=0, doc="(2-17), Table 2-1")
    k_ef_hat: float = param(0.4, gt=0, doc="(2-19), Table 2-1")
    e_hat_M_e: float = param(0.08, ge=0, doc="m, Table 2-1")
    e_tilde_M_e: float = param(0.05, ge=0, doc="m, Table 2-1")
    e_tilde_m_e: float = param(0.05, ge=0, doc="m, Table 2-1")
    p1: list[float] = param([-1.5, -0.86], doc="m, leader body frame (Section 2.4)")
    p2: list[float] = param([-1.5, 0.86], doc="m, leader body frame")
    a: float = param(1.0, gt=0, doc="m, desired circle radius")
    omega: float = param(0.1, doc="rad/s, desired circle rate")
    adjacency: list[list[float]] = param([[0.0, 1.0], [1.0, 0.0]], ge=0, doc="follower graph (Section 1.3.2)")
    follower_reset: bool = True
    d_0_bar: float = param(0.002, gt=0, doc="m/s, leader disturbance bound, omitted")
    d_f_bar: float = param(0.002, gt=0, doc="m/s, follower disturbance bound, omitted")
    c_e: float = param(2.2, ge=0, doc="Lipschitz constant of f_e, (2-42)")
    c_1: float = param(0.0, ge=0, doc="MVT constant of N~, (2-50)")
    disturbance: SinusoidConfig = field(default_factory=SinusoidConfig)  # Assumption 2.2
    montecarlo: MonteCarloConfig = field(default_factory=MonteCarloConfig)

    def problems(self):
        if self.plant_drift not in rx.PLANT_DRIFTS:
            yield "plant_drift", f"must be one of {', '.join(rx.PLANT_DRIFTS)} (got {self.plant_drift!r})"
        if self.dt >= self.horizon_s:
            yield "dt", f"must be < horizon_s = {self.horizon_s:g}"
        if self.turn_radius > self.R_com:
            yield "turn_radius", f"must be <= R_com = {self.R_com:g} (the relay services the leader first)"
        if self.omega == 0:
            yield "omega", "must be non-zero (the leader's heading follows the circle)"
        for key in ("p1", "p2", "x_r_init"):
            if len(getattr(self, key)) != 2:
                yield key, "must be a planar vector [x, y]"
        if len(self.region.center) != 2:
            yield "region.center", "must be a planar vector [x, y]"
        n = len(self.adjacency)
        if n != 2 or any(len(row) != n for row in self.adjacency):
            yield "adjacency", "must be a 2 x 2 matrix (two followers p1, p2)"
        elif any(self.adjacency[i][j] != self.adjacency[j][i] for i in range(n) for j in range(n)) \
                or any(self.adjacency[i][i] != 0 for i in range(n)):
            yield "adjacency", "must be symmetric with a zero diagonal (undirected graph)"


# ----------------------------------------------------------------------------- pure glue
def theory(cfg: RelayExplorerConfig) -> bnd.Ch2Theory:
    P = np.array([cfg.p1, cfg.p2], float)
    return bnd.Ch2Theory(k_r_hat=cfg.k_r_hat, c_r=cfg.c_r, d_r_bar=cfg.d_r_bar, e_M_r=cfg.e_M_r,
                         e_hat_M_r=cfg.e_hat_M_r, e_tilde_M_r=cfg.e_tilde_M_r, R_com=cfg.R_com, c_e=cfg.c_e,
                         d_0_bar=cfg.d_0_bar, e_hat_M_e=cfg.e_hat_M_e, e_tilde_M_e=cfg.e_tilde_M_e,
                         e_tilde_m_e=cfg.e_tilde_m_e, k_ef_hat=cfg.k_ef_hat, c_1=cfg.c_1,
                         P_norm=float(np.linalg.norm(P)),
                         laplacian=rx.laplacian(np.array(cfg.adjacency, float)))


def params(cfg: RelayExplorerConfig, plant_drift: str | None = None) -> rx.Ch2Params:
    rates = tuple(g.phi for g in theory(cfg).guub(0.0).values())  # phi does not depend on c_2
    return rx.Ch2Params(
        dt=cfg.dt, horizon_s=cfg.horizon_s, k_r=cfg.k_r, k_r_hat=cfg.k_r_hat, d_r_bar=cfg.d_r_bar,
        v_r_max=cfg.v_r_max, R_com=cfg.R_com, k_vrd=cfg.k_vrd, region_center=tuple(cfg.region.center),
        region_radius=cfg.region.radius, turn_radius=cfg.turn_radius, x_r_init=tuple(cfg.x_r_init),
        k_e0_hat=cfg.k_e0_hat, a=cfg.a, omega=cfg.omega, d_0_bar=cfg.d_0_bar,
        plant_drift=plant_drift or cfg.plant_drift, k_ef_hat=cfg.k_ef_hat,
        p_body=(tuple(cfg.p1), tuple(cfg.p2)), adjacency=tuple(tuple(r) for r in cfg.adjacency),
        d_f_bar=cfg.d_f_bar, follower_reset=cfg.follower_reset, guub_rates=rates)


def disturbance(cfg: RelayExplorerConfig, prm: rx.Ch2Params, draws: int, stream: int) -> rx.AgentDisturbance:
    rng = np.random.default_rng([cfg.seed, stream])
    d = cfg.disturbance
    return rx.agent_disturbance(rng, draws, prm.disturbance_bounds, terms=d.terms,
                                freq_hz=(d.freq_hz[0], d.freq_hz[1]), fill=d.fill)


def checks_frame(checks: list[bnd.Check]) -> pd.DataFrame:
    """One row per (check, draw): bound, observed, ratio, holds."""
    frames = []
    for i, c in enumerate(checks):
        frames.append(pd.DataFrame({"check": i, "agent": c.agent, "quantity": c.quantity,
                                    "equation": c.equation, "kind": c.kind, "draw": np.arange(c.bound.size),
                                    "bound": c.bound, "observed": c.observed, "ratio": c.ratio,
                                    "holds": c.holds}))
    return pd.concat(frames, ignore_index=True)


CHECK_KEYS = ["check", "agent", "quantity", "equation"]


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


def event_rows(events: dict[str, list[float]], paper_events: dict[str, list[float]]) -> pd.DataFrame:
    rows = []
    pairs = (("feedback_region_entry", "feedback_region_entries_s"), ("service", "services_s"))
    for name, paper_name in pairs:
        ours, theirs = events[name], paper_events[paper_name]
        for i in range(max(len(ours), len(theirs))):
            rows.append({"event": name, "index": i, "t_paper_s": theirs[i] if i < len(theirs) else math.nan,
                         "t_s": ours[i] if i < len(ours) else math.nan})
    return pd.DataFrame(rows)


def _save_record(path: Path, rec: rx.Ch2Record) -> None:
    """Draw 0: states, estimates, desired positions (agents relay, leader, followers), the three
    errors of every agent, the switching signals and the relay's leg."""
    errors = {k: v[:, 0] for k, v in rec.errors().items()}
    np.savez_compressed(path, t=rec.t, x=rec.x[:, 0], xh=rec.xh[:, 0], xd=rec.xd[:, 0], p=rec.p,
                        phi_r=rec.phi_r[:, 0], phi_e=rec.phi_e[:, 0], outbound=rec.outbound[:, 0], **errors)


def load_record(path: Path) -> rx.Ch2Record:
    z = np.load(path)
    return rx.Ch2Record(t=z["t"], x=z["x"][:, None], xh=z["xh"][:, None], xd=z["xd"][:, None], p=z["p"],
                        phi_r=z["phi_r"][:, None], phi_e=z["phi_e"][:, None], outbound=z["outbound"][:, None])


# ----------------------------------------------------------------------------- run
def run(cfg: RelayExplorerConfig, ctx: StageContext) -> dict[str, float]:
    th = theory(cfg)
    prm = params(cfg)
    alt_drift = next(d for d in rx.PLANT_DRIFTS if d != cfg.plant_drift)
    dist = disturbance(cfg, prm, 1, stream=0)
    ctx.log.info("recorded run (plant_drift=%s, dt=%g s, %d steps)", cfg.plant_drift, cfg.dt, prm.steps)
    stats, rec = rx.simulate(prm, dist, 1, record=True)
    alt_stats, alt_rec = rx.simulate(params(cfg, alt_drift), dist, 1, record=True)
    _save_record(ctx.out / "trajectory.npz", rec)
    _save_record(ctx.out / "alternative.npz", alt_rec)
    checks = bnd.bound_checks(th, stats)
    single = checks_frame(checks)
    single.to_parquet(ctx.out / "checks.parquet", index=False)

    draws = cfg.montecarlo.draws
    ctx.log.info("Monte Carlo: %d draws in one batch", draws)
    mc_dist = disturbance(cfg, prm, draws, stream=1)
    mc_stats, _ = rx.simulate(prm, mc_dist, draws)
    mc = checks_frame(bnd.bound_checks(th, mc_stats))
    mc.to_parquet(ctx.out / "montecarlo.parquet", index=False)

    literal_stats = stats if cfg.plant_drift == "literal" else alt_stats
    observed = {"relay_loss_max_s": float(stats.relay_loss_max_s[0]),
                "leader_loss_max_s": float(stats.leader_loss_max_s[0]),
                "c_e_observed": float(stats.c_e_observed[0]), "c2_observed": float(stats.c2_observed[0]),
                "explorer_speed_max": float(stats.explorer_speed_max[0]), "v_e_max": cfg.v_e_max,
                "relay_init_in_region": float(np.hypot(*(np.subtract(cfg.x_r_init, cfg.region.center)))
                                              <= cfg.region.radius),
                "disturbance_max_ratio": float(max((mc_dist.source.bound.reshape(draws, -1)
                                                    / prm.disturbance_bounds).max(),
                                                   (dist.source.bound / prm.disturbance_bounds).max())),
                "literal_et_max": float(literal_stats.leader_et_max[0]),
                "plant_drift_literal": float(cfg.plant_drift == "literal")}
    audit = bnd.theory_audit(th, observed)
    events = {k: [round(float(v), 6) for v in vals] for k, vals in rec.events().items()}
    alt_events = {k: [round(float(v), 6) for v in vals] for k, vals in alt_rec.events().items()}
    dw = th.dwell_bounds()
    guub = th.guub(observed["c2_observed"])
    mc_violations = int((~mc["holds"]).sum())
    metrics = {"dwell_bound_relay_s": dw["relay_printed"], "dwell_bound_relay_derived_s": dw["relay_derived"],
               "dwell_observed_relay_s": observed["relay_loss_max_s"], "dwell_bound_leader_s": dw["leader"],
               "dwell_observed_leader_s": observed["leader_loss_max_s"],
               "relay_e_max_m": float(stats.relay_e_loss[0]), "leader_e_max_m": float(stats.leader_e_max[0]),
               "leader_e_tilde_max_m": float(stats.leader_et_max[0]),
               "alternative_leader_e_tilde_max_m": float(alt_stats.leader_et_max[0]),
               "formation_max_m": float(stats.formation_max[0]), "c2": observed["c2_observed"],
               "services": float(len(events["service"])),
               "entries": float(len(events["feedback_region_entry"])),
               "audit_failing": float(sum(not r["holds"] for r in audit)),
               "checks_failing": float((~single["holds"]).sum()), "mc_draws": float(draws),
               "mc_violations": float(mc_violations)}
    result = {"events": events, "alternative_events": alt_events, "alternative_plant_drift": alt_drift,
              "alternative_stats": alt_stats.draw(0), "stats": stats.draw(0), "dwell_bounds": dw,
              "guub": {k: {"phi": g.phi, "eps": g.eps, "ultimate": g.ultimate} for k, g in guub.items()},
              "graph": th.graph(), "observed": observed, "audit": audit, "metrics": metrics}
    (ctx.out / "result.json").write_text(json.dumps(result, indent=2, sort_keys=True, default=float))
    return metrics


# ----------------------------------------------------------------------------- report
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
OURS = (  # parameters the paper omits
    ("k_vrd", "k_vrd", "-"), ("turn_radius", "turn radius", "m"), ("d_0_bar", "d-bar_0", "m/s"),
    ("d_f_bar", "d-bar_i", "m/s"), ("c_r", "c_r", "-"), ("c_e", "c_e", "-"), ("c_1", "c_1", "-"),
    ("dt", "dt", "s"),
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
              "unit": unit, "source": "ours (omitted by the paper; docs/deviations/ch2.md)"}
             for name, sym, unit in OURS]
    return pd.DataFrame(rows)


def _norms(rec: rx.Ch2Record) -> dict[str, np.ndarray]:
    return {k: np.linalg.norm(v[:, 0], axis=-1) for k, v in rec.errors().items()}  # (T, A)


def _error_figure(rec: rx.Ch2Record, agent: int, name: str, events: dict, relay: bool = False):
    n = _norms(rec)
    fig, ax = plotting.figure(size=(6.4, 3.6))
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
    ax.legend(fontsize=7, loc="upper right")
    return fig


def _circle(ax, center, radius, **kw) -> None:
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(center[0] + radius * np.cos(th), center[1] + radius * np.sin(th), **kw)


def _fig_2_2(cfg: RelayExplorerConfig, rec: rx.Ch2Record):
    fig, ax = plotting.figure(size=(5.6, 5.2))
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
    ax.legend(fontsize=7, loc="lower left")
    return fig


def _fig_2_4(rec: rx.Ch2Record):
    fig, ax = plotting.figure(size=(5.6, 5.2))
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
    ax.legend(fontsize=7, loc="center", ncols=2)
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
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.axvline(1.0, color="r", ls="--", lw=0.8)
        else:
            ax.text(0.5, 0.5, "bound = 0: ratio infinite", ha="center", va="center", transform=ax.transAxes)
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


def report(cfg: RelayExplorerConfig, artifact_dir: Path, paper: dict) -> Section:
    ch2 = paper["ch2"]
    result = json.loads((artifact_dir / "result.json").read_text())
    rec, alt = load_record(artifact_dir / "trajectory.npz"), load_record(artifact_dir / "alternative.npz")
    checks = pd.read_parquet(artifact_dir / "checks.parquet")
    mc = pd.read_parquet(artifact_dir / "montecarlo.parquet")
    events = result["events"]

    t21 = table_2_1(cfg, ch2)
    dwell = checks[checks["kind"] == "dwell"]
    dwell_times = pd.DataFrame({"agent": dwell["agent"], "equation": dwell["equation"],
                                "bound_s": dwell["bound"], "observed_max_s": dwell["observed"],
                                "holds": dwell["holds"], "quantity": dwell["quantity"]})
    err = checks[checks["kind"] == "error"]
    error_bounds = err[["agent", "quantity", "equation", "bound", "observed"]].rename(
        columns={"observed": "observed_max"}).assign(holds=err["holds"].to_numpy())
    ev = event_rows(events, ch2["events"])
    mc_table = montecarlo_table(mc)
    audit = pd.DataFrame(result["audit"])[list(AUDIT_COLUMNS)]

    pvo = [{"quantity": f"Table 2-1 {r.parameter}", "paper": r.paper_value, "ours": r.value}
           for r in t21.itertuples() if not math.isnan(r.paper_value)]
    pvo += [{"quantity": f"ch2 {r.event} {r.index} (s)", "paper": r.t_paper_s, "ours": r.t_s}
            for r in ev.itertuples() if not math.isnan(r.t_paper_s)]
    paired = ev.dropna()
    mae = float((paired["t_s"] - paired["t_paper_s"]).abs().mean()) if len(paired) else math.nan

    m = result["metrics"]
    alt_drift = result["alternative_plant_drift"]
    main_is_literal = cfg.plant_drift == "literal"
    literal_m = m["leader_e_tilde_max_m" if main_is_literal else "alternative_leader_e_tilde_max_m"]
    literal_services = (events if main_is_literal else result["alternative_events"])["service"]
    first_literal = _fmt(literal_services[0]) if literal_services else "never"
    failing = [r["check"] for r in result["audit"] if not r["holds"]]
    label = mc_table["agent"] + " " + mc_table["equation"]
    always = label[mc_table["violations"] == mc_table["draws"]].tolist()
    sometimes = label[(mc_table["violations"] > 0) & (mc_table["violations"] < mc_table["draws"])].tolist()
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

**Events.** Feedback-region entries at {', '.join(_fmt(t) for t in events['feedback_region_entry'])} s
(paper 0, 19, 34, 49) and services at {', '.join(_fmt(t) for t in events['service'])} s (paper 8, 25,
40, 57); mean absolute difference {_fmt(mae)} s over the paired events.

**Dwell times.** The longest loss-of-feedback interval of the relay is
{_fmt(m['dwell_observed_relay_s'])} s against the (2-31) bound {_fmt(m['dwell_bound_relay_s'])} s
((2-35) prefactor: {_fmt(m['dwell_bound_relay_derived_s'])} s); the leader goes
{_fmt(m['dwell_observed_leader_s'])} s without the relay against a (2-42) bound of
{_fmt(m['dwell_bound_leader_s'])} s (Table 2-1's e~_M,e = e~_m,e makes it 0). The paper's own
switching pattern (services 15-17 s apart) therefore violates both dwell conditions, while every
error stays far below its threshold: the bounds assume exponential growth of e~ where the drift-free
relay's error grows linearly.

**Audit.** {len(failing)} of {len(audit)} checks fail: {'; '.join(failing) if failing else 'none'}.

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
    summary.update({"event_time_mae_s": mae, "plant_drift": cfg.plant_drift, "audit_failing": failing})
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
                     "without a paper value are our choices.",
        "ch2_dwell_times": "Maximum dwell-time bounds vs the longest observed interval without feedback "
                           "(relay) or without the relay (leader).",
        "ch2_events": "Feedback-region entries and services: Figure 2-3's times vs ours.",
        "ch2_error_bounds": "Error thresholds of Section 2.3 vs the recorded run (maxima at the instants "
                            "named).",
        "ch2_montecarlo": "observed / bound over the Monte Carlo draws (draws_observed: draws where the "
                          "instant occurred; inf ratios are excluded from the quantiles, kept in ratio_max).",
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
                           "ch2_error_bounds": error_bounds, "ch2_montecarlo": mc_table},
                   figures=figures, captions=captions, audit=audit, paper_vs_ours=pd.DataFrame(pvo),
                   summary=summary, deviations=("ch2.md",))


STAGE = register(Stage(name="relay_explorer", schema=RelayExplorerConfig, run=run, version="3", report=report,
                       report_version="4",
                       description="chapter 2: relay-explorer simulation, bounds, Monte Carlo"))
