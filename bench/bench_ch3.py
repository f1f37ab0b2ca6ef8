"""Chapter-3 simulation benchmark: real-time factor of one draw, and the Monte Carlo batch
against running the same draws one by one (side by side, same process).

    .venv/bin/python bench/bench_ch3.py [--draws 1000] [--loop 20] [--repeat 3]

Uses the paper preset's parameters (conf/nonholonomic/paper.yaml through Hydra). Pin one
core for the real-time factor, e.g. ``taskset -c 0``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

from pipeline.config import validate  # noqa: E402
from pipeline.sim import nonholonomic as nh  # noqa: E402
from pipeline.sim.disturbance import SinusoidDisturbance  # noqa: E402
from pipeline.stages.nonholonomic import compute as stage  # noqa: E402
from pipeline.stages.nonholonomic import params  # noqa: E402
from pipeline.stages.nonholonomic.schema import NonholonomicConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def paper_config() -> NonholonomicConfig:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("config", overrides=["experiment=paper"])
    return validate(NonholonomicConfig, cfg.nonholonomic, "nonholonomic")


def one_draw(dist: SinusoidDisturbance, n: int) -> SinusoidDisturbance:
    return dist.take(slice(n, n + 1))


def timed(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--draws", type=int, default=1000, help="Monte Carlo batch size")
    ap.add_argument("--loop", type=int, default=20, help="draws run one by one (extrapolated)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dt", type=float, default=None, help="RK4 step (default: the paper preset's)")
    args = ap.parse_args()
    cfg = paper_config()
    if args.dt:
        cfg = dataclasses.replace(cfg, dt=args.dt)
    ref = stage.desired_reference(cfg)
    cp, bp, pl = params.controller_params(cfg), params.bound_params(cfg), params.plant(cfg)
    dist = stage.disturbances(cfg, args.draws)
    q0 = np.tile(ref.q_d[0] + np.asarray(cfg.initial_error, float), (args.draws, 1))
    horizon = float(ref.t[-1])

    def single(n: int = 0, record: int | None = 0):
        return nh.simulate(ref, q0[n:n + 1], cp, bp, pl, one_draw(dist, n), record=record)

    t_single = timed(single, args.repeat)
    print(f"horizon {horizon:.2f} s simulated, dt = {cfg.dt} s, {len(ref.t[::2]) - 1} RK4 steps")
    print(f"one draw (recorded):   {t_single:8.3f} s   real-time factor {horizon / t_single:7.1f}x")
    t0 = time.perf_counter()
    for n in range(args.loop):
        single(n, record=None)
    per_draw = (time.perf_counter() - t0) / args.loop
    t_batch = timed(lambda: nh.simulate(ref, q0, cp, bp, pl, dist, record=0), 1)
    loop_total = per_draw * args.draws
    print(f"one by one:            {per_draw:8.3f} s per draw -> {loop_total:8.1f} s for {args.draws} "
          f"(measured on {args.loop})")
    print(f"batch of {args.draws}:        {t_batch:8.3f} s   ({t_batch / args.draws * 1e3:.2f} ms per draw)")
    print(f"batch throughput:      {args.draws * horizon / t_batch:8.0f} simulated draw-seconds per second")
    print(f"batch vs loop speed-up: {loop_total / t_batch:7.1f}x (goal >= 20x; 1000 draws goal <= 60 s)")


if __name__ == "__main__":
    main()
