"""Robot poses of the camera dataset's trajectory families (Section 3.4 and beyond).

Pure numpy. Each family places the robot near one landmark (the origin of a feedback
region, Assumption 3.2) with the landmark on the camera's side:

- ``circle``: closed-loop circle tracking about the landmark, (3-1) + (3-80) with bounded
  disturbances (Assumption 3.1): the paper's own trajectory, at any radius;
- ``free``: poses drawn inside an annulus about the landmark, the heading decoupled from
  the position: the landmark lies up to ``bearing`` off the optical axis;
- ``pass``: straight or gently curved drives (a unicycle with constant inputs) through
  the region, passing the landmark on the camera side; ``approach``: the entering half of
  such a drive, starting outside the region, as the exploration tour arrives;
- ``tour``: the chapter-3 exploration reference (3-6)-(3-9) of the ``nonholonomic`` stage,
  sampled at the frame rate inside the regions, with a tracking-error jitter.

Poses are world-frame ``[x, y, theta]`` with ``theta`` wrapped to (-pi, pi].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from pipeline.sim.disturbance import SinusoidDisturbance, sinusoid_disturbance
from pipeline.sim.unicycle import (
    circle_reference,
    circle_tracking_control,
    integrate_rk4,
    unicycle_rhs,
    wrap_angle,
)


@dataclass(frozen=True)
class CircleSpec:
    """Closed-loop circle tracking, (3-1) + (3-80), sampled as camera frames."""

    f: float                 # Hz, circle frequency (Section 3.4)
    k1: float                # (3-80)
    k2: float                # (3-80)
    dt: float                # s, RK4 step
    frame_every: int         # RK4 steps per frame
    frames: int              # frames per sequence
    disturbance_bound: tuple[float, float, float]  # |d_i| bounds, Assumption 3.1 (m/s, m/s, rad/s)
    initial_error: tuple[float, float, float]      # max |q(0) - q_d(0)| per component


def _circle_reference(t: float | np.ndarray, centres: np.ndarray, radii: np.ndarray, phases: np.ndarray,
                      f: float) -> np.ndarray:
    """Reference poses (S, 3) of several circles at time ``t``, or (T, S, 3) for times (T,)."""
    unit, _ = circle_reference(np.asarray(t)[..., None], np.zeros(2), 1.0, f, phases)  # heading: radius-free
    return np.concatenate([centres + radii[:, None] * unit[..., :2], unit[..., 2:]], axis=-1)


def reference_circles(centres: np.ndarray, radii: np.ndarray, phases: np.ndarray, seeds: Sequence[int],
                      spec: CircleSpec) -> tuple[np.ndarray, np.ndarray]:
    """The reference circles of :func:`simulate_circles` at its frame times, ``t`` (F,) and
    ``q`` (S, F, 3): no controller, no disturbance (``seeds`` unused: same signature)."""
    t = np.arange(spec.frames) * spec.frame_every * spec.dt
    q = _circle_reference(t, np.asarray(centres, float), np.asarray(radii, float), np.asarray(phases, float),
                          spec.f)
    return t, q.transpose(1, 0, 2)


def simulate_circles(centres: np.ndarray, radii: np.ndarray, phases: np.ndarray,
                     seeds: Sequence[int], spec: CircleSpec) -> tuple[np.ndarray, np.ndarray]:
    """Robot poses of several sequences, each driven around its circle by (3-80).

    ``centres`` (S, 2), ``radii`` and ``phases`` (S,); sequence ``s`` draws its initial
    error and disturbance from ``seeds[s]`` alone, so results do not depend on which
    sequences are simulated together. Returns ``t`` (F,) and ``q`` (S, F, 3) at the frame
    times. Radii may all differ (one batch): (3-80)'s ``v_1r = 2 pi f r`` is per sequence.
    """
    centres, radii, phases = np.asarray(centres, float), np.asarray(radii, float), np.asarray(phases, float)
    n_steps = (spec.frames - 1) * spec.frame_every + 1
    t = np.arange(n_steps) * spec.dt
    rngs = [np.random.default_rng(s) for s in seeds]
    q0_err = np.stack([g.uniform(-1, 1, 3) for g in rngs]) * np.asarray(spec.initial_error)
    dist = SinusoidDisturbance.concat(
        [sinusoid_disturbance(g, 1, 3, np.asarray(spec.disturbance_bound, float)) for g in rngs])
    v_r = np.column_stack([2 * np.pi * spec.f * radii, np.full(len(radii), 2 * np.pi * spec.f)])
    reference = partial(_circle_reference, centres=centres, radii=radii, phases=phases, f=spec.f)

    def rhs(tk: float, qk: np.ndarray) -> np.ndarray:
        return unicycle_rhs(qk, circle_tracking_control(qk, reference(tk), v_r, spec.k1, spec.k2), dist(tk))

    q_start = reference(0.0)
    traj = integrate_rk4(rhs, q_start + q0_err, t)  # (T, S, 3)
    q = traj[::spec.frame_every].transpose(1, 0, 2).copy()
    q[..., 2] = wrap_angle(q[..., 2])
    return t[::spec.frame_every], q


def free_poses(rng: np.random.Generator, centre: np.ndarray, n: int, distance: tuple[float, float],
               bearing: float, mount_yaw: float) -> np.ndarray:
    """``n`` poses (n, 3) about ``centre``: positions uniform (by area) in the annulus
    ``distance = (inner, outer)`` m, headings such that the landmark lies uniformly up to
    ``bearing`` rad either side of the optical axis (camera yaw = heading + ``mount_yaw``)."""
    r = np.sqrt(rng.uniform(distance[0] ** 2, distance[1] ** 2, n))
    polar = rng.uniform(-np.pi, np.pi, n)
    off_axis = rng.uniform(-bearing, bearing, n)
    xy = np.asarray(centre, float) + r[:, None] * np.stack([np.cos(polar), np.sin(polar)], axis=1)
    heading = wrap_angle(polar + np.pi - off_axis - mount_yaw)  # camera looks back at the centre
    return np.column_stack([xy, heading])


def arc(start: np.ndarray, heading: np.ndarray, curvature: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses (..., n, 3) of unicycles with constant inputs (v, kappa v), (3-1) without
    disturbance, at arc lengths ``s`` (..., n) (m, negative: before the start pose) from
    start positions (..., 2), headings (...) and curvatures (...)."""
    s = np.asarray(s, float)
    h, k = np.asarray(heading, float)[..., None], np.asarray(curvature, float)[..., None]
    start = np.asarray(start, float)
    # sin(k s)/k and (1 - cos(k s))/k, continuous at k = 0
    along = s * np.sinc(k * s / np.pi)
    side = k * s**2 / 2 * np.sinc(k * s / (2 * np.pi)) ** 2
    c, sn = np.cos(h), np.sin(h)
    x = start[..., 0:1] + along * c - side * sn
    y = start[..., 1:2] + along * sn + side * c
    return np.stack([x, y, wrap_angle(h + k * s)], axis=-1)


def pass_poses(centre: np.ndarray, closest: np.ndarray, polar: np.ndarray, curvature: np.ndarray,
               reach: float, frames: int, mount_yaw: float, entering_only: bool = False, grid: int = 801
               ) -> tuple[np.ndarray, np.ndarray]:
    """Drives past landmarks: for each of S drives, ``frames`` poses evenly spaced in arc
    length over the part of the drive within ``reach`` m of its landmark.

    At arc length 0 drive i is ``closest[i]`` m from ``centre[i]`` (S, 2), in direction
    ``polar[i]``, with the landmark straight along the optical axis; the path is an arc of
    ``curvature[i]`` (1/m, 0: straight). ``entering_only`` keeps the half before arc
    length 0 (an approach). Returns the poses (S, frames, 3) and arc lengths (S, frames).
    """
    centre, closest = np.asarray(centre, float), np.asarray(closest, float)
    polar, n = np.asarray(polar, float), len(closest)
    start = centre + closest[:, None] * np.stack([np.cos(polar), np.sin(polar)], axis=1)
    heading = polar + np.pi - mount_yaw
    span = 2.0 * reach + np.pi * closest  # longer than any drive within reach of the centre
    s = span[:, None] * np.linspace(-1.0, 1.0, grid)
    q = arc(start, heading, curvature, s)
    inside = np.hypot(q[..., 0] - centre[:, None, 0], q[..., 1] - centre[:, None, 1]) <= reach
    mid, rows = grid // 2, np.arange(n)
    # the contiguous stretch within reach around s = 0
    back, ahead = inside[:, mid::-1], inside[:, mid:]
    lo = np.where(back.all(axis=1), 0, mid - np.argmin(back, axis=1) + 1)
    hi = np.where(ahead.all(axis=1), grid - 1, mid + np.argmin(ahead, axis=1) - 1)
    s_lo, s_hi = s[rows, lo], (np.zeros(n) if entering_only else s[rows, hi])
    s_frames = s_lo[:, None] + (s_hi - s_lo)[:, None] * np.linspace(0.0, 1.0, frames)
    return arc(start, heading, curvature, s_frames), s_frames


def jitter(rng: np.random.Generator, q: np.ndarray, bound: Sequence[float]) -> np.ndarray:
    """``q`` plus a uniform perturbation within ``+-bound`` per component (a tracking error)."""
    out = np.asarray(q, float) + rng.uniform(-1.0, 1.0, np.shape(q)) * np.asarray(bound, float)
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def nearest_landmark(q: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the landmark nearest to each pose (..., 3) and its distance (m)."""
    d = np.hypot(np.asarray(q)[..., None, 0] - centres[:, 0], np.asarray(q)[..., None, 1] - centres[:, 1])
    return d.argmin(axis=-1), d.min(axis=-1)
