"""Resolve a target into the stage graph and run it through the store (imperative shell)."""

from __future__ import annotations

import json
import logging
import platform
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from filelock import FileLock
from omegaconf import DictConfig, ListConfig
from tqdm.auto import tqdm

from pipeline import runtime as rt
from pipeline.config import to_plain, validate, validate_run
from pipeline.errors import ConfigError
from pipeline.stage import Stage, StageContext, registry
from pipeline.store import Result, Store, make_tempdir, stage_key
from pipeline.tracking import make_tracker

log = logging.getLogger("dwell")


@dataclass(frozen=True)
class Plan:
    """A validated run: stages in dependency order with their schema objects."""

    order: list[str]
    configs: dict[str, Any]
    inputs: dict[str, tuple[str, ...]]
    runtime: rt.Runtime


def stage_inputs(stage: Stage, cfg: Any) -> tuple[str, ...]:
    """A stage's inputs; a callable ``inputs`` is evaluated on its validated config."""
    return tuple(stage.inputs(cfg)) if callable(stage.inputs) else tuple(stage.inputs)


def _as_list(value: Any) -> list[str]:
    if isinstance(value, (list, tuple, ListConfig)):
        return [str(v) for v in value]
    return [str(value)]


def plan(cfg: DictConfig, stages: Mapping[str, Stage]) -> Plan:
    """Validate ``target`` and every needed stage config; no side effects."""
    validate_run(cfg, stages)
    order: list[str] = []
    configs: dict[str, Any] = {}
    inputs: dict[str, tuple[str, ...]] = {}
    visiting: set[str] = set()

    def visit(name: str, via: str) -> None:
        if name in order:
            return
        if name not in stages:
            raise ConfigError(f"{via}: unknown stage {name!r} (known: {', '.join(sorted(stages))})")
        if name in visiting:
            raise ConfigError(f"{via}: stage graph has a cycle through {name!r}")
        visiting.add(name)
        configs[name] = validate(stages[name].schema, cfg.get(name), name)
        inputs[name] = stage_inputs(stages[name], configs[name])
        for dep in inputs[name]:
            visit(dep, f"{name}.inputs")
        visiting.discard(name)
        order.append(name)

    for target in _as_list(cfg.target):
        visit(target, "target")
    force = cfg.get("force", False)
    if not isinstance(force, bool):
        for name in _as_list(force):
            if name not in stages:
                raise ConfigError(f"force: unknown stage {name!r} (known: {', '.join(sorted(stages))})")
    runtime = rt.resolve(validate(rt.RuntimeConfig, cfg.get("runtime", {}), "runtime"))
    return Plan(order, configs, inputs, runtime)


def _forced(cfg: DictConfig, name: str) -> bool:
    force = cfg.get("force", False)
    return force if isinstance(force, bool) else name in _as_list(force)


def _versions() -> dict[str, str]:
    import numpy
    return {"python": platform.python_version(), "numpy": numpy.__version__}


def publish(src: Path, dest: Path) -> None:
    """Replace ``dest`` by a copy of ``src``; readers never see a half-written tree, and
    parallel jobs publishing to one place take turns (the last one wins)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(dest.parent / f".{dest.name}.lock")):
        tmp = make_tempdir(dest.parent, f".{dest.name}-")
        try:
            shutil.copytree(src, tmp, dirs_exist_ok=True)
            old = dest.with_name(f".{dest.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            if dest.exists():
                dest.rename(old)
            tmp.rename(dest)
            shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


RUN_RECORD = "stages.json"


def write_run_record(results: Mapping[str, Result], path: Path) -> None:
    """Per-stage key, cached flag, wall time and metrics of one run (read by the sweep
    summary and by CI's cache checks)."""
    record = {name: {"key": r.key, "cached": r.cached, "wall_s": r.wall_s,
                     "metrics": dict(r.manifest.get("metrics", {}))} for name, r in results.items()}
    path.write_text(json.dumps(record, indent=2, sort_keys=True))


def timing_table(results: Sequence[Result]) -> str:
    """The per-stage table printed at the end of every run."""
    rows = [("stage", "status", "wall_s", "key")]
    rows += [(r.stage, "cached" if r.cached else "computed", f"{r.wall_s:.2f}", r.key) for r in results]
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def run(cfg: DictConfig, experiment: str) -> dict[str, Result]:
    """Run ``cfg.target`` and its inputs; return each stage's store result."""
    stages = registry()
    p = plan(cfg, stages)
    store = Store(cfg.paths.data, verify=cfg.get("verify", "quick"))
    tracker = make_tracker(cfg, experiment)
    results: dict[str, Result] = {}
    for name in p.order:
        stage = stages[name]
        config = to_plain(p.configs[name])
        input_keys = {d: results[d].key + (f"/r{stages[d].report_version}" if stage.consumes_reports else "")
                      for d in p.inputs[name]}
        key = stage_key(name, config, input_keys, stage.version)
        record = {"config": config, "inputs": input_keys, "version": stage.version,
                  "versions": _versions(), "experiment": experiment}
        stage_log = log.getChild(name)

        def compute(tmp: Path, stage: Stage = stage, name: str = name, key: str = key,
                    log: logging.Logger = stage_log) -> Mapping[str, Any]:
            log.info("computing %s (key %s)", name, key)
            ctx = StageContext(out=tmp, inputs={d: results[d].path for d in p.inputs[name]},
                               log=log, progress=_progress(name), store=store, runtime=p.runtime)
            return stage.compute(p.configs[name], ctx)

        res = store.get_or_compute(name, key, record, compute, force=_forced(cfg, name),
                                   inputs=[results[d] for d in p.inputs[name]])
        stage_log.info("%s %s (key %s, %.2f s)", name, "cached" if res.cached else "computed",
                       key, res.wall_s)
        if not res.cached:
            tracker.log_stage(name, key, config, res.manifest.get("metrics", {}), res.wall_s,
                              stage.description)
        if stage.publish_to:
            publish(res.path, Path(cfg.paths.outputs) / stage.publish_to / experiment)
        results[name] = res
    print(timing_table(list(results.values())), file=sys.stdout, flush=True)
    return results


def _progress(name: str):
    def progress(iterable=None, **kwargs):
        kwargs.setdefault("desc", name)
        kwargs.setdefault("mininterval", 1.0)
        kwargs.setdefault("dynamic_ncols", True)
        return tqdm(iterable, **kwargs)
    return progress
