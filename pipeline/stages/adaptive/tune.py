"""The held-out-seed comparison that chose chapter 4's retraining design.

Runs stage ``adaptive`` (and its inputs, through the stage store) on the TUNING seeds
(``adaptive.tuning_seeds``, disjoint from the reported ones) for every design of the
grid: data gate (none | ||e|| <= 0.2 and ||de/dt|| <= 5), LM goal (1e-3, the paper's |
1e-4), the estimates at deployment (keep, the paper's | reset | model, see
``pipeline.sim.adaptive.deployed_estimates``), the deployment guard (none, as
the paper | error | slope, see ``pipeline.sim.adaptive.Policy``) and the retraining data
(collection, the paper's | all). Prints one markdown row per design and the chosen one:

    .venv/bin/python -m pipeline.stages.adaptive.tune --reported --write docs/deviations/ch4.md
    .venv/bin/python -m pipeline.stages.adaptive.tune experiment=smoke --only paper
    .venv/bin/python -m pipeline.stages.adaptive.tune --only paper "gate none, ..." --write F --tag T

The choice (:func:`choose`): fewest runs (seed x case) that miss a goal of the issue,
i.e. that fail (max ||e|| after the settle time above the threshold) or where the
ordering DNN1 > DNN2 > DNN3 does not hold; then fewest failed runs; then fewest
departures from the paper's settings; then the lowest mean RMSE e of DNN3. Extra arguments are Hydra overrides
applied to every design (give them before ``--only``, whose names take every argument
after it).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CONF = Path(__file__).resolve().parents[3] / "conf"
GATES = {"none": (None, None), "0.2/5": (0.2, 5.0)}  # max ||e||, max ||de/dt|| (1/s)
GOALS = (1e-3, 1e-4)
W_HAT = ("keep", "reset", "model")
GUARD = ("none", "error", "slope")
DATA = ("collection", "all")
# section 4.5: no gate, goal 1e-3, W_hat continuous, no guard, the collection periods' data
PAPER = ("none", 1e-3, "keep", "none", "collection")


@dataclass(frozen=True)
class Design:
    gate: str
    goal: float
    w_hat: str
    guard: str
    data: str

    @property
    def name(self) -> str:
        return (
            "paper"
            if self.departures == 0
            else (f"gate {self.gate}, goal {self.goal:g}, {self.w_hat}, guard {self.guard}, data {self.data}")
        )

    @property
    def departures(self) -> int:
        """How many of the five settings differ from the paper's."""
        return sum(a != b for a, b in zip((self.gate, self.goal, self.w_hat, self.guard, self.data), PAPER))

    def overrides(self) -> list[str]:
        err, rate = GATES[self.gate]
        null = lambda v: "null" if v is None else repr(v)  # noqa: E731
        return [
            f"adaptive.retraining.max_error={null(err)}",
            f"adaptive.retraining.max_error_rate={null(rate)}",
            f"drift_pretrain.lm.goal={self.goal!r}",
            f"adaptive.retraining.deployment.w_hat={self.w_hat}",
            f"adaptive.retraining.deployment.guard={self.guard}",
            f"adaptive.retraining.data={self.data}",
        ]


def grid() -> list[Design]:
    return [Design(*d) for d in itertools.product(GATES, GOALS, W_HAT, GUARD, DATA)]


def score(
    rows: list[dict[str, Any]], retrain: list[dict[str, Any]], fail_error: float, paper: dict[str, Any]
) -> dict[str, Any]:
    """One design's numbers over the tuning seeds (per case: failed and ordered runs)."""
    import pandas as pd

    from pipeline.stages.adaptive.present import per_seed, table_4_1

    df = pd.DataFrame(rows)
    seeds = per_seed(df, paper, fail_error)
    table = table_4_1(df, paper, fail_error)
    out: dict[str, Any] = {"runs": len(seeds)}
    for case, g in seeds.groupby("case"):
        out[f"failed_{case}"] = int(g["failed"].sum())
        out[f"ordered_{case}"] = int(g["ordered"].sum())
    out["failed"] = int(seeds["failed"].sum())
    out["unordered"] = int((~seeds["ordered"]).sum())
    out["missed"] = int((seeds["failed"] | ~seeds["ordered"]).sum())
    for dnn, g in df.groupby("dnn"):
        out[f"mean_{dnn}"] = float(g["rmse_e"].mean())
    out["median_abs_log"] = float(table["abs_log_ratio"].median())
    out["guard_kept"] = sum(not r["deployed"] for r in retrain)
    out["retrainings"] = len(retrain)
    return out


def choose(results: list[tuple[Design, dict[str, Any]]]) -> Design:
    """Fewest runs that fail or miss the DNN ordering, then fewest failed runs (a failure is
    a destabilised loop, an unordered run is not), then closest to the paper's settings, then
    the lowest mean RMSE e of the last DNN."""

    def key(item):
        d, s = item
        last = s.get("mean_DNN3", math.inf)
        return (s["missed"], s["failed"], d.departures, last if math.isfinite(last) else math.inf)

    return min(results, key=key)[0]


def markdown(results: list[tuple[Design, dict[str, Any]]], chosen: Design, cases: list[str]) -> str:
    head = [
        "design",
        "departures",
        "runs missing a goal",
        *[f"failed {c}" for c in cases],
        *[f"ordered {c}" for c in cases],
        "guard kept",
        "mean RMSE e DNN1 / DNN2 / DNN3",
        "median abs log(ours/paper)",
        "stage wall s",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for d, s in results:
        runs = s["runs"] // len(cases)
        name = f"**{d.name}** (chosen)" if d == chosen else d.name
        cells = [
            name,
            str(d.departures),
            f"{s['missed']}/{s['runs']}",
            *[f"{s[f'failed_{c}']}/{runs}" for c in cases],
            *[f"{s[f'ordered_{c}']}/{runs}" for c in cases],
            f"{s['guard_kept']}/{s['retrainings']}" if d.guard != "none" else "-",
            " / ".join(f"{s.get(f'mean_DNN{j}', math.nan):.3g}" for j in (1, 2, 3)),
            f"{s['median_abs_log']:.2f}",
            f"{s['wall_s']:.0f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def evaluate(design: Design, seeds: str, extra: list[str]) -> tuple[dict[str, Any], list[int], list[str]]:
    """Run stage ``adaptive`` (inputs through the store) for ``design`` on the seed list
    ``seeds`` (``tuning_seeds`` or ``reported_seeds``); its score, the seeds and the cases."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from pipeline.artifacts import read_json
    from pipeline.config import validate
    from pipeline.runner import run
    from pipeline.stages.adaptive.schema import AdaptiveConfig

    overrides = ["target=adaptive", "tracking=none", f"adaptive.seeds=${{adaptive.{seeds}}}"]
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("config", overrides=[*overrides, *design.overrides(), *extra])
    experiment = OmegaConf.select(cfg, "hydra.runtime.choices.experiment", default=None) or "paper"
    with contextlib.redirect_stdout(sys.stderr):  # the runner's timing table
        res = run(cfg, experiment)["adaptive"]
    ad = validate(AdaptiveConfig, cfg.adaptive, "adaptive")
    s = score(
        read_json(res.path / "rmse.json"),
        read_json(res.path / "retraining.json"),
        ad.evaluation.fail_error,
        OmegaConf.to_container(cfg.paper, resolve=True),
    )
    s["wall_s"] = res.wall_s if not res.cached else res.manifest.get("wall_s", math.nan)
    print(
        f"{design.name} on {seeds}: failed {s['failed']}, unordered {s['unordered']}, "
        f"missed {s['missed']}/{s['runs']}",
        file=sys.stderr,
        flush=True,
    )
    return s, list(ad.seeds), list(ad.cases)


def write_between(doc: Path, text: str, tag: str = "tune") -> None:
    """Replace the lines between ``<!-- {tag}: begin -->`` and ``<!-- {tag}: end -->`` of ``doc``."""
    begin, end = f"<!-- {tag}: begin -->", f"<!-- {tag}: end -->"
    old = doc.read_text()
    if begin not in old or end not in old:
        raise SystemExit(f"{doc}: no {begin} ... {end} markers")
    head, rest = old.split(begin, 1)
    doc.write_text(f"{head}{begin}\n{text}\n{end}{rest.split(end, 1)[1]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--only", nargs="*", default=None, help="design names to run (e.g. paper); default: the grid"
    )
    ap.add_argument(
        "--reported",
        action="store_true",
        help="then run the chosen and the paper's design on the reported seeds (a check, never a choice)",
    )
    ap.add_argument(
        "--write", type=Path, default=None, help="put the tables between the markers of this file"
    )
    ap.add_argument("--tag", default="tune", help="the markers' name: <!-- TAG: begin --> ... end")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides applied to every design")
    args = ap.parse_args(argv)

    results = []
    for d in (d for d in grid() if args.only is None or d.name in args.only):
        s, tuning, cases = evaluate(d, "tuning_seeds", args.overrides)
        results.append((d, s))
    chosen = choose(results)
    out = [f"Tuning seeds {tuning}; chosen: **{chosen.name}**.", "", markdown(results, chosen, cases)]
    if args.reported:
        paper = next(d for d in grid() if d.departures == 0)
        check = []
        for d in dict.fromkeys([chosen, paper]):
            s, reported, cases = evaluate(d, "reported_seeds", args.overrides)
            check.append((d, s))
        out += [
            "",
            f"The same columns on the reported seeds {reported} (computed after the choice, "
            "never used for it):",
            "",
            markdown(check, chosen, cases),
        ]
    text = "\n".join(out)
    print(text)
    if args.write:
        write_between(args.write, text, args.tag)
    return 0


if __name__ == "__main__":
    sys.exit(main())
