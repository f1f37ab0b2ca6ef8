"""Retraining speed: our LM (models.lm) vs torch-levenberg-marquardt vs Adam, one core.

Same data, same network (Figure 4-2), same start weights, same target: training MSE
< goal on [-1, 1]-scaled targets (no early stopping, so every method is timed to the
same MSE). Data: a closed-loop-like retraining set (25 s at 100 Hz around the circle
|x| = 5, as the first retraining of the adaptive stage sees) and the 600 s pre-training
set of drift_data. Prints wall times and the ratios, measured side by side.

    .venv/bin/python bench/bench_lm.py [--goal 1e-3] [--adam-cap 60]
"""

from __future__ import annotations

import argparse
import importlib.util
import time

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from models.drift import Scaling, init_net
from models.lm import LMOptions, train_drift_net
from pipeline.sim.vdp import drift, excitation, excited_run

ACTS = ["tansig", "logsig", "tansig", "linear"]
LAYERS = [10, 5, 8, 2]


def datasets(rng):
    t = np.arange(0, 25, 0.01)
    radius = 5 + 0.3 * np.sin(0.37 * t)
    x = np.stack([radius * np.cos(t), radius * np.sin(t)], axis=1)
    y = drift(x, 10.0) + np.stack([0.5 * np.sin(t), 0.3 * np.cos(t)], axis=1)  # a theta-tilde like offset
    pre = excited_run(excitation(rng, 8.0, 3, (0.01, 0.1)), 10.0, 600.0, 0.05)
    return {"retraining (2500 samples)": (x, y), "pre-training (12001 samples)": (pre["x"], pre["f"])}


def torch_net(net):
    mods = []
    for w, b, act in zip(net.weights, net.biases, net.activations):
        lin = torch.nn.Linear(*w.shape).double()
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(w.T))
            lin.bias.copy_(torch.from_numpy(b))
        mods.append(lin)
        mods += {"tansig": [torch.nn.Tanh()], "logsig": [torch.nn.Sigmoid()], "linear": []}[act]
    return torch.nn.Sequential(*mods)


def time_ours(net, x, y, goal):
    start = time.perf_counter()
    _, res = train_drift_net(
        net,
        x,
        y,
        np.random.default_rng(1),
        LMOptions(goal=goal, max_fail=10**9, max_epochs=5000),
        split=(1.0, 0.0, 0.0),
    )
    return time.perf_counter() - start, res.epochs, float(res.curve[-1, 0])


def time_package(net, xs, ys, goal, cap_s):
    from torch_levenberg_marquardt.training import LevenbergMarquardtModule

    model = torch_net(net)
    lm = LevenbergMarquardtModule(model, learning_rate=1.0, solve_method="cholesky")
    xt, yt = torch.from_numpy(xs), torch.from_numpy(ys)
    start, epochs, loss = time.perf_counter(), 0, np.inf
    while loss >= goal and time.perf_counter() - start < cap_s:
        _, loss_t, stop, _ = lm.training_step(xt, yt)
        loss, epochs = float(loss_t), epochs + 1
        if stop:
            break
    return time.perf_counter() - start, epochs, loss


def time_adam(net, xs, ys, goal, cap_s, lr=1e-2):
    model = torch_net(net)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    xt, yt = torch.from_numpy(xs), torch.from_numpy(ys)
    start, epochs, loss = time.perf_counter(), 0, np.inf
    while loss >= goal and time.perf_counter() - start < cap_s:
        opt.zero_grad()
        out = torch.nn.functional.mse_loss(model(xt), yt)
        out.backward()
        opt.step()
        loss, epochs = float(out), epochs + 1
    return time.perf_counter() - start, epochs, loss


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--goal", type=float, default=1e-3)
    ap.add_argument("--adam-cap", type=float, default=60.0, help="seconds before Adam is stopped")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    have_pkg = importlib.util.find_spec("torch_levenberg_marquardt") is not None
    print(
        f"goal: training MSE < {args.goal:g} on scaled targets; one core; network 2-10-5-8-2 (151 parameters)"
    )
    with threadpool_limits(1, user_api="blas"):
        for name, (x, y) in datasets(rng).items():
            net = init_net(np.random.default_rng(5), 2, LAYERS, ACTS, Scaling.fit(x), Scaling.fit(y))
            xs, ys = net.x_scale.forward(x), net.y_scale.forward(y)
            ours = time_ours(net, x, y, args.goal)
            rows = [("ours (numpy LM, trainlm rules)", ours)]
            if have_pkg:
                rows.append(
                    ("torch-levenberg-marquardt", time_package(net, xs, ys, args.goal, args.adam_cap))
                )
            rows.append(("torch Adam lr=1e-2 (full batch)", time_adam(net, xs, ys, args.goal, args.adam_cap)))
            print(f"\n{name}")
            for label, (wall, epochs, mse) in rows:
                reached = "reached" if mse < args.goal else "NOT reached (cap)"
                print(
                    f"  {label:34s} {wall:8.3f} s  {epochs:6d} epochs  final MSE {mse:.3g}  {reached}  "
                    f"ratio vs ours {wall / ours[0]:7.1f}x"
                )


if __name__ == "__main__":
    main()
