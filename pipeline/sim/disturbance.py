"""Bounded, seeded exogenous disturbances (Assumption 2.2 in ch. 2, Assumption 3.1 in ch. 3).

A disturbance is a sum of sinusoids with random frequencies, phases and directions,
scaled so that ``||d(t)||_2 <= bound`` holds for every ``t`` by construction (the sum
of the term amplitudes is the bound). Its derivative is bounded too, by
``bound * 2*pi*f_max``, which is what the ch. 3 analysis needs. Batched over a leading
draw axis so Monte Carlo runs are one numpy evaluation per time step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SinusoidDisturbance:
    """``d(t)[n] = sum_k a[n,k] * u[n,k] * sin(2 pi f[n,k] t + p[n,k])``.

    Shapes: ``amplitude`` and ``freq_hz`` and ``phase`` are (draws, terms); ``direction``
    is (draws, terms, dim) with unit rows. ``sum_k amplitude[n,k] <= bound``.
    """

    amplitude: np.ndarray
    freq_hz: np.ndarray
    phase: np.ndarray
    direction: np.ndarray

    @property
    def bound(self) -> np.ndarray:
        """Per-draw upper bound on ``||d(t)||`` (the triangle inequality over terms)."""
        return (self.amplitude * np.linalg.norm(self.direction, axis=2)).sum(axis=1)

    @property
    def rate_bound(self) -> np.ndarray:
        """Per-draw upper bound on ``||d'(t)||``."""
        scale = self.amplitude * np.linalg.norm(self.direction, axis=2)
        return (scale * 2 * np.pi * self.freq_hz).sum(axis=1)

    def __call__(self, t: float | np.ndarray) -> np.ndarray:
        """d(t) with shape (draws, dim) for scalar ``t``; (draws, T, dim) for an array."""
        t = np.asarray(t, dtype=float)
        if t.ndim == 0:
            s = self.amplitude * np.sin(2 * np.pi * self.freq_hz * t + self.phase)
            return (s[:, None, :] @ self.direction)[:, 0]
        s = self.amplitude[:, None, :] * np.sin(
            2 * np.pi * self.freq_hz[:, None, :] * t[None, :, None] + self.phase[:, None, :])
        return s @ self.direction  # batched matmul over draws: (n, T, k) @ (n, k, dim)

    def take(self, rows: slice | np.ndarray) -> SinusoidDisturbance:
        """The sub-batch of draws ``rows``."""
        return SinusoidDisturbance(self.amplitude[rows], self.freq_hz[rows], self.phase[rows],
                                   self.direction[rows])

    @staticmethod
    def concat(parts: Sequence[SinusoidDisturbance]) -> SinusoidDisturbance:
        """Stack batches of draws along the draw axis."""
        return SinusoidDisturbance(*(np.concatenate([getattr(p, f) for p in parts])
                                     for f in ("amplitude", "freq_hz", "phase", "direction")))


def sinusoid_disturbance(rng: np.random.Generator, draws: int, dim: int, bound: float | np.ndarray,
                         terms: int = 3, freq_hz: tuple[float, float] = (0.05, 0.5),
                         fill: float = 1.0) -> SinusoidDisturbance:
    """Draw ``draws`` independent disturbances in R^dim with ``||d|| <= fill * bound``.

    ``bound`` may be a scalar or a per-dimension vector; with a vector, each component
    ``|d_i| <= fill * bound_i`` holds (directions are axis-scaled, amplitudes split over
    terms). ``fill`` in [0, 1] sets how much of the bound the disturbance may use.
    """
    if draws < 1 or dim < 1 or terms < 1:
        raise ValueError("draws, dim and terms must be >= 1")
    lo, hi = freq_hz
    if not 0 < lo <= hi:
        raise ValueError("freq_hz must satisfy 0 < low <= high")
    weights = rng.dirichlet(np.ones(terms), size=draws)  # (draws, terms), rows sum to 1
    freq = rng.uniform(lo, hi, size=(draws, terms))
    phase = rng.uniform(0, 2 * np.pi, size=(draws, terms))
    direction = rng.normal(size=(draws, terms, dim))
    bound_arr = np.asarray(bound, dtype=float)
    if bound_arr.ndim == 0:
        direction /= np.linalg.norm(direction, axis=2, keepdims=True)
        amplitude = fill * float(bound_arr) * weights
    else:
        if bound_arr.shape != (dim,):
            raise ValueError(f"bound must be a scalar or have shape ({dim},)")
        direction /= np.abs(direction).max(axis=2, keepdims=True)  # |u_i| <= 1 per component
        direction *= bound_arr
        amplitude = fill * weights
    return SinusoidDisturbance(amplitude, freq, phase, direction)


def spawned_disturbance(seeds: Sequence[np.random.SeedSequence | int], dim: int,
                        bound: float | np.ndarray, **kwargs) -> SinusoidDisturbance:
    """One draw per seed, each from its own generator, so draw n does not depend on how
    many draws are simulated together (kwargs as in :func:`sinusoid_disturbance`)."""
    return SinusoidDisturbance.concat([
        sinusoid_disturbance(np.random.default_rng(s), 1, dim, bound, **kwargs) for s in seeds])
