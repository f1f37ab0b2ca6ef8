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
import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.sim import nonholonomic as nh
from pipeline.sim.unicycle import wrap_angle
from pipeline.stages.vision_loop.schema import CAMERA_VARIANTS
from pipeline.vision import render as r
from pipeline.vision import world as lw
from pipeline.vision.appearance import AppearanceDraws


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


# a pillar's corners counter-clockwise (units of its half width); face k joins corners k and k + 1
_CORNERS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
_NORMALS = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
_NEXT = np.array([1, 2, 3, 0])


def landmark_fraction(q: np.ndarray, centres: np.ndarray, half_width: float, height: float, mount: lw.Mount,
                      cam: r.Camera) -> np.ndarray:
    """Fraction of each frame's pixels that show the landmark pillar about ``centres`` (n, 2),
    for robot poses ``q`` (n, 3): what the segmentation mask counts, found without rendering.

    The camera is level, so a side face of the (square, axis-aligned) pillar projects to a
    quadrilateral whose vertical edges are the corners' and whose top and bottom edges are
    straight lines in the image; the pixels of each image column inside the faces that look
    at the camera are counted (top and bottom faces are hidden while the camera is within
    the pillar's height). A face with a corner behind the camera counts as not visible.
    """
    eye, yaw = lw.camera_pose(q, mount)
    xy = centres[:, None] + _CORNERS[None] * half_width  # (n, 4, 2)
    pts = np.empty((len(q), 4, 2, 3))  # corner, bottom/top, (x, y, z)
    pts[..., :2], pts[..., 2] = xy[:, :, None], (0.0, height)
    px = r.project(pts, eye[:, None, None], yaw[:, None, None], cam)
    a, b = px, px[:, _NEXT]  # the two vertical edges of each face
    mid = centres[:, None] + 0.5 * (xy + xy[:, _NEXT] - 2 * centres[:, None])
    faces = np.einsum("fk,nfk->nf", _NORMALS, eye[:, None, :2] - mid) > 0
    faces &= (a[:, :, 0, 2] > cam.near) & (b[:, :, 0, 2] > cam.near)
    ua, ub = a[:, :, 0, 0, None], b[:, :, 0, 0, None]
    cols = np.arange(cam.width) + 0.5
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (cols - ua) / (ub - ua)
    inside = faces[..., None] & (cols >= np.minimum(ua, ub)) & (cols < np.maximum(ua, ub))
    top = a[:, :, 1, 1, None] + t * (b[:, :, 1, 1, None] - a[:, :, 1, 1, None])
    bottom = a[:, :, 0, 1, None] + t * (b[:, :, 0, 1, None] - a[:, :, 0, 1, None])
    shown = np.clip(bottom, 0, cam.height) - np.clip(top, 0, cam.height)
    return np.where(inside, np.maximum(shown, 0.0), 0.0).sum(axis=(1, 2)) / (cam.width * cam.height)


class CameraFeedback:
    """The :class:`pipeline.sim.nonholonomic.Feedback` of a vision-loop batch.

    ``predict(checkpoint, images)`` maps frames to poses (N, 3) and landmark confidences
    (N,); a camera frame is a measurement only if its confidence reaches the checkpoint's
    ``min_confidence`` (rejected ones are logged, not used); ``render(q, appearance)``
    renders poses (N, 3) with per-frame appearance draws and says which frames the
    segmentation mask finds in view (``FramePool.render``); ``appearance`` holds one draw per
    (disturbance draw, instant) (row ``d * instants + m``), ``noise`` (D, instants, 3) the
    noisy_truth errors; ``filter_params`` (its ``r`` (3, N): per row) drive the filtered rows;
    ``keep_rows`` are the rows whose first frame at each region visit is kept (figures).
    """

    continuous = False

    def __init__(self, *, every: int, dt: float, combos: list[Combo], draws: int, world, render, predict,
                 min_confidence: dict[str, float], appearance: AppearanceDraws, instants: int,
                 noise: np.ndarray, filter_params: nh.FilterParams,
                 keep_rows: set[int], progress=None):
        self.every, self.elapsed, self.instants = every, every * dt, instants
        self.world, self.render, self.predict = world, render, predict
        self.min_confidence = min_confidence
        self.appearance, self.noise = appearance, noise
        self.keep_rows, self.progress = keep_rows, progress
        variant = np.repeat([c.variant for c in combos], draws)
        self.draw = np.tile(np.arange(draws), len(combos))
        self.checkpoint = np.repeat([c.checkpoint for c in combos], draws)
        self.camera = np.isin(variant, CAMERA_VARIANTS)
        self.noisy = variant == "noisy_truth"
        self.filtered = np.repeat([c.estimator == "filtered" for c in combos], draws)
        self.filtered_rows = np.flatnonzero(self.filtered)
        self.filter_params = dataclasses.replace(filter_params, r=filter_params.r[:, self.filtered_rows])
        self.var = filter_params.r.copy()  # the first measurement starts the filter
        self.centres = np.asarray(world.spec.landmarks, float)
        self.log = MeasurementLog()
        self.rendered = self.mask_agrees = 0  # frames rendered; of them, seen in view by the mask too
        self.cpu_s = {"render": 0.0, "inference": 0.0}  # this process's CPU time in each (timing only)

    def in_view(self, q: np.ndarray, region: np.ndarray) -> np.ndarray:
        """Whether the region's landmark covers at least ``world.in_view_fraction`` of each frame."""
        w = self.world
        shown = landmark_fraction(q.T, self.centres[region], w.spec.pillar_half_width, w.spec.pillar_height,
                                  w.mount, w.camera)
        return shown >= w.in_view_fraction

    def measure(self, m: int, q: np.ndarray, seen: np.ndarray, region: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Measured poses y (3, N): the truth, truth plus drawn noise, or the localizer's output
        on the rendered frame (rows not ``seen`` keep the true pose; they are not used), and
        whether each row's measurement is confident enough to use (N,)."""
        y, confident = q.copy(), np.ones(q.shape[1], bool)
        noisy = np.flatnonzero(seen & self.noisy)
        y[:, noisy] += self.noise[self.draw[noisy], m].T
        cam = np.flatnonzero(seen & self.camera)
        if cam.size:
            poses = np.stack([q[0, cam], q[1, cam], wrap_angle(q[2, cam])], axis=1)
            t0 = time.process_time()
            images, mask = self.render(poses, self.appearance.take(self.draw[cam] * self.instants + m))
            t1 = time.process_time()
            self.rendered += len(cam)
            self.mask_agrees += int(mask.sum())
            for ckpt in np.unique(self.checkpoint[cam]):
                sel = self.checkpoint[cam] == ckpt
                poses, conf = self.predict(ckpt, images[sel])
                y[:, cam[sel]] = poses.T
                confident[cam[sel]] = conf >= self.min_confidence[ckpt]
            self.cpu_s["render"] += t1 - t0
            self.cpu_s["inference"] += time.process_time() - t1
            for i, n in enumerate(cam):
                key = (int(n), int(region[n]))
                if key[0] in self.keep_rows and key not in self.log.frames:
                    self.log.frames[key] = (m, images[i], q[:, n].copy(), y[:, n].copy())
        return y, confident

    def __call__(self, m: int, q: np.ndarray, q_hat: np.ndarray, inside: np.ndarray, region: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        seen = inside.copy()
        if inside.any():
            seen[inside] = self.in_view(q[:, inside], region[inside])
        # without a landmark in view there is nothing to render or reset (the filtered rows'
        # spread still grows)
        y, confident = self.measure(m, q, seen, region) if seen.any() else (q, seen)
        usable = seen & confident
        used = usable & ~self.filtered
        out = nh.reset_map(q_hat, y, used) if used.any() else q_hat.copy()
        f = self.filtered_rows
        if f.size:
            out[:, f], self.var[:, f], used[f] = nh.filter_update(q_hat[:, f], self.var[:, f], y[:, f],
                                                                  usable[f], self.elapsed, self.filter_params)
        rows = np.flatnonzero(seen)
        if rows.size:
            d = y[:, rows] - q[:, rows]
            self.log.add(row=rows, instant=np.full(rows.size, m), region=region[rows],
                         error=pose_error(y[:, rows], q[:, rows]), error_xy=np.hypot(d[0], d[1]),
                         error_theta=np.abs(wrap_angle(d[2])), post=pose_error(out[:, rows], q[:, rows]),
                         used=used[rows])
        if self.progress is not None:
            self.progress(1)
        return seen, out
