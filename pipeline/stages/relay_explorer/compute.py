"""Compute half of stage ``relay_explorer``: the chapter-2 simulation runs (Section 2.4).

One recorded run of the configured plant (paper preset: ``plant_drift=estimate``), one of the
other reading of (2-2), a sensitivity batch (the calibrated design values k_vrd, turn_radius
and x_r(t_0) varied one at a time under the recorded run's disturbance), and a Monte Carlo
batch of ``montecarlo.draws`` disturbance draws. Each batch is one vectorised simulation.

Artifacts: ``trajectory.npz`` and ``alternative.npz`` (recorded runs: states, estimates,
desired positions, errors e / e_hat / e_tilde, phi_r, phi_e), ``checks.parquet`` (every bound
vs the recorded run), ``montecarlo.parquet`` (every bound vs every draw),
``montecarlo_events.parquet`` and ``calibration_events.parquet`` (feedback-region entries and
services of every draw / variant), ``result.json`` (events, bounds, audit, variants, metrics).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.sim import bounds_ch2 as bnd
from pipeline.sim import relay_explorer as rx
from pipeline.stage import StageContext
from pipeline.stages.relay_explorer.schema import RelayExplorerConfig

# disturbance streams of the seed: disjoint, so the calibration search never sees the
# recorded run's or the Monte Carlo's draws
STREAM_RECORDED, STREAM_MONTECARLO, STREAM_SEARCH = 0, 1, 2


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


def select(dist: rx.AgentDisturbance, draw_of_run: Sequence[int] | np.ndarray) -> rx.AgentDisturbance:
    """Run ``i`` gets draw ``draw_of_run[i]`` of ``dist`` (design variants under shared draws)."""
    rows = (np.asarray(draw_of_run, int)[:, None] * dist.agents + np.arange(dist.agents)).ravel()
    return rx.AgentDisturbance(dist.source.take(rows), dist.agents)


# ----------------------------------------------------------------------------- calibration
CALIBRATED = ("k_vrd", "turn_radius", "x_r_init")  # the paper omits them; chosen for Figure 2-3's events


def point_label(x: Sequence[float]) -> str:
    return f"[{x[0]:g}, {x[1]:g}]"


@dataclass(frozen=True)
class Variant:
    """One setting of the three calibrated design values; ``parameter`` names the one varied
    (``configured``: none)."""

    parameter: str
    k_vrd: float
    turn_radius: float
    x_r_init: tuple[float, float]

    @property
    def value(self) -> str:
        """The varied value, as printed in the table (``-`` for the configured point)."""
        if self.parameter not in CALIBRATED:
            return "-"
        v = getattr(self, self.parameter)
        return point_label(v) if isinstance(v, tuple) else f"{v:g}"


def configured(cfg: RelayExplorerConfig) -> Variant:
    return Variant("configured", cfg.k_vrd, cfg.turn_radius, (cfg.x_r_init[0], cfg.x_r_init[1]))


def one_at_a_time(cfg: RelayExplorerConfig) -> list[Variant]:
    """The configured point, then each listed value of k_vrd, turn_radius and x_r_init with the
    other two at their configured values (the ``ch2_calibration`` table)."""
    base, c = configured(cfg), cfg.calibration
    return [base,
            *(dataclasses.replace(base, parameter="k_vrd", k_vrd=k) for k in c.k_vrd),
            *(dataclasses.replace(base, parameter="turn_radius", turn_radius=r) for r in c.turn_radius),
            *(dataclasses.replace(base, parameter="x_r_init", x_r_init=(x[0], x[1])) for x in c.x_r_init)]


def full_grid(cfg: RelayExplorerConfig) -> list[Variant]:
    """Every combination of the listed values (the calibration search)."""
    c = cfg.calibration
    return [Variant("grid", k, r, (x[0], x[1]))
            for k, r, x in itertools.product(c.k_vrd, c.turn_radius, c.x_r_init)]


def batched(prm: rx.Ch2Params, variants: Sequence[Variant]) -> rx.Ch2Params:
    """``prm`` with one (k_vrd, turn_radius, x_r_init) per draw."""
    return dataclasses.replace(prm, k_vrd=np.array([v.k_vrd for v in variants]),
                               turn_radius=np.array([v.turn_radius for v in variants]),
                               x_r_init=np.array([v.x_r_init for v in variants]))


def event_frame(sw: rx.Switching) -> pd.DataFrame:
    """Feedback-region entries and services of every draw: ``draw, event, index, t_s``."""
    frames = []
    for name, (draw, t) in sw.rising_edges().items():
        index = np.arange(draw.size) - np.searchsorted(draw, draw, side="left")
        frames.append(pd.DataFrame({"draw": draw, "event": name, "index": index, "t_s": t}))
    return pd.concat(frames, ignore_index=True)


def events_by_draw(frame: pd.DataFrame, draws: int) -> list[dict[str, list[float]]]:
    """:func:`event_frame` back to one ``{event: [t, ...]}`` per draw (every draw present)."""
    out: list[dict[str, list[float]]] = [{"feedback_region_entry": [], "service": []} for _ in range(draws)]
    for (draw, name), g in frame.sort_values(["draw", "event", "index"]).groupby(["draw", "event"]):
        out[int(draw)][str(name)] = g["t_s"].tolist()
    return out


# ----------------------------------------------------------------------------- tables
def checks_frame(checks: list[bnd.Check]) -> pd.DataFrame:
    """One row per (check, draw): bound, observed, ratio, holds."""
    frames = []
    for i, c in enumerate(checks):
        frames.append(pd.DataFrame({"check": i, "agent": c.agent, "quantity": c.quantity,
                                    "equation": c.equation, "kind": c.kind, "draw": np.arange(c.bound.size),
                                    "bound": c.bound, "observed": c.observed, "ratio": c.ratio,
                                    "holds": c.holds}))
    return pd.concat(frames, ignore_index=True)


def _save_record(path: Path, rec: rx.Ch2Record) -> None:
    """Draw 0: states, estimates, desired positions (agents relay, leader, followers), the three
    errors of every agent, the switching signals and the relay's leg."""
    errors = {k: v[:, 0] for k, v in rec.errors().items()}
    np.savez_compressed(path, t=rec.t, x=rec.x[:, 0], xh=rec.xh[:, 0], xd=rec.xd[:, 0], p=rec.p,
                        phi_r=rec.phi_r[:, 0], phi_e=rec.phi_e[:, 0], outbound=rec.outbound[:, 0], **errors)


def _observed(cfg: RelayExplorerConfig, prm: rx.Ch2Params, main: rx.Ch2Run, literal: rx.Ch2Run,
              dists: Iterable[rx.AgentDisturbance]) -> dict[str, float]:
    """The recorded run's numbers the theory audit reads (:func:`bnd.theory_audit`)."""
    stats, rec = main.stats, main.record
    xh0, out = rec.xh[:, 0, 1], rec.outbound[:, 0]
    aim = np.linalg.norm(rx.outbound_aim_point(xh0, cfg.k_vrd) - xh0, axis=-1)
    e_tilde_r = np.linalg.norm(rec.x[:, :, 0] - rec.xh[:, :, 0], axis=-1)
    bound_ratio = max(float((d.source.bound.reshape(-1, d.agents) / prm.disturbance_bounds).max())
                      for d in dists)
    return {"relay_loss_max_s": float(stats.relay_loss_max_s[0]),
            "leader_loss_max_s": float(stats.leader_loss_max_s[0]),
            "c_e_observed": float(stats.c_e_observed[0]), "c2_observed": float(stats.c2_observed[0]),
            "explorer_speed_max": float(stats.explorer_speed_max[0]), "v_e_max": cfg.v_e_max,
            "relay_init_in_region": float(np.hypot(*(np.subtract(cfg.x_r_init, cfg.region.center)))
                                          <= cfg.region.radius),
            "disturbance_max_ratio": bound_ratio,
            "literal_et_max": float(literal.stats.leader_et_max[0]),
            "plant_drift_literal": float(cfg.plant_drift == "literal"),
            "aim_offset_max": float(aim[out].max(initial=0.0)), "turn_radius": cfg.turn_radius,
            "relay_estimator_ratio": float(bnd.relay_estimation_drift_ratio(rec.t, e_tilde_r, rec.phi_r,
                                                                            cfg.d_r_bar)[0])}


def _rounded(events: dict[str, np.ndarray]) -> dict[str, list[float]]:
    return {k: [round(float(v), 6) for v in vals] for k, vals in events.items()}


# ----------------------------------------------------------------------------- run
def run(cfg: RelayExplorerConfig, ctx: StageContext) -> dict[str, float]:
    th, prm = theory(cfg), params(cfg)
    steps = prm.steps + 1

    def bar(desc: str) -> Callable[[Iterable[int]], Iterable[int]]:
        return lambda it: ctx.progress(it, desc=f"relay_explorer {desc}", total=steps, unit="step")

    alt_drift = next(d for d in rx.PLANT_DRIFTS if d != cfg.plant_drift)
    dist = disturbance(cfg, prm, 1, stream=STREAM_RECORDED)
    ctx.log.info("recorded runs (plant_drift=%s and %s, dt=%g s, %d steps)", cfg.plant_drift, alt_drift,
                 cfg.dt, prm.steps)
    main = rx.simulate(prm, dist, 1, record=True, progress=bar("recorded run"))
    alt = rx.simulate(params(cfg, alt_drift), dist, 1, record=True, progress=bar("other (2-2) reading"))
    _save_record(ctx.out / "trajectory.npz", main.record)
    _save_record(ctx.out / "alternative.npz", alt.record)
    single = checks_frame(bnd.bound_checks(th, main.stats))
    single.to_parquet(ctx.out / "checks.parquet", index=False)

    variants = one_at_a_time(cfg)
    ctx.log.info("sensitivity of the calibrated values: %d variants in one batch", len(variants))
    sens = rx.simulate(batched(prm, variants), select(dist, [0] * len(variants)), len(variants),
                       progress=bar("sensitivity"))
    event_frame(sens.switching).to_parquet(ctx.out / "calibration_events.parquet", index=False)

    draws = cfg.montecarlo.draws
    ctx.log.info("Monte Carlo: %d draws in one batch", draws)
    mc_dist = disturbance(cfg, prm, draws, stream=STREAM_MONTECARLO)
    mc_run = rx.simulate(prm, mc_dist, draws, progress=bar("Monte Carlo"))
    mc = checks_frame(bnd.bound_checks(th, mc_run.stats))
    mc.to_parquet(ctx.out / "montecarlo.parquet", index=False)
    event_frame(mc_run.switching).to_parquet(ctx.out / "montecarlo_events.parquet", index=False)

    literal = main if cfg.plant_drift == "literal" else alt
    observed = _observed(cfg, prm, main, literal, (dist, mc_dist))
    audit = bnd.theory_audit(th, observed)
    events, alt_events = _rounded(main.record.events()), _rounded(alt.record.events())
    dw = th.dwell_bounds()
    guub = th.guub(observed["c2_observed"])
    stats = main.stats
    metrics = {"dwell_bound_relay_s": dw["relay_printed"], "dwell_bound_relay_derived_s": dw["relay_derived"],
               "dwell_observed_relay_s": observed["relay_loss_max_s"], "dwell_bound_leader_s": dw["leader"],
               "dwell_observed_leader_s": observed["leader_loss_max_s"],
               "relay_e_max_m": float(stats.relay_e_loss[0]), "leader_e_max_m": float(stats.leader_e_max[0]),
               "leader_e_tilde_max_m": float(stats.leader_et_max[0]),
               "alternative_leader_e_tilde_max_m": float(alt.stats.leader_et_max[0]),
               "formation_max_m": float(stats.formation_max[0]), "c2": observed["c2_observed"],
               "services": float(len(events["service"])),
               "entries": float(len(events["feedback_region_entry"])),
               "audit_failing": float(sum(not r["holds"] and not r["by_construction"] for r in audit)),
               "checks_failing": float((~single["holds"]).sum()), "mc_draws": float(draws),
               "mc_violations": float((~mc["holds"]).sum()), "calibration_variants": float(len(variants))}
    result = {"events": events, "alternative_events": alt_events, "alternative_plant_drift": alt_drift,
              "alternative_stats": alt.stats.draw(0), "stats": stats.draw(0), "dwell_bounds": dw,
              "guub": {k: {"phi": g.phi, "eps": g.eps, "ultimate": g.ultimate} for k, g in guub.items()},
              "graph": th.graph(), "observed": observed, "audit": audit, "metrics": metrics,
              "calibration": [dict(dataclasses.asdict(v), value=v.value) for v in variants]}
    (ctx.out / "result.json").write_text(json.dumps(result, indent=2, sort_keys=True, default=float))
    return metrics
