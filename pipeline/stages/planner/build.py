"""From the ``planner`` config to the planning objects, and the checks a planning problem
must pass before anything runs (config validation calls :func:`problems`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import numpy as np

from pipeline.planning import dwell as dw
from pipeline.planning import tours
from pipeline.planning.sensor import Sensor
from pipeline.planning.world import World
from pipeline.planning.world import problems as world_problems
from pipeline.stages.planner.schema import PlannerConfig

HEADING_MARGIN = 0.5  # rad


def switch_model(cfg: PlannerConfig) -> dw.SwitchModel:
    """The prediction constants of the loop the planner serves."""
    from pipeline.stages.nonholonomic.params import bound_params

    loop = cfg.loop
    d = loop.disturbance.dbar
    return dw.SwitchModel(
        bp=bound_params(loop),
        alpha1=loop.controller.alpha1,
        alpha3=loop.controller.alpha3,
        dbar_xy=float(np.hypot(d[0], d[1])),
        dbar_th=float(d[2]),
    )


def level_model(model: dw.SwitchModel, level: float) -> dw.SwitchModel:
    """``model`` for the disturbance bound d-bar = (level, level, level) (Assumption 3.1): the
    prediction of a loop whose d-bar is that, with the same gains, bounds and calibration."""
    return dataclasses.replace(
        model,
        bp=dataclasses.replace(model.bp, dbar=math.sqrt(3) * level),
        dbar_xy=math.sqrt(2) * level,
        dbar_th=level,
    )


def dominating_level(dbar: list[float]) -> float:
    """The least level whose d-bar (level, level, level) bounds every quantity the prediction
    takes from ``dbar``: ||d-bar|| (the epsilon of (3-72)), ||(d-bar_1, d-bar_2)|| and d-bar_3
    (the drift of :func:`~pipeline.planning.dwell.drift_bound`)."""
    d = np.asarray(dbar, dtype=float)
    return float(max(np.linalg.norm(d) / math.sqrt(3), math.hypot(d[0], d[1]) / math.sqrt(2), d[2]))


def ladder(cfg: PlannerConfig) -> Iterator[float]:
    """The levels of the disturbance ladder the coverage planner plans at, ascending: the absolute
    levels ``ladder_floor 2^(k / ladder_per_doubling)``, k = 0, 1, ..., from the first that
    dominates the loop's d-bar (:func:`dominating_level`) on. The levels do not depend on the
    loop's d-bar, only where they start does, and a smaller d-bar starts no later: the candidates
    of a larger d-bar are among those of a smaller one (docs/deviations/ch3_planner.md)."""
    s = cfg.search
    need = dominating_level(cfg.loop.disturbance.dbar) * (1 - 1e-12)  # a level equal to it up to rounding
    k = max(math.floor(s.ladder_per_doubling * math.log2(need / s.ladder_floor)), 0)
    while s.ladder_floor * 2 ** (k / s.ladder_per_doubling) < need:
        k += 1
    while True:
        yield s.ladder_floor * 2 ** (k / s.ladder_per_doubling)
        k += 1


def world(cfg: PlannerConfig) -> World:
    return World.of(cfg.area, cfg.obstacles, cfg.loop.landmarks, cfg.loop.region_radius)


def sensor(cfg: PlannerConfig) -> Sensor:
    """The footprint every tour's coverage is measured with."""
    s = cfg.sensor
    if s.model == "disc":
        return Sensor.disc(s.radius_m)
    return Sensor.from_camera(s.range_m, s.fov_deg, s.width, s.height, s.mount_height, s.mount_yaw_deg)


def planning_margin(cfg: PlannerConfig) -> float:
    """How far the planned (unsmoothed) path keeps from region boundaries and obstacles: the
    tracking margin plus the smoothing margin, so that the smoothed reference keeps the
    tracking margin (the timeline is verified on it with the tracking margin alone)."""
    return cfg.margins.tracking_m + cfg.margins.smoothing_m


def loiter_radius(cfg: PlannerConfig) -> float:
    return cfg.loop.region_radius - planning_margin(cfg) - cfg.margins.loiter_inset_m


def spec(cfg: PlannerConfig, horizon: float) -> tours.Spec:
    s = cfg.search
    return tours.Spec(
        speed=cfg.limits.speed,
        omega_max=cfg.limits.omega_max,
        omega_u=cfg.limits.omega_u,
        margin=planning_margin(cfg),
        margin_s=cfg.margins.time_s,
        ds=s.sample_m,
        sensor=sensor(cfg),
        horizon=horizon,
        start_region=cfg.start_region,
        initial_error=tuple(float(e) for e in cfg.loop.initial_error),
        loiter_radius=loiter_radius(cfg),
        angles=s.stations,
        offsets=tuple(float(np.radians(o)) for o in s.offsets_deg),
        loiter_angles=s.loiter_angles,
        via_points=s.via_points,
        viewpoint_spacing=s.viewpoint_spacing_m,
        headings=s.headings,
        shortlist=s.shortlist,
        heading_limits=heading_limits(cfg),
    )


def heading_limits(cfg: PlannerConfig) -> tuple[float, float]:
    """The unwrapped heading of a planned reference stays inside the predictor's projection
    set (3-11) by ``HEADING_MARGIN`` (the loop's heading error stays below it)."""
    lo, hi = cfg.loop.projection.lo[2], cfg.loop.projection.hi[2]
    return lo + HEADING_MARGIN, hi - HEADING_MARGIN


def problems(cfg: PlannerConfig) -> Iterator[tuple[str, str]]:
    """Every reason the planning problem cannot be posed, as (relative key, rule)."""
    loop = cfg.loop
    if not loop.landmarks or any(len(p) != 2 for p in loop.landmarks):
        return  # reported by the loop's own checks
    if len(cfg.area) < 3 or any(len(p) != 2 for p in cfg.area):
        yield "area", "needs at least 3 points [x, y]"
        return
    if any(len(o) < 3 or any(len(p) != 2 for p in o) for o in cfg.obstacles):
        yield "obstacles", "each obstacle needs at least 3 points [x, y]"
        return
    w = world(cfg)
    found = list(world_problems(w, {"area": "area", "obstacles": "obstacles"}))
    yield from found
    if found:
        return
    if cfg.calibration.draws and cfg.calibration.seed == loop.seed:
        yield (
            "calibration.seed",
            f"must differ from loop.seed = {loop.seed}: the reported draws must not tune the plan",
        )
    n = len(loop.landmarks)
    if cfg.start_region >= n:
        yield "start_region", f"must be < {n} (the number of feedback regions)"
        return
    lo, hi = loop.projection.lo, loop.projection.hi
    x0, y0, x1, y1 = w.area.bounds
    diagonal = math.hypot(x1 - x0, y1 - y0)
    key, reach = (("sensor.radius_m", cfg.sensor.radius_m) if cfg.sensor.model == "disc"
                  else ("sensor.range_m", cfg.sensor.range_m))
    if reach > diagonal:
        yield (key, f"must be <= {diagonal:.3g} m, the exploration area's diagonal: a larger footprint "
                    "sees the whole area from anywhere, so coverage measures nothing")
    if x0 < lo[0] or y0 < lo[1] or x1 > hi[0] or y1 > hi[1]:
        yield (
            "area",
            (
                f"must lie inside the predictor's projection set x in [{lo[0]:g}, {hi[0]:g}], "
                f"y in [{lo[1]:g}, {hi[1]:g}] (loop.projection, (3-11))"
            ),
        )
    if cfg.limits.speed >= loop.bounds.c:
        yield (
            "limits.speed",
            (
                f"must be below c = {loop.bounds.c:g} m/s (loop.bounds.c): c bounds |v_1| while "
                "phi = u in (3-74) (Assumption 3.6)"
            ),
        )
    radius = loiter_radius(cfg)
    if radius <= 0:
        yield "margins.tracking_m", "the margins leave no room for a loiter circle inside the regions"
        return
    rho = cfg.limits.speed / cfg.limits.omega_max
    if rho > radius:
        yield (
            "limits.omega_max",
            (
                f"too low for the (3-78) minimum dwell-time: staying inside a region at "
                f"{cfg.limits.speed:g} m/s needs a loiter circle of radius <= {radius:.3g} m, "
                f"i.e. omega_max >= {cfg.limits.speed / radius:.3g} rad/s"
            ),
        )
    model = switch_model(cfg)
    if not model.bp.e_T > model.bp.ultimate_ball:
        yield (
            "loop.bounds.e_T",
            (
                f"must exceed sqrt(3)(sqrt(beta_1) + beta_3) = {model.bp.ultimate_ball:.4g}: "
                "otherwise the (3-78) minimum does not exist and no tour can leave a region"
            ),
        )
        return
    if n >= 2:
        gaps = np.linalg.norm(w.centers[:, None] - w.centers[None], axis=-1)[np.triu_indices(n, 1)]
        gap = float(gaps.min()) - 2 * (loop.region_radius - planning_margin(cfg))
        longest = dw.longest_excursion(model) - cfg.margins.time_s
        if longest * cfg.limits.speed < gap:
            yield (
                "loop.bounds.e_M",
                (
                    f"the (3-72) maximum dwell-time ({max(longest, 0.0):.3g} s at best) is shorter "
                    f"than the shortest inter-region transit ({gap / cfg.limits.speed:.3g} s: "
                    f"{gap:.3g} m at {cfg.limits.speed:g} m/s): raise e_M or lower d-bar"
                ),
            )
