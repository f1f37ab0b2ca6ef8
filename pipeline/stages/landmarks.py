"""Stage ``landmarks``: render the Section 3.4 pose dataset (PyBullet, TinyRenderer).

A camera robot drives circles about each of the five landmarks with the (3-80)
controller on the unicycle (3-1), perturbed by bounded disturbances; its monocular
camera looks perpendicular to the heading, at the circle's centre. Every frame is
stored with the true world-frame pose, the landmark id and the time
(:mod:`pipeline.vision.dataset` format), split into train / val / test by sequence.

Frames are rendered in blocks by ``workers`` processes, each holding an identical world;
a block's pixels depend only on its poses and per-frame augmentation draws, which the
parent computes, so the bytes do not depend on the number of workers.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import plotting
from pipeline.config import param
from pipeline.stage import Section, Stage, StageContext, register
from pipeline.vision import dataset as ds
from pipeline.vision import render as r
from pipeline.vision import world as lw

SPLIT_IDS = {name: i for i, name in enumerate(ds.SPLITS)}
SEQUENCES = "sequences.parquet"


@dataclass
class CameraConfig:
    width: int = param(96, ge=8, doc="pixels")
    height: int = param(96, ge=8, doc="pixels")
    fov_deg: float = param(60.0, gt=0, lt=180, doc="vertical field of view")
    near: float = param(0.05, gt=0, doc="m")
    far: float = param(15.0, gt=0, doc="m")
    mount_height: float = param(0.25, gt=0, doc="m above the floor")
    mount_yaw_deg: float = param(90.0, ge=-180, le=180, doc="Section 3.4: perpendicular to the heading")

    def problems(self):
        if self.far <= self.near:
            yield "far", f"must be > near ({self.near})"


@dataclass
class TrajectoryConfig:
    r: float = param(0.8, gt=0, doc="m, Section 3.4")
    f: float = param(0.05, gt=0, doc="Hz, Section 3.4")
    k1: float = param(0.5, gt=0, doc="(3-80)")
    k2: float = param(3.0, gt=0, doc="(3-80)")
    dt: float = param(0.05, gt=0, doc="s, RK4 step")
    frame_rate_hz: float = param(10.0, gt=0)
    disturbance_bound: list[float] = param([0.03, 0.03, 0.05], ge=0, doc="Assumption 3.1")
    initial_error: list[float] = param([0.03, 0.03, 0.05], ge=0)

    @property
    def frame_every(self) -> int:
        return int(round(1 / (self.frame_rate_hz * self.dt)))

    def problems(self):
        steps = 1 / (self.frame_rate_hz * self.dt)
        if steps < 1 or abs(steps - round(steps)) > 1e-9:
            yield "dt", f"1 / (frame_rate_hz * dt) must be a whole number of steps (got {steps:g})"
        for key in ("disturbance_bound", "initial_error"):
            if len(getattr(self, key)) != 3:
                yield key, "needs three components (x, y, theta)"


@dataclass
class AugmentConfig:
    light_jitter: float = param(0.5, ge=0)
    ambient: list[float] = param([0.45, 0.75], ge=0, le=0.95)
    gain: list[float] = param([0.8, 1.2], gt=0)
    noise_std: float = param(3.0, ge=0, doc="grey levels")

    def problems(self):
        for key in ("ambient", "gain"):
            lo_hi = getattr(self, key)
            if len(lo_hi) != 2 or lo_hi[0] > lo_hi[1]:
                yield key, "must be [low, high] with low <= high"


@dataclass
class SplitConfig:
    sequences: int = param(1, ge=1)
    duration_s: float = param(30.0, gt=0, doc="s per sequence")
    radius_offsets_m: list[float] = param([0.0])
    phase_offset_deg: float = 0.0
    augment: bool = False

    def problems(self):
        if not self.radius_offsets_m:
            yield "radius_offsets_m", "needs at least one offset"


@dataclass
class Splits:
    train: SplitConfig = field(default_factory=lambda: SplitConfig(sequences=6, augment=True))
    val: SplitConfig = field(default_factory=SplitConfig)
    test: SplitConfig = field(default_factory=SplitConfig)


@dataclass
class LandmarksConfig:
    seed: int = 0
    workers: int = param(2, ge=1)
    chunk_frames: int = param(128, ge=1)
    landmarks: list[list[float]] = param([[0.0, 0.0]], doc="Section 3.4, conf/world")
    region_radius: float = param(0.8, gt=0, doc="m, feedback region radius")
    world_seed: int = 0
    clutter: int = param(12, ge=0)
    camera: CameraConfig = field(default_factory=CameraConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    splits: Splits = field(default_factory=Splits)

    def problems(self):
        if not self.landmarks or any(len(p) != 2 for p in self.landmarks):
            yield "landmarks", "must be a non-empty list of [x, y]"
        for name in ds.SPLITS:
            split = getattr(self.splits, name)
            radii = [self.trajectory.r + o for o in split.radius_offsets_m]
            if min(radii) <= lw.WorldSpec.pillar_half_width * 2:
                yield f"splits.{name}.radius_offsets_m", "every circle must clear the landmark pillar"
            if round(split.duration_s * self.trajectory.frame_rate_hz) < 1:
                yield f"splits.{name}.duration_s", "gives no frames at frame_rate_hz"


# ----------------------------------------------------------------------------- pure setup
def world_spec(cfg: LandmarksConfig) -> lw.WorldSpec:
    return lw.WorldSpec(landmarks=tuple(tuple(map(float, p)) for p in cfg.landmarks), clutter=cfg.clutter,
                        seed=cfg.world_seed)


def camera(cfg: LandmarksConfig) -> tuple[r.Camera, lw.Mount]:
    c = cfg.camera
    return (r.Camera(c.width, c.height, c.fov_deg, c.near, c.far),
            lw.Mount(height=c.mount_height, yaw=float(np.radians(c.mount_yaw_deg))))


def intrinsics(cfg: LandmarksConfig) -> dict:
    cam, mount = camera(cfg)
    return {**cam.intrinsics(), "mount_height": mount.height, "mount_yaw": mount.yaw}


def sequence_table(cfg: LandmarksConfig) -> pd.DataFrame:
    """One row per sequence: split, landmark, radius, phase, seed (the split plan)."""
    rows = []
    for name in ds.SPLITS:
        split = getattr(cfg.splits, name)
        frames = int(round(split.duration_s * cfg.trajectory.frame_rate_hz))
        for j in range(len(cfg.landmarks)):
            for k in range(split.sequences):
                seed = int(np.random.SeedSequence([cfg.seed, SPLIT_IDS[name], j, k]).generate_state(1)[0])
                offsets = split.radius_offsets_m
                rows.append({"sequence": len(rows), "split": name, "landmark": j, "frames": frames,
                             "radius": cfg.trajectory.r + offsets[k % len(offsets)],
                             "phase": float(np.radians(split.phase_offset_deg + 360.0 * k / split.sequences)),
                             "augment": split.augment, "seed": seed})
    return pd.DataFrame(rows)


def trajectories(cfg: LandmarksConfig, seqs: pd.DataFrame) -> pd.DataFrame:
    """The frame index (:data:`pipeline.vision.dataset.INDEX_COLUMNS`) of every sequence."""
    tr = cfg.trajectory
    centres = np.asarray(cfg.landmarks, float)
    parts = []
    for frames, group in seqs.groupby("frames", sort=False):  # one simulation per sequence length
        spec = lw.CircleSpec(f=tr.f, k1=tr.k1, k2=tr.k2, dt=tr.dt, frame_every=tr.frame_every,
                             frames=int(frames), disturbance_bound=tuple(tr.disturbance_bound),
                             initial_error=tuple(tr.initial_error))
        t, q = lw.simulate_circles(centres[group["landmark"].to_numpy()], group["radius"].to_numpy(),
                                   group["phase"].to_numpy(), group["seed"].tolist(), spec)
        for (_, row), qs in zip(group.iterrows(), q):
            parts.append(pd.DataFrame({"split": row["split"], "landmark": row["landmark"],
                                       "sequence": row["sequence"], "t": t, "x": qs[:, 0], "y": qs[:, 1],
                                       "theta": qs[:, 2]}))
    index = pd.concat(parts, ignore_index=True).sort_values(["sequence", "t"], kind="stable")
    return index.reset_index(drop=True).rename_axis("frame").reset_index()


def frame_augmentation(cfg: LandmarksConfig, index: pd.DataFrame, seqs: pd.DataFrame) -> lw.Augment:
    on = seqs.set_index("sequence").loc[index["sequence"], "augment"].to_numpy(bool)
    a = cfg.augment
    seed = int(np.random.SeedSequence([cfg.seed, 7]).generate_state(1)[0])
    return lw.augmentation(seed, on, a.light_jitter, tuple(a.ambient), tuple(a.gain), a.noise_std)


# ----------------------------------------------------------------------------- rendering
def render_into(images: np.ndarray, q: np.ndarray, aug: lw.Augment, spec: lw.WorldSpec, cam: r.Camera,
                mount: lw.Mount, workers: int, chunk: int, progress=None) -> None:
    """Render poses ``q`` (N, 3) into ``images`` (N, H, W, 3) with ``workers`` processes.

    Workers are forked (the world is rebuilt in each, nothing GL-like is inherited; a
    fork costs milliseconds where spawning re-imports the whole program).
    """
    tasks = [(s, q[s:s + chunk], aug.take(slice(s, s + chunk))) for s in range(0, len(q), chunk)]
    bar = progress(total=len(q), desc="render frames", unit="frame") if progress else None
    pool = local = None
    if workers == 1:
        local = lw.Renderer(spec, cam, mount)
        results = ((s, local.frames(qs, a)) for s, qs, a in tasks)
    else:
        pool = mp.get_context("fork").Pool(workers, initializer=lw.init_worker, initargs=(spec, cam, mount))
        results = pool.imap_unordered(_render_task, tasks)
    try:
        for start, block in results:
            images[start:start + len(block)] = block
            if bar is not None:
                bar.update(len(block))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if local is not None:
            local.close()
        if bar is not None:
            bar.close()


def _render_task(task: tuple[int, np.ndarray, lw.Augment]) -> tuple[int, np.ndarray]:
    return lw.render_block(*task)


def run(cfg: LandmarksConfig, ctx: StageContext) -> dict[str, float]:
    seqs = sequence_table(cfg)
    index = trajectories(cfg, seqs)
    aug = frame_augmentation(cfg, index, seqs)
    spec, (cam, mount) = world_spec(cfg), camera(cfg)
    q = index[["x", "y", "theta"]].to_numpy()
    centres = np.asarray(cfg.landmarks, float)[index["landmark"].to_numpy()]
    px = lw.landmark_centre_pixels(q, centres, spec, mount, cam)
    in_view = lw.in_image(px, cam)
    ctx.log.info("rendering %d frames (%d sequences) at %dx%d with %d workers", len(q), len(seqs),
                 cam.width, cam.height, cfg.workers)
    images = ds.allocate_images(ctx.out, len(q), cam.height, cam.width)
    t0 = time.perf_counter()
    render_into(images, q, aug, spec, cam, mount, cfg.workers, cfg.chunk_frames, ctx.progress)
    wall = time.perf_counter() - t0
    del images
    ds.finalize(ctx.out, index, intrinsics(cfg), np.asarray(cfg.landmarks, float))
    seqs.to_parquet(ctx.out / SEQUENCES, index=False)
    radius_err = np.hypot(index["x"] - centres[:, 0], index["y"] - centres[:, 1]) \
        - seqs.set_index("sequence").loc[index["sequence"], "radius"].to_numpy()
    metrics = {"frames": float(len(q)), "sequences": float(len(seqs)), "render_s": wall,
               "frames_per_s": len(q) / wall, "centre_in_view_fraction": float(in_view.mean()),
               "max_radius_error_m": float(np.abs(radius_err).max())}
    metrics.update({f"frames_{s}": float((index["split"] == s).sum()) for s in ds.SPLITS})
    (ctx.out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


# ----------------------------------------------------------------------------- report
def driven_circles(index: pd.DataFrame, seqs: pd.DataFrame, centres: np.ndarray) -> pd.DataFrame:
    """Per sequence: nominal radius, mean driven radius and the lap frequency actually driven."""
    rows = []
    for seq, part in index.groupby("sequence", sort=True):
        c = centres[int(part["landmark"].iloc[0])]
        dx, dy = part["x"].to_numpy() - c[0], part["y"].to_numpy() - c[1]
        polar = np.unwrap(np.arctan2(dy, dx))
        rate = np.polyfit(part["t"].to_numpy(), polar, 1)[0] if len(part) > 1 else np.nan
        rows.append({"sequence": seq, "radius_mean_m": float(np.hypot(dx, dy).mean()),
                     "f_hz": float(rate / (2 * np.pi))})
    return seqs[["sequence", "split", "landmark", "radius"]].merge(pd.DataFrame(rows), on="sequence")


def _overview(cfg: LandmarksConfig, data: ds.LandmarkDataset) -> np.ndarray:
    """A perspective render of the world with the feedback regions drawn on the floor."""
    spec, (_, mount) = world_spec(cfg), camera(cfg)
    world = lw.Renderer(spec, r.Camera(8, 8), mount)
    try:
        for c in data.landmarks:
            r.add_ring(world.cid, c, cfg.region_radius, width=0.04, rgba=(0.85, 0.1, 0.1, 1))
        first = data.index[data.index["sequence"] == data.index["sequence"].min()]  # a lap of landmark 1
        polar = np.arctan2(first["y"] - data.landmarks[0, 1], first["x"] - data.landmarks[0, 0])
        pose = first.iloc[int(np.argmin(np.abs(polar + np.pi / 3)))]  # in front of the pillar
        lw.place_robot(world.cid, world.robot, pose[["x", "y", "theta"]].to_numpy(float))
        lo, hi = data.landmarks.min(axis=0), data.landmarks.max(axis=0)
        mid = (lo + hi) / 2
        view = r.Camera(800, 450, 45.0, 0.1, 60.0)
        eye = (mid[0], lo[1] - 5.5, 5.0)
        return r.render(world.cid, view, eye, (mid[0], mid[1] + 0.3, 0.0), ambient=0.7, diffuse=0.3)
    finally:
        world.close()


def _fig_overview(cfg: LandmarksConfig, data: ds.LandmarkDataset):
    fig, (ax_img, ax_top) = plotting.figure(1, 2, size=(12.0, 4.2), width_ratios=[1.35, 1])
    ax_img.imshow(_overview(cfg, data))
    ax_img.set_axis_off()
    ax_img.set_title("PyBullet world: landmarks, feedback regions (red), camera robot")
    colors = {"train": "tab:blue", "val": "tab:orange", "test": "tab:green"}
    for name in ds.SPLITS:
        part = data.split(name)
        for k, (_, seq) in enumerate(part.groupby("sequence")):
            ax_top.plot(seq["x"], seq["y"], lw=0.6, color=colors[name], label=name if k == 0 else None)
    theta = np.linspace(0, 2 * np.pi, 200)
    for j, (x, y) in enumerate(data.landmarks):
        rf = cfg.region_radius
        ax_top.plot(x + rf * np.cos(theta), y + rf * np.sin(theta), "r--", lw=0.9, zorder=3,
                    label="feedback region" if j == 0 else None)
        ax_top.plot(x, y, "ks", ms=5, label="landmark" if j == 0 else None)
        ax_top.annotate(f"{j + 1}", (x, y), xytext=(6, 6), textcoords="offset points")
    ax_top.set_aspect("equal")
    ax_top.set_xlabel("x (m)")
    ax_top.set_ylabel("y (m)")
    ax_top.set_title("Driven circles (3-80) by split")
    ax_top.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=7, ncols=5)
    return fig


def _fig_frames(data: ds.LandmarkDataset, per_landmark: int = 6):
    n = len(data.landmarks)
    fig, axes = plotting.figure(n, per_landmark, size=(1.3 * per_landmark, 1.35 * n), squeeze=False)
    images = data.images()
    for j in range(n):
        rows = data.index[data.index["landmark"] == j]
        picks = rows.iloc[np.linspace(0, len(rows) - 1, per_landmark).round().astype(int)]
        for ax, (_, row) in zip(axes[j], picks.iterrows()):
            ax.imshow(images[int(row["frame"])])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{row['split']} θ={np.degrees(row['theta']):.0f}°", fontsize=6)
        axes[j, 0].set_ylabel(f"landmark {j + 1}", fontsize=8)
    return fig


def report(cfg: LandmarksConfig, artifact_dir: Path, paper: dict) -> Section:
    data = ds.LandmarkDataset.open(artifact_dir, verify=False)
    metrics = json.loads((artifact_dir / "metrics.json").read_text())
    seqs = pd.read_parquet(artifact_dir / SEQUENCES)
    summary = (data.index.groupby(["split", "landmark"], sort=False).size().rename("frames").reset_index())
    per_seq = seqs.groupby(["split", "landmark"], sort=False).agg(
        sequences=("sequence", "size"), radius_min_m=("radius", "min"), radius_max_m=("radius", "max"))
    summary = summary.merge(per_seq.reset_index(), on=["split", "landmark"])
    summary["landmark"] += 1  # 1-based, as the paper numbers its landmarks
    dist = np.linalg.norm(data.landmarks[:, None] - data.landmarks[None], axis=-1)
    gap = float(dist[np.triu_indices(len(dist), 1)].min()) if len(dist) > 1 else float("inf")
    audit = pd.DataFrame([
        {"check": "feedback regions disjoint", "equation": "Assumption 3.4",
         "value": gap, "requirement": f"min centre distance > 2 r_F = {2 * cfg.region_radius:g} m",
         "holds": gap > 2 * cfg.region_radius, "note": "landmark layout from conf/world"},
        {"check": "landmark centre projects inside every frame", "equation": "Section 3.4 (FOV)",
         "value": metrics["centre_in_view_fraction"], "requirement": "fraction = 1",
         "holds": metrics["centre_in_view_fraction"] == 1.0, "note": "camera perpendicular to heading"},
    ])
    cam = data.intrinsics
    circles = driven_circles(data.index, seqs, data.landmarks)
    nominal = circles[np.isclose(circles["radius"], cfg.trajectory.r)]
    ch3 = paper.get("ch3", {}).get("circle", {})
    pvo = pd.DataFrame([
        {"quantity": "ch3 experiment circle radius r (m), mean driven at offset 0",
         "paper": ch3.get("r", np.nan), "ours": float(nominal["radius_mean_m"].mean())},
        {"quantity": "ch3 experiment circle frequency f (Hz), driven",
         "paper": ch3.get("f", np.nan), "ours": float(circles["f_hz"].mean())},
    ])
    md = (f"The Section 3.4 experiment rebuilt in PyBullet: {len(data.landmarks)} patterned landmark pillars "
          f"at the feedback-region centres, walls and clutter, and a Kobuki-like robot whose camera looks "
          f"perpendicular to its heading. The robot drives circles of radius r = {cfg.trajectory.r:g} m "
          f"(offsets per split) at f = {cfg.trajectory.f:g} Hz under (3-80) with k1 = {cfg.trajectory.k1:g}, "
          f"k2 = {cfg.trajectory.k2:g} and bounded disturbances; {int(metrics['frames'])} frames of "
          f"{cam['width']}x{cam['height']} px were rendered at {metrics['frames_per_s']:.0f} frames/s "
          f"({cfg.workers} workers). Splits are by sequence; the motion-capture ground truth of the paper "
          f"is the simulator's true pose.")
    return Section(
        chapter=3, order=1, title="Landmark world and pose dataset (Section 3.4)", markdown=md,
        tables={"landmarks_summary": summary},
        figures={"fig_3_1": _fig_overview(cfg, data), "fig_3_1_frames": _fig_frames(data)},
        captions={"landmarks_summary": "Frames per split and landmark (1-based here; 0-based in the dataset "
                                       "index), with the circle radii of the split's sequences.",
                  "fig_3_1": "Experimental setup (cf. Figure 3-1): rendered world and the driven circles.",
                  "fig_3_1_frames": "Sample camera frames per landmark (train frames are augmented)."},
        audit=audit, paper_vs_ours=pvo,
        summary={"frames": metrics["frames"], "sequences": metrics["sequences"],
                 "centre_in_view_fraction": metrics["centre_in_view_fraction"],
                 "max_radius_error_m": metrics["max_radius_error_m"]},
        deviations=("ch3_experiment.md",))


STAGE = register(Stage(name="landmarks", schema=LandmarksConfig, run=run, version="3", report=report,
                       report_version="3",
                       description="PyBullet landmark world and rendered pose dataset (Section 3.4)"))
