import json
import multiprocessing as mp
import time
from pathlib import Path

import pytest

from pipeline.store import MANIFEST, Store, stage_key


def _write(out: Path, value: str = "x") -> dict:
    (out / "a.txt").write_text(value)
    return {"m": 1.0}


def test_key_is_canonical_and_sensitive():
    k = stage_key("s", {"a": 1, "b": {"c": [1, 2]}}, {"up": "k1"}, "1")
    assert k == stage_key("s", {"b": {"c": [1, 2]}, "a": 1}, {"up": "k1"}, "1")  # key order is irrelevant
    assert k != stage_key("s", {"a": 2, "b": {"c": [1, 2]}}, {"up": "k1"}, "1")
    assert k != stage_key("s", {"a": 1, "b": {"c": [1, 2]}}, {"up": "k2"}, "1")
    assert k != stage_key("s", {"a": 1, "b": {"c": [1, 2]}}, {"up": "k1"}, "2")
    assert k != stage_key("t", {"a": 1, "b": {"c": [1, 2]}}, {"up": "k1"}, "1")


def test_miss_then_hit(tmp_path):
    store = Store(tmp_path)
    calls = []
    compute = lambda out: calls.append(1) or _write(out)  # noqa: E731
    first = store.get_or_compute("s", "k", {"config": {}}, compute)
    second = store.get_or_compute("s", "k", {"config": {}}, compute)
    assert (first.cached, second.cached) == (False, True)
    assert len(calls) == 1
    assert (second.path / "a.txt").read_text() == "x"
    manifest = json.loads((second.path / MANIFEST).read_text())
    assert manifest["key"] == "k" and manifest["metrics"] == {"m": 1.0} and manifest["wall_s"] >= 0
    assert store.get_or_compute("s", "k", {}, compute, force=True).cached is False
    assert len(calls) == 2


def test_crash_leaves_no_hit_and_no_debris(tmp_path):
    store = Store(tmp_path)

    def boom(out: Path):
        (out / "partial.bin").write_bytes(b"half")
        raise RuntimeError("mid-stage failure")

    with pytest.raises(RuntimeError):
        store.get_or_compute("s", "k", {}, boom)
    assert store.manifest("s", "k") is None
    assert [p.name for p in (tmp_path / "s").iterdir() if not p.name.endswith(".lock")] == []
    assert store.get_or_compute("s", "k", {}, _write).cached is False


def test_directory_without_valid_manifest_is_not_a_hit(tmp_path):
    store = Store(tmp_path)
    bogus = tmp_path / "s" / "k"
    bogus.mkdir(parents=True)
    (bogus / MANIFEST).write_text("{not json")
    assert store.manifest("s", "k") is None
    (bogus / MANIFEST).write_text(json.dumps({"stage": "s", "key": "other"}))
    assert store.manifest("s", "k") is None
    res = store.get_or_compute("s", "k", {}, _write)
    assert not res.cached and (res.path / "a.txt").exists()


def _racer(root: str, counter: str) -> None:
    def compute(out: Path):
        with open(counter, "a") as f:
            f.write("computed\n")
        time.sleep(0.5)
        return _write(out)

    Store(root).get_or_compute("s", "k", {}, compute)


def test_two_processes_racing_on_one_key_compute_once(tmp_path):
    counter = tmp_path / "count.txt"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_racer, args=(str(tmp_path / "store"), str(counter))) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    assert counter.read_text().count("computed") == 1
    assert Store(tmp_path / "store").manifest("s", "k") is not None
