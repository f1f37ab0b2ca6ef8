"""Multirun: the sweep summary (unit) and real sweeps through joblib and submitit_local."""

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml

from pipeline import sweep
from pipeline.runner import JOB_ERROR, RUN_RECORD

ROOT = Path(__file__).resolve().parents[2]


def _job(sweep_dir: Path, num: int, overrides: list[str], metrics: dict | None, cached: bool = False) -> None:
    job = sweep_dir / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if metrics is None:
        (job / JOB_ERROR).write_text(json.dumps({"exit_code": 2, "error": "config error: s.k: must be > 0"}))
    else:
        (job / RUN_RECORD).write_text(json.dumps({"s": {"key": "k", "cached": cached, "wall_s": 0.1,
                                                        "metrics": metrics}}))


def test_collect_and_plot(tmp_path):
    for i, (k, e) in enumerate([(0.3, 1.2), (0.5, 1.2), (0.3, 1.5), (0.5, 1.5)]):
        _job(tmp_path, i, ["experiment=smoke", f"s.k={k}", f"s.e={e}"], {"bound": k * e, "obs": k})
    (tmp_path / "99").mkdir()  # not a job dir (no overrides): ignored
    _job(tmp_path, 10, ["experiment=smoke", "s.k=-1", "s.e=1.2"], None)
    df = sweep.collect(tmp_path)
    assert list(df["job"]) == ["0", "1", "2", "3", "10"]
    assert list(df["status"]) == ["ok"] * 4 + ["failed"]
    assert df["error"].iloc[-1] == "config error: s.k: must be > 0"
    df = df[df["status"] == "ok"]
    assert sweep.swept_keys(df) == ["s.k", "s.e"]
    assert df["s/bound"].tolist() == pytest.approx([0.36, 0.6, 0.45, 0.75])
    png = sweep.plot(df, ["s/bound", "s/obs"], None, tmp_path / "summary")
    assert png.is_file() and png.stat().st_size > 1000
    with pytest.raises(KeyError, match="no column 'nope'"):
        sweep.plot(df, ["nope"], None, tmp_path / "summary")


def test_a_vector_swept_along_its_diagonal_plots_as_a_number(tmp_path):
    for i, d in enumerate([0.004, 0.008, 0.012]):
        _job(tmp_path, i, [f"s.dbar=[{d},{d},{d}]"], {"cov": 1 - 10 * d})
    df = sweep.collect(tmp_path)
    assert df["s.dbar"].iloc[0] == [0.004, 0.004, 0.004]
    png = sweep.plot(df, ["s/cov"], "s.dbar", tmp_path / "summary")
    assert png.is_file() and png.stat().st_size > 1000


@pytest.mark.parametrize("launcher", ["local", "submitit_local_cpu"])
def test_real_sweep_writes_summary_and_a_failed_job_does_not_stop_it(tmp_path, launcher):
    args = [sys.executable, "-m", "pipeline", "-m", f"hydra/launcher={launcher}", "experiment=smoke",
            "target=relay_explorer", "relay_explorer.seed=0,1", "relay_explorer.dt=0.02,-1",
            f"paths.data={tmp_path / 'data'}", f"paths.outputs={tmp_path / 'outputs'}"]
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 2, res.stderr[-3000:]  # the worst job's exit code
    (summary,) = (tmp_path / "outputs" / "multirun").glob(f"*/*/{sweep.SUMMARY}")
    df = pd.read_csv(summary)
    ok, failed = df[df["status"] == "ok"], df[df["status"] == "failed"]
    assert sorted(ok["relay_explorer.seed"]) == [0, 1] and set(ok["relay_explorer.dt"]) == {0.02}
    assert not ok["relay_explorer/cached"].any()  # distinct keys: each computed once
    assert len(failed) == 2 and all(e.startswith("config error: relay_explorer.dt") for e in failed["error"])
    assert (summary.parent / "sweep_summary.png").is_file()
    if launcher == "local":  # tracking: a sweep run, an invocation per job nested under it
        from mlflow.tracking import MlflowClient

        client = MlflowClient(f"sqlite:///{tmp_path / 'outputs' / 'mlflow.db'}")
        runs = client.search_runs([client.get_experiment_by_name("dwell-smoke").experiment_id])
        (parent,) = [r for r in runs if r.data.tags.get("dwell.kind") == "sweep"]
        jobs = [r for r in runs if r.data.tags.get("dwell.kind") == "invocation"]
        assert parent.info.status == "FAILED" and len(jobs) == 2
        assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in jobs)
        assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {sweep.SUMMARY}
