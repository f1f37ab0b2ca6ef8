"""Per-frame appearance randomisation of the rendered camera frames (pure numpy).

An :class:`AppearanceModel` gives ranges; :func:`draw_appearance` draws one
:class:`AppearanceDraws` row per frame from a seed (so a frame's look does not depend on
which worker renders it); the renderer uses the light draws and
:func:`apply_appearance` the rest, after rendering:

- light: direction (the default plus a jitter), ambient and diffuse coefficients;
- decor: the seed of the wall, floor and clutter textures (the landmark patterns are the
  map and never change);
- a small occluder in front of the lens (a solid rectangle), then horizontal motion blur
  (a box filter), then colour temperature (red and blue gains ``e^{+-c}``) times an
  exposure gain, then zero-mean sensor noise, then 8-bit quantisation.

A model whose ranges are single points and whose probabilities are 0 leaves the
rendered frame untouched (the reference appearance).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

DEFAULT_LIGHT = np.array([0.4, 0.6, 1.0])
Range = tuple[float, float]


@dataclass(frozen=True)
class AppearanceModel:
    """Ranges ``(low, high)`` of the uniform per-frame draws."""

    light_jitter: float = 0.0               # per component of the light direction
    ambient: Range = (0.6, 0.6)             # ambient coefficient
    diffuse: Range = (0.35, 0.35)           # diffuse coefficient
    colour_shift: Range = (0.0, 0.0)        # |c|: red gain e^c, blue gain e^-c, random sign
    exposure: Range = (1.0, 1.0)            # brightness gain
    noise_std: Range = (0.0, 0.0)           # grey levels
    blur_prob: float = 0.0                  # chance of motion blur
    blur_px: Range = (1.0, 1.0)             # blur length (px, rounded; 1: none)
    occluder_prob: float = 0.0              # chance of an occluder
    occluder_size: Range = (0.1, 0.2)       # its width and height, fractions of the image side
    decor_seeds: tuple[int, ...] = (0,)     # wall/floor/clutter textures, one per frame

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, raw: dict) -> AppearanceModel:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})


@dataclass(frozen=True)
class AppearanceDraws:
    """One row per frame (arrays of length N)."""

    light_direction: np.ndarray  # (N, 3)
    ambient: np.ndarray          # (N,)
    diffuse: np.ndarray          # (N,)
    gains: np.ndarray            # (N, 3) float32: exposure x colour temperature, per channel
    noise_std: np.ndarray        # (N,)
    noise_seed: np.ndarray       # (N,) uint64
    blur_px: np.ndarray          # (N,) int, 1: none
    occluder: np.ndarray         # (N, 4) float: u0, v0, width, height as image fractions (0: none)
    occluder_rgb: np.ndarray     # (N, 3) uint8
    decor: np.ndarray            # (N,) int

    def __len__(self) -> int:
        return len(self.ambient)

    def take(self, rows) -> AppearanceDraws:
        """The draws of some frames (a slice or an index array)."""
        return AppearanceDraws(*(getattr(self, f.name)[rows] for f in fields(self)))

    @classmethod
    def concat(cls, parts: list[AppearanceDraws]) -> AppearanceDraws:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))


def draw_appearance(model: AppearanceModel, seed: int, n: int) -> AppearanceDraws:
    """``n`` frames' draws from ``model``; the same ``seed`` and ``n`` give the same draws."""
    rng = np.random.default_rng(seed)
    u = lambda lo_hi: rng.uniform(lo_hi[0], lo_hi[1], n)  # noqa: E731
    direction = DEFAULT_LIGHT + rng.uniform(-1, 1, (n, 3)) * model.light_jitter
    direction[:, 2] = np.abs(direction[:, 2]) + 0.2  # light from above
    ambient, diffuse = u(model.ambient), u(model.diffuse)
    shift = u(model.colour_shift) * rng.choice([-1.0, 1.0], n)
    gains = (u(model.exposure)[:, None] * np.exp(np.outer(shift, [1.0, 0.0, -1.0]))).astype(np.float32)
    noise_std = u(model.noise_std)
    noise_seed = rng.integers(0, 2**63, n, dtype=np.uint64)
    blur = np.where(rng.uniform(size=n) < model.blur_prob, np.rint(u(model.blur_px)), 1).astype(int)
    size = rng.uniform(model.occluder_size[0], model.occluder_size[1], (n, 2))
    corner = rng.uniform(0, 1, (n, 2)) * (1 - size)
    on = rng.uniform(size=n) < model.occluder_prob
    occluder = np.where(on[:, None], np.hstack([corner, size]), 0.0)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    decor = np.asarray(model.decor_seeds, int)[rng.integers(0, len(model.decor_seeds), n)]
    return AppearanceDraws(direction, ambient, diffuse, gains, noise_std, noise_seed, np.maximum(blur, 1),
                           occluder, rgb, decor)


_TRIANGULAR_STD = np.sqrt(2 * (256**2 - 1) / 12)  # of the sum of two uniform bytes


def sensor_noise(seed: int, shape: tuple[int, ...], std: float) -> np.ndarray:
    """Zero-mean pixel noise with standard deviation ``std`` (float32, ``shape``).

    The sum of two uniform random bytes (a triangular distribution, bell-like and
    bounded): a tenth of the cost of Gaussian draws, which dominated the render time.
    """
    n = int(np.prod(shape))
    raw = np.frombuffer(np.random.default_rng(seed).bytes(2 * n), np.uint8).reshape(2, *shape)
    return (raw[0].astype(np.float32) + raw[1] - np.float32(255)) * np.float32(std / _TRIANGULAR_STD)


def box_blur_rows(img: np.ndarray, length: int) -> np.ndarray:
    """Horizontal moving average of ``length`` px (edge pixels repeated), float32."""
    x = np.asarray(img, np.float32)
    left = (length - 1) // 2
    padded = np.pad(x, ((0, 0), (left + 1, length - 1 - left), (0, 0)), mode="edge")
    padded[:, 0] = 0.0
    c = np.cumsum(padded, axis=1, dtype=np.float32)
    return (c[:, length:] - c[:, :-length]) / np.float32(length)


def apply_appearance(img: np.ndarray, draws: AppearanceDraws, i: int) -> np.ndarray:
    """Frame ``img`` (H, W, 3) uint8 after the post-render draws of row ``i``."""
    occ, blur, gains = draws.occluder[i], int(draws.blur_px[i]), draws.gains[i]
    std = float(draws.noise_std[i])
    if occ[2] <= 0 and blur <= 1 and np.all(gains == 1) and std <= 0:
        return img
    h, w, _ = img.shape
    x = img.astype(np.float32)
    if occ[2] > 0:
        u0, v0 = int(occ[0] * w), int(occ[1] * h)
        dv, du = max(1, int(round(occ[3] * h))), max(1, int(round(occ[2] * w)))
        x[v0:v0 + dv, u0:u0 + du] = draws.occluder_rgb[i]
    if blur > 1:
        x = box_blur_rows(x, blur)
    x *= gains
    if std > 0:
        x += sensor_noise(int(draws.noise_seed[i]), x.shape, std)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)
