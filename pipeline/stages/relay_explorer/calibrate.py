"""The calibration search of the three chapter-2 design values the paper omits.

    python -m pipeline.stages.relay_explorer.calibrate [--out FILE] [hydra overrides ...]

k_vrd ((2-56)/(2-57)), turn_radius (when the relay turns back) and x_r(t_0) are not given by
the dissertation. This command scans every combination of the values listed under
``relay_explorer.calibration`` (paper preset: 6 x 6 x 6) as one batched simulation, each on
``calibration.search_draws`` disturbance draws of a stream used by no reported run, and ranks
them by the event-time MAE against Figure 2-3's entries and services
(:func:`pipeline.sim.relay_explorer.event_time_mae`, averaged over the draws). The configured
values are this ranking's choice (docs/deviations/ch2.md); the stage's ``ch2_calibration``
table shows how the fit degrades one value at a time.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.sim import relay_explorer as rx
from pipeline.stages.relay_explorer import compute
from pipeline.stages.relay_explorer.schema import RelayExplorerConfig

CONF = Path(__file__).resolve().parents[3] / "conf"


def steady(ok: np.ndarray) -> np.ndarray:
    """Points of a grid (one axis per parameter) where ``ok`` holds at the point and at each
    one-step neighbour along every axis (points off the grid's edge do not count)."""
    padded = np.pad(ok, 1, constant_values=True)
    out = ok.copy()
    for axis in range(ok.ndim):
        for step in (-1, 1):
            idx = [slice(1, n + 1) for n in ok.shape]
            idx[axis] = slice(1 + step, ok.shape[axis] + 1 + step)
            out &= padded[tuple(idx)]
    return out


def search(cfg: RelayExplorerConfig, paper: Mapping[str, Sequence[float]],
           progress: Callable[[Iterable[int]], Iterable[int]] = lambda it: it) -> pd.DataFrame:
    """Every grid point's event-time MAE (mean and max over the search draws) and event counts,
    ranked: first the points where the relay keeps Figure 2-3's cycle (as many entries and
    services as the paper, in every draw) at the point and one grid step away in each value
    (``steady``: the fit does not sit next to a failure), then by mean MAE; ties keep grid order.
    The first row is the calibration's choice."""
    prm = compute.params(cfg)
    grid = compute.full_grid(cfg)
    draws = cfg.calibration.search_draws
    dist = compute.disturbance(cfg, prm, draws, stream=compute.STREAM_SEARCH)
    # draw-major: run i is grid point i % G under search draw i // G
    runs = [v for _ in range(draws) for v in grid]
    batch = compute.select(dist, np.repeat(np.arange(draws), len(grid)))
    sim = rx.simulate(compute.batched(prm, runs), batch, len(runs), progress=progress)
    per_run = compute.events_by_draw(compute.event_frame(sim.switching), len(runs))
    mae = np.array([rx.event_time_mae(ev, paper, cfg.horizon_s) for ev in per_run]).reshape(draws, len(grid))
    services = np.array([len(ev["service"]) for ev in per_run]).reshape(draws, len(grid))
    entries = np.array([len(ev["feedback_region_entry"]) for ev in per_run]).reshape(draws, len(grid))
    cycles = (services.min(axis=0) >= len(paper["service"])) & (
        entries.min(axis=0) >= len(paper["feedback_region_entry"]))
    c = cfg.calibration
    shape = (len(c.k_vrd), len(c.turn_radius), len(c.x_r_init))  # full_grid's product order
    table = pd.DataFrame({"k_vrd": [v.k_vrd for v in grid], "turn_radius": [v.turn_radius for v in grid],
                          "x_r_init": [compute.point_label(v.x_r_init) for v in grid],
                          "event_time_mae_s": mae.mean(axis=0), "event_time_mae_max_s": mae.max(axis=0),
                          "services_min": services.min(axis=0), "entries_min": entries.min(axis=0),
                          "draws": draws, "cycles": cycles, "steady": steady(cycles.reshape(shape)).ravel()})
    ranked = table.sort_values(["steady", "event_time_mae_s"], ascending=[False, True], kind="stable")
    return ranked.reset_index(drop=True)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipeline.stages.relay_explorer.calibrate",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/ch2_calibration_search.csv"),
                    help="where to write the ranked grid (CSV)")
    ap.add_argument("--top", type=int, default=10, help="rows to print")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. experiment=smoke")
    args = ap.parse_args(argv)

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    from tqdm import tqdm

    from pipeline.config import validate
    from pipeline.stages.relay_explorer.present import paper_events

    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        root = compose("config", overrides=list(args.overrides))
    cfg = validate(RelayExplorerConfig, root.relay_explorer, "relay_explorer")
    paper = paper_events(OmegaConf.to_container(root.paper.ch2, resolve=True))
    runs = len(compute.full_grid(cfg)) * cfg.calibration.search_draws
    table = search(cfg, paper, lambda it: tqdm(it, desc=f"calibration search ({runs} runs)", mininterval=1.0))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, index=False)
    mine = (table["k_vrd"] == cfg.k_vrd) & (table["turn_radius"] == cfg.turn_radius) & (
        table["x_r_init"] == compute.point_label(cfg.x_r_init))
    print(table.head(args.top).to_string())
    rank = np.flatnonzero(mine.to_numpy())
    print(f"configured point: rank {rank[0] + 1} of {len(table)}" if rank.size
          else "configured point: not on the grid")
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
