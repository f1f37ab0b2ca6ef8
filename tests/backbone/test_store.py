import hashlib
import json
import logging
import multiprocessing as mp
import os
import stat
import time
from pathlib import Path

import pytest

from pipeline import store as store_mod
from pipeline.errors import DataError
from pipeline.store import MANIFEST, QUARANTINE, Store, make_tempdir, stage_key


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


def _race(root: Path, counter: Path) -> None:
    """Two processes asking for one key at once; both must succeed."""
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_racer, args=(str(root), str(counter))) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
        assert p.exitcode == 0


def test_two_processes_racing_on_one_key_compute_once(tmp_path):
    counter = tmp_path / "count.txt"
    _race(tmp_path / "store", counter)
    assert counter.read_text().count("computed") == 1
    assert Store(tmp_path / "store").manifest("s", "k") is not None


# ----------------------------------------------------------------------------- verification
def _files(out: Path) -> dict:
    (out / "a.txt").write_text("x" * 100)
    (out / "sub").mkdir()
    (out / "sub" / "big.bin").write_bytes(bytes(range(256)) * 4096)  # 1 MiB + sampled when SMALL_FILE is low
    return {"m": 1.0}


@pytest.fixture
def small_threshold(monkeypatch):
    """Files over 64 KiB (and not text) are sampled on a quick check."""
    monkeypatch.setattr(store_mod, "SMALL_FILE", 1 << 16)
    monkeypatch.setattr(store_mod, "_VERIFIED", {})


def test_manifest_records_size_and_sha256_of_every_artifact(tmp_path, small_threshold):
    res = Store(tmp_path).get_or_compute("s", "k", {}, _files)
    files = json.loads((res.path / MANIFEST).read_text())["files"]
    assert set(files) == {"a.txt", "sub/big.bin"}
    assert files["a.txt"] == {"size": 100, "sha256": hashlib.sha256(b"x" * 100).hexdigest()}
    big = (res.path / "sub" / "big.bin").read_bytes()
    assert files["sub/big.bin"]["size"] == len(big)
    assert files["sub/big.bin"]["sha256"] == hashlib.sha256(big).hexdigest()
    assert "sample" in files["sub/big.bin"] and "sample" not in files["a.txt"]


def _corrupt_in_middle_of_a_block(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage, file", [
    (lambda p: (p / "a.txt").unlink(), "a.txt: missing"),
    (lambda p: (p / "a.txt").write_text("x" * 50), "a.txt: 50 bytes, the manifest says 100"),
    (lambda p: (p / "a.txt").write_text("y" * 100), "a.txt: content differs"),  # same size
    (lambda p: _corrupt_in_middle_of_a_block(p / "sub" / "big.bin", 10), "sub/big.bin: content differs"),
    (lambda p: (p / MANIFEST).write_text((p / MANIFEST).read_text()[:40]), "manifest.json: unreadable"),
    (lambda p: (p / MANIFEST).unlink(), "manifest.json: missing"),
])
def test_a_damaged_hit_is_quarantined_with_one_warning_and_recomputed(tmp_path, small_threshold, caplog,
                                                                      damage, file):
    store, calls = Store(tmp_path), []
    compute = lambda out: calls.append(1) or _files(out)  # noqa: E731
    first = store.get_or_compute("s", "k", {}, compute)
    damage(first.path)
    store_mod._VERIFIED.clear()  # a new process
    with caplog.at_level(logging.WARNING, logger="dwell.store"):
        again = store.get_or_compute("s", "k", {}, compute)
    assert not again.cached and len(calls) == 2
    assert store.problem("s", "k", "full") is None
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "\n" not in warnings[0]
    assert f"{first.path}/{file}" in warnings[0]
    quarantined = list((tmp_path / QUARANTINE / "s").iterdir())
    assert len(quarantined) == 1 and quarantined[0].name.startswith("k-")
    assert str(quarantined[0]) in warnings[0]
    assert (quarantined[0] / "sub" / "big.bin").is_file()  # moved aside whole, not deleted


def test_a_manifest_without_checksums_is_not_a_hit(tmp_path, small_threshold):
    store = Store(tmp_path)
    res = store.get_or_compute("s", "k", {}, _files)
    manifest = json.loads((res.path / MANIFEST).read_text())
    del manifest["files"]
    (res.path / MANIFEST).write_text(json.dumps(manifest))
    assert store.problem("s", "k") == "manifest.json: no checksums (written by an older version)"
    assert store.get_or_compute("s", "k", {}, _files).cached is False


def test_a_quick_check_samples_large_files_and_a_full_check_reads_all(tmp_path, small_threshold):
    store = Store(tmp_path)
    res = store.get_or_compute("s", "k", {}, _files)
    big = res.path / "sub" / "big.bin"
    _corrupt_in_middle_of_a_block(big, store_mod.SAMPLE_BYTES + 10)  # between the first two samples
    store_mod._VERIFIED.clear()
    assert store.problem("s", "k", "quick") is None
    assert store.problem("s", "k", "full") == "sub/big.bin: content differs from its sha256 in the manifest"
    store_mod._VERIFIED.clear()
    assert Store(tmp_path, verify="full").get_or_compute("s", "k", {}, _files).cached is False


def test_text_files_are_hashed_in_full_on_a_quick_check_whatever_their_size(tmp_path, small_threshold):
    store = Store(tmp_path)
    table = "x,y\n" + "".join(f"{i},{i * i}\n" for i in range(20000))  # ~200 KB of CSV
    res = store.get_or_compute("s", "k", {}, lambda out: (out / "t.csv").write_text(table) and {})
    assert "sample" not in json.loads((res.path / MANIFEST).read_text())["files"]["t.csv"]
    (res.path / "t.csv").write_text(table.replace("19999,", "19998,"))  # one digit, same size
    store_mod._VERIFIED.clear()
    assert store.problem("s", "k", "quick") == "t.csv: content differs from its sha256 in the manifest"


def test_inputs_are_verified_in_full_before_a_consumer_computes(tmp_path, small_threshold, caplog):
    store, calls = Store(tmp_path), []
    producer = lambda out: calls.append("a") or _files(out)  # noqa: E731
    a = store.get_or_compute("a", "ka", {}, producer)
    _corrupt_in_middle_of_a_block(a.path / "sub" / "big.bin", store_mod.SAMPLE_BYTES + 10)
    store_mod._VERIFIED.clear()  # next run: the damage escapes the quick check ...
    a = store.get_or_compute("a", "ka", {}, producer)
    assert a.cached

    def consumer(out: Path):
        data = (a.path / "sub" / "big.bin").read_bytes()
        assert hashlib.sha256(data).hexdigest() == json.loads((a.path / MANIFEST).read_text())["files"][
            "sub/big.bin"]["sha256"]
        return _write(out)

    with caplog.at_level(logging.WARNING, logger="dwell.store"):  # ... but not the consumer's use
        b = store.get_or_compute("b", "kb", {}, consumer, inputs=[a])
    assert not b.cached and calls == ["a", "a"]
    assert "a/ka/sub/big.bin: content differs" in caplog.text


def test_a_cached_consumer_reads_nothing_so_its_inputs_are_not_hashed_in_full(tmp_path, small_threshold,
                                                                              monkeypatch):
    store = Store(tmp_path)
    a = store.get_or_compute("a", "ka", {}, _files)
    store.get_or_compute("b", "kb", {}, _write, inputs=[a])
    store_mod._VERIFIED.clear()
    hashed = []
    original = store_mod.file_sha256
    monkeypatch.setattr(store_mod, "file_sha256", lambda p: hashed.append(p.name) or original(p))
    a = store.get_or_compute("a", "ka", {}, _files)
    assert store.get_or_compute("b", "kb", {}, _write, inputs=[a]).cached
    assert sorted(hashed) == ["a.txt", "a.txt"]  # the small files of a and b; big.bin only sampled


def test_a_verified_hit_is_not_hashed_again_in_the_same_process(tmp_path, small_threshold, monkeypatch):
    store = Store(tmp_path)
    store.get_or_compute("s", "k", {}, _files)
    hashed = []
    original = store_mod.file_sha256
    monkeypatch.setattr(store_mod, "file_sha256", lambda p: hashed.append(p.name) or original(p))
    store_mod._VERIFIED.clear()
    assert store.get_or_compute("s", "k", {}, _files).cached and hashed == ["a.txt"]
    assert store.get_or_compute("s", "k", {}, _files).cached and hashed == ["a.txt"]


def test_use_raises_a_data_error_when_it_cannot_recompute(tmp_path, small_threshold):
    res = Store(tmp_path).get_or_compute("s", "k", {}, _files)
    (res.path / "a.txt").unlink()
    store_mod._VERIFIED.clear()
    with pytest.raises(DataError, match=r"s/k/a.txt: missing; recompute it with force=\[s\]$"):
        Store(tmp_path).use(res)


def test_force_replaces_an_entry_without_a_window_of_half_deleted_files(tmp_path, small_threshold):
    store = Store(tmp_path)
    store.get_or_compute("s", "k", {}, _files)
    seen = []

    def compute(out: Path):  # the old entry is complete while the new one is computed
        seen.append(store.problem("s", "k", "full"))
        return _write(out, "new")

    res = store.get_or_compute("s", "k", {}, compute, force=True)
    assert seen == [None] and (res.path / "a.txt").read_text() == "new"
    assert not (res.path / "sub").exists()
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [".k.lock", "k"]


def _hold_lock(lock: str, ready, release) -> None:
    from filelock import FileLock
    with FileLock(lock):
        ready.set()
        release.wait(30)


def test_leftovers_of_a_killed_run_are_removed_unless_their_key_is_being_computed(tmp_path):
    (tmp_path / "s" / ".tmp-dead-1234abcd" / "x").mkdir(parents=True)
    (tmp_path / "s" / ".tmp-busy-5678abcd").mkdir()
    (tmp_path / "s" / ".dead.tracking.json").write_text("{}")  # the tracker's record of an entry: kept
    ctx = mp.get_context("spawn")
    gone = ctx.Process(target=int)
    gone.start()
    gone.join(30)
    # a record being written by a process that was killed (gone) and by a live one (kept)
    (tmp_path / "s" / f".dead.tracking.json.{gone.pid}.tmp").write_text("{")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(tmp_path / "s" / ".busy.lock"), ready, release))
    holder.start()
    (tmp_path / "s" / f".busy.tracking.json.{holder.pid}.tmp").write_text("{")
    try:
        assert ready.wait(30)
        store_mod._SWEPT.clear()  # a new process
        Store(tmp_path).get_or_compute("s", "k", {}, _write)
    finally:
        release.set()
        holder.join(30)
    names = sorted(p.name for p in (tmp_path / "s").iterdir() if not p.name.endswith(".lock"))
    busy = f".busy.tracking.json.{holder.pid}.tmp"
    assert names == [busy, ".dead.tracking.json", ".tmp-busy-5678abcd", "k"]


def test_directories_get_the_umask_mode_not_0700(tmp_path):
    old = os.umask(0o022)
    try:
        seen = []
        res = Store(tmp_path / "store").get_or_compute(
            "s", "k", {}, lambda out: seen.append(out.stat().st_mode) or _write(out))
        tmp = make_tempdir(tmp_path, ".x-")
    finally:
        os.umask(old)
    assert stat.S_IMODE(seen[0]) == 0o755 and stat.S_IMODE(res.path.stat().st_mode) == 0o755
    assert stat.S_IMODE(tmp.stat().st_mode) == 0o755 and tmp.name.startswith(".x-")


def test_two_processes_finding_one_damaged_entry_quarantine_and_recompute_it_once(tmp_path):
    root = tmp_path / "store"
    res = Store(root).get_or_compute("s", "k", {}, _write)
    (res.path / "a.txt").write_text("damaged")
    counter = tmp_path / "count.txt"
    _race(root, counter)
    assert counter.read_text().count("computed") == 1
    assert len(list((root / QUARANTINE / "s").iterdir())) == 1
    assert (res.path / "a.txt").read_text() == "x"
