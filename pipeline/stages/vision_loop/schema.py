"""Config schema of stage ``vision_loop`` (stdlib and :mod:`pipeline.config` only).

``loop`` is the chapter-3 switched loop of stage ``nonholonomic`` (interpolated field by
field from its node, so this stage's key follows the controller, tour and bounds it
runs). The rules that need the landmark world import :mod:`pipeline.vision.world`
(numpy only) when they run.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

from pipeline.config import param
from pipeline.stages.nonholonomic.schema import BYTES_PER_DRAW, BYTES_PER_TRACE_STEP, SwitchedLoopConfig

VARIANTS = ("truth", "atloc", "posenet", "noisy_truth")
CAMERA_VARIANTS = ("atloc", "posenet")
ESTIMATORS = ("reset", "filtered")
CHECKPOINTS = ("best", "all")


@dataclass
class FilterConfig:
    gate: float = param(3.0, gt=0, doc="innovation gate in standard deviations (sum nu_i^2/s_i <= gate^2)")
    r_scale: float = param(1.0, gt=0, doc="measurement std = r_scale x the localizer's robust tour error")


@dataclass
class VisionMonteCarloConfig:
    draws: int = param(100, ge=1, le=10000, doc="disturbance draws, the same for every variant")


@dataclass
class VisionLoopConfig:
    seed: int = param(0, ge=0)
    loop: SwitchedLoopConfig = field(default_factory=SwitchedLoopConfig)
    world_landmarks: list[list[float]] = param([[0.0, 0.0]], doc="the landmarks stage's layout (= loop's)")
    measurement_rate_hz: float = param(10.0, gt=0, doc="camera measurements per second (Section 3.4: ~10 Hz)")
    camera_rate_hz: float = param(10.0, gt=0, doc="the dataset camera's frame rate (landmarks stage)")
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    estimators: list[str] = field(default_factory=lambda: list(ESTIMATORS))
    checkpoints: str = param("best", doc="best: the lowest validation error per variant; all: every seed")
    noise_variant: str = param("atloc", doc="whose tour-condition errors noisy_truth draws (and R) from")
    appearance: str = param("tour", doc="the dataset condition whose appearance model renders the frames")
    confidence_gate: bool = True   # drop camera measurements below the checkpoint's val-calibrated confidence
    filter: FilterConfig = field(default_factory=FilterConfig)
    montecarlo: VisionMonteCarloConfig = field(default_factory=VisionMonteCarloConfig)

    @property
    def measure_every(self) -> int:
        """RK4 steps between measurement instants."""
        return int(round(1 / (self.measurement_rate_hz * self.loop.dt)))

    def problems(self) -> Iterator[tuple[str, str]]:
        for key, values, known in (("variants", self.variants, VARIANTS),
                                   ("estimators", self.estimators, ESTIMATORS)):
            if not values or len(set(values)) != len(values) or not set(values) <= set(known):
                yield key, f"must be distinct names from {', '.join(known)} (got {values})"
        if self.checkpoints not in CHECKPOINTS:
            yield "checkpoints", f"must be one of {', '.join(CHECKPOINTS)} (got {self.checkpoints!r})"
        if self.noise_variant not in CAMERA_VARIANTS:
            yield "noise_variant", f"must be one of {', '.join(CAMERA_VARIANTS)} (got {self.noise_variant!r})"
        if self.measurement_rate_hz > self.camera_rate_hz:
            yield "measurement_rate_hz", (f"must be <= the camera's frame rate camera_rate_hz = "
                                          f"{self.camera_rate_hz:g} (landmarks.trajectory.frame_rate_hz)")
        steps = 1 / (self.measurement_rate_hz * self.loop.dt)
        if math.isfinite(steps) and (steps < 1 or abs(steps - round(steps)) > 1e-9):
            yield "measurement_rate_hz", (f"1 / (measurement_rate_hz x loop.dt) must be a whole number of "
                                          f"steps (got {steps:g})")
        if [list(map(float, p)) for p in self.world_landmarks] != [list(map(float, p)) for p in
                                                                    self.loop.landmarks]:
            yield "world_landmarks", (f"the rendered world's landmarks {self.world_landmarks} differ from "
                                      f"the loop's feedback regions {self.loop.landmarks}")
        from pipeline.vision.world import WorldSpec  # numpy only

        corner = math.sqrt(2) * WorldSpec.pillar_half_width
        if self.loop.reference.source == "tour" and self.loop.reference.pass_offset_m <= corner:
            yield "loop.reference.pass_offset_m", (f"must exceed the pillar's corner distance {corner:.3g} "
                                                   "m: the tour would drive into the landmarks and the "
                                                   "camera, looking left, would not see them")

    def footprint(self) -> Iterator[tuple[str, float]]:
        combos = len(self.variants) * len(self.estimators)
        yield "loop.dt", self.loop.horizon_steps() * BYTES_PER_TRACE_STEP * combos
        yield "montecarlo.draws", combos * self.montecarlo.draws * BYTES_PER_DRAW
