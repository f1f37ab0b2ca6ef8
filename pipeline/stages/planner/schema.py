"""Config schema of the ``planner`` stage (stdlib, dataclasses and light project modules only).

``loop`` is the whole ``nonholonomic`` node: the planner derives its constraints from the
loop's gains, disturbance bound and dwell-time parameters, certifies every tour with the
loop's Monte Carlo, and its cache key follows every one of them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

from pipeline.config import param
from pipeline.stages.nonholonomic.schema import NonholonomicConfig

PLANNERS = ("tour", "planned", "frontier", "lawnmower")  # rows of ch3_planner.csv, in this order
SENSORS = ("disc", "camera")  # footprints coverage is measured with (pipeline/planning/sensor.py)
LOOP_BLOCK = 250 * 40  # floats per draw the switched loop holds at once (250-step blocks, ~40 per step)


@dataclass
class SensorConfig:
    """The footprint every tour's coverage is measured with (the hand-built tour's too):
    a disc about the vehicle, or the floor the chapter-3 camera sees (its field of view,
    aspect, height and yaw are the landmark dataset's; the range is ours)."""

    model: str = param("disc", doc="disc | camera")
    radius_m: float = param(0.5, gt=0, doc="m, disc radius")
    range_m: float = param(1.5, gt=0, doc="m, camera: the farthest floor point counted as seen")
    fov_deg: float = param(60.0, gt=0, lt=180, doc="deg, camera vertical field of view (Section 3.4)")
    width: int = param(96, ge=1, doc="px, camera image width (with height: the horizontal field)")
    height: int = param(96, ge=1, doc="px, camera image height")
    mount_height: float = param(0.25, gt=0, doc="m, camera above the floor (optical axis level)")
    mount_yaw_deg: float = param(90.0, gt=-360, lt=360, doc="deg, optical axis from the heading (+: left)")

    def problems(self) -> Iterator[tuple[str, str]]:
        import math

        if self.model not in SENSORS:
            yield "model", f"must be one of {', '.join(SENSORS)} (got {self.model!r})"
        near = self.mount_height / math.tan(math.radians(self.fov_deg) / 2)
        if self.model == "camera" and self.range_m <= near:
            yield (
                "range_m",
                f"must exceed {near:.3g} m: a level camera at mount_height = {self.mount_height:g} m "
                f"with a {self.fov_deg:g} deg field sees no floor nearer than that",
            )


@dataclass
class LimitsConfig:
    speed: float = param(
        0.7, gt=0, doc="m/s, v_d1 of the planned tours (the tour's); below c of (3-74) (Assumption 3.6)"
    )
    omega_max: float = param(
        1.5, gt=0, doc="rad/s, |v_d2| limit (Assumption 3.5); turning radius speed/omega_max"
    )
    omega_u: float = param(0.7, gt=0, doc="rad/s, |v_d2| limit while phi = u: |v_1| grows with v_d2 (3-74)")
    smoothing_s: float = param(
        0.7, gt=0, le=5, doc="s, raised-cosine smoothing of v_d2 (bounds v_d', Assumption 3.5)"
    )


@dataclass
class MarginsConfig:
    tracking_m: float = param(
        0.1, gt=0, doc="m, regions shrunk / obstacles grown by it (||q - q_d|| stays below)"
    )
    smoothing_m: float = param(0.06, ge=0, doc="m, bound on how far smoothing moves the path (audited)")
    time_s: float = param(0.1, ge=0, doc="s, slack kept on (3-72) and (3-78)")
    loiter_inset_m: float = param(0.1, ge=0, doc="m, loiter circle this far inside the shrunk region")


@dataclass
class SearchConfig:
    sample_m: float = param(0.05, gt=0, le=0.5, doc="m, pose spacing along paths and coverage-raster cell")
    stations: int = param(12, ge=3, le=72, doc="entry/exit poses per region boundary")
    offsets_deg: list[float] = param(
        [-35.0, 0.0, 35.0], gt=-90, lt=90, doc="station headings relative to the radial direction"
    )
    loiter_angles: int = param(16, ge=4, le=72, doc="loiter poses per circle and direction")
    via_points: int = param(
        8, ge=0, le=36, doc="interior poses of pass-through visits: the centre and a ring of this many"
    )
    viewpoint_spacing_m: float = param(0.3, gt=0.05, doc="m, grid of excursion viewpoints")
    headings: int = param(8, ge=1, le=36, doc="viewpoint headings")
    shortlist: int = param(48, ge=1, le=2000, doc="feasible excursions compared exactly per step")
    ladder_floor: float = param(
        0.0025, gt=0, le=1, doc="d-bar per component of the lowest level of the disturbance ladder"
    )
    ladder_per_doubling: int = param(
        8, ge=1, le=16, doc="ladder levels per doubling of d-bar: floor 2^(k / this), k = 0, 1, ..."
    )


@dataclass
class OmplConfig:
    rrt_iterations: int = param(200, ge=10, le=5000, doc="RRT* iterations per obstacle detour")
    resolution_m: float = param(
        0.02, gt=0, le=0.2, doc="m, validity-checking resolution and free-space raster"
    )


@dataclass
class CalibrationConfig:
    draws: int = param(0, ge=0, le=1000, doc="tuning draws of the hand-built tour (0: the bounds alone)")
    seed: int = param(
        1000, ge=0, doc="seed of the tuning draws; must differ from loop.seed (the reported draws)"
    )
    safety: float = param(0.25, ge=0, doc="factor 1 + safety on the largest observed/predicted ||rho||^2")


@dataclass
class PlannerConfig:
    seed: int = 0
    area: list[list[float]] = param(
        [[-1.5, -1.5], [7.5, -1.5], [7.5, 4.1], [-1.5, 4.1]], doc="exploration area polygon [[x, y], ...] (m)"
    )
    obstacles: list[list[list[float]]] = param([], doc="obstacle polygons (m)")
    start_region: int = param(0, ge=0, doc="index of the feedback region the tours start in (Assumption 3.3)")
    sensor: SensorConfig = field(default_factory=SensorConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    margins: MarginsConfig = field(default_factory=MarginsConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    ompl: OmplConfig = field(default_factory=OmplConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    draws: int = param(
        200, ge=1, le=20000, doc="Monte Carlo draws certifying every tour (held-out: loop.seed)"
    )
    coverage_points: int = param(60, ge=2, le=2000, doc="times at which coverage-over-time is evaluated")
    loop: NonholonomicConfig = field(default_factory=NonholonomicConfig)

    def problems(self) -> Iterator[tuple[str, str]]:
        from pipeline.stages.planner.build import problems

        yield from problems(self)

    def footprint(self) -> Iterator[tuple[str, float]]:
        """Peak bytes: the loop's per-draw blocks and the viewpoint-to-station Dubins tables."""
        yield "draws", self.draws * LOOP_BLOCK * 8.0
        x0 = min(p[0] for p in self.area)
        x1 = max(p[0] for p in self.area)
        y0 = min(p[1] for p in self.area)
        y1 = max(p[1] for p in self.area)
        views = (x1 - x0) * (y1 - y0) / self.search.viewpoint_spacing_m**2 * self.search.headings
        stations = len(self.loop.landmarks) * self.search.stations * len(self.search.offsets_deg)
        yield "search.viewpoint_spacing_m", 3 * views * stations * 8.0
