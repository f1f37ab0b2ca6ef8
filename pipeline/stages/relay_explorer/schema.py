"""Config schema of stage ``relay_explorer`` (stdlib and :mod:`pipeline.config` only).

Bounds keep every value finite and the run's size sane: a step count above
:data:`MAX_STEPS` or a Monte Carlo batch above ``montecarlo.draws``'s bound would take
hours, and :meth:`RelayExplorerConfig.footprint` estimates the memory the batched arrays of
a run need, per responsible key, so validation can refuse a config before any work.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

from pipeline.config import MonteCarloConfig, SinusoidConfig, param

# the two readings of (2-2) (pipeline.sim.relay_explorer.PLANT_DRIFTS; a test keeps them equal)
PLANT_DRIFTS = ("estimate", "literal")
MAX_STEPS = 1_000_000  # horizon_s / dt: a recorded run of 1e6 steps takes minutes, the Monte Carlo hours
WORLD_M = 100.0        # |coordinate| bound, m: Section 2.4's world spans about +-8 m
# bytes per step of a recorded run: 32 floats of trajectories (x, x^, x_d, x_rd, x^_0', v_f) kept,
# plus the errors and the saved copies while it is written
RECORD_BYTES = 100 * 8
# bytes per step and draw of an unrecorded batch: the switching signals and their edges
SWITCHING_BYTES = 8
BLOCK_BYTES = 64 << 20  # the batched loop's snapshot blocks and disturbance block, at most


@dataclass
class RegionConfig:
    center: list[float] = param([5.5, -5.5], ge=-WORLD_M, le=WORLD_M,
                                doc="m, feedback region centre = x_goal of (2-57)")
    radius: float = param(1.5, gt=0, le=WORLD_M, doc="m, Section 2.4.1")


@dataclass
class CalibrationConfig:
    """The values the sensitivity table ``ch2_calibration`` varies one at a time around the
    configured ones (the stage), and whose full grid the calibration search scans
    (``python -m pipeline.stages.relay_explorer.calibrate``). The configured k_vrd, turn_radius
    and x_r_init were chosen on this grid: they are calibrated, not the paper's."""

    k_vrd: list[float] = param([1.0, 1.5, 2.0, 3.0, 4.0, 8.0], gt=0, le=1000, doc="(2-56)/(2-57) gain")
    turn_radius: list[float] = param([0.4, 0.6, 0.8, 1.0, 1.2, 1.5], gt=0, le=WORLD_M, doc="m")
    x_r_init: list[list[float]] = param(
        [[5.5, -5.5], [5.3, -5.3], [5.15, -5.15], [5.0, -5.0], [4.8, -4.8], [4.5, -4.5]],
        ge=-WORLD_M, le=WORLD_M, doc="m, x_r(t_0) candidates (Assumption 2.6: in F)")
    search_draws: int = param(2, ge=1, le=64, doc="disturbance draws per grid point in the search "
                              "(a stream disjoint from the recorded run and the Monte Carlo)")

    @property
    def variants(self) -> int:
        """Runs of the one-at-a-time table: the configured point plus every listed value."""
        return 1 + len(self.k_vrd) + len(self.turn_radius) + len(self.x_r_init)


@dataclass
class RelayExplorerConfig:
    seed: int = param(0, ge=0)
    dt: float = param(0.01, gt=0, le=1.0, doc="s, forward-Euler step")
    horizon_s: float = param(64.0, gt=0, le=3600.0, doc="s, Figure 2-3")
    plant_drift: str = param("estimate", doc="estimate | literal: the leader drift in the true plant (2-2)")
    v_r_max: float = param(0.75, gt=0, le=100, doc="m/s, Table 2-1")
    R_com: float = param(1.5, gt=0, le=WORLD_M, doc="m, Table 2-1, Assumption 2.4")
    k_r: float = param(0.3, gt=0, le=1e3, doc="(2-13), Table 2-1")
    k_r_hat: float = param(0.5, gt=0, le=1e3, doc="(2-14), Table 2-1")
    d_r_bar: float = param(0.001, gt=0, le=10, doc="m/s, Table 2-1, Assumption 2.2")
    e_M_r: float = param(1.5, gt=0, le=WORLD_M, doc="m, Table 2-1, (2-31)")
    e_hat_M_r: float = param(1.2, ge=0, le=WORLD_M, doc="m, Table 2-1, Theorem 2.2")
    e_tilde_M_r: float = param(0.13, ge=0, le=WORLD_M, doc="m, Table 2-1")
    region: RegionConfig = field(default_factory=RegionConfig)
    k_vrd: float = param(2.0, gt=0, le=1000, doc="(2-56)/(2-57), omitted by the paper; calibrated")
    turn_radius: float = param(0.8, gt=0, le=WORLD_M,
                               doc="m, relay turns back within this distance of the leader; calibrated")
    x_r_init: list[float] = param([5.3, -5.3], ge=-WORLD_M, le=WORLD_M,
                                  doc="m, x_r(t_0) (Assumption 2.6); calibrated")
    c_r: float = param(0.0, ge=0, le=1e3, doc="Lipschitz constant of f_r, (2-31)")
    v_e_max: float = param(0.4, gt=0, le=100, doc="m/s, Table 2-1")
    k_e0_hat: float = param(0.2, gt=0, le=1e3, doc="(2-17), Table 2-1")
    k_ef_hat: float = param(0.4, gt=0, le=1e3, doc="(2-19), Table 2-1")
    e_hat_M_e: float = param(0.08, ge=0, le=WORLD_M, doc="m, Table 2-1")
    e_tilde_M_e: float = param(0.05, ge=0, le=WORLD_M, doc="m, Table 2-1")
    e_tilde_m_e: float = param(0.05, ge=0, le=WORLD_M, doc="m, Table 2-1")
    p1: list[float] = param([-1.5, -0.86], ge=-WORLD_M, le=WORLD_M, doc="m, leader body frame (Section 2.4)")
    p2: list[float] = param([-1.5, 0.86], ge=-WORLD_M, le=WORLD_M, doc="m, leader body frame")
    a: float = param(1.0, gt=0, le=WORLD_M, doc="m, desired circle radius")
    omega: float = param(0.1, ge=-1.0, le=1.0, doc="rad/s, desired circle rate (non-zero)")
    adjacency: list[list[float]] = param([[0.0, 1.0], [1.0, 0.0]], ge=0, le=1e3,
                                         doc="follower graph (Section 1.3.2)")
    follower_reset: bool = True
    d_0_bar: float = param(0.002, gt=0, le=10, doc="m/s, leader disturbance bound, omitted")
    d_f_bar: float = param(0.002, gt=0, le=10, doc="m/s, follower disturbance bound, omitted")
    c_e: float = param(2.2, ge=0, le=1e3, doc="Lipschitz constant of f_e, (2-42)")
    c_1: float = param(0.0, ge=0, le=1e3, doc="MVT constant of N~, (2-50)")
    disturbance: SinusoidConfig = field(default_factory=SinusoidConfig)  # Assumption 2.2
    montecarlo: MonteCarloConfig = field(default_factory=MonteCarloConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)

    @property
    def steps(self) -> int:
        return int(round(self.horizon_s / self.dt))

    def problems(self) -> Iterator[tuple[str, str]]:
        if self.plant_drift not in PLANT_DRIFTS:
            yield "plant_drift", f"must be one of {', '.join(PLANT_DRIFTS)} (got {self.plant_drift!r})"
        if self.dt >= self.horizon_s:
            yield "dt", f"must be < horizon_s = {self.horizon_s:g}"
        elif self.horizon_s / self.dt > MAX_STEPS:
            yield "dt", f"horizon_s / dt = {self.horizon_s / self.dt:.3g} steps, at most {MAX_STEPS:g}"
        if self.montecarlo.draws > 100_000:
            yield "montecarlo.draws", "must be <= 100000 (one batch; larger takes hours)"
        if self.turn_radius > self.R_com:
            yield "turn_radius", f"must be <= R_com = {self.R_com:g} (the relay services the leader first)"
        if any(r > self.R_com for r in self.calibration.turn_radius):
            yield "calibration.turn_radius", f"every value must be <= R_com = {self.R_com:g}"
        if self.omega == 0:
            yield "omega", "must be non-zero (the leader's heading follows the circle)"
        for key in ("p1", "p2", "x_r_init"):
            if len(getattr(self, key)) != 2:
                yield key, "must be a planar vector [x, y]"
        if len(self.region.center) != 2:
            yield "region.center", "must be a planar vector [x, y]"
        elif len(self.p1) == 2 and len(self.p2) == 2:
            reach = self.a + max(math.hypot(*self.p1), math.hypot(*self.p2))
            if math.hypot(*self.region.center) - self.region.radius <= reach:
                yield "region", (f"the feedback region must lie outside the explored environment (Assumption "
                                 f"2.5): its nearest point is within {reach:.3g} m of the origin, where the "
                                 "explorers' desired paths run (a + max ||p_i||)")
        if any(len(x) != 2 for x in self.calibration.x_r_init):
            yield "calibration.x_r_init", "every entry must be a planar vector [x, y]"
        n = len(self.adjacency)
        if n != 2 or any(len(row) != n for row in self.adjacency):
            yield "adjacency", "must be a 2 x 2 matrix (two followers p1, p2)"
        elif any(self.adjacency[i][j] != self.adjacency[j][i] for i in range(n) for j in range(n)) \
                or any(self.adjacency[i][i] != 0 for i in range(n)):
            yield "adjacency", "must be symmetric with a zero diagonal (undirected graph)"

    def footprint(self) -> Iterator[tuple[str, float]]:
        """Estimated peak bytes of the run's batched arrays, per responsible key: the two
        recorded runs (full trajectories), the Monte Carlo batch and the sensitivity batch
        (switching signals over every step, plus the loop's bounded blocks)."""
        steps = self.steps + 1
        yield "horizon_s", 2.0 * steps * RECORD_BYTES
        yield "montecarlo.draws", float(steps * self.montecarlo.draws * SWITCHING_BYTES
                                        + self.montecarlo.draws * 4096 + BLOCK_BYTES)
        yield "calibration", float(steps * self.calibration.variants * SWITCHING_BYTES + BLOCK_BYTES)
