"""The landmark dataset format: round trip and clear errors on damaged files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import DataError
from pipeline.vision.dataset import IMAGES, INDEX, INTRINSICS, META, LandmarkDataset, write_dataset

INTRINSICS_FAKE = {"width": 8, "height": 6, "fov_deg": 60.0, "fx": 5.2, "fy": 5.2, "cx": 4.0,
                   "cy": 3.0, "near": 0.05, "far": 10.0, "mount_height": 0.25,
                   "mount_yaw": float(np.pi / 2)}


def fake(root, n=10):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(n, 6, 8, 3), dtype=np.uint8)
    split = ["train"] * (n - 4) + ["val"] * 2 + ["test"] * 2
    index = pd.DataFrame({"frame": np.arange(n), "split": split, "condition": split[:-2] + ["iid", "tour"],
                          "set": "s", "family": "circle", "landmark": np.arange(n) % 2,
                          "sequence": np.arange(n) // 3, "t": np.linspace(0, 1, n), "x": rng.normal(size=n),
                          "y": rng.normal(size=n), "theta": rng.uniform(-3, 3, size=n), "decor": 0,
                          "visible": np.linspace(0.0, 0.5, n), "in_view": np.arange(n) != 7})
    landmarks = np.array([[0.0, 0.0], [3.0, 0.0]])
    write_dataset(root, images, index, INTRINSICS_FAKE, landmarks)
    return images, index, landmarks


def test_round_trip(tmp_path):
    images, index, landmarks = fake(tmp_path)
    ds = LandmarkDataset.open(tmp_path)
    loaded = ds.images()
    assert isinstance(loaded, np.memmap) and loaded.dtype == np.uint8
    np.testing.assert_array_equal(loaded, images)
    pd.testing.assert_frame_equal(ds.index[list(index.columns)], index, check_dtype=False)
    np.testing.assert_array_equal(ds.landmarks, landmarks)
    assert ds.intrinsics == INTRINSICS_FAKE
    assert set(ds.split("val")["frame"]) == {6, 7}
    assert set(ds.split("val", in_view=True)["frame"]) == {6}
    assert list(ds.split("test")["condition"]) == ["iid", "tour"]


def test_truncated_images_name_the_file(tmp_path):
    fake(tmp_path)
    path = tmp_path / IMAGES
    path.write_bytes(path.read_bytes()[:-7])
    for verify in (True, False):
        with pytest.raises(DataError, match=IMAGES):
            LandmarkDataset.open(tmp_path, verify=verify)


def test_corrupted_images_name_the_file(tmp_path):
    fake(tmp_path)
    path = tmp_path / IMAGES
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(DataError, match=f"{IMAGES}: checksum mismatch"):
        LandmarkDataset.open(tmp_path)


@pytest.mark.parametrize("name", [INDEX, INTRINSICS, META])
def test_missing_file_names_it(tmp_path, name):
    fake(tmp_path)
    (tmp_path / name).unlink()
    with pytest.raises(DataError, match=f"{name}: missing"):
        LandmarkDataset.open(tmp_path)


def test_garbled_index_names_it(tmp_path):
    fake(tmp_path)
    (tmp_path / INDEX).write_bytes(b"not parquet")
    with pytest.raises(DataError, match=f"{INDEX}: checksum mismatch"):
        LandmarkDataset.open(tmp_path)
    with pytest.raises(DataError, match=f"{INDEX}: cannot be read as Parquet"):  # the parser complains
        LandmarkDataset.open(tmp_path, verify=False)


def test_writer_rejects_bad_index(tmp_path):
    images, index, landmarks = fake(tmp_path / "ok")
    with pytest.raises(DataError, match="frame"):
        write_dataset(tmp_path / "bad", images, index.iloc[::-1], INTRINSICS_FAKE, landmarks)
    unwrapped = index.assign(theta=index["theta"] + 2 * np.pi)
    with pytest.raises(DataError, match="theta"):
        write_dataset(tmp_path / "bad2", images, unwrapped, INTRINSICS_FAKE, landmarks)
