"""``python -m pipeline [key=value ...]``: run ``target`` (default: the full report)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from pipeline import runner
from pipeline.errors import ConfigError, DwellError


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    try:
        runner.run(cfg, hc.runtime.choices["experiment"])
    except ConfigError as err:
        # rejected before any work: also remove the run dir Hydra made for this job
        if hc.mode.name == "RUN":
            shutil.rmtree(Path(hc.runtime.output_dir), ignore_errors=True)
        print(f"config error: {err}", file=sys.stderr)
        sys.exit(2)
    except DwellError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
