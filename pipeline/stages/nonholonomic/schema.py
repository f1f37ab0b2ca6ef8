"""Config schema of stage ``nonholonomic`` (stdlib and :mod:`pipeline.config` only).

:class:`SwitchedLoopConfig` is what the chapter-3 switched loop runs on (world, tour,
controller, disturbance, bounds, projection); ``vision_loop`` interpolates the same node.
:class:`NonholonomicConfig` adds the Monte Carlo batch and the (3-80) circle mode. The
cross-field rules that need the tour's geometry import :mod:`pipeline.sim.nonholonomic`
(numpy only) when they run.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

from pipeline.config import MonteCarloConfig, SinusoidConfig, param

REFERENCE_SOURCES = ("tour", "planned")
# peak bytes per Monte Carlo draw: the loop's block of 250 steps x ~60 doubles (states, bounds,
# ratios) plus its switch events; per recorded step: ~25 doubles of trace
BYTES_PER_DRAW = 8 * (250 * 60 + 200)
BYTES_PER_TRACE_STEP = 8 * 25


@dataclass
class ReferenceConfig:
    source: str = param("tour", doc="tour: the landmark tour below; planned: the planner stage's plan.npz")
    order: list[int] = param([0, 1, 2, 3, 4], ge=0, doc="landmark visiting order of the tour (Remark 3.1)")
    pass_offset_m: float = param(0.0, ge=0, doc="m, closest approach to each landmark, on the left (camera) "
                                                "side; 0: the tour's corners are the landmarks")
    speed: float = param(0.5, gt=0, doc="m/s, v_d1 (3-9)")
    omega_peak: float = param(1.5, gt=0, doc="rad/s, peak v_d2 of each turn (Assumption 3.5)")
    alpha_peak: float = param(4.0, gt=0, doc="rad/s^2, peak v_d2' of each turn (Assumption 3.5)")
    laps: float = param(1.0, gt=0, le=1000, doc="tours of the landmarks")

    def problems(self):
        if self.source not in REFERENCE_SOURCES:
            yield "source", f"must be one of {', '.join(REFERENCE_SOURCES)} (got {self.source!r})"


@dataclass
class ControllerConfig:
    k_s: float = param(1.0, gt=0, doc="(3-46)/(3-47); lambda_e = 2 k_s (3-56)")
    k_n2: float = param(20.0, gt=0, doc="(3-46)/(3-47)")
    k1_hat: float = param(1.0, gt=0, doc="(3-35), phi = u")
    k2_hat: float = param(1.0, gt=0, doc="(3-35), phi = u")
    alpha0: float = param(0.2, gt=0, doc="(3-44)")
    alpha1: float = param(1.0, gt=0, doc="(3-44)")
    eps1: float = param(0.05, gt=0, doc="(3-44)")
    alpha2: float = param(0.2, gt=0, doc="(3-45)")
    alpha3: float = param(1.0, gt=0, doc="(3-45)")
    eps2: float = param(0.05, gt=0, doc="(3-45)")


@dataclass
class DisturbanceConfig(SinusoidConfig):
    dbar: list[float] = param([0.01, 0.01, 0.01], gt=0, doc="d-bar_1..3, Assumption 3.1")
    dbar4: float = param(0.025, gt=0, doc="Assumption 3.1 / (3-48): > d-bar_1 + d-bar_2")

    def problems(self):
        if len(self.dbar) != 3:
            yield "dbar", "needs 3 entries (d-bar_1, d-bar_2, d-bar_3)"
        yield from super().problems()


@dataclass
class BoundsConfig:
    c: float = param(0.8, gt=0, doc="(3-74): bound on |v_1| while phi = u; lambda_u = 2c + 1")
    e_M: float = param(2.0, gt=0, doc="(3-72): user bound on ||e|| at each arrival")
    e_T: float = param(1.0, gt=0, doc="(3-78): user target for ||e|| at each departure")


@dataclass
class ProjectionConfig:
    lo: list[float] = param([-2.0, -2.0, -6.3], doc="(3-11): lower corner of the known set (m, m, rad)")
    hi: list[float] = param([8.0, 5.0, 12.6], doc="(3-11): upper corner of the known set")
    layer: float = param(0.2, gt=0, doc="boundary layer of the continuous projection")

    def problems(self):
        if len(self.lo) != 3 or len(self.hi) != 3:
            yield "lo", "lo and hi need 3 entries (x, y, theta)"
        elif not all(map(math.isfinite, self.lo + self.hi)):
            yield "lo", f"lo and hi must be finite (got lo = {self.lo}, hi = {self.hi})"
        elif any(a >= b for a, b in zip(self.lo, self.hi)):
            yield "hi", "must exceed lo in every coordinate"


@dataclass
class CircleConfig:
    enabled: bool = True
    landmark: int = param(0, ge=0, doc="index into landmarks")
    r: float = param(0.8, gt=0, doc="m, Section 3.4")
    f: float = param(0.05, gt=0, doc="Hz, Section 3.4")
    k1: float = param(0.5, gt=0, doc="(3-80)")
    k2: float = param(3.0, gt=0, doc="(3-80)")
    duration_s: float = param(60.0, gt=0, le=1e5)
    dt: float = param(0.05, gt=0, doc="s, RK4 step")
    initial_error: list[float] = param([0.2, -0.2, 0.3], doc="q(0) - q_d(0) (m, m, rad)")
    settle_s: float = param(30.0, ge=0, doc="steady state is judged after this time")
    tolerance_m: float = param(0.03, gt=0, doc="steady-state position error tolerance")

    def problems(self):
        if len(self.initial_error) != 3:
            yield "initial_error", "needs 3 entries"
        if self.settle_s >= self.duration_s:
            yield "settle_s", f"must be < duration_s = {self.duration_s:g} (nothing left to judge)"
        if self.dt >= self.duration_s:
            yield "dt", f"must be < duration_s = {self.duration_s:g}"


@dataclass
class SwitchedLoopConfig:
    """The chapter-3 switched loop: world, exploration reference, controller, bounds."""

    seed: int = param(0, ge=0)
    landmarks: list[list[float]] = param([[0.0, 0.0]], doc="feedback-region centres, conf/world")
    region_radius: float = param(0.8, gt=0, doc="m, Section 3.4")
    dt: float = param(0.02, gt=0, doc="s, RK4 step of the switched loop")
    initial_error: list[float] = param([0.05, -0.05, 0.05], doc="q(t_0) - q_d(t_0) (m, m, rad)")
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    bounds: BoundsConfig = field(default_factory=BoundsConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)

    def problems(self) -> Iterator[tuple[str, str]]:
        if not self.landmarks or any(len(p) != 2 for p in self.landmarks):
            yield "landmarks", "must be a non-empty list of [x, y]"
            return
        if len(self.initial_error) != 3:
            yield "initial_error", "needs 3 entries"
        gap = min((math.dist(a, b) for i, a in enumerate(self.landmarks) for b in self.landmarks[i + 1:]),
                  default=math.inf)
        if gap <= 2 * self.region_radius:
            yield "region_radius", (f"regions overlap (Assumption 3.4): the closest landmarks are {gap:g} m "
                                    f"apart, so the radius must be < {gap / 2:g} m")
        if self.reference.source == "tour":
            yield from self._tour_problems()

    def _tour_problems(self) -> Iterator[tuple[str, str]]:
        r = self.reference
        if any(not 0 <= j < len(self.landmarks) for j in r.order):
            yield "reference.order", f"indices must lie in [0, {len(self.landmarks)})"
            return
        if len(r.order) < 2:
            yield "reference.order", "a tour needs at least 2 landmarks"
            return
        if r.pass_offset_m >= self.region_radius:
            yield "reference.pass_offset_m", (f"must be < region_radius = {self.region_radius:g}: the tour "
                                              "would never enter a feedback region")
            return
        from pipeline.sim.tour import tour_intervals  # numpy only

        try:
            segments = tour_intervals(self.landmarks, r.order, r.pass_offset_m, r.speed, r.omega_peak,
                                      r.alpha_peak, r.laps, self.region_radius)
        except ValueError as err:
            yield "reference.order", f"{err} (landmarks {self.landmarks})"
            return
        horizon, shortest = segments
        if self.dt >= horizon:
            yield "dt", f"must be < the horizon, {horizon:.4g} s (reference.laps x one lap)"
        elif self.dt > shortest:
            yield "dt", (f"must be <= {shortest:.4g} s, the shortest time the tour spends inside or outside "
                         "a feedback region (at least one step per interval)")

    def horizon_steps(self) -> float:
        """RK4 steps of one run (an estimate from the straight-line tour length; planned: 0)."""
        r = self.reference
        if r.source != "tour" or not self.landmarks or not 0 < self.dt < math.inf:
            return 0.0
        lap = sum(math.dist(self.landmarks[a], self.landmarks[b]) for a, b in
                  zip(r.order, r.order[1:] + r.order[:1]) if max(a, b) < len(self.landmarks)) / r.speed
        return r.laps * lap / self.dt


@dataclass
class NonholonomicConfig(SwitchedLoopConfig):
    montecarlo: MonteCarloConfig = field(default_factory=MonteCarloConfig)
    circle: CircleConfig = field(default_factory=CircleConfig)

    def problems(self) -> Iterator[tuple[str, str]]:
        yield from super().problems()
        if self.landmarks and self.circle.landmark >= len(self.landmarks):
            yield "circle.landmark", f"must be < {len(self.landmarks)}"

    def footprint(self) -> Iterator[tuple[str, float]]:
        yield "dt", self.horizon_steps() * BYTES_PER_TRACE_STEP
        yield "montecarlo.draws", self.montecarlo.draws * BYTES_PER_DRAW
        if self.circle.enabled:
            yield "circle.dt", self.circle.duration_s / self.circle.dt * BYTES_PER_TRACE_STEP
