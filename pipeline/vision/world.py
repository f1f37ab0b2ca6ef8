"""The Section 3.4 experiment as a PyBullet world: five landmarks, a camera robot, walls.

Pure pieces (numpy in, numpy out): procedural landmark textures, the camera pose of a
robot pose (camera perpendicular to the heading, Section 3.4), the closed-loop circle
trajectories of (3-1) + (3-80) with bounded disturbances (Assumption 3.1), per-frame
augmentation draws. :func:`build_world` populates a PyBullet client with
:mod:`pipeline.vision.render`; :func:`render_frames` renders a block of frames in it.

Landmark ``j`` is a square pillar whose four faces carry four different patterns of the
same family (stripes, checks, rings, diagonals, dots), so both the landmark and the side
it is seen from are visible in an image; the walls and clutter give the background
structure a real room has.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from pipeline.sim.disturbance import SinusoidDisturbance, sinusoid_disturbance
from pipeline.sim.unicycle import (
    circle_reference,
    circle_tracking_control,
    integrate_rk4,
    unicycle_rhs,
    wrap_angle,
)
from pipeline.vision import render as r

TEXTURE_PX = 64
FAMILIES = ("stripes", "checks", "rings", "diagonals", "dots")
BASE_HEIGHT = 0.08  # m, the robot's base (a Kobuki is about 0.09 m tall)


# ----------------------------------------------------------------------------- textures
def pattern(family: str, face: int, rng: np.random.Generator, size: int = TEXTURE_PX) -> np.ndarray:
    """One landmark face: an RGB uint8 (size, size, 3) pattern of ``family``.

    The face index sets the spatial frequency (faces of one pillar differ); ``rng``
    picks the two colours.
    """
    yy, xx = (np.mgrid[0:size, 0:size] + 0.5) / size
    k = 2 + face  # cycles across the face
    if family == "stripes":
        mask = np.floor(yy * 2 * k) % 2 == 0
    elif family == "checks":
        mask = (np.floor(xx * k) + np.floor(yy * k)) % 2 == 0
    elif family == "rings":
        mask = np.floor(np.hypot(xx - 0.5, yy - 0.5) * 2 * (k + 1)) % 2 == 0
    elif family == "diagonals":
        mask = np.floor((xx + (yy if face % 2 else -yy)) * k) % 2 == 0
    elif family == "dots":
        cx, cy = np.modf(xx * k)[0] - 0.5, np.modf(yy * k)[0] - 0.5
        mask = np.hypot(cx, cy) < 0.3
    else:
        raise ValueError(f"unknown pattern family {family!r}")
    a, b = rng.integers(0, 256, size=(2, 3))
    b = 255 - a if np.abs(a - b).sum() < 200 else b  # keep the two colours apart
    return np.where(mask[..., None], a, b).astype(np.uint8)


def wall_texture(rng: np.random.Generator, size: int = TEXTURE_PX) -> np.ndarray:
    """A wall: a colour gradient with irregular vertical panels ("posters")."""
    x = (np.arange(size) + 0.5) / size
    c0, c1 = rng.uniform(60, 220, size=(2, 3))
    tex = np.broadcast_to(c0 + (c1 - c0) * x[None, :, None], (size, size, 3)).copy()
    for _ in range(5):
        u0, w = rng.integers(0, size - 8), rng.integers(4, 12)
        v0, h = rng.integers(4, size // 2), rng.integers(8, size // 2)
        tex[v0:v0 + h, u0:u0 + w] = rng.uniform(0, 255, size=3)
    return tex.astype(np.uint8)


# ----------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class WorldSpec:
    """Everything that fixes the world's appearance (identical in every worker)."""

    landmarks: tuple[tuple[float, float], ...]
    pillar_half_width: float = 0.15   # m
    pillar_height: float = 0.5        # m
    wall_margin: float = 2.5          # m, walls this far beyond the outermost landmarks
    wall_height: float = 1.5          # m
    clutter: int = 12                 # boxes and cylinders along the walls
    seed: int = 0                     # textures and clutter layout


@dataclass(frozen=True)
class Mount:
    """The monocular camera on the robot (Section 3.4): height, yaw offset from the heading."""

    height: float = 0.25   # m above the floor
    yaw: float = np.pi / 2  # rad; +pi/2 looks left, at the centre of a counter-clockwise circle


def camera_pose(q: np.ndarray, mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Eye positions (..., 3) and viewing yaws (...) of robot poses ``q = [x, y, theta]``."""
    q = np.asarray(q, float)
    eye = np.stack([q[..., 0], q[..., 1], np.full(q.shape[:-1], mount.height)], axis=-1)
    return eye, q[..., 2] + mount.yaw


def landmark_centre_pixels(q: np.ndarray, centres: np.ndarray, spec: WorldSpec, mount: Mount,
                           cam: r.Camera) -> np.ndarray:
    """Projected (u, v, depth) of each frame's landmark centre (half the pillar's height)."""
    eye, yaw = camera_pose(q, mount)
    pts = np.concatenate([centres, np.full(centres.shape[:-1] + (1,), spec.pillar_height / 2)], axis=-1)
    return r.project(pts, eye, yaw, cam)


def in_image(px: np.ndarray, cam: r.Camera) -> np.ndarray:
    """Which projected points (..., 3) lie in front of the camera and inside the image."""
    u, v, depth = px[..., 0], px[..., 1], px[..., 2]
    return (depth > cam.near) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)


def _arena(spec: WorldSpec) -> tuple[np.ndarray, np.ndarray]:
    lm = np.asarray(spec.landmarks, float)
    return lm.min(axis=0) - spec.wall_margin, lm.max(axis=0) + spec.wall_margin


def _pillar(cid: int, centre: Sequence[float], w: float, height: float, textures: Sequence[int],
            cap_rgba: r.RGBA = (0.25, 0.25, 0.25, 1.0)) -> list[int]:
    """A square pillar of half width ``w``: four outward textured faces and a plain cap."""
    c = np.array([centre[0], centre[1], 0.0])
    up = np.array([0.0, 0.0, height])
    bodies = []
    for k, tex in enumerate(textures):
        a = k * np.pi / 2
        n, t = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
        bodies.append(r.add_quad(cid, c + w * n - w * t, 2 * w * t, up, texture=tex))
    bodies.append(r.add_quad(cid, c + (-w, -w, height), (2 * w, 0, 0), (0, 2 * w, 0), rgba=cap_rgba))
    return bodies


def build_world(cid: int, spec: WorldSpec, texture_dir: Path) -> dict[str, list]:
    """Populate client ``cid``: floor, textured walls facing in, clutter, landmark pillars.

    Returns body ids by role: ``floor``, ``walls``, ``clutter`` (one list each) and
    ``landmarks`` (one list of bodies per landmark, in the order of ``spec.landmarks``).
    Surfaces are one-sided quads (the cheapest thing TinyRenderer draws).
    """
    rng = np.random.default_rng(spec.seed)
    lo, hi = _arena(spec)
    size = hi - lo
    tex = lambda img: r.load_texture(cid, img, texture_dir)  # noqa: E731
    # Bodies are drawn in creation order and TinyRenderer depth-tests before shading, so
    # creating near things first (pillars, clutter, walls, floor) shades each pixel ~once.
    pillars = []
    for j, centre in enumerate(spec.landmarks):
        family = FAMILIES[j % len(FAMILIES)]
        faces = [tex(pattern(family, f, rng)) for f in range(4)]
        pillars.append(_pillar(cid, centre, spec.pillar_half_width, spec.pillar_height, faces))
    corners = [((lo[0], lo[1]), (0.0, size[1])), ((hi[0], hi[1]), (0.0, -size[1])),
               ((hi[0], lo[1]), (-size[0], 0.0)), ((lo[0], hi[1]), (size[0], 0.0))]
    clutter = []
    for k in range(spec.clutter):
        along, inset = rng.uniform(0.1, 0.9), rng.uniform(0.3, 0.8)
        (ox, oy), (ux, uy) = corners[k % 4]
        normal = np.array([uy, -ux]) / np.hypot(ux, uy)  # the wall's inward normal
        pos = np.array([ox + along * ux, oy + along * uy]) + inset * normal
        rgba = (*rng.uniform(0.1, 0.9, 3), 1.0)
        height = rng.uniform(0.3, 1.0)
        if k % 3:
            half = rng.uniform(0.1, 0.3, 2)
            clutter.append(r.add_box(cid, (*half, height / 2), (*pos, height / 2), yaw=rng.uniform(0, np.pi),
                                     rgba=rgba))
        else:
            clutter.append(r.add_cylinder(cid, rng.uniform(0.08, 0.2), height, (*pos, height / 2), rgba=rgba))
    up = (0.0, 0.0, spec.wall_height)
    walls = [r.add_quad(cid, (*o, 0.0), (*u, 0.0), up, texture=tex(wall_texture(rng))) for o, u in corners]
    cells = np.maximum(np.round(size / 0.5), 1).astype(int)  # 0.5 m floor tiles
    floor_img = r.checker(2 * TEXTURE_PX, int(cells.max()), (150, 140, 120), (175, 165, 145))
    floor = r.add_quad(cid, (*lo, 0.0), (size[0], 0, 0), (0, size[1], 0), texture=tex(floor_img))
    return {"floor": [floor], "walls": walls, "clutter": clutter, "landmarks": pillars}


def add_robot(cid: int, mount: Mount) -> int:
    """A Kobuki-like wheeled robot: round base, two wheels, a mast carrying the camera.

    The camera housing ends just below the optical centre, so the camera never sees it.
    """
    lift = BASE_HEIGHT / 2 + 0.005  # base centre above the floor
    wheel = (0.7071068, 0.0, 0.0, 0.7071068)  # axle along the body's y axis
    top = mount.height - lift - 0.01  # housing top, body frame
    parts = [r.Part("cylinder", (0.17, BASE_HEIGHT), rgba=(0.15, 0.15, 0.18, 1)),
             r.Part("cylinder", (0.035, 0.02), (0.0, 0.12, -0.005), (0.05, 0.05, 0.05, 1), wheel),
             r.Part("cylinder", (0.035, 0.02), (0.0, -0.12, -0.005), (0.05, 0.05, 0.05, 1), wheel),
             r.Part("box", (0.015, 0.015, (top - 0.05) / 2), (0.0, 0.0, (top - 0.05) / 2),
                    (0.7, 0.7, 0.7, 1)),
             r.Part("box", (0.025, 0.03, 0.025), (0.0, 0.0, top - 0.025), (0.9, 0.5, 0.1, 1),
                    r.yaw_quaternion(mount.yaw)),
             r.Part("box", (0.05, 0.02, 0.01), (0.11, 0.0, BASE_HEIGHT / 2), (0.9, 0.9, 0.9, 1))]  # nose
    return r.add_compound(cid, parts, (0, 0, lift))


def place_robot(cid: int, robot: int, q: Sequence[float]) -> None:
    r.set_pose(cid, robot, (q[0], q[1], BASE_HEIGHT / 2 + 0.005), yaw=q[2])


# ----------------------------------------------------------------------------- trajectories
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


def simulate_circles(centres: np.ndarray, radii: np.ndarray, phases: np.ndarray,
                     seeds: Sequence[int], spec: CircleSpec) -> tuple[np.ndarray, np.ndarray]:
    """Robot poses of several sequences, each driven around its circle by (3-80).

    ``centres`` (S, 2), ``radii`` and ``phases`` (S,); sequence ``s`` draws its initial
    error and disturbance from ``seeds[s]`` alone, so results do not depend on which
    sequences are simulated together. Returns ``t`` (F,) and ``q`` (S, F, 3) at the frame
    times, heading wrapped to (-pi, pi].
    """
    centres, radii, phases = np.asarray(centres, float), np.asarray(radii, float), np.asarray(phases, float)
    n_steps = (spec.frames - 1) * spec.frame_every + 1
    t = np.arange(n_steps) * spec.dt
    q = np.empty((len(radii), spec.frames, 3))
    rngs = [np.random.default_rng(s) for s in seeds]
    q0_err = np.stack([g.uniform(-1, 1, 3) for g in rngs]) * np.asarray(spec.initial_error)
    draws = [sinusoid_disturbance(g, 1, 3, np.asarray(spec.disturbance_bound, float)) for g in rngs]
    for radius in np.unique(radii):  # (3-80)'s reference velocities depend on r: batch per radius
        idx = np.flatnonzero(radii == radius)
        dist = SinusoidDisturbance.concat([draws[i] for i in idx])
        c, ph = centres[idx], phases[idx]

        def rhs(tk: float, qk: np.ndarray, c=c, ph=ph, radius=radius, dist=dist) -> np.ndarray:
            q_d, v_r = circle_reference(tk, c, radius, spec.f, ph)
            return unicycle_rhs(qk, circle_tracking_control(qk, q_d, v_r, spec.k1, spec.k2), dist(tk))

        q_start, _ = circle_reference(0.0, c, radius, spec.f, ph)
        traj = integrate_rk4(rhs, q_start + q0_err[idx], t)  # (T, B, 3)
        q[idx] = traj[::spec.frame_every].transpose(1, 0, 2)
    q[..., 2] = wrap_angle(q[..., 2])
    return t[::spec.frame_every], q


# ----------------------------------------------------------------------------- rendering
@dataclass(frozen=True)
class Augment:
    """Per-frame image augmentation draws (lighting and sensor noise)."""

    light_direction: np.ndarray  # (N, 3)
    ambient: np.ndarray          # (N,)
    diffuse: np.ndarray          # (N,)
    gain: np.ndarray             # (N,) brightness multiplier
    noise_std: np.ndarray        # (N,) grey levels, additive zero-mean noise (sensor_noise)
    noise_seed: np.ndarray       # (N,) uint64

    def take(self, rows: slice) -> Augment:
        """The draws of a block of frames."""
        return Augment(*(getattr(self, f.name)[rows] for f in fields(self)))


DEFAULT_LIGHT = np.array([0.4, 0.6, 1.0])


def augmentation(seed: int, enabled: np.ndarray, light_jitter: float, ambient_range: tuple[float, float],
                 gain_range: tuple[float, float], noise_std: float) -> Augment:
    """Draw augmentation for frames where ``enabled`` (N,) is true; identity elsewhere."""
    n = len(enabled)
    rng = np.random.default_rng(seed)
    on = np.asarray(enabled, bool)
    direction = DEFAULT_LIGHT + on[:, None] * rng.uniform(-light_jitter, light_jitter, (n, 3))
    direction[:, 2] = np.abs(direction[:, 2]) + 0.2  # light from above
    ambient = np.where(on, rng.uniform(*ambient_range, n), 0.6)
    gain = np.where(on, rng.uniform(*gain_range, n), 1.0)
    return Augment(direction, ambient, 0.95 - ambient, gain, np.where(on, noise_std, 0.0),
                   rng.integers(0, 2**63, n, dtype=np.uint64))


def render_frames(cid: int, cam: r.Camera, mount: Mount, robot: int, q: np.ndarray,
                  aug: Augment) -> np.ndarray:
    """Render the camera view of each pose ``q`` (N, 3): uint8 (N, H, W, 3)."""
    eye, yaw = camera_pose(q, mount)
    target = eye + np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
    out = np.empty((len(q), cam.height, cam.width, 3), np.uint8)
    for i in range(len(q)):
        place_robot(cid, robot, q[i])
        img = r.render(cid, cam, eye[i], target[i], light_direction=aug.light_direction[i],
                       ambient=float(aug.ambient[i]), diffuse=float(aug.diffuse[i]))
        if aug.gain[i] != 1.0 or aug.noise_std[i] > 0:
            noise = sensor_noise(int(aug.noise_seed[i]), img.shape, float(aug.noise_std[i]))
            img = np.clip(np.rint(img * np.float32(aug.gain[i]) + noise), 0, 255).astype(np.uint8)
        out[i] = img
    return out


_TRIANGULAR_STD = np.sqrt(2 * (256**2 - 1) / 12)  # of the sum of two uniform bytes


def sensor_noise(seed: int, shape: tuple[int, ...], std: float) -> np.ndarray:
    """Zero-mean pixel noise with standard deviation ``std`` (float32, ``shape``).

    The sum of two uniform random bytes (a triangular distribution, bell-like and
    bounded): a tenth of the cost of Gaussian draws, which dominated the render time.
    """
    n = int(np.prod(shape))
    raw = np.frombuffer(np.random.default_rng(seed).bytes(2 * n), np.uint8).reshape(2, *shape)
    return (raw[0].astype(np.float32) + raw[1] - np.float32(255)) * np.float32(std / _TRIANGULAR_STD)


class Renderer:
    """A headless client holding the world and the robot, ready to render poses."""

    def __init__(self, spec: WorldSpec, cam: r.Camera, mount: Mount):
        self.cid = r.connect()
        self.cam, self.mount = cam, mount
        with tempfile.TemporaryDirectory(prefix="dwell_tex_") as tmp:  # textures are loaded into memory
            self.bodies = build_world(self.cid, spec, Path(tmp))
        self.robot = add_robot(self.cid, mount)

    def frames(self, q: np.ndarray, aug: Augment) -> np.ndarray:
        return render_frames(self.cid, self.cam, self.mount, self.robot, q, aug)

    def close(self) -> None:
        r.disconnect(self.cid)


# One renderer per worker process (multiprocessing initializer / task pair).
_WORKER: Renderer | None = None


def init_worker(spec: WorldSpec, cam: r.Camera, mount: Mount) -> None:
    global _WORKER
    _WORKER = Renderer(spec, cam, mount)


def render_block(start: int, q: np.ndarray, aug: Augment) -> tuple[int, np.ndarray]:
    """Worker task: render a block of frames starting at frame ``start``."""
    assert _WORKER is not None, "init_worker has not run in this process"
    return start, _WORKER.frames(q, aug)
