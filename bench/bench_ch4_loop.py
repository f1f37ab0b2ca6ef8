"""Closed-loop speed of the chapter-4 simulator (pipeline.sim.adaptive), one core.

Times the 100 s loop of section 4.5 (no retraining, so only the fast timescale is
measured) for one case alone and for the three cases batched, at the paper preset's
step and at half of it. Prints microseconds per step and the real-time factor
(simulated seconds per second; batched: case-seconds per second), by wall time and by
this process's CPU time (the machine is shared, so CPU time is the steadier figure).

    .venv/bin/python bench/bench_ch4_loop.py
"""

from __future__ import annotations

import time

import numpy as np
from threadpoolctl import threadpool_limits

from models.drift import Scaling, init_net, output_weights
from pipeline.sim import adaptive as sim
from pipeline.sim.vdp import THETA, drift

ACTS = ["tansig", "logsig", "tansig", "linear"]


def loop_time(batch: int, dt: float, horizon: float = 100.0, sample_dt: float = 0.01) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) for one 100 s loop."""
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
    start, cpu = time.perf_counter(), time.process_time()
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
        10**9,
        0,
        lambda *a: None,
        lambda i, w: 0.0,
    )
    return time.perf_counter() - start, time.process_time() - cpu


def main():
    horizon = 100.0
    print("100 s closed loop (4-8)-(4-10), exponential Euler, one core")
    with threadpool_limits(1, user_api="blas"):
        for dt in (0.002, 0.001):
            for batch in (1, 3):
                wall, cpu = loop_time(batch, dt, horizon)
                steps = horizon / dt
                print(
                    f"  dt={dt:g} s  cases={batch}  wall {wall:6.2f} s  CPU {cpu:6.2f} s  "
                    f"{cpu / steps * 1e6:6.1f} CPU-us/step  "
                    f"real-time factor {horizon * batch / wall:6.1f}x wall, "
                    f"{horizon * batch / cpu:6.1f}x CPU"
                    + ("  (case-seconds per second)" if batch > 1 else "")
                )


if __name__ == "__main__":
    main()
