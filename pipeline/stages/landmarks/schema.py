"""Config schema of stage ``landmarks`` (stdlib, dataclasses and :mod:`pipeline.config` only).

The dataset is a set of named *sets* (``sets.<name>``), each one trajectory family about
every landmark, rendered under one named appearance model (``appearance.<name>``) and
assigned to a split (train / val / test); a test set also names its *condition*, the
generalisation question it answers (:data:`CONDITIONS`). A val set may name a validation
condition (:data:`VAL_CONDITIONS`): ``shifted_appearance`` frames, outside the training
appearance but disjoint from the held-out test ranges, let augmentation be tuned for
appearance robustness on validation data only.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

from pipeline.config import param, problems_of
from pipeline.vision import PILLAR_HALF_WIDTH, ROBOT_RADIUS

SPLITS = ("train", "val", "test")
CONDITIONS = ("iid", "held_out_trajectory", "held_out_appearance", "tour")
VAL_CONDITIONS = ("shifted_appearance",)
FAMILIES = ("circle", "free", "pass", "approach", "tour")
MIN_PIXELS = 16            # smallest image side the stage renders
CLEARANCE_M = PILLAR_HALF_WIDTH + ROBOT_RADIUS  # the robot's centre never gets closer to a pillar's centre


def _band_problems(obj, keys: tuple[str, ...]) -> Iterator[tuple[str, str]]:
    for key in keys:
        lo_hi = getattr(obj, key)
        if len(lo_hi) != 2 or lo_hi[0] > lo_hi[1]:
            yield key, f"must be [low, high] with low <= high (got {lo_hi})"


@dataclass
class CameraConfig:
    width: int = param(96, ge=MIN_PIXELS, le=1024, doc="pixels")
    height: int = param(96, ge=MIN_PIXELS, le=1024, doc="pixels")
    fov_deg: float = param(60.0, gt=0, lt=180, doc="vertical field of view")
    near: float = param(0.05, gt=0, doc="m")
    far: float = param(15.0, gt=0, le=1000, doc="m")
    mount_height: float = param(0.25, gt=0, le=1.4, doc="m above the floor")
    mount_yaw_deg: float = param(90.0, ge=-180, le=180, doc="Section 3.4: perpendicular to the heading")

    def problems(self):
        if self.far <= self.near:
            yield "far", f"must be > near ({self.near})"

    @property
    def half_fov_h(self) -> float:
        """Half the horizontal field of view (rad)."""
        return math.atan(self.width / self.height * math.tan(math.radians(self.fov_deg) / 2))


@dataclass
class CircleConfig:
    """The closed-loop circles of Section 3.4: (3-1) + (3-80), bounded disturbances."""

    f: float = param(0.05, gt=0, le=10, doc="Hz, Section 3.4")
    k1: float = param(0.5, gt=0, doc="(3-80)")
    k2: float = param(3.0, gt=0, doc="(3-80)")
    dt: float = param(0.05, gt=0, le=1, doc="s, RK4 step")
    disturbance_bound: list[float] = param([0.03, 0.03, 0.05], ge=0, doc="Assumption 3.1")
    initial_error: list[float] = param([0.03, 0.03, 0.05], ge=0)

    def problems(self):
        for key in ("disturbance_bound", "initial_error"):
            if len(getattr(self, key)) != 3:
                yield key, "needs three components (x, y, theta)"


@dataclass
class TourConfig:
    """The chapter-3 exploration tour, as stage ``nonholonomic`` drives it (interpolated)."""

    order: list[int] = param([0, 1, 2, 3, 4], ge=0, doc="landmark visiting order (Remark 3.1)")
    speed: float = param(0.5, gt=0, le=10, doc="m/s, v_d1 (3-9)")
    omega_peak: float = param(1.5, gt=0, le=100, doc="rad/s, Assumption 3.5")
    alpha_peak: float = param(4.0, gt=0, le=1000, doc="rad/s^2, peak turn acceleration (Assumption 3.5)")
    pass_offset_m: float = param(0.5, ge=0, doc="m, closest approach to each landmark on the camera side")


@dataclass
class AppearanceConfig:
    """Ranges [low, high] of the per-frame appearance draws (pipeline.vision.appearance)."""

    light_jitter: float = param(0.0, ge=0, le=2)
    ambient: list[float] = param([0.6, 0.6], ge=0, le=1)
    diffuse: list[float] = param([0.35, 0.35], ge=0, le=1)
    colour_shift: list[float] = param([0.0, 0.0], ge=0, le=1, doc="|c|: red gain e^c, blue e^-c")
    exposure: list[float] = param([1.0, 1.0], gt=0, le=4)
    noise_std: list[float] = param([0.0, 0.0], ge=0, le=64, doc="grey levels")
    blur_prob: float = param(0.0, ge=0, le=1)
    blur_px: list[float] = param([1.0, 1.0], ge=1, le=16, doc="horizontal motion blur length")
    occluder_prob: float = param(0.0, ge=0, le=1)
    occluder_size: list[float] = param([0.1, 0.2], gt=0, le=0.5, doc="fractions of the image side")
    decor_seeds: list[int] = param([0], ge=0, le=2**31 - 1,
                                   doc="wall/floor/clutter textures (landmarks stay fixed)")

    def problems(self):
        yield from _band_problems(self, ("ambient", "diffuse", "colour_shift", "exposure", "noise_std",
                                         "blur_px", "occluder_size"))
        if not self.decor_seeds:
            yield "decor_seeds", "needs at least one seed"


@dataclass
class SetConfig:
    """One trajectory family about every landmark, in one split and appearance.

    Per landmark: ``sequences`` sequences of ``frames`` frames (circle: frames at the frame
    rate; free: independent poses; pass/approach: evenly spaced along the drive; tour:
    ``sequences`` jittered copies of the tour's frames within ``reach_m``, ``frames``
    unused). ``distance_m`` is the circle radius band, the free poses' annulus, or the
    closest-approach band of a pass/approach.
    """

    split: str = "train"
    condition: str = ""   # test sets: one of CONDITIONS; val sets: empty or one of VAL_CONDITIONS
    family: str = "circle"
    appearance: str = "train"
    sequences: int = param(1, ge=1, le=100_000, doc="per landmark")
    frames: int = param(100, ge=1, le=100_000, doc="per sequence")
    distance_m: list[float] = param([0.8, 0.8], gt=0, doc="m, radius / annulus / closest approach")
    reach_m: float = param(0.8, gt=0, doc="m, pass/approach/tour frames lie this close to the landmark")
    bearing_deg: float = param(25.0, ge=0, le=90, doc="free: landmark up to this far off the optical axis")
    curvature: list[float] = param([0.0, 0.0], ge=-2, le=2, doc="1/m, pass/approach path curvature band")
    jitter: list[float] = param([0.0, 0.0, 0.0], ge=0, le=1, doc="tour: tracking error (m, m, rad)")

    def problems(self):
        if self.split not in SPLITS:
            yield "split", f"must be one of {', '.join(SPLITS)} (got {self.split!r})"
        if self.family not in FAMILIES:
            yield "family", f"unknown trajectory family {self.family!r} (known: {', '.join(FAMILIES)})"
        if self.split == "test" and self.condition not in CONDITIONS:
            yield "condition", f"a test set needs one of {', '.join(CONDITIONS)} (got {self.condition!r})"
        if self.split == "val" and self.condition not in ("", *VAL_CONDITIONS):
            yield "condition", f"a val set's condition is empty or one of {', '.join(VAL_CONDITIONS)} " \
                               f"(got {self.condition!r})"
        if self.split == "train" and self.condition:
            yield "condition", "training sets have no condition"
        yield from _band_problems(self, ("distance_m", "curvature"))
        if len(self.jitter) != 3:
            yield "jitter", "needs three components (x, y, theta)"
        if self.distance_m and self.distance_m[0] < CLEARANCE_M:
            yield "distance_m", f"must keep the robot off the pillar: >= {CLEARANCE_M:g} m"
        if self.family in ("pass", "approach") and self.distance_m and self.distance_m[-1] >= self.reach_m:
            yield "reach_m", f"must exceed the closest approach ({self.distance_m[-1]:g} m)"

    def max_distance(self) -> float:
        """The farthest this set's frames get from their landmark (m)."""
        return self.distance_m[-1] if self.family in ("circle", "free") else self.reach_m


@dataclass
class LandmarksConfig:
    seed: int = param(0, ge=0)
    # the room is built around the landmarks and the tour planned through them: bounded so
    # that validation's own planning of the frames stays small
    landmarks: list[list[float]] = param([[0.0, 0.0]], ge=-1000, le=1000, doc="m, Section 3.4, conf/world")
    region_radius: float = param(0.8, gt=0, doc="m, feedback region radius")
    world_seed: int = param(0, ge=0, doc="landmark patterns and clutter layout")
    clutter: int = param(12, ge=0, le=200)
    wall_margin: float = param(2.5, gt=0, le=50, doc="m, walls beyond the outermost landmarks")
    frame_rate_hz: float = param(10.0, gt=0, le=1000)
    in_view_fraction: float = param(0.02, gt=0, le=1, doc="least image fraction showing the landmark")
    camera: CameraConfig = field(default_factory=CameraConfig)
    circle: CircleConfig = field(default_factory=CircleConfig)
    tour: TourConfig = field(default_factory=TourConfig)
    appearance: dict[str, AppearanceConfig] = field(default_factory=dict)
    sets: dict[str, SetConfig] = field(default_factory=dict)

    @property
    def frame_every(self) -> int:
        return int(round(1 / (self.frame_rate_hz * self.circle.dt)))

    def problems(self):
        cheap = list(self._static_problems())
        yield from cheap
        if not cheap:  # the geometry is only worth planning for a config that is otherwise sound
            yield from self._in_view_problems()

    def _static_problems(self) -> Iterator[tuple[str, str]]:
        if not self.landmarks or any(len(p) != 2 for p in self.landmarks):
            yield "landmarks", "must be a non-empty list of [x, y]"
            return
        steps = 1 / (self.frame_rate_hz * self.circle.dt)
        if steps < 1 or abs(steps - round(steps)) > 1e-9:
            yield "circle.dt", f"1 / (frame_rate_hz * dt) must be a whole number of steps (got {steps:g})"
        if any(not 0 <= j < len(self.landmarks) for j in self.tour.order):
            yield "tour.order", f"indices must lie in [0, {len(self.landmarks)})"
        if self.tour.pass_offset_m >= self.region_radius:  # as nonholonomic checks its copy
            yield "tour.pass_offset_m", f"must be < region_radius = {self.region_radius:g} (to enter regions)"
        # entries of the dict nodes: their bounds and rules (validation recurses into
        # dataclass fields only)
        for group in ("appearance", "sets"):
            for name, item in getattr(self, group).items():
                yield from problems_of(item, f"{group}.{name}")
        for split in SPLITS:
            if not any(s.split == split for s in self.sets.values()):
                yield "sets", f"the {split!r} split is empty: give it at least one set"
        clear = self._region_clearance()
        looks: dict[str, str] = {}   # condition -> appearance (World.condition_appearance)
        for name, s in self.sets.items():
            condition = s.condition or s.split
            if looks.setdefault(condition, s.appearance) != s.appearance:
                yield f"sets.{name}.appearance", (f"every set of condition {condition!r} must share one "
                                                  f"appearance (another uses {looks[condition]!r})")
            if s.appearance not in self.appearance:
                yield f"sets.{name}.appearance", (f"unknown appearance {s.appearance!r} "
                                                  f"(known: {', '.join(sorted(self.appearance))})")
            key = "distance_m" if s.family in ("circle", "free") else "reach_m"
            if s.max_distance() >= clear:
                yield f"sets.{name}.{key}", (f"{s.max_distance():g} m reaches another landmark's side, its "
                                             f"feedback region or a wall: must be < {clear:.3g} m")
        yield from self._decor_problems(looks)

    def _decor_problems(self, looks: dict[str, str]) -> Iterator[tuple[str, str]]:
        """A shifted or held-out look must be unseen: its decors (wall, floor, clutter
        textures) in no training frame, and the held-out test decors in no other condition
        (validation included, or tuning on val would see them)."""
        decors = {c: set(self.appearance[a].decor_seeds) for c, a in looks.items() if a in self.appearance}
        for cond, others in (("shifted_appearance", ("train",)),
                             ("held_out_appearance", tuple(c for c in decors if c != "held_out_appearance"))):
            if cond not in decors:
                continue
            for other in others:
                shared = decors[cond] & decors.get(other, set())
                if shared:
                    yield f"appearance.{looks[cond]}.decor_seeds", (
                        f"decor seed(s) {sorted(shared)} of condition {cond!r} also appear in {other!r} "
                        f"(appearance {looks[other]!r}): a held-out look needs decors of its own")
                    break

    def _region_clearance(self) -> float:
        """How far frames may stray from their landmark: nearer to it than to any other,
        outside every other feedback region, and off the walls (with the robot's radius)."""
        gaps = [math.dist(a, b) for i, a in enumerate(self.landmarks) for b in self.landmarks[i + 1:]]
        return min([min(g / 2, g - self.region_radius) for g in gaps] + [self.wall_margin - ROBOT_RADIUS])

    def _in_view_problems(self) -> Iterator[tuple[str, str]]:
        """A set none of whose planned frames sees its landmark, decided from geometry (the
        landmark centre's projection) before anything is rendered."""
        from pipeline.stages.landmarks.plan import centre_in_view, plan_frames

        try:
            frames = plan_frames(self, closed_loop=False)
        except ValueError as err:  # the tour geometry (e.g. a U-turn)
            yield "tour", str(err)
            return
        seen = centre_in_view(self, frames)
        for k, name in enumerate(self.sets):
            if not seen[frames.set_index == k].any():
                family, yaw = self.sets[name].family, self.camera.mount_yaw_deg
                yield f"sets.{name}", (f"no frame has its landmark in view (family {family!r}, camera yaw "
                                       f"{yaw:g} deg): nothing to train on or score")

    def footprint(self) -> Iterator[tuple[str, float]]:
        """Peak bytes the frames imply: the image file, and the localizer's in-memory
        training frames (uint8) with a float32 batch copy per training process."""
        pixels = self.camera.width * self.camera.height * 3
        for name, s in self.sets.items():
            frames = len(self.landmarks) * s.sequences * s.frames
            yield f"sets.{name}.sequences", frames * pixels * (2 if s.split == "train" else 1)
