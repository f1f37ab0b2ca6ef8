"""Speed of chapter 4: the batched closed loop and the whole ``adaptive`` stage.

1. Fast timescale only (``pipeline.sim.adaptive``, no retraining, one core): CPU
   microseconds per step and the real-time factor for the three cases of one seed
   (batch 3) and for cases x 10 seeds (batch 30), side by side.
2. The ``adaptive`` stage of the paper preset (10 seeds x 3 cases, the default design,
   retraining included), recomputed (``force``) with ``runtime.workers`` = 2 and 1,
   upstream stages from the store (computed first if absent). Goal: <= 60 s wall on the
   2-core machine. The machine is shared: the load average is printed beside every
   number, and only ratios measured in one run are comparable.

    .venv/bin/python bench/bench_ch4_loop.py [--loop-only] [--data DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from models.drift import Scaling, init_net, output_weights
from pipeline.sim import adaptive as sim
from pipeline.sim.vdp import THETA, drift

ACTS = ["tansig", "logsig", "tansig", "linear"]
CONF = Path(__file__).resolve().parents[1] / "conf"


def loop_cpu(batch: int, dt: float = 0.002, horizon: float = 20.0, sample_dt: float = 0.01) -> float:
    """CPU seconds per step of the loop without retraining."""
    nets = [
        init_net(
            np.random.default_rng(c),
            2,
            [10, 5, 8, 2],
            ACTS,
            Scaling(np.full(2, -8.0), np.full(2, 8.0)),
            Scaling(np.full(2, -400.0), np.full(2, 400.0)),
        )
        for c in range(batch)
    ]
    sps = int(round(sample_dt / dt))
    steps = int(round(horizon / sample_dt)) * sps
    xd, xd_dot = sim.desired(np.arange(steps + 1) * dt, 5.0, 1.0)
    state = sim.LoopState(
        np.tile([-5.0, 8.0], (batch, 1)),
        np.stack([output_weights(n) for n in nets]),
        np.tile([6.0, 6.0], (batch, 1)),
    )
    gains = sim.Gains(75.0, 0.05, 500.0, np.array([0.1, 0.05]), 0.1)
    cpu = time.process_time()
    sim.closed_loop(
        nets,
        state,
        lambda x, out: drift(x, 10.0, out),
        THETA,
        gains,
        xd,
        xd_dot,
        dt,
        sps,
        sim.Policy(period_rows=10**9, count=0),
        lambda requests: [],
    )
    return (time.process_time() - cpu) / steps


def stage_wall(workers: int, data: str) -> tuple[float, dict]:
    """Wall seconds of the paper preset's ``adaptive`` stage (forced), and its metrics."""
    from hydra import compose, initialize_config_dir

    from pipeline.runner import run

    overrides = [
        "target=adaptive",
        "tracking=none",
        "force=[adaptive]",
        f"runtime.workers={workers}",
        f"paths.data={data}",
    ]
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=overrides)
    with contextlib.redirect_stdout(sys.stderr):
        res = run(cfg, "paper")["adaptive"]
    return res.wall_s, dict(res.manifest["metrics"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--loop-only", action="store_true")
    ap.add_argument("--data", default="data", help="the stage store (upstream stages are reused)")
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("fast timescale, (4-8)-(4-10), dt = 2 ms, one core (CPU time)")
    with threadpool_limits(1, user_api="blas"):
        per_step = {b: loop_cpu(b) for b in (3, 30)}
    for b, s in per_step.items():
        print(
            f"  batch {b:2d} ({b // 3:2d} seed(s) x 3 cases): {s * 1e6:6.1f} CPU-us/step, 100 s loop "
            f"{s * 5e4:5.1f} CPU-s, real-time factor {100 * b / (s * 5e4):6.1f} run-s per CPU-s"
        )
    print(f"  batch 30 vs 10 x batch 3: {10 * per_step[3] / per_step[30]:.1f}x less CPU per run")
    if args.loop_only:
        return
    print("stage adaptive, paper preset (10 seeds x 3 cases, 100 s, 60 retrainings), goal <= 60 s wall")
    for workers in (2, 1):
        load = os.getloadavg()[0]
        wall, m = stage_wall(workers, args.data)
        print(
            f"  runtime.workers={workers}: wall {wall:6.1f} s (load {load:.1f}); retraining "
            f"{m['retrain_wall_sum_s']:.1f} s of single-core LM in total"
        )


if __name__ == "__main__":
    main()
