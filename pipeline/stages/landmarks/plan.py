"""The frame plan of stage ``landmarks``: every frame's pose, before anything is rendered.

Pure numpy (no pandas, no renderer), so that config validation can decide from geometry
whether a set's landmark is ever in view. Each sequence draws everything random from its
own seed, ``SeedSequence([seed, crc32(set name), landmark, sequence])``, so adding, removing
or reordering sets leaves the other sets' frames unchanged.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from pipeline.sim import tour as exploration
from pipeline.stages.landmarks.schema import LandmarksConfig, SetConfig
from pipeline.vision import render as r
from pipeline.vision import trajectories as tr
from pipeline.vision import world as lw
from pipeline.vision.appearance import AppearanceModel


def world_spec(cfg: LandmarksConfig) -> lw.WorldSpec:
    return lw.WorldSpec(landmarks=tuple(tuple(map(float, p)) for p in cfg.landmarks), clutter=cfg.clutter,
                        wall_margin=cfg.wall_margin, seed=cfg.world_seed)


def camera(cfg: LandmarksConfig) -> tuple[r.Camera, lw.Mount]:
    c = cfg.camera
    return (r.Camera(c.width, c.height, c.fov_deg, c.near, c.far),
            lw.Mount(height=c.mount_height, yaw=float(np.radians(c.mount_yaw_deg))))


def world(cfg: LandmarksConfig) -> lw.World:
    """The world, camera and appearance models the dataset is rendered with."""
    cam, mount = camera(cfg)
    appearances = {name: AppearanceModel(**{k: tuple(v) if isinstance(v, list) else v
                                            for k, v in vars(a).items()})
                   for name, a in cfg.appearance.items()}
    conditions = {s.condition or s.split: s.appearance for s in cfg.sets.values()}
    return lw.World(spec=world_spec(cfg), camera=cam, mount=mount, appearances=appearances,
                    conditions=conditions, in_view_fraction=cfg.in_view_fraction,
                    region_radius=cfg.region_radius)


@dataclass(frozen=True)
class FramePlan:
    """Per frame: its set (index into ``cfg.sets``), sequence, landmark, time and pose."""

    set_index: np.ndarray  # (N,) int
    sequence: np.ndarray   # (N,) int, numbered over the whole dataset
    landmark: np.ndarray   # (N,) int
    t: np.ndarray          # (N,) s since the sequence started
    q: np.ndarray          # (N, 3) world-frame poses


def sequence_seed(cfg: LandmarksConfig, name: str, landmark: int, k: int) -> int:
    entropy = [cfg.seed, zlib.crc32(name.encode()), landmark, k]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def tour_reference(cfg: LandmarksConfig) -> tuple[np.ndarray, np.ndarray]:
    """One lap of the exploration tour (3-6)-(3-9), as stage ``nonholonomic`` drives it, at
    the frame rate: times (M,) and poses (M, 3)."""
    t = cfg.tour
    ref = exploration.tour_reference(np.asarray(cfg.landmarks, float), order=t.order,
                                     pass_offset_m=t.pass_offset_m, speed=t.speed, omega_peak=t.omega_peak,
                                     alpha_peak=t.alpha_peak, laps=1.0, h=1.0 / cfg.frame_rate_hz)
    return ref.t[:-1], ref.q_d[:-1]  # the last sample closes the lap (the first again)


def _sequence(cfg: LandmarksConfig, s: SetConfig, centre: np.ndarray, rng: np.random.Generator,
              tour: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """Times and poses of one free or tour sequence about ``centre``."""
    mount_yaw = float(np.radians(cfg.camera.mount_yaw_deg))
    if s.family == "free":
        bearing = float(np.radians(s.bearing_deg))
        q = tr.free_poses(rng, centre, s.frames, tuple(s.distance_m), bearing, mount_yaw)
        return np.arange(s.frames) / cfg.frame_rate_hz, q
    t_ref, q_ref = tour  # family "tour": the lap's frames near this landmark
    near = np.hypot(q_ref[:, 0] - centre[0], q_ref[:, 1] - centre[1]) <= s.reach_m
    return t_ref[near], tr.jitter(rng, q_ref[near], s.jitter)


def plan_frames(cfg: LandmarksConfig, closed_loop: bool = True) -> FramePlan:
    """Every frame of every set, in set order, then landmark, sequence and time.

    ``closed_loop=False`` puts circle frames on their reference circle instead of
    simulating (3-80) (what config validation uses: the circle's geometry, quickly).
    """
    centres = np.asarray(cfg.landmarks, float)
    tour = tour_reference(cfg) if any(s.family == "tour" for s in cfg.sets.values()) else None
    mount_yaw = float(np.radians(cfg.camera.mount_yaw_deg))
    parts: list[tuple[int, int, int, np.ndarray, np.ndarray]] = []  # set, landmark, sequence, t, q
    circles: list[tuple[int, int, int, float, float, int]] = []      # ..., radius, phase, seed
    for k_set, (name, s) in enumerate(cfg.sets.items()):
        drives = []  # pass / approach: (sequence, landmark, closest, polar, curvature), one batch
        for j, centre in enumerate(centres):
            for k in range(s.sequences):
                seed = sequence_seed(cfg, name, j, k)
                rng = np.random.default_rng(seed)
                empty = (k_set, j, len(parts), np.empty(0), np.empty((0, 3)))  # filled below
                if s.family == "circle":
                    radius, phase = rng.uniform(*s.distance_m), rng.uniform(-np.pi, np.pi)
                    circles.append((k_set, j, len(parts), radius, phase, seed))
                    parts.append(empty)
                elif s.family in ("pass", "approach"):
                    drives.append((len(parts), j, rng.uniform(*s.distance_m), rng.uniform(-np.pi, np.pi),
                                   rng.uniform(*s.curvature)))
                    parts.append(empty)
                else:
                    parts.append((k_set, j, len(parts), *_sequence(cfg, s, centre, rng, tour)))
        if drives:
            seq, lm, closest, polar, kappa = (np.array(c) for c in zip(*drives))
            q, arc_s = tr.pass_poses(centres[lm], closest, polar, kappa, s.reach_m, s.frames, mount_yaw,
                                     entering_only=s.family == "approach")
            t = (arc_s - arc_s[:, :1]) / cfg.tour.speed
            for i, k_seq in enumerate(seq):
                parts[k_seq] = (k_set, int(lm[i]), int(k_seq), t[i], q[i])
    names = list(cfg.sets)
    by_frames: dict[int, list[tuple]] = {}
    for c in circles:  # one closed-loop simulation per sequence length
        by_frames.setdefault(cfg.sets[names[c[0]]].frames, []).append(c)
    for frames, group in by_frames.items():
        spec = tr.CircleSpec(f=cfg.circle.f, k1=cfg.circle.k1, k2=cfg.circle.k2, dt=cfg.circle.dt,
                             frame_every=cfg.frame_every, frames=frames,
                             disturbance_bound=tuple(cfg.circle.disturbance_bound),
                             initial_error=tuple(cfg.circle.initial_error))
        circle = (tr.simulate_circles if closed_loop else tr.reference_circles)
        t, q = circle(centres[[c[1] for c in group]], np.array([c[3] for c in group]),
                      np.array([c[4] for c in group]), [c[5] for c in group], spec)
        for c, qs in zip(group, q):
            parts[c[2]] = (c[0], c[1], c[2], t, qs)
    sizes = [len(p[3]) for p in parts]
    rep = lambda i: np.repeat([p[i] for p in parts], sizes).astype(int)  # noqa: E731
    return FramePlan(set_index=rep(0), landmark=rep(1), sequence=rep(2),
                     t=np.concatenate([p[3] for p in parts]), q=np.concatenate([p[4] for p in parts]))


def centre_in_view(cfg: LandmarksConfig, frames: FramePlan) -> np.ndarray:
    """Whether each planned frame's landmark centre projects inside the image (N,)."""
    spec, (cam, mount) = world_spec(cfg), camera(cfg)
    centres = np.asarray(cfg.landmarks, float)[frames.landmark]
    return lw.in_image(lw.landmark_centre_pixels(frames.q, centres, spec, mount, cam), cam)
