"""Multirun: the sweep summary (unit) and real sweeps through joblib and submitit_local."""

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from pipeline import sweep
from pipeline.runner import RUN_RECORD

ROOT = Path(__file__).resolve().parents[2]


def _job(sweep_dir: Path, num: int, overrides: list[str], metrics: dict, cached: bool = False) -> None:
    job = sweep_dir / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (job / RUN_RECORD).write_text(json.dumps({"s": {"key": "k", "cached": cached, "wall_s": 0.1,
                                                    "metrics": metrics}}))


def test_collect_and_plot(tmp_path):
    for i, (k, e) in enumerate([(0.3, 1.2), (0.5, 1.2), (0.3, 1.5), (0.5, 1.5)]):
        _job(tmp_path, i, ["experiment=smoke", f"s.k={k}", f"s.e={e}"], {"bound": k * e, "obs": k})
    (tmp_path / "9").mkdir()  # an unfinished job is ignored
    df = sweep.collect(tmp_path)
    assert list(df["job"]) == ["0", "1", "2", "3"]
    assert sweep.swept_keys(df) == ["s.k", "s.e"]
    assert df["s/bound"].tolist() == pytest.approx([0.36, 0.6, 0.45, 0.75])
    png = sweep.plot(df, ["s/bound", "s/obs"], None, tmp_path / "summary")
    assert png.is_file() and png.stat().st_size > 1000
    with pytest.raises(KeyError, match="no column 'nope'"):
        sweep.plot(df, ["nope"], None, tmp_path / "summary")


@pytest.mark.parametrize("launcher", ["local", "submitit_local_cpu"])
def test_real_sweep_writes_summary(tmp_path, launcher):
    args = [sys.executable, "-m", "pipeline", "-m", f"hydra/launcher={launcher}", "experiment=smoke",
            "target=relay_explorer", "tracking=none", "relay_explorer.seed=0,1",
            f"paths.data={tmp_path / 'data'}", f"paths.outputs={tmp_path / 'outputs'}"]
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    (summary,) = (tmp_path / "outputs" / "multirun").glob(f"*/*/{sweep.SUMMARY}")
    df = pd.read_csv(summary)
    assert sorted(df["relay_explorer.seed"]) == [0, 1]
    assert not df["relay_explorer/cached"].any()  # distinct keys: each computed once
    assert (summary.parent / "sweep_summary.png").is_file()
