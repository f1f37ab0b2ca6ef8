"""Unicycle kinematics (3-1)-(3-5), the circle reference of Section 3.4, the circle
tracking controller (3-80), and a fixed-step RK4 integrator.

Every function is vectorised over leading axes: a pose ``q`` is ``(..., 3)`` =
``[x, y, theta]``, a velocity ``v`` is ``(..., 2)`` = ``[linear, angular]``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(a, dtype=float)
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def input_matrix(q: np.ndarray) -> np.ndarray:
    """S(q) of (3-3): shape (..., 3, 2)."""
    q = np.asarray(q, dtype=float)
    th = q[..., 2]
    s = np.zeros(q.shape[:-1] + (3, 2))
    s[..., 0, 0] = np.cos(th)
    s[..., 1, 0] = np.sin(th)
    s[..., 2, 1] = 1.0
    return s


def unicycle_rhs(q: np.ndarray, v: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
    """(3-1): ``q' = S(q) v + d``; ``d`` (..., 3) is the exogenous disturbance (3-5)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    lead = np.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    th = np.broadcast_to(q[..., 2], lead)
    v1, v2 = np.broadcast_to(v[..., 0], lead), np.broadcast_to(v[..., 1], lead)
    dq = np.stack([v1 * np.cos(th), v1 * np.sin(th), v2], axis=-1)
    return dq if d is None else dq + np.asarray(d, dtype=float)


def circle_reference(t: np.ndarray | float, center: np.ndarray, r: float, f: float,
                     phase: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Counter-clockwise circle of radius ``r`` about ``center`` at ``f`` Hz (Section 3.4).

    Returns the desired pose ``q_d`` (..., 3) at time(s) ``t`` (heading tangent to the
    circle, i.e. polar angle + pi/2, wrapped) and the constant reference velocities
    ``v_r = [v_1r, v_2r] = [2 pi f r, 2 pi f]`` (the expression under (3-80) simplifies
    to ``2 pi f r`` since sin^2 + cos^2 = 1).
    """
    t = np.asarray(t, dtype=float)
    center = np.asarray(center, dtype=float)
    ang = 2 * np.pi * f * t + phase
    q_d = np.stack([center[..., 0] + r * np.cos(ang), center[..., 1] + r * np.sin(ang),
                    wrap_angle(ang + np.pi / 2)], axis=-1)
    v_r = np.array([2 * np.pi * f * r, 2 * np.pi * f])
    return q_d, v_r


def circle_errors(q: np.ndarray, q_d: np.ndarray) -> np.ndarray:
    """The errors under (3-80): ``[e1, e2] = R(theta)^T [x~, y~]``, ``e3 = wrap(theta~)``."""
    q = np.asarray(q, dtype=float)
    diff = q - np.asarray(q_d, dtype=float)
    c, s = np.cos(q[..., 2]), np.sin(q[..., 2])
    e1 = c * diff[..., 0] + s * diff[..., 1]
    e2 = -s * diff[..., 0] + c * diff[..., 1]
    return np.stack([e1, e2, wrap_angle(diff[..., 2])], axis=-1)


def circle_tracking_control(q: np.ndarray, q_d: np.ndarray, v_r: np.ndarray,
                            k1: float, k2: float) -> np.ndarray:
    """Time-varying tracking controller (3-80); ``sin(e3)/e3 -> 1`` at ``e3 = 0``.

    ``v_1 = -k1 e1 + v_1r cos(e3)``, ``v_2 = -v_1r sinc(e3) e2 - k2 e3 + v_2r``.
    """
    e = circle_errors(q, q_d)
    v_r = np.asarray(v_r, dtype=float)
    sinc = np.sinc(e[..., 2] / np.pi)  # numpy's sinc is sin(pi x)/(pi x)
    v1 = -k1 * e[..., 0] + v_r[..., 0] * np.cos(e[..., 2])
    v2 = -v_r[..., 0] * sinc * e[..., 1] - k2 * e[..., 2] + v_r[..., 1]
    return np.stack([v1, v2], axis=-1)


def rk4_step(rhs: Callable[[float, np.ndarray], np.ndarray], t: float, y: np.ndarray,
             dt: float) -> np.ndarray:
    """One classical fourth-order Runge-Kutta step of ``y' = rhs(t, y)``."""
    k1 = rhs(t, y)
    k2 = rhs(t + dt / 2, y + dt / 2 * k1)
    k3 = rhs(t + dt / 2, y + dt / 2 * k2)
    k4 = rhs(t + dt, y + dt * k3)
    return y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def integrate_rk4(rhs: Callable[[float, np.ndarray], np.ndarray], y0: np.ndarray,
                  t: np.ndarray) -> np.ndarray:
    """Fixed-step RK4 over the grid ``t`` (T,); returns ``y`` with shape (T, *y0.shape)."""
    t = np.asarray(t, dtype=float)
    y = np.empty((t.size,) + np.shape(y0))
    y[0] = y0
    for k in range(t.size - 1):
        y[k + 1] = rk4_step(rhs, t[k], y[k], t[k + 1] - t[k])
    return y


def simulate_circle_tracking(q0: np.ndarray, t: np.ndarray, center: np.ndarray, r: float,
                             f: float, k1: float, k2: float, phase: float = 0.0,
                             disturbance: Callable[[float], np.ndarray] | None = None
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed loop (3-1) + (3-80) on the circle, RK4 over ``t``.

    ``q0`` may carry leading batch axes (..., 3); ``disturbance(t)`` returns d (..., 3).
    Returns ``(q, q_d, v)`` with shapes (T, ..., 3), (T, 3), (T, ..., 2); ``q``'s heading
    is unwrapped (continuous), compare it through :func:`circle_errors`.
    """
    def rhs(tk: float, q: np.ndarray) -> np.ndarray:
        q_d, v_r = circle_reference(tk, center, r, f, phase)
        d = None if disturbance is None else disturbance(tk)
        return unicycle_rhs(q, circle_tracking_control(q, q_d, v_r, k1, k2), d)

    q = integrate_rk4(rhs, np.asarray(q0, dtype=float), t)
    q_d, v_r = circle_reference(t, center, r, f, phase)
    qd_b = q_d.reshape((t.size,) + (1,) * (q.ndim - 2) + (3,))
    v = circle_tracking_control(q, qd_b, v_r, k1, k2)
    return q, q_d, v
