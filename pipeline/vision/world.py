"""The Section 3.4 experiment as a PyBullet world: five landmarks, a camera robot, walls.

Pure pieces (numpy in, numpy out): procedural landmark textures, the camera pose of a
robot pose (camera perpendicular to the heading, Section 3.4) and the projection of the
landmarks into the image. :func:`build_world` populates a PyBullet client with
:mod:`pipeline.vision.render`; a :class:`Renderer` renders frames of one decor in it, and
a :class:`FramePool` renders batches of frames in parallel worker processes. A
:class:`World` (written by the ``landmarks`` stage as ``world.json``, read back by
:func:`load_world`) holds everything needed to render frames exactly as the dataset did.

Landmark ``j`` is a square pillar whose four faces carry four different patterns of the
same family (stripes, checks, rings, diagonals, dots), so both the landmark and the side
it is seen from are visible in an image; the walls and clutter give the background
structure a real room has. The world seed fixes the landmark patterns (the map) and the
clutter layout; the decor seed of each frame fixes the wall, floor and clutter textures.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.runtime import die_with_parent
from pipeline.vision import PILLAR_HALF_WIDTH, ROBOT_RADIUS
from pipeline.vision import render as r
from pipeline.vision.appearance import AppearanceDraws, AppearanceModel, apply_appearance, draw_appearance
from pipeline.vision.trajectories import nearest_landmark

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
    """The world's geometry and landmark patterns (identical in every worker)."""

    landmarks: tuple[tuple[float, float], ...]
    pillar_half_width: float = PILLAR_HALF_WIDTH   # m
    pillar_height: float = 0.5        # m
    wall_margin: float = 2.5          # m, walls this far beyond the outermost landmarks
    wall_height: float = 1.5          # m
    clutter: int = 12                 # boxes and cylinders along the walls
    seed: int = 0                     # landmark patterns (the map) and clutter layout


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


def build_world(cid: int, spec: WorldSpec, decor: int, texture_dir: Path) -> dict[str, list]:
    """Populate client ``cid``: floor, textured walls facing in, clutter, landmark pillars.

    The world seed draws the landmark patterns and the clutter layout; ``decor`` draws the
    wall, floor and clutter colours. Returns body ids by role: ``floor``, ``walls``,
    ``clutter`` (one list each) and ``landmarks`` (one list of bodies per landmark, in the
    order of ``spec.landmarks``). Surfaces are one-sided quads (the cheapest thing
    TinyRenderer draws).
    """
    rng = np.random.default_rng(spec.seed)
    paint = np.random.default_rng([int(decor), 0xDEC0])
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
        rgba = (*paint.uniform(0.1, 0.9, 3), 1.0)
        height = rng.uniform(0.3, 1.0)
        if k % 3:
            half = rng.uniform(0.1, 0.3, 2)
            clutter.append(r.add_box(cid, (*half, height / 2), (*pos, height / 2), yaw=rng.uniform(0, np.pi),
                                     rgba=rgba))
        else:
            clutter.append(r.add_cylinder(cid, rng.uniform(0.08, 0.2), height, (*pos, height / 2), rgba=rgba))
    up = (0.0, 0.0, spec.wall_height)
    walls = [r.add_quad(cid, (*o, 0.0), (*u, 0.0), up, texture=tex(wall_texture(paint))) for o, u in corners]
    cells = np.maximum(np.round(size / 0.5), 1).astype(int)  # 0.5 m floor tiles
    tile = paint.uniform(100, 190, 3)
    floor_img = r.checker(2 * TEXTURE_PX, int(cells.max()), tile.astype(int), (tile + 25).astype(int))
    floor = r.add_quad(cid, (*lo, 0.0), (size[0], 0, 0), (0, size[1], 0), texture=tex(floor_img))
    return {"floor": [floor], "walls": walls, "clutter": clutter, "landmarks": pillars}


def add_robot(cid: int, mount: Mount) -> int:
    """A Kobuki-like wheeled robot: round base, two wheels, a mast carrying the camera.

    The camera housing ends just below the optical centre, so the camera never sees it.
    """
    lift = BASE_HEIGHT / 2 + 0.005  # base centre above the floor
    wheel = (0.7071068, 0.0, 0.0, 0.7071068)  # axle along the body's y axis
    top = mount.height - lift - 0.01  # housing top, body frame
    parts = [r.Part("cylinder", (ROBOT_RADIUS, BASE_HEIGHT), rgba=(0.15, 0.15, 0.18, 1)),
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


# ----------------------------------------------------------------------------- rendering
class Renderer:
    """A headless client holding the world in one decor and the robot, ready to render poses."""

    def __init__(self, spec: WorldSpec, cam: r.Camera, mount: Mount, decor: int = 0):
        self.cid = r.connect()
        self.cam, self.mount = cam, mount
        with tempfile.TemporaryDirectory(prefix="dwell_tex_") as tmp:  # textures are loaded into memory
            self.bodies = build_world(self.cid, spec, decor, Path(tmp))
        self.robot = add_robot(self.cid, mount)
        self._owner = np.full(self.robot + 2, -1)  # body id -> landmark index (-1: not a landmark)
        for j, bodies in enumerate(self.bodies["landmarks"]):
            self._owner[bodies] = j

    def frame(self, q: np.ndarray, draws: AppearanceDraws, i: int, landmark: int) -> tuple[np.ndarray, float]:
        """The camera frame of pose ``q`` (3,) with the draws of row ``i``, and the fraction of
        its pixels that show landmark ``landmark`` (from the segmentation mask)."""
        eye, yaw = camera_pose(q, self.mount)
        place_robot(self.cid, self.robot, q)
        rgb, seg = r.render(self.cid, self.cam, eye, eye + (np.cos(yaw), np.sin(yaw), 0.0),
                            light_direction=draws.light_direction[i], ambient=float(draws.ambient[i]),
                            diffuse=float(draws.diffuse[i]), segmentation=True)
        visible = float(np.mean(self._owner[np.minimum(seg, len(self._owner) - 1)] == landmark))
        return apply_appearance(rgb, draws, i), visible

    def close(self) -> None:
        r.disconnect(self.cid)


class RenderSet:
    """One process's renderers of a world, one per decor seed, built on first use."""

    def __init__(self, spec: WorldSpec, cam: r.Camera, mount: Mount):
        self.spec, self.cam, self.mount = spec, cam, mount
        self.renderers: dict[int, Renderer] = {}

    def render(self, q: np.ndarray, draws: AppearanceDraws, landmark: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Frames uint8 (N, H, W, 3) of poses ``q`` (N, 3) and the visible fraction (N,) of
        each frame's ``landmark``."""
        images = np.empty((len(q), self.cam.height, self.cam.width, 3), np.uint8)
        visible = np.empty(len(q))
        for i in range(len(q)):
            decor = int(draws.decor[i])
            if decor not in self.renderers:
                self.renderers[decor] = Renderer(self.spec, self.cam, self.mount, decor)
            images[i], visible[i] = self.renderers[decor].frame(q[i], draws, i, int(landmark[i]))
        return images, visible

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()
        self.renderers.clear()


# One render set per worker process (multiprocessing initializer / task pair).
_WORKER: RenderSet | None = None


def _init_worker(spec: WorldSpec, cam: r.Camera, mount: Mount) -> None:
    global _WORKER
    die_with_parent()
    _WORKER = RenderSet(spec, cam, mount)


def _render_task(task: tuple[int, np.ndarray, AppearanceDraws, np.ndarray]
                 ) -> tuple[int, np.ndarray, np.ndarray]:
    assert _WORKER is not None, "_init_worker has not run in this process"
    start, q, draws, landmark = task
    return (start, *_WORKER.render(q, draws, landmark))


# ----------------------------------------------------------------------------- the world
WORLD_FILE = "world.json"
WORLD_FORMAT = 1


@dataclass(frozen=True)
class World:
    """Everything that fixes how a frame is rendered: the world, the camera and its mount,
    the appearance model of each condition, and what counts as a landmark in view."""

    spec: WorldSpec
    camera: r.Camera
    mount: Mount
    appearances: Mapping[str, AppearanceModel]
    conditions: Mapping[str, str] = field(default_factory=dict)  # condition -> appearance name
    in_view_fraction: float = 0.02   # least image fraction showing the nearest landmark
    region_radius: float = 0.8       # m, feedback regions about the landmarks

    @property
    def landmarks(self) -> np.ndarray:
        return np.asarray(self.spec.landmarks, float)

    def condition_appearance(self, name: str) -> AppearanceModel:
        """The appearance model of a condition (``tour``, ``iid``, ...) or of an appearance
        name (``reference``: no randomisation)."""
        key = self.conditions.get(name, name)
        if key not in self.appearances:
            known = sorted({*self.appearances, *self.conditions})
            raise KeyError(f"unknown condition or appearance {name!r} (known: {', '.join(known)})")
        return self.appearances[key]

    def draw_appearance(self, seed: int, n: int, condition: str) -> AppearanceDraws:
        """Per-frame draws of ``n`` frames under ``condition`` (seeded)."""
        return draw_appearance(self.condition_appearance(condition), seed, n)

    def nearest_landmark(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The landmark each pose (..., 3) is about (the nearest) and its distance (m)."""
        return nearest_landmark(q, self.landmarks)

    def intrinsics(self) -> dict[str, float]:
        """The pinhole camera and its mounting (the dataset's ``intrinsics.json``)."""
        return {**self.camera.intrinsics(), "mount_height": self.mount.height, "mount_yaw": self.mount.yaw}

    def to_json(self) -> dict:
        return {"format_version": WORLD_FORMAT, "spec": asdict(self.spec), "camera": self.intrinsics(),
                "appearances": {k: m.to_json() for k, m in self.appearances.items()},
                "conditions": dict(self.conditions), "in_view_fraction": self.in_view_fraction,
                "region_radius": self.region_radius}

    @classmethod
    def from_json(cls, raw: dict) -> World:
        spec = dict(raw["spec"])
        spec["landmarks"] = tuple(tuple(map(float, p)) for p in spec["landmarks"])
        c = raw["camera"]
        return cls(spec=WorldSpec(**spec), camera=r.Camera(int(c["width"]), int(c["height"]), c["fov_deg"],
                                                           c["near"], c["far"]),
                   mount=Mount(height=c["mount_height"], yaw=c["mount_yaw"]),
                   appearances={k: AppearanceModel.from_json(v) for k, v in raw["appearances"].items()},
                   conditions=dict(raw["conditions"]), in_view_fraction=float(raw["in_view_fraction"]),
                   region_radius=float(raw["region_radius"]))


def save_world(world: World, directory: Path) -> Path:
    path = Path(directory) / WORLD_FILE
    path.write_text(json.dumps(world.to_json(), indent=2, sort_keys=True))
    return path


def load_world(artifact_dir: Path) -> World:
    """The world of a ``landmarks`` artifact directory (its ``world.json``).

    Raises :class:`~pipeline.errors.DataError` naming the file when it is missing or malformed.
    """
    from pipeline.artifacts import read_json
    from pipeline.errors import DataError

    path = Path(artifact_dir) / WORLD_FILE
    raw = read_json(path)
    try:
        return World.from_json(raw)
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(f"{path}: malformed world description ({type(err).__name__}: {err})") from None


class FramePool:
    """Parallel, deterministic rendering of a :class:`World`, for one big batch or many small.

    ::

        with FramePool(world, workers) as pool:
            images, in_view = pool.render(q, world.draw_appearance(seed, len(q), "tour"))

    Worker processes are forked once (each builds the world, one client per decor seed,
    on first use) and reused by every call. A frame's pixels depend only on its pose and
    its appearance draws, so the bytes are identical for any number of workers.
    """

    def __init__(self, world: World, workers: int = 1):
        self.world, self.workers = world, max(1, int(workers))
        self._pool = None
        self._local: RenderSet | None = None

    def __enter__(self) -> FramePool:
        w = self.world
        if self.workers > 1:
            # fork: the world is rebuilt in each worker (nothing GL-like is inherited) and a
            # fork costs milliseconds where spawning re-imports the whole program
            self._pool = mp.get_context("fork").Pool(self.workers, initializer=_init_worker,
                                                     initargs=(w.spec, w.camera, w.mount))
        else:
            self._local = RenderSet(w.spec, w.camera, w.mount)
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None
        if self._local is not None:
            self._local.close()
            self._local = None

    def render_into(self, out: np.ndarray, q: np.ndarray, draws: AppearanceDraws,
                    progress: Callable[[int], object] | None = None) -> np.ndarray:
        """Render poses ``q`` (N, 3) into ``out`` (N, H, W, 3) uint8 (an array or a memory
        map); returns the fraction (N,) of each frame's pixels showing its nearest landmark.
        ``progress(n)`` is called as blocks of ``n`` frames finish."""
        q = np.asarray(q, float)
        if len(draws) != len(q):
            raise ValueError(f"{len(q)} poses but {len(draws)} appearance draws")
        landmark, _ = self.world.nearest_landmark(q)
        visible = np.empty(len(q))
        chunk = max(1, min(64, math.ceil(len(q) / (4 * self.workers))))
        tasks = [(s, q[s:s + chunk], draws.take(slice(s, s + chunk)), landmark[s:s + chunk])
                 for s in range(0, len(q), chunk)]
        if self._pool is None and self._local is None:
            raise RuntimeError("FramePool.render* must be called inside its `with` block")
        results = (self._pool.imap_unordered(_render_task, tasks) if self._pool is not None
                   else ((s, *self._local.render(qs, d, j)) for s, qs, d, j in tasks))
        for start, block, vis in results:
            out[start:start + len(block)] = block
            visible[start:start + len(block)] = vis
            if progress is not None:
                progress(len(block))
        return visible

    def render(self, q: np.ndarray, draws: AppearanceDraws) -> tuple[np.ndarray, np.ndarray]:
        """Frames uint8 (N, H, W, 3) of poses ``q`` (N, 3) and ``in_view`` (N,): whether the
        frame's nearest landmark covers at least ``world.in_view_fraction`` of the image."""
        cam = self.world.camera
        images = np.empty((len(q), cam.height, cam.width, 3), np.uint8)
        visible = self.render_into(images, q, draws)
        return images, visible >= self.world.in_view_fraction
