"""Small, generic PyBullet helpers: a headless world, primitive bodies, a pinhole camera.

Everything runs in DIRECT mode (no display, no GUI thread) and renders with
TinyRenderer, PyBullet's deterministic software rasteriser, so an image depends only
on the scene and the camera. Typical use::

    cid = connect()
    add_floor(cid, half_size=5.0, texture=load_texture(cid, checker(64, 8), tmpdir))
    add_box(cid, (0.2, 0.2, 0.3), (1.0, 0.0, 0.3), rgba=(0.9, 0.2, 0.1, 1))
    body = add_compound(cid, [Part("cylinder", (0.18, 0.1)), Part("box", (0.03, 0.03, 0.1), (0, 0, 0.15))])
    cam = Camera(width=96, height=96, fov_deg=60)
    rgb = render(cid, cam, eye=(0, -2, 0.5), target=(0, 0, 0.3))   # uint8 (H, W, 3)

Bodies are static (mass 0): place them with :func:`set_pose`. Textures are RGB uint8
arrays written as PNG (PyBullet loads textures from files only).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

Vec3 = Sequence[float]
RGBA = tuple[float, float, float, float]
_SHAPES = {"box": "GEOM_BOX", "cylinder": "GEOM_CYLINDER", "sphere": "GEOM_SPHERE"}


class _LazyPyBullet:
    """``pybullet``, imported on first use: importing it prints a build banner to stderr and
    costs start-up time, which runs that render nothing (cached reruns, config errors) skip."""

    def __getattr__(self, name: str):
        from pipeline.console import quiet_import

        return getattr(quiet_import("pybullet"), name)


pb = _LazyPyBullet()


def connect() -> int:
    """A new headless PyBullet client (DIRECT mode); returns its id."""
    return pb.connect(pb.DIRECT)


def disconnect(cid: int) -> None:
    pb.disconnect(physicsClientId=cid)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """The (x, y, z, w) quaternion of a rotation by ``yaw`` radians about +z."""
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


def write_png(path: Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 (H, W, 3) array as an 8-bit PNG (no dependency beyond zlib)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, 3 * w)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
                     + chunk(b"IEND", b""))
    return path


def load_texture(cid: int, rgb: np.ndarray, directory: Path, name: str | None = None) -> int:
    """Register an RGB uint8 image as a texture (written as PNG under ``directory``)."""
    directory.mkdir(parents=True, exist_ok=True)
    name = name or f"tex_{zlib.crc32(np.ascontiguousarray(rgb).tobytes()):08x}"
    return pb.loadTexture(str(write_png(directory / f"{name}.png", rgb)), physicsClientId=cid)


def checker(size: int, cells: int, a: Sequence[int] = (40, 40, 40), b: Sequence[int] = (200, 200, 200)
            ) -> np.ndarray:
    """A ``size`` x ``size`` checkerboard of ``cells`` x ``cells`` squares in colours a / b."""
    ij = (np.arange(size) * cells // size)
    mask = (ij[:, None] + ij[None, :]) % 2 == 0
    return np.where(mask[..., None], np.asarray(a, np.uint8), np.asarray(b, np.uint8))


@dataclass(frozen=True)
class Part:
    """One primitive of a compound body, in the body frame.

    ``size``: box half extents (3,), cylinder (radius, length), sphere (radius,).
    """

    shape: str
    size: tuple[float, ...]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: RGBA = (0.7, 0.7, 0.7, 1.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


def _visual(cid: int, part: Part) -> int:
    kind = getattr(pb, _SHAPES[part.shape])
    kw: dict = {"rgbaColor": list(part.rgba), "physicsClientId": cid}
    if part.shape == "box":
        kw["halfExtents"] = list(part.size)
    elif part.shape == "cylinder":
        kw["radius"], kw["length"] = part.size
    else:
        kw["radius"] = part.size[0]
    return pb.createVisualShape(kind, **kw)


def add_compound(cid: int, parts: Sequence[Part], position: Vec3 = (0, 0, 0), yaw: float = 0.0,
                 textures: Sequence[int | None] = ()) -> int:
    """A static body made of primitives rigidly attached to the first one; returns its id.

    ``textures[i]`` (optional) is a texture id for ``parts[i]``.
    """
    if not parts:
        raise ValueError("a compound body needs at least one part")
    base, *links = parts
    if any(base.offset) or base.orientation != (0.0, 0.0, 0.0, 1.0):
        raise ValueError("the first part defines the body frame: give it no offset/orientation")
    n = len(links)
    body = pb.createMultiBody(
        baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=_visual(cid, base),
        basePosition=list(position), baseOrientation=yaw_quaternion(yaw),
        baseInertialFramePosition=[0, 0, 0],
        linkMasses=[0] * n, linkCollisionShapeIndices=[-1] * n,
        linkVisualShapeIndices=[_visual(cid, p) for p in links],
        linkPositions=[list(p.offset) for p in links], linkOrientations=[list(p.orientation) for p in links],
        linkInertialFramePositions=[[0, 0, 0]] * n, linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
        linkParentIndices=[0] * n, linkJointTypes=[pb.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n,
        physicsClientId=cid)
    for link, tex in enumerate(textures):
        if tex is not None:
            pb.changeVisualShape(body, link - 1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1],
                                 physicsClientId=cid)
    return body


def add_box(cid: int, half_extents: Vec3, position: Vec3, yaw: float = 0.0,
            rgba: RGBA = (0.7, 0.7, 0.7, 1.0), texture: int | None = None) -> int:
    """A static box; with ``texture`` the colour is white so the texture shows as is.

    PyBullet's box maps each face to a part of the texture only; :func:`add_quad` shows a
    whole image on a face.
    """
    part = Part("box", tuple(half_extents), rgba=(1, 1, 1, 1) if texture is not None else rgba)
    return add_compound(cid, [part], position, yaw, textures=(texture,))


def add_cylinder(cid: int, radius: float, length: float, position: Vec3,
                 rgba: RGBA = (0.7, 0.7, 0.7, 1.0), texture: int | None = None) -> int:
    """A static upright cylinder centred at ``position``."""
    part = Part("cylinder", (radius, length), rgba=(1, 1, 1, 1) if texture is not None else rgba)
    return add_compound(cid, [part], position, textures=(texture,))


def add_quad(cid: int, origin: Vec3, u: Vec3, v: Vec3, rgba: RGBA = (0.7, 0.7, 0.7, 1.0),
             texture: int | None = None, two_sided: bool = False) -> int:
    """A flat rectangle with corners ``origin``, ``+u``, ``+u+v``, ``+v`` (2 triangles).

    Its front faces ``u x v``; TinyRenderer culls back faces, so a one-sided quad is
    invisible from behind (``two_sided`` adds the back). A texture is shown upright with
    its columns along ``u`` and its rows along ``-v`` (image row 0 at the ``+v`` edge).
    The cheapest large surface to render: walls, floors, posters.
    """
    o, du, dv = (np.asarray(a, float) for a in (origin, u, v))
    normal = np.cross(du, dv)
    normal /= np.linalg.norm(normal)
    corners = [o, o + du, o + du + dv, o + dv]
    indices = [0, 1, 2, 0, 2, 3] + ([0, 2, 1, 0, 3, 2] if two_sided else [])
    shape = pb.createVisualShape(pb.GEOM_MESH, vertices=[c.tolist() for c in corners], indices=indices,
                                 uvs=[[0, 0], [1, 0], [1, 1], [0, 1]], normals=[normal.tolist()] * 4,
                                 rgbaColor=[1, 1, 1, 1] if texture is not None else list(rgba),
                                 physicsClientId=cid)
    body = pb.createMultiBody(0, -1, shape, [0, 0, 0], physicsClientId=cid)
    if texture is not None:
        pb.changeVisualShape(body, -1, textureUniqueId=texture, physicsClientId=cid)
    return body


def add_floor(cid: int, half_size: float, rgba: RGBA = (0.6, 0.6, 0.6, 1.0),
              texture: int | None = None, thickness: float = 0.01) -> int:
    """A square floor slab whose top face is the plane z = 0."""
    return add_box(cid, (half_size, half_size, thickness), (0, 0, -thickness), rgba=rgba, texture=texture)


def add_ring(cid: int, center: Sequence[float], radius: float, width: float = 0.03,
             rgba: RGBA = (0.1, 0.1, 0.1, 1.0), segments: int = 48, z: float = 0.002) -> int:
    """A circle drawn on the floor (a ring of thin flat boxes), one body."""
    ang = 2 * np.pi * np.arange(segments) / segments
    half_len = radius * np.tan(np.pi / segments) + width / 2
    parts = [Part("box", (width / 2, half_len, z / 2),
                  (radius * (np.cos(a) - 1), radius * np.sin(a), 0.0), rgba,
                  yaw_quaternion(a)) for a in ang]
    return add_compound(cid, parts, (center[0] + radius, center[1], z / 2))


def set_pose(cid: int, body: int, position: Vec3, yaw: float = 0.0) -> None:
    """Move a body (its base frame) to ``position`` with heading ``yaw`` about +z."""
    pb.resetBasePositionAndOrientation(body, list(position), yaw_quaternion(yaw), physicsClientId=cid)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera; ``fov_deg`` is the vertical field of view (PyBullet's convention)."""

    width: int
    height: int
    fov_deg: float = 60.0
    near: float = 0.05
    far: float = 20.0

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels: fx = fy)."""
        return self.height / 2 / np.tan(np.radians(self.fov_deg) / 2)

    def intrinsics(self) -> dict[str, float]:
        f = float(self.focal)
        return {"width": self.width, "height": self.height, "fov_deg": float(self.fov_deg), "fx": f, "fy": f,
                "cx": self.width / 2, "cy": self.height / 2, "near": float(self.near), "far": float(self.far)}

    def projection_matrix(self) -> list[float]:
        return pb.computeProjectionMatrixFOV(self.fov_deg, self.width / self.height, self.near, self.far)


def project(points: np.ndarray, eye: np.ndarray, yaw: np.ndarray, cam: Camera) -> np.ndarray:
    """Pixel coordinates (u right, v down) of world ``points`` seen by level cameras.

    The camera at ``eye`` (..., 3) looks horizontally along heading ``yaw`` (...), up = +z,
    as :func:`render` with ``target = eye + (cos yaw, sin yaw, 0)``. Returns (..., 3):
    u, v and the depth along the optical axis (negative: behind the camera).
    """
    d = np.asarray(points, float) - np.asarray(eye, float)
    c, s = np.cos(yaw), np.sin(yaw)
    depth = c * d[..., 0] + s * d[..., 1]
    right = s * d[..., 0] - c * d[..., 1]
    f = cam.focal
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.width / 2 + f * right / depth
        v = cam.height / 2 - f * d[..., 2] / depth
    return np.stack([u, v, depth], axis=-1)


_RESET_CAMERA = Camera(2, 2)   # the cheapest call that flips TinyRenderer's state (render)


def render(cid: int, cam: Camera, eye: Vec3, target: Vec3, up: Vec3 = (0, 0, 1),
           light_direction: Vec3 | None = None, light_color: Vec3 = (1, 1, 1),
           ambient: float = 0.6, diffuse: float = 0.35, specular: float = 0.05,
           shadow: bool = False, segmentation: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Render with TinyRenderer: uint8 (H, W, 3) RGB, plus the (H, W) body-id mask on request.

    TinyRenderer keeps a state across calls that flips with each one (pybullet 3.2.7): about
    one frame in 30,000 differs by a grey level between an even and an odd call count. Each
    call here ends with a 2 x 2 render that flips it back, so an image's bytes never depend
    on what its client rendered before (chunking, worker count; docs/deviations).
    """
    view = pb.computeViewMatrix(list(eye), list(target), list(up))
    kw = {"lightColor": list(light_color), "lightAmbientCoeff": ambient, "lightDiffuseCoeff": diffuse,
          "lightSpecularCoeff": specular, "shadow": int(shadow)}
    if light_direction is not None:
        kw["lightDirection"] = list(light_direction)
    flags = 0 if segmentation else pb.ER_NO_SEGMENTATION_MASK
    _, _, rgba, _, seg = pb.getCameraImage(cam.width, cam.height, view, cam.projection_matrix(),
                                           renderer=pb.ER_TINY_RENDERER, flags=flags,
                                           physicsClientId=cid, **kw)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[..., :3].copy()
    if segmentation:
        seg = np.asarray(seg).reshape(cam.height, cam.width)
        seg = np.where(seg < 0, -1, seg & ((1 << 24) - 1))
    pb.getCameraImage(2, 2, view, _RESET_CAMERA.projection_matrix(), renderer=pb.ER_TINY_RENDERER,
                      flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=cid, **kw)
    return (rgb, seg) if segmentation else rgb
