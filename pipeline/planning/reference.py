"""From a planned path to a reference trajectory the nonholonomic loop can follow, and the
timeline of feedback intervals a reference implies.

The planned path is a Dubins-car path: constant speed and a turn rate that jumps between
0 and +-omega_max, so v_d' would be unbounded. We smooth the turn rate in time with a
raised-cosine (Hann) kernel of width ``smoothing_s``: the result is continuous with
|v_d2| <= omega_max (an average of values within the limit) and
|v_d2'| <= (largest jump) * (kernel peak) = 2 omega_max * 2 / smoothing_s, so the reference
satisfies Assumption 3.5. The heading equals the planned one outside the kernel windows
(a symmetric kernel keeps linear functions), and q_d is integrated from it by (3-6) with
Simpson's rule, exactly as :func:`pipeline.sim.tour.exploration_reference` does for
the hand-built tour.
"""

from __future__ import annotations

import numpy as np

from pipeline.sim.tour import Reference


def hann(width: float, step: float) -> np.ndarray:
    """A discrete raised-cosine kernel of ``width`` seconds on a grid of ``step`` (sum 1; an
    odd number of taps, so that it is centred)."""
    n = max(int(round(width / step)), 1) | 1
    k = 0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(n) + 0.5) / n)
    return k / k.sum()


def to_reference(
    poses: np.ndarray, s: np.ndarray, speed: float, h: float, horizon: float, smoothing_s: float
) -> Reference:
    """The reference for a path with poses (n, 3) at arc lengths ``s`` (n,), traversed at
    ``speed`` for ``horizon`` seconds on a grid of step ``h`` (q_d, v_d, v_d' as in (3-6)-(3-9)).

    The turn rate is evaluated on a grid of step h/2 (the RK4 stage times of the loop) and
    smoothed there; the path must be at least ``speed * horizon`` long.
    """
    if s[-1] < speed * horizon - 1e-9:
        raise ValueError(f"path of {s[-1]:.3f} m is shorter than {speed * horizon:.3f} m (horizon)")
    heading = np.unwrap(poses[:, 2])
    n = int(round(horizon / h))
    fine = np.arange(2 * n + 1) * (h / 2)
    theta = np.interp(speed * fine, s, heading)
    rate = np.diff(theta) / (h / 2)  # piecewise-constant turn rate, per half step
    kernel = hann(smoothing_s, h / 2)
    pad = len(kernel)
    smooth = np.convolve(np.pad(rate, pad, mode="edge"), kernel, mode="same")[pad:-pad]
    # the smoothed heading is the kernel average of the planned one, extended before the start at
    # its first turn rate: it starts at that average (not at theta[0], which would offset the
    # whole heading wherever the turn rate changes within half a kernel of the start)
    half = len(kernel) // 2
    before = theta[0] - rate[0] * (h / 2) * np.arange(half, 0, -1)
    th0 = float(kernel @ np.concatenate([before, theta[: half + 1]]))
    th = th0 + np.concatenate([[0.0], np.cumsum(smooth) * (h / 2)])
    c, sn = np.cos(th), np.sin(th)

    def simpson(f: np.ndarray) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(h / 6 * (f[0:-1:2] + 4 * f[1::2] + f[2::2]))])

    q = np.stack([poses[0, 0] + speed * simpson(c), poses[0, 1] + speed * simpson(sn), th[::2]], axis=1)
    w_fine = np.concatenate([[smooth[0]], 0.5 * (smooth[:-1] + smooth[1:]), [smooth[-1]]])
    w = w_fine[::2]
    t = np.arange(n + 1) * h
    return Reference(
        t=t,
        q_d=q,
        v_d=np.stack([np.full(n + 1, speed), w], axis=1),
        dv_d=np.stack([np.zeros(n + 1), np.gradient(w, h)], axis=1),
        h=h,
    )


def timeline(
    xy: np.ndarray, t: np.ndarray, centers: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Intervals of a path sampled at times ``t`` inside / outside the discs of ``radius``:
    start times and whether each is inside (alternating; the first interval starts at t[0])."""
    inside = (np.linalg.norm(xy[:, None] - centers[None], axis=-1) <= radius).any(axis=1)
    change = np.flatnonzero(np.diff(inside)) + 1
    starts = np.concatenate([[0], change])
    return t[starts], inside[starts]
