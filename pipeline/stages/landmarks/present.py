"""Report section of stage ``landmarks``: the rendered world, the sets per split and
condition, sample frames per condition (Figure 3-1), the geometric audit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import plotting
from pipeline.artifacts import read_json, read_parquet
from pipeline.stage import Section
from pipeline.stages.landmarks.compute import METRICS, SEQUENCES
from pipeline.stages.landmarks.schema import CONDITIONS, VAL_CONDITIONS, LandmarksConfig
from pipeline.vision import dataset as ds
from pipeline.vision import render as r
from pipeline.vision import world as lw

ROWS = ("train", "val", *VAL_CONDITIONS, *CONDITIONS)   # the conditions column of the index, in report order
COLOURS = {"train": "tab:blue", "val": "tab:orange", "shifted_appearance": "tab:olive", "iid": "tab:green",
           "held_out_trajectory": "tab:purple", "held_out_appearance": "tab:brown", "tour": "tab:red"}


def _overview(world: lw.World, data: ds.LandmarkDataset) -> np.ndarray:
    """A perspective render of the world with the feedback regions drawn on the floor."""
    renderer = lw.Renderer(world.spec, r.Camera(8, 8), world.mount)
    try:
        for c in data.landmarks:
            r.add_ring(renderer.cid, c, world.region_radius, width=0.04, rgba=(0.85, 0.1, 0.1, 1))
        seen = data.index[data.index["in_view"] & (data.index["landmark"] == 0)]
        lw.place_robot(renderer.cid, renderer.robot, seen.iloc[0][["x", "y", "theta"]].to_numpy(float))
        lo, hi = data.landmarks.min(axis=0), data.landmarks.max(axis=0)
        mid = (lo + hi) / 2
        view = r.Camera(800, 450, 45.0, 0.1, 60.0)
        eye = (mid[0], lo[1] - 5.5, 5.0)
        return r.render(renderer.cid, view, eye, (mid[0], mid[1] + 0.3, 0.0), ambient=0.7, diffuse=0.3)
    finally:
        renderer.close()


def _fig_overview(world: lw.World, data: ds.LandmarkDataset):
    fig, (ax_img, ax_top) = plotting.figure(1, 2, size=(12.0, 4.6), width_ratios=[1.35, 1])
    ax_img.imshow(_overview(world, data))
    ax_img.set_axis_off()
    ax_img.set_title("PyBullet world: landmarks, feedback regions (red), camera robot")
    seen = data.index[data.index["in_view"]]
    for cond in [c for c in ROWS if c in set(seen["condition"])]:
        part = seen[seen["condition"] == cond]
        ax_top.plot(part["x"], part["y"], ".", ms=0.6, color=COLOURS[cond], label=cond, rasterized=True)
    theta = np.linspace(0, 2 * np.pi, 200)
    for j, (x, y) in enumerate(data.landmarks):
        rf = world.region_radius
        ax_top.plot(x + rf * np.cos(theta), y + rf * np.sin(theta), "r--", lw=0.9, zorder=3,
                    label="feedback region" if j == 0 else None)
        ax_top.plot(x, y, "ks", ms=5, label="landmark" if j == 0 else None)
        ax_top.annotate(f"{j + 1}", (x, y), xytext=(6, 6), textcoords="offset points")
    ax_top.set_aspect("equal")
    ax_top.set_xlabel("x (m)")
    ax_top.set_ylabel("y (m)")
    ax_top.set_title("Frames that show their landmark, by split / condition")
    legend = ax_top.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=7, ncols=4)
    for handle in legend.legend_handles:
        handle.set_markersize(5)
    return fig


def _fig_frames(data: ds.LandmarkDataset, per_row: int = 6):
    """In-view sample frames of each split / condition (evenly spread over its frames)."""
    seen = data.index[data.index["in_view"]]
    rows = [c for c in ROWS if c in set(seen["condition"])]
    fig, axes = plotting.figure(len(rows), per_row, size=(1.3 * per_row, 1.45 * len(rows)), squeeze=False)
    images = data.images()
    for i, cond in enumerate(rows):
        part = seen[seen["condition"] == cond]
        picks = part.iloc[np.linspace(0, len(part) - 1, per_row).round().astype(int)]
        for ax, (_, row) in zip(axes[i], picks.iterrows()):
            ax.imshow(images[int(row["frame"])])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{row['family']} L{int(row['landmark']) + 1}", fontsize=6)
        axes[i, 0].set_ylabel(cond.replace("_", "\n"), fontsize=7)
    return fig


def set_summary(cfg: LandmarksConfig, seqs: pd.DataFrame) -> pd.DataFrame:
    """Per set: split, condition, family, appearance, sequences, frames, in-view frames and
    the distance range to the landmark."""
    g = seqs.groupby("set", sort=False).agg(
        sequences=("sequence", "size"), frames=("frames", "sum"), in_view_frames=("in_view_frames", "sum"),
        distance_min_m=("distance_min_m", "min"), distance_max_m=("distance_max_m", "max"))
    out = pd.DataFrame([{"set": name, "split": s.split, "condition": s.condition or s.split,
                         "family": s.family, "appearance": s.appearance} for name, s in cfg.sets.items()])
    return out.merge(g.reset_index(), on="set")


def report(cfg: LandmarksConfig, artifact_dir: Path, paper: dict) -> Section:
    data = ds.LandmarkDataset.open(artifact_dir, verify=False)
    world = lw.load_world(artifact_dir)
    metrics = read_json(artifact_dir / METRICS)
    seqs = read_parquet(artifact_dir / SEQUENCES)
    summary = set_summary(cfg, seqs)
    dist = np.linalg.norm(data.landmarks[:, None] - data.landmarks[None], axis=-1)
    gap = float(dist[np.triu_indices(len(dist), 1)].min()) if len(dist) > 1 else float("inf")
    least = summary.groupby("condition")["in_view_frames"].sum()
    audit = pd.DataFrame([
        {"check": "feedback regions disjoint", "equation": "Assumption 3.4",
         "value": gap, "requirement": f"min centre distance > 2 r_F = {2 * cfg.region_radius:g} m",
         "holds": gap > 2 * cfg.region_radius, "note": "landmark layout from conf/world",
         "by_construction": False},
        {"check": "every split and condition has frames showing their landmark",
         "equation": "Section 3.4 (FOV)",
         "value": float(least.min()), "requirement": "in-view frames > 0 (segmentation mask)",
         "holds": bool(least.min() > 0), "note": "config validation checks it from geometry before rendering",
         "by_construction": True},
    ])
    circles = seqs[(seqs["family"] == "circle") & seqs["f_hz"].notna()]
    train_circles = [s for s in cfg.sets.values() if s.family == "circle" and s.split == "train"]
    ch3 = paper.get("ch3", {}).get("circle", {})
    pvo = pd.DataFrame([
        {"quantity": "ch3 experiment circle radius r (m): training band mid-point",
         "paper": ch3.get("r", np.nan),
         "ours": float(np.mean(train_circles[0].distance_m)) if train_circles else np.nan, "kind": "input"},
        {"quantity": "ch3 experiment circle frequency f (Hz), driven", "paper": ch3.get("f", np.nan),
         "ours": float(circles["f_hz"].mean()) if len(circles) else np.nan, "kind": "measured"},
    ])
    cam = data.intrinsics
    md = (f"The Section 3.4 experiment rebuilt in PyBullet: {len(data.landmarks)} patterned landmark pillars "
          "at the feedback-region centres, walls and clutter, and a Kobuki-like robot whose camera looks "
          "perpendicular to its heading. Instead of one circle per landmark the dataset holds trajectory "
          "families (closed-loop (3-80) circles over a band of radii, free poses with the landmark off the "
          "optical axis, straight and curved passes, approaches from outside the region, and the chapter-3 "
          "exploration tour), each under its own appearance model (light, colour temperature, exposure, "
          "noise, blur, occluders, wall and floor textures). Test conditions hold out sequences (iid), whole "
          "trajectory families, the appearance, and follow the tour. "
          f"{int(metrics['frames'])} frames of {cam['width']}x{cam['height']} px were rendered "
          f"({100 * metrics['in_view_fraction']:.0f} % show their landmark; only those are trained on and "
          "scored); the motion-capture ground truth of the paper is the simulator's true pose.")
    return Section(
        chapter=3, order=1, title="Landmark world and pose dataset (Section 3.4)", markdown=md,
        tables={"landmarks_summary": summary},
        figures={"fig_3_1": _fig_overview(world, data), "fig_3_1_frames": _fig_frames(data)},
        captions={"landmarks_summary": "Per set: split, test condition, trajectory family, appearance model, "
                                       "sequences, frames, frames that show their landmark, distance range.",
                  "fig_3_1": "Experimental setup (cf. Figure 3-1): rendered world and the frames of each "
                             "condition.",
                  "fig_3_1_frames": "Sample frames per split and test condition (only frames that show their "
                                    "landmark)."},
        audit=audit, paper_vs_ours=pvo,
        summary={"frames": metrics["frames"], "sequences": metrics["sequences"],
                 "in_view_fraction": metrics["in_view_fraction"]},
        deviations=("ch3_experiment.md",))
