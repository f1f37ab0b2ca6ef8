"""Camera measurements as the feedback of the chapter-3 switched loop.

The Monte Carlo batch is laid out as ``combos x draws``: row ``n`` runs combination
``n // D`` (a feedback variant with an estimator) on disturbance draw ``n % D``, so every
combination meets the same disturbances, the same appearance draws and (``noisy_truth``)
the same noise. At each measurement instant :class:`CameraFeedback` finds the rows that
see a landmark (in a feedback region, the region's landmark centre inside the image),
renders the camera rows' frames across the worker pool, runs each checkpoint once on
all of its frames, and corrects the estimates (reset map psi or the gated filter).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pipeline.sim import nonholonomic as nh
from pipeline.sim.unicycle import wrap_angle
from pipeline.stages.vision_loop.schema import CAMERA_VARIANTS
from pipeline.vision import render as r
from pipeline.vision import world as lw


@dataclass(frozen=True)
class Combo:
    """One row block of the batch: a feedback variant, an estimator and (camera variants)
    the checkpoint that produces the measured pose."""

    variant: str
    estimator: str
    checkpoint: str = ""  # "<variant>/seed<k>" for a camera variant

    @property
    def name(self) -> str:
        return f"{self.checkpoint or self.variant}/{self.estimator}"


LOG_COLUMNS = ("row", "instant", "region", "error", "error_xy", "error_theta", "post", "used")


@dataclass
class MeasurementLog:
    """Every instant a row saw a landmark: row, instant, region, the measurement error
    ||y - q|| (and its position and absolute heading parts), ||e~|| after the correction
    and whether the estimator used it."""

    columns: dict[str, list[np.ndarray]] = field(default_factory=lambda: {k: [] for k in LOG_COLUMNS})
    # (row, region) -> (instant, frame, true pose, measured pose) at the row's first view of the region
    frames: dict[tuple[int, int], tuple] = field(default_factory=dict)

    def add(self, **values: np.ndarray) -> None:
        for k, v in values.items():
            self.columns[k].append(np.asarray(v))

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v) if v else np.zeros(0) for k, v in self.columns.items()}


def pose_error(y: np.ndarray, q: np.ndarray) -> np.ndarray:
    """||y - q|| of poses (3, N) with the heading difference wrapped to (-pi, pi]."""
    d = y - q
    return np.sqrt(d[0] ** 2 + d[1] ** 2 + wrap_angle(d[2]) ** 2)


def pillar_in_view(q: np.ndarray, centres: np.ndarray, half_width: float, mount: lw.Mount, cam: r.Camera
                   ) -> np.ndarray:
    """Whether any part of the landmark pillar about ``centres`` (n, 2) lies in the frame of
    each robot pose ``q`` (n, 3): its corners in front of the camera span a horizontal
    interval that overlaps the image (the landmark's pixels in the segmentation mask, found
    without rendering; the camera's vertical field covers the pillar's height here)."""
    eye, yaw = lw.camera_pose(q, mount)
    corners = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]]) * half_width
    height = np.broadcast_to(eye[:, None, 2:], (len(q), 4, 1))
    pts = np.concatenate([centres[:, None] + corners[None], height], axis=2)
    px = r.project(pts, eye[:, None], yaw[:, None], cam)
    front = px[..., 2] > cam.near
    u_lo = np.where(front, px[..., 0], np.inf).min(axis=1)
    u_hi = np.where(front, px[..., 0], -np.inf).max(axis=1)
    return front.any(axis=1) & (u_hi >= 0) & (u_lo < cam.width)


class CameraFeedback:
    """The :class:`pipeline.sim.nonholonomic.Feedback` of a vision-loop batch.

    ``predict(checkpoint, images)`` maps frames to poses (N, 3); ``render(q, appearance)``
    renders poses (N, 3) with per-frame appearance draws; ``appearance`` holds one draw per
    (disturbance draw, instant) (row ``d * instants + m``), ``noise`` (D, instants, 3) the
    noisy_truth errors; ``filter_params`` (its ``r`` (3, N): per row) drive the filtered rows;
    ``keep_rows`` are the rows whose first frame at each region visit is kept (figures).
    """

    continuous = False

    def __init__(self, *, every: int, dt: float, combos: list[Combo], draws: int, world, render, predict,
                 appearance: lw.Augment, instants: int, noise: np.ndarray, filter_params: nh.FilterParams,
                 keep_rows: set[int], progress=None):
        self.every, self.elapsed = every, every * dt
        self.combos, self.D, self.instants = combos, draws, instants
        self.world, self.render, self.predict = world, render, predict
        self.appearance, self.noise, self.fp = appearance, noise, filter_params
        self.keep_rows, self.progress = keep_rows, progress
        variant = np.repeat([c.variant for c in combos], draws)
        self.draw = np.tile(np.arange(draws), len(combos))
        self.checkpoint = np.repeat([c.checkpoint for c in combos], draws)
        self.camera = np.isin(variant, CAMERA_VARIANTS)
        self.noisy = variant == "noisy_truth"
        self.filtered = np.repeat([c.estimator == "filtered" for c in combos], draws)
        self.var = filter_params.r.copy()  # the first measurement starts the filter
        self.centres = np.asarray(world.spec.landmarks, float)
        self.log = MeasurementLog()

    def in_view(self, q: np.ndarray, region: np.ndarray) -> np.ndarray:
        """Whether the region's landmark shows in each frame (q (3, n))."""
        w = self.world
        return pillar_in_view(q.T, self.centres[region], w.spec.pillar_half_width, w.mount, w.camera)

    def measure(self, m: int, q: np.ndarray, seen: np.ndarray, region: np.ndarray) -> np.ndarray:
        """Measured poses y (3, N): the truth, truth plus drawn noise, or the localizer's output
        on the rendered frame (rows not ``seen`` keep the true pose; they are not used)."""
        y = q.copy()
        noisy = np.flatnonzero(seen & self.noisy)
        y[:, noisy] += self.noise[self.draw[noisy], m].T
        cam = np.flatnonzero(seen & self.camera)
        if cam.size:
            poses = np.stack([q[0, cam], q[1, cam], wrap_angle(q[2, cam])], axis=1)
            images = self.render(poses, self.appearance.take(self.draw[cam] * self.instants + m))
            for ckpt in np.unique(self.checkpoint[cam]):
                sel = self.checkpoint[cam] == ckpt
                y[:, cam[sel]] = self.predict(ckpt, images[sel]).T
            for i, n in enumerate(cam):
                if n in self.keep_rows and (n, region[n]) not in self.log.frames:
                    self.log.frames[(n, int(region[n]))] = (m, images[i], q[:, n].copy(), y[:, n].copy())
        return y

    def __call__(self, m: int, q: np.ndarray, q_hat: np.ndarray, inside: np.ndarray, region: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        seen = inside.copy()
        seen[inside] = self.in_view(q[:, inside], region[inside])
        y = self.measure(m, q, seen, region)
        out = nh.reset_map(q_hat, y, seen & ~self.filtered)
        used = seen & ~self.filtered
        f = np.flatnonzero(self.filtered)
        if f.size:
            fp = dataclasses.replace(self.fp, r=self.fp.r[:, f])
            out[:, f], self.var[:, f], used[f] = nh.filter_update(q_hat[:, f], self.var[:, f], y[:, f],
                                                                  seen[f], self.elapsed, fp)
        rows = np.flatnonzero(seen)
        d = y[:, rows] - q[:, rows]
        self.log.add(row=rows, instant=np.full(rows.size, m), region=region[rows],
                     error=pose_error(y[:, rows], q[:, rows]), error_xy=np.hypot(d[0], d[1]),
                     error_theta=np.abs(wrap_angle(d[2])), post=pose_error(out[:, rows], q[:, rows]),
                     used=used[rows])
        if self.progress is not None:
            self.progress(1)
        return seen, out
