"""The control-affine Van der Pol oscillator of section 4.5 and its excitation data.

Dynamics (4-18)/(4-19): ``x' = f(x) + g u`` with
``f(x) = [mu (x1 - x1^3/3 - x2), x1/mu]`` and ``g = diag(5, 3)``, so that
``g u = Y(x, u) theta`` with ``Y = diag(u)`` and ``theta = [5, 3]`` (Assumption 4.1).

Excitation for the pre-training data: a seeded multisine reference ``r(t)`` with
``|r_i(t)| <= amplitude`` and the input ``u = g^-1 (r' - f(r))``. From ``x(0) = r(0)``
this input makes ``x(t) = r(t)`` the exact solution of (4-18)/(4-19), so the 600 s
experiment is evaluated in closed form at the sample times (no time-stepping error);
``tests/sim/test_vdp.py`` integrates a stretch numerically to confirm it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sim.disturbance import sinusoid_disturbance

THETA = np.array([5.0, 3.0])  # diag of g in (4-19)


def drift(x: np.ndarray, mu: float, out: np.ndarray | None = None) -> np.ndarray:
    """``f(x)`` of (4-18) for states ``x`` (..., 2); ``out`` (not aliasing ``x``) avoids allocation."""
    x1, x2 = x[..., 0], x[..., 1]
    out = np.empty_like(x) if out is None else out
    f1 = out[..., 0]
    np.multiply(x1, x1, out=f1)
    f1 *= x1
    f1 *= -1.0 / 3.0
    f1 += x1
    f1 -= x2
    f1 *= mu
    np.divide(x1, mu, out=out[..., 1])
    return out


def regressor_times(u: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``Y(x, u) theta`` of (4-2)/(4-6) with ``Y = diag(u)``: elementwise ``u * theta``."""
    return u * theta


@dataclass(frozen=True)
class Multisine:
    """``r_i(t) = sum_k a_ik sin(2 pi f_ik t + p_ik)``, one sum per state component."""

    amplitude: np.ndarray  # (2, terms)
    freq_hz: np.ndarray  # (2, terms)
    phase: np.ndarray  # (2, terms)

    def value(self, t: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * self.freq_hz[None] * t[:, None, None] + self.phase[None]
        return (self.amplitude[None] * np.sin(arg)).sum(axis=2)

    def rate(self, t: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * self.freq_hz[None] * t[:, None, None] + self.phase[None]
        return (self.amplitude[None] * 2 * np.pi * self.freq_hz[None] * np.cos(arg)).sum(axis=2)


def excitation(
    rng: np.random.Generator, amplitude: float, terms: int, freq_hz: tuple[float, float]
) -> Multisine:
    """A seeded reference with ``|r_i| <= amplitude`` (amplitudes split over the terms).

    Frequencies, phases and the split come from :func:`sinusoid_disturbance` with one
    axis-aligned draw per state component.
    """
    comps = [
        sinusoid_disturbance(rng, draws=1, dim=1, bound=amplitude, terms=terms, freq_hz=freq_hz)
        for _ in range(2)
    ]
    return Multisine(
        amplitude=np.vstack([np.abs(c.amplitude[0] * c.direction[0, :, 0]) for c in comps]),
        freq_hz=np.vstack([c.freq_hz[0] for c in comps]),
        phase=np.vstack([c.phase[0] for c in comps]),
    )


def excited_run(ref: Multisine, mu: float, horizon_s: float, sample_dt: float) -> dict[str, np.ndarray]:
    """Samples ``t, x, u, f`` of the excited experiment (x = r exactly, see module doc)."""
    t = np.arange(0.0, horizon_s + 0.5 * sample_dt, sample_dt)
    x = ref.value(t)
    u = (ref.rate(t) - drift(x, mu)) / THETA
    return {"t": t, "x": x, "u": u, "f": drift(x, mu)}
