"""Planner benchmark: planning wall time of each planner on the paper world and in the smoke
preset, against the goals (<= 30 s paper, <= 2 s smoke), side by side with the Monte Carlo
that certifies the plan, and the coverage of each tour against the hand-built one.

    .venv/bin/python bench/bench_planner.py [--repeat 2] [--draws 100] [--sensor camera] [KEY=VALUE ...]

``--sensor camera`` measures coverage with the camera's floor footprint (planner.sensor.model);
trailing ``KEY=VALUE`` are Hydra overrides for both presets (e.g. planner.sensor.range_m=2.0).
``--intervals`` also prints, for the hand-built and the planned tour, each feedback (F) and
excursion (U) interval of the reference as seconds:newly covered percent of the denied region.

Planning includes the calibration draws when ``planner.calibration.draws > 0`` (0 in both
presets), and each dwell-aware planner is charged the station/viewpoint Dubins tables they
share; the planned tour's time is that of every level of its disturbance ladder (printed).
Timings are best-of-``repeat`` wall seconds on this machine (say its load); the CPU
seconds of the three plans are printed beside them.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from hydra import compose, initialize_config_dir  # noqa: E402

from pipeline.config import validate  # noqa: E402
from pipeline.planning.reference import timeline  # noqa: E402
from pipeline.planning.world import covered  # noqa: E402
from pipeline.stages.planner import build, compute  # noqa: E402
from pipeline.stages.planner.schema import PLANNERS, PlannerConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
GOALS = {"paper": 30.0, "smoke": 2.0}


def config(experiment: str, overrides: list[str]) -> PlannerConfig:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("config", overrides=[f"experiment={experiment}", *overrides])
    return validate(PlannerConfig, cfg.planner, "planner")


def intervals(cfg: PlannerConfig, ref) -> str:
    """The reference's intervals inside / outside the regions shrunk by the tracking margin, each
    as F|U seconds:percent of the denied region it newly covers."""
    from shapely.geometry import Polygon

    world, sensor = build.world(cfg), build.sensor(cfg)
    r_in = cfg.loop.region_radius - cfg.margins.tracking_m
    starts, inside = timeline(ref.q_d[:, :2], ref.t, world.centers, r_in)
    ends, seen, out = np.append(starts[1:], ref.t[-1]), Polygon(), []
    for a, b, fb in zip(starts, ends, inside):
        i0, i1 = np.searchsorted(ref.t, [a, b])
        part = covered(ref.q_d[max(i0 - 1, 0) : i1 + 1], sensor, world.denied)
        new = 100 * part.difference(seen).area / world.denied.area
        out.append(f"{'F' if fb else 'U'}{b - a:.1f}:{new:.1f}")
        seen = seen.union(part)
    return " ".join(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--draws", type=int, default=100, help="Monte Carlo draws timed beside the planning")
    ap.add_argument("--sensor", choices=("disc", "camera"), default="disc")
    ap.add_argument("--intervals", action="store_true", help="coverage per interval of tour and plan")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. planner.sensor.range_m=2.0")
    args = ap.parse_args()
    overrides = [f"planner.sensor.model={args.sensor}", *args.overrides]
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; {' '.join(overrides)}")
    print(f"{'preset':7} {'planner':10} {'plan_s':>8} {'goal_s':>7} {'plan/goal':>9} {'mc_s':>7} "
          f"{'plan/mc':>8} {'coverage':>9} {'vs tour':>8}")
    for experiment, goal in GOALS.items():
        cfg = config(experiment, overrides)
        tour = compute.hand_built_tour(cfg.loop)
        best: dict[str, float] = {}
        cpu = float("inf")
        for _ in range(args.repeat):
            c0 = time.process_time()
            plans, refs, wall, _ = compute.plan_all(cfg, tour)
            cpu = min(cpu, time.process_time() - c0)
            best = {n: min(wall[n], best.get(n, float("inf"))) for n in wall}
        refs = {"tour": tour, **refs}
        denied, sensor = build.world(cfg).denied, build.sensor(cfg)
        cov = {n: covered(r.q_d, sensor, denied).area / denied.area for n, r in refs.items()}
        t0 = time.perf_counter()
        res = compute.certify(cfg.loop, args.draws, refs["planned"])
        mc = time.perf_counter() - t0
        violations = compute.summarise("planned", cfg, refs["planned"], res, build.world(cfg), 0.0)[0][
            "dwell_violations"
        ]
        for name in PLANNERS:
            plan_s = best.get(name, 0.0)
            print(f"{experiment:7} {name:10} {plan_s:8.2f} {goal:7.1f} {plan_s / goal:9.2f} {mc:7.2f} "
                  f"{plan_s / mc:8.2f} {cov[name]:9.3f} {cov[name] / cov['tour']:8.2f}")
        print(f"{experiment:7} CPU seconds of the three plans together (load-independent): {cpu:.2f}")
        print(f"{experiment:7} planned tour: {violations} dwell violations in {args.draws} draws")
        ladder = next(step for step in plans["planned"].steps if step["kind"] == "ladder")
        levels = " ".join(f"{r['dbar_level']:.4g}:{100 * r['coverage']:.1f}" for r in ladder["levels"])
        print(f"{experiment:7} ladder (level:coverage %), kept {ladder['dbar_level']:.4g}: {levels}")
        if args.intervals:
            for name in ("tour", "planned"):
                print(f"{experiment:7} {name:10} {intervals(cfg, refs[name])}")
        horizon = float(tour.t[-1])
        for label, speed in (("the tour's speed", float(tour.v_d[0, 0])), ("c of (3-74)", cfg.loop.bounds.c)):
            top = sensor.ceiling(horizon, speed, cfg.limits.omega_max, denied.area)
            print(f"{experiment:7} sweep ceiling at {label} ({speed:g} m/s): {top:.3f} = "
                  f"{top / cov['tour']:.2f}x the tour (the 2x goal needs {2 * cov['tour']:.3f})")


if __name__ == "__main__":
    main()
