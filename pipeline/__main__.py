"""``python -m pipeline [key=value ...]``: run ``target`` (default: the full report)."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.errors import HydraException
from omegaconf import DictConfig

from pipeline import runner
from pipeline.errors import ConfigError, DwellError


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir)
    try:
        results = runner.run(cfg, hc.runtime.choices["experiment"])
    except ConfigError as err:
        if hc.mode.name == "RUN":  # rejected before any work: leave nothing behind
            _remove_run_dir(out, Path(cfg.paths.outputs))
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    except DwellError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    runner.write_run_record(results, out / runner.RUN_RECORD)


def _remove_run_dir(path: Path, outputs: Path) -> None:
    """Delete Hydra's run dir for this job, then its parents up to ``outputs`` (inclusive)
    that are left empty."""
    shutil.rmtree(path, ignore_errors=True)
    outputs = outputs.resolve()
    for parent in path.resolve().parents:
        if (parent != outputs and outputs not in parent.parents) or any(parent.iterdir()):
            break
        parent.rmdir()


def composition_error(err: HydraException) -> str:
    """One line for a Hydra composition error (unknown key, bad option, syntax)."""
    cause = err.__cause__
    key = getattr(cause, "full_key", None)
    if key:
        rule = str(getattr(cause, "msg", cause)).strip().splitlines()[0]
        return f"{key}: {rule} (a new key needs a leading +, e.g. +{key}=...)"
    message = " ".join(str(err).split("Config search path")[0].split())
    override = getattr(err, "override", None)  # OverrideParseException: the offending override
    return f"{override}: {message}" if override else message


def cli() -> None:
    """Run :func:`main`, turning Hydra's multi-line composition errors into one line
    (unless the user asked for full traces with HYDRA_FULL_ERROR=1)."""
    traces = os.environ.get("HYDRA_FULL_ERROR") == "1"
    os.environ["HYDRA_FULL_ERROR"] = "1"  # let composition errors reach us, unformatted
    try:
        main()
    except HydraException as err:
        if traces:
            raise
        print(f"config error: {composition_error(err)}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    cli()
