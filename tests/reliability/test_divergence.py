"""Training divergence is one line naming the stage and the likely key (issue 15), for the
trainings of chapter 4 through their stages' own ``run`` (the localizer's is in
``tests/vision/test_training.py``, the LM's own checks in ``tests/models/test_lm.py``)."""

from __future__ import annotations

import logging
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import validate
from pipeline.errors import DataError, TrainingDiverged
from pipeline.stage import StageContext
from pipeline.stages import drift_pretrain
from pipeline.stages.adaptive import compute
from pipeline.stages.adaptive.schema import AdaptiveConfig


def _ctx(out: Path, **inputs: Path) -> StageContext:
    out.mkdir(parents=True)
    return StageContext(out=out, inputs=inputs, log=logging.getLogger("test"),
                        progress=lambda it=None, **kw: it if it is not None else range(kw.get("total", 0)))


def _pretrain_cfg(h, **changes):
    cfg = validate(drift_pretrain.DriftPretrainConfig, h.smoke_config().drift_pretrain, "drift_pretrain")
    return replace(cfg, seeds=[0], **changes)


def test_a_nan_in_the_drift_data_is_a_data_error_naming_the_file_and_stage(h, tmp_path):
    rng = np.random.default_rng(0)
    x, f = rng.uniform(-2, 2, (1, 50, 2)), rng.uniform(-2, 2, (1, 50, 2))
    f[0, 9, 1] = np.nan
    (tmp_path / "data").mkdir()
    for case in "AB":
        np.savez(tmp_path / "data" / f"data_{case}.npz", seeds=np.array([0]), x=x, f=f)
    with pytest.raises(DataError, match=r"data_A\.npz: expected finite x and f .*; recompute drift_data$"):
        drift_pretrain.run(_pretrain_cfg(h), _ctx(tmp_path / "pre", drift_data=tmp_path / "data"))


@pytest.mark.filterwarnings("error::RuntimeWarning")  # the loop stops before numpy warns
def test_a_diverging_closed_loop_stops_at_once_naming_the_runs_and_the_adaptation_gain(h, tmp_path):
    """Gamma_W = 1e12 (finite, so valid): the loop blows up within the first second; it stops
    at the first sample row whose state is not finite, without overflow warnings."""
    pre = _pretrain_cfg(h, trained=[], random=["A", "B", "C"])  # DNN1 untrained: no data needed
    drift_pretrain.run(pre, _ctx(tmp_path / "pre"))
    cfg = validate(AdaptiveConfig, h.smoke_config().adaptive, "adaptive")
    cfg = replace(cfg, seeds=[0], reported_seeds=[0], tuning_seeds=[], cases=["A", "B"],
                  gains=replace(cfg.gains, Gamma_W=1e12))
    with pytest.raises(TrainingDiverged) as err:
        compute.run(cfg, _ctx(tmp_path / "ad", drift_pretrain=tmp_path / "pre"))
    line = str(err.value)
    assert re.fullmatch(
        r"adaptive: the closed loop diverged by t = 0\.\d+ s \(case A seed 0, case B seed 0: the state is "
        r"not finite\); lower adaptive\.gains\.Gamma_W \(now 1e\+12\) or adaptive\.dt \(now 0\.005\)", line)
