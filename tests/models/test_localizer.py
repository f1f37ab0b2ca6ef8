"""AtLoc-style localizer: shapes, wrap-safe heading, dropout in eval, attention, save/load."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.localizer import (
    INPUT_NORMS,
    Localizer,
    LocalizerSpec,
    VectorSelfAttention,
    load_localizer,
    normalise_input,
    predict_poses,
    predict_with_confidence,
    saliency,
    save_localizer,
    to_input,
)

SMALL = dict(widths=(8, 16, 32), feat_dim=32, xy_mean=(3.0, 1.0), xy_scale=(2.0, 1.5))


@pytest.fixture
def frames() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, size=(5, 40, 48, 3), dtype=np.uint8)


@pytest.mark.parametrize("attention", [True, False])
def test_shapes_and_heading_range(attention: bool, frames: np.ndarray) -> None:
    torch.manual_seed(0)
    model = Localizer(LocalizerSpec(attention=attention, **SMALL)).eval()
    x = to_input(torch.from_numpy(frames))
    assert x.shape == (5, 3, 40, 48) and float(x.max()) <= 1.0
    pose = model(x)
    assert pose.shape == (5, 3) and model.codes(x).shape == (5, 4)
    assert torch.all(pose[:, 2].abs() <= math.pi)
    c = model.codes(x)
    torch.testing.assert_close(pose[:, 2], torch.atan2(c[:, 3], c[:, 2]))
    torch.testing.assert_close(pose[:, :2], torch.tensor([3.0, 1.0]) + torch.tensor([2.0, 1.5]) * c[:, :2])


def test_variants_differ_only_by_the_attention_block() -> None:
    atloc, posenet = Localizer(LocalizerSpec(**SMALL)), Localizer(LocalizerSpec(attention=False, **SMALL))
    extra = set(atloc.state_dict()) - set(posenet.state_dict())
    assert extra and all(k.startswith("attention.") for k in extra)
    assert set(posenet.state_dict()) <= set(atloc.state_dict())


def test_attention_rows_are_a_distribution_and_residual() -> None:
    torch.manual_seed(0)
    att = VectorSelfAttention(64)
    v = torch.randn(3, 64)
    a = att.affinity(v)
    assert a.shape == (3, 8, 8)
    torch.testing.assert_close(a.sum(-1), torch.ones(3, 8))
    torch.nn.init.zeros_(att.W.weight)
    torch.nn.init.zeros_(att.W.bias)
    torch.testing.assert_close(att(v), v)   # W = 0 leaves only the residual path


def test_dropout_is_active_in_train_and_off_in_eval(frames: np.ndarray) -> None:
    torch.manual_seed(0)
    model = Localizer(LocalizerSpec(dropout=0.5, **SMALL))
    x = to_input(torch.from_numpy(frames))
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(x), model(x))
        model.train()
        model.encoder.eval()   # isolate dropout from batch-norm batch statistics
        assert not torch.allclose(model(x), model(x))


@pytest.fixture
def one_thread():
    """torch on one thread: what the stage scores with, where the batch size cannot change a
    result's bits (several threads split a convolution differently for different batches)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path, frames: np.ndarray, one_thread) -> None:
    torch.manual_seed(1)
    model = Localizer(LocalizerSpec(**SMALL))
    model.train()
    with torch.no_grad():   # move the batch-norm running statistics away from their initial values
        model(to_input(torch.from_numpy(frames)))
    before = predict_poses(model, frames, batch_size=2)
    assert model.training   # predict restores the mode it found
    save_localizer(model, tmp_path / "m")
    loaded = load_localizer(tmp_path / "m")
    assert loaded.spec == model.spec and not loaded.training
    np.testing.assert_array_equal(predict_poses(loaded, frames, batch_size=2), before)
    assert before.shape == (5, 3) and before.dtype == np.float64
    for m in (model, loaded):   # the convolutions' layout, from construction and through loading
        convs = [p for p in m.parameters() if p.dim() == 4]
        assert convs and all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)


def test_saliency_shape(frames: np.ndarray) -> None:
    s = saliency(Localizer(LocalizerSpec(**SMALL)), frames[:2])
    assert s.shape == (2, 40, 48) and np.all(s >= 0) and s.max() > 0


@pytest.mark.parametrize("stem", ["pool", "stride4"])
def test_both_stems_downsample_by_four_and_the_schema_knows_the_smallest_frame(stem: str) -> None:
    from pipeline.stages.localizer.schema import min_input_size

    widths = (8, 16, 32)
    model = Localizer(LocalizerSpec(widths=widths, feat_dim=16, stem=stem)).eval()
    side = min_input_size(list(widths))

    def before_last_stage(n: int) -> tuple[int, int]:
        x = model.encoder.stem(torch.zeros(1, 3, n, n))
        return tuple(model.encoder.stages[:-1](x).shape[-2:])

    with torch.no_grad():
        assert model.encoder.stem(torch.zeros(1, 3, 96, 96)).shape[-2:] == (24, 24)
        assert before_last_stage(side) == (2, 2)        # every stage still halves a real map
        assert before_last_stage(side // 2) == (1, 1)   # smaller: the last stage sees one padded cell


def test_the_anchored_head_mixes_landmark_centres_plus_offsets(tmp_path, frames: np.ndarray,
                                                               one_thread) -> None:
    anchors = ((0.0, 0.0), (3.0, 0.0), (1.5, 2.6))
    model = Localizer(LocalizerSpec(widths=(8, 16), feat_dim=16, anchors=anchors, offset_scale=0.5)).eval()
    code = torch.tensor([[20.0, 0.0, 0.0, 1.0, -1.0, 0, 0, 0, 0],     # landmark 0, offset (0.5, -0.5)
                         [0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0]])      # undecided: the centres' mean
    xy = model.position(code)
    torch.testing.assert_close(xy[0], torch.tensor([0.5, -0.5]), atol=1e-6, rtol=0)
    torch.testing.assert_close(xy[1], torch.tensor([1.5, 2.6 / 3]), atol=1e-6, rtol=0)
    assert model.codes(to_input(torch.from_numpy(frames))).shape == (5, 3 * 3 + 2)
    torch.testing.assert_close(model.confidence(code), torch.tensor([1.0, 1.0 / 3]), atol=1e-6, rtol=0)
    poses, confidence = predict_with_confidence(model, frames)
    np.testing.assert_array_equal(poses, predict_poses(model, frames))   # the same batches: the same bytes
    # other batch shapes round differently on some CPUs (oneDNN's AVX2 kernels): close, not equal
    np.testing.assert_allclose(predict_with_confidence(model, frames, batch_size=2)[0], poses, atol=1e-4)
    assert confidence.shape == (5,) and np.all((confidence >= 1 / 3) & (confidence <= 1))
    direct = Localizer(LocalizerSpec(widths=(8, 16), feat_dim=16)).eval()
    np.testing.assert_array_equal(predict_with_confidence(direct, frames)[1], np.ones(5))
    save_localizer(model, tmp_path / "m")
    loaded = load_localizer(tmp_path / "m")
    assert loaded.spec == model.spec
    np.testing.assert_array_equal(predict_poses(loaded, frames), predict_poses(model, frames))


def test_the_landmark_term_is_the_cross_entropy_of_the_nearest_landmark() -> None:
    anchors = ((0.0, 0.0), (3.0, 0.0), (1.5, 2.6))
    model = Localizer(LocalizerSpec(widths=(8, 16), feat_dim=16, anchors=anchors))
    code = torch.tensor([[2.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 1, 0]] * 3)
    xy = torch.tensor([[0.2, -0.1], [2.4, 0.3], [1.0, 2.0]])       # nearest: landmarks 0, 1, 2
    log_p = torch.log_softmax(code[0, :3], dim=0)
    torch.testing.assert_close(model.landmark_nll(code, xy), -log_p.mean())
    assert float(model.landmark_nll(code[:1], xy[:1])) < float(model.landmark_nll(code[:1], xy[2:]))
    with pytest.raises(ValueError, match="anchors"):
        Localizer(LocalizerSpec(widths=(8, 16), feat_dim=16)).landmark_nll(code, xy)


def test_input_norm_is_the_same_in_either_memory_layout(frames: np.ndarray) -> None:
    """Channels-last frames are normalised along their rows, others per channel plane:
    the values must agree, and the layout is kept."""
    x = to_input(torch.from_numpy(frames))
    assert x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()
    for mode in INPUT_NORMS:
        last, planes = normalise_input(x, mode), normalise_input(x.contiguous(), mode)
        torch.testing.assert_close(last, planes, atol=1e-6, rtol=1e-6)
        assert last.is_contiguous(memory_format=torch.channels_last)


def test_gain_input_norm_cancels_exposure_and_white_balance(frames: np.ndarray) -> None:
    x = to_input(torch.from_numpy(frames)) * 0.7                      # headroom: no clipping below
    gains = torch.tensor([1.3, 0.9, 0.6]).view(1, 3, 1, 1)           # warm white balance, dim exposure
    torch.testing.assert_close(normalise_input(x * gains, "gain"), normalise_input(x, "gain"),
                               atol=2e-3, rtol=0)                  # up to the 1e-3 in the divisor
    assert not torch.allclose(normalise_input(x * gains, "none"), normalise_input(x, "none"), atol=1e-2)
    grey = torch.full((1, 3, 4, 4), 0.5)
    torch.testing.assert_close(normalise_input(grey, "gain"), normalise_input(grey, "none"),
                               atol=1e-3, rtol=0)
    torch.manual_seed(0)
    model = Localizer(LocalizerSpec(input_norm="gain", **SMALL)).eval()
    with torch.no_grad():
        torch.testing.assert_close(model(x * gains), model(x), atol=1e-3, rtol=0)
    with pytest.raises(ValueError, match="input_norm"):
        normalise_input(x, "whiten")
