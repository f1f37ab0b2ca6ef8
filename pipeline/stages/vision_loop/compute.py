"""Stage ``vision_loop``, compute side: the chapter-3 switched loop closed by the camera.

The unicycle (3-1) runs the exploration tour of stage ``nonholonomic`` (same controller,
predictor, bounds and code: :func:`pipeline.sim.nonholonomic.simulate`) in the landmark
world of stage ``landmarks``; its feedback is a camera measurement at
``measurement_rate_hz`` where the robot is in a feedback region with the landmark in
view, from the ``localizer`` stage's checkpoints (or the true pose, or the true pose plus
the localizer's measured tour errors). All combinations run in one batch on the same
disturbance draws (:mod:`pipeline.stages.vision_loop.measure`).

Artifacts: ``trace.npz`` (draw 0 of every combination), ``events.parquet``,
``rows.parquet`` (per-row worst ratios and statistics), ``measurements.parquet``,
``frames.npz`` (camera frames at region entries), ``combos.json``, ``loop.parquet`` and
``budget.parquet`` (the two result tables), ``metrics.json``; ``timing.json`` (wall
times, kept out of the tables: ``loop_s`` the closed loop with its rendering and
inference, ``loop_cpu_s`` the CPU time this process spent in it (all of it with one render
worker: a measure that the machine's other load barely changes), of it ``render_cpu_s``
and ``inference_cpu_s`` (this process's: all of the rendering only with one worker),
``renderers_s`` building the renderers before it, ``stage_s`` all).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.artifacts import read_json, read_parquet
from pipeline.errors import DataError
from pipeline.runtime import Runtime
from pipeline.sim import nonholonomic as nh
from pipeline.sim.tour import Reference
from pipeline.sim.unicycle import wrap_angle
from pipeline.stage import StageContext
from pipeline.stages.nonholonomic import compute as loop
from pipeline.stages.nonholonomic.params import bound_params, controller_params
from pipeline.stages.nonholonomic.params import plant as loop_plant
from pipeline.stages.vision_loop.measure import CameraFeedback, Combo
from pipeline.stages.vision_loop.schema import CAMERA_VARIANTS, VisionLoopConfig
from pipeline.stages.vision_loop.tables import budget_table, interval_ordinals, loop_table
from pipeline.vision.appearance import AppearanceDraws
from pipeline.vision.world import WORLD_FILE, FramePool, World, load_world

CHECKPOINTS = "checkpoints.json"


def check_world(localizer_dir: Path, world: World, landmarks_dir: Path) -> dict:
    """The localizer's ``checkpoints.json``, if its models were trained for this world and
    camera (the landmark layout and intrinsics of the ``landmarks`` artifact's world.json);
    else a DataError naming the file."""
    source = localizer_dir / CHECKPOINTS
    info = read_json(source)
    lm = np.asarray(info.get("landmarks", []), float)
    if lm.shape != world.landmarks.shape or not np.allclose(lm, world.landmarks):
        raise DataError(f"{source}: trained for landmarks {lm.tolist()}, but {landmarks_dir / WORLD_FILE} "
                        f"renders {world.landmarks.tolist()}")
    cam = world.intrinsics()
    trained = info.get("intrinsics", {})
    if set(trained) != set(cam) or not np.allclose([trained[k] for k in cam], list(cam.values())):
        raise DataError(f"{source}: trained for camera {trained}, but {landmarks_dir / WORLD_FILE} "
                        f"has {cam}")
    return info


def select_checkpoints(cfg: VisionLoopConfig, entries: list[dict], source: Path) -> dict[str, list[dict]]:
    """Per camera variant, its checkpoints: the lowest validation position error (``best``) or all."""
    out = {}
    for v in sorted(set(cfg.variants) & set(CAMERA_VARIANTS) | {cfg.noise_variant}):
        mine = sorted((e for e in entries if e["variant"] == v), key=lambda e: e["seed"])
        if not mine:
            raise DataError(f"{source}: no checkpoint of variant {v!r} (vision_loop.variants needs it)")
        out[v] = mine if cfg.checkpoints == "all" else [min(mine, key=lambda e: e["val_median_position_m"])]
    return out


def tour_errors(pred: pd.DataFrame, variant: str, seed: int) -> np.ndarray:
    """The localizer's (x, y, theta) errors on the ``tour`` condition (heading wrapped), (M, 3)."""
    mine = (pred["condition"] == "tour") & (pred["method"] == variant) & pred["seed"].eq(seed).fillna(False)
    p = pred[mine]
    return np.stack([p["pred_x"] - p["x"], p["pred_y"] - p["y"], wrap_angle(p["pred_theta"] - p["theta"])],
                    axis=1)


def measurement_sd(errors: np.ndarray, scale: float) -> np.ndarray:
    """A robust per-axis spread of measurement errors (about 0, bias included): 1.4826 median |e_i|."""
    return scale * 1.4826 * np.median(np.abs(errors), axis=0)


def checkpoint_name(entry: dict) -> str:
    return f"{entry['variant']}/seed{entry['seed']}"


def combinations(cfg: VisionLoopConfig, ckpts: dict[str, list[dict]]) -> list[Combo]:
    """Variant x estimator (x checkpoint), in config order."""
    out = []
    for v in cfg.variants:
        names = [checkpoint_name(e) for e in ckpts[v]] if v in CAMERA_VARIANTS else [""]
        out += [Combo(v, est, name) for est in cfg.estimators for name in names]
    return out


def _predictor(localizer_dir: Path, ckpts: dict[str, list[dict]], world: World, runtime: Runtime | None):
    """``predict(checkpoint_name, images) -> (poses, confidences)`` with every checkpoint
    loaded and traced once (one forward pass per call, so a pose does not depend on how
    frames are batched; :class:`~pipeline.stages.vision_loop.infer.TracedLocalizer`)."""
    import torch

    from models.localizer import load_localizer
    from pipeline.stages.vision_loop.infer import TracedLocalizer

    if runtime is not None:
        torch.set_num_threads(runtime.threads)
    h, w = world.camera.height, world.camera.width
    models = {checkpoint_name(e): TracedLocalizer(load_localizer(localizer_dir / e["file"]), h, w)
              for es in ckpts.values() for e in es}
    return lambda name, images: models[name](images)


def confidence_thresholds(cfg: VisionLoopConfig, ckpts: dict[str, list[dict]], source: Path
                          ) -> dict[str, float]:
    """Per checkpoint, the landmark confidence a camera measurement needs: the threshold the
    localizer calibrated on its val frames, or 0 (every measurement) without the gate."""
    out = {}
    for e in (e for es in ckpts.values() for e in es):
        if cfg.confidence_gate and "confidence_threshold" not in e:
            raise DataError(f"{source}: checkpoint {checkpoint_name(e)} has no confidence_threshold "
                            "(vision_loop.confidence_gate needs it; rerun with force=[localizer])")
        out[checkpoint_name(e)] = float(e["confidence_threshold"]) if cfg.confidence_gate else 0.0
    return out


def build_renderers(pool: FramePool, appearance: AppearanceDraws, q: np.ndarray) -> None:
    """Render a throwaway frame of pose ``q`` (1, 3) per decor of ``appearance``: the pool
    builds a world per decor on first use (in a worker process: the one that gets the
    frame), so this moves that set-up out of the timed loop. A frame depends only on its
    pose and draws, never on what was rendered before."""
    _, first = np.unique(appearance.decor, return_index=True)
    pool.render(np.repeat(q, len(first), axis=0), appearance.take(first))


def plant(cfg: VisionLoopConfig, world: World) -> nh.Plant:
    """The loop's plant inside the rendered world's walls (a draw that reaches them is lost)."""
    lm = np.asarray(world.spec.landmarks, float)
    walls = np.stack([lm.min(axis=0) - world.spec.wall_margin, lm.max(axis=0) + world.spec.wall_margin])
    return dataclasses.replace(loop_plant(cfg.loop), arena=walls)


def run(cfg: VisionLoopConfig, ctx: StageContext) -> dict[str, float]:
    t_start = time.perf_counter()
    lc, D = cfg.loop, cfg.montecarlo.draws
    world = load_world(ctx.inputs["landmarks"])
    info = check_world(ctx.inputs["localizer"], world, ctx.inputs["landmarks"])
    ckpts = select_checkpoints(cfg, info["checkpoints"], ctx.inputs["localizer"] / CHECKPOINTS)
    pred = read_parquet(ctx.inputs["localizer"] / "predictions.parquet")
    combos = combinations(cfg, ckpts)
    plan = ctx.inputs["planner"] / loop.PLAN if lc.reference.source == "planned" else None
    ref = loop.desired_reference(lc, plan=plan)
    steps = (len(ref.t) - 1) // 2
    every = cfg.measure_every
    instants = steps // every + 1
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 11]))
    entries = {checkpoint_name(e): e for es in ckpts.values() for e in es}
    errors = {name: tour_errors(pred, e["variant"], e["seed"]) for name, e in entries.items()}
    for name, err in errors.items():
        if not len(err):
            raise DataError(f"{ctx.inputs['localizer'] / 'predictions.parquet'}: no tour-condition rows of "
                            f"{name} (the noise and the filter's variances come from them)")
    noise_src = errors[checkpoint_name(ckpts[cfg.noise_variant][0])]
    noise = noise_src[rng.integers(0, len(noise_src), (D, instants))]
    sd = np.stack([measurement_sd(errors[c.checkpoint] if c.checkpoint else noise_src, cfg.filter.r_scale)
                   for c in combos])
    fp = nh.FilterParams(r=np.repeat(sd ** 2, D, axis=0).T, dbar=np.asarray(lc.disturbance.dbar, float),
                         c=lc.bounds.c, gate=cfg.filter.gate)
    appearance = world.draw_appearance(int(np.random.SeedSequence([cfg.seed, 12]).generate_state(1)[0]),
                                       D * instants, cfg.appearance)
    dist = loop.disturbances(lc, D)
    dist = dist.take(np.tile(np.arange(D), len(combos)))
    q0 = np.tile(ref.q_d[0] + np.asarray(lc.initial_error, float), (len(combos) * D, 1))
    recorded = [c * D for c in range(len(combos))]
    camera_rows = D * sum(c.variant in CAMERA_VARIANTS for c in combos)  # the frames of one instant, at most
    workers = ctx.runtime.workers_for(camera_rows) if ctx.runtime is not None else 1
    ctx.log.info("vision loop: %d combinations x %d draws, %d measurement instants, %d render workers",
                 len(combos), D, instants, workers)
    bar = ctx.progress(total=instants, desc="vision_loop", unit="instant")
    thresholds = confidence_thresholds(cfg, ckpts, ctx.inputs["localizer"] / CHECKPOINTS)
    with FramePool(world, workers) as pool:  # fork the renderers before torch (or CUDA) starts
        predict = _predictor(ctx.inputs["localizer"], ckpts, world, ctx.runtime)
        t_setup = time.perf_counter()
        if camera_rows:
            build_renderers(pool, appearance, q0[:1])
        setup = time.perf_counter() - t_setup
        fb = CameraFeedback(every=every, dt=lc.dt, combos=combos, draws=D, world=world, render=pool.render,
                            predict=predict, min_confidence=thresholds, appearance=appearance,
                            instants=instants, noise=noise, filter_params=fp, keep_rows=set(recorded),
                            progress=bar.update)
        t0, cpu0 = time.perf_counter(), time.process_time()
        res = nh.simulate(ref, q0, controller_params(lc), bound_params(lc), plant(cfg, world), dist,
                          record=recorded, feedback=fb)
    bar.close()
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    timing = {"loop_s": wall, "loop_cpu_s": cpu, **{f"{k}_cpu_s": v for k, v in fb.cpu_s.items()},
              "renderers_s": setup, "stage_s": time.perf_counter() - t_start}
    return write(cfg, ctx.out, combos, ref, res, fb, timing)


def write(cfg: VisionLoopConfig, out: Path, combos: list[Combo], ref: Reference, res: nh.LoopResult,
          fb: CameraFeedback, timing: dict[str, float]) -> dict[str, float]:
    """The artifacts and metrics of a finished batch."""
    D, lc, log, every = cfg.montecarlo.draws, cfg.loop, fb.log, fb.every
    bp = bound_params(lc)
    t_end, steps = float(res.t[-1]), len(res.t) - 1
    np.savez(out / "trace.npz", t=res.t, q_d=ref.q_d[::2], **res.trace)
    events = pd.DataFrame({f: res.events[f] for f in nh.EVENT_FIELDS}).astype(
        {"draw": int, "step": int, "arrival": bool, "region": int, "certifiable": bool})
    events.to_parquet(out / "events.parquet", index=False)
    per_row = pd.DataFrame({**res.worst, **res.stats})
    per_row.to_parquet(out / "rows.parquet", index=False)
    meas = pd.DataFrame(log.arrays()).astype({"row": int, "instant": int, "region": int, "used": bool})
    meas.to_parquet(out / "measurements.parquet", index=False)
    keys = sorted(log.frames)
    np.savez_compressed(out / "frames.npz", row=np.array([k[0] for k in keys], int),
                        region=np.array([k[1] for k in keys], int),
                        instant=np.array([log.frames[k][0] for k in keys], int),
                        images=np.stack([log.frames[k][1] for k in keys]) if keys else np.zeros((0, 1, 1, 3)),
                        q=np.array([log.frames[k][2] for k in keys]).reshape(-1, 3),
                        y=np.array([log.frames[k][3] for k in keys]).reshape(-1, 3))
    (out / "combos.json").write_text(json.dumps([c.__dict__ for c in combos], indent=2))
    ev = interval_ordinals(events, t_end)
    ref_combo = next((i for i, c in enumerate(combos) if c.variant == "truth" and c.estimator == "reset"), 0)
    budget = budget_table(ev, np.arange(ref_combo * D, (ref_combo + 1) * D), every * lc.dt, bp)
    eps_star = float(budget["eps_star"].min()) if len(budget) else 0.0
    table = loop_table(combos, D, ev, per_row, meas, t_end, steps, bp, eps_star)
    table.to_parquet(out / "loop.parquet", index=False)
    budget.to_parquet(out / "budget.parquet", index=False)
    metrics = {"draws": float(D), "combinations": float(len(combos)), "eps_star": eps_star,
               "measurements": float(len(meas)), "horizon_s": t_end, "frames_rendered": float(fb.rendered),
               "frames_in_view_by_mask": float(fb.mask_agrees)}
    for r in table.to_dict("records"):
        key = f"{r['checkpoints'] or r['variant']}_{r['estimator']}".replace("/", "_")
        metrics[f"{key}_rmse_e"] = r["rmse_e"]
        metrics[f"{key}_dwell_violations"] = float(r["violations_(3-72)"] + r["violations_(3-78)"])
        metrics[f"{key}_post_reset_p90"] = r["post_reset_etilde_p90"]
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    timing["realtime_factor_batch"] = t_end / timing["loop_s"]
    (out / "timing.json").write_text(json.dumps(timing, indent=2, sort_keys=True))
    return {**metrics, **timing}
