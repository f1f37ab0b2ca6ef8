"""Training glue: in-loop augmentation keeps labels consistent; divergence is one clear error."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.localizer import LocalizerSpec, to_input
from pipeline.vision import render as r
from pipeline.vision.training import (
    Augmentation,
    LocalizerModule,
    PoseDataModule,
    TrainingDiverged,
    TrainSettings,
    augment_batch,
    fit_localizer,
)

CAM = r.Camera(48, 48, 60.0)


def test_no_augmentation_is_the_plain_input():
    images = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (4, 48, 48, 3), dtype=np.uint8))
    poses = torch.rand(4, 3)
    x, p = augment_batch(images, poses, Augmentation(), CAM.focal, torch.Generator().manual_seed(0))
    torch.testing.assert_close(x, to_input(images))
    torch.testing.assert_close(p, poses)


def test_a_horizontal_shift_turns_the_heading_label_as_a_camera_yaw_would():
    """A point seen straight ahead moves by du pixels in the image; projecting it from the
    augmented heading must move it by the same du."""
    eye, yaw = np.array([0.0, 0.0, 0.25]), 0.3
    point = eye + np.array([np.cos(yaw), np.sin(yaw), 0.0]) * 2.0
    u0 = r.project(point, eye, yaw, CAM)[0]
    images = np.zeros((8, 48, 48, 3), np.uint8)
    images[:, :, int(u0)] = 255    # a bright column where the point projects
    poses = torch.tensor([[0.0, 0.0, yaw]] * 8, dtype=torch.float64)
    aug = Augmentation(shift_px=4)
    x, p = augment_batch(torch.from_numpy(images), poses, aug, CAM.focal, torch.Generator().manual_seed(3))
    du = x[:, 0, 24].argmax(dim=1).numpy() - int(u0)
    assert len(set(du.tolist())) > 2 and np.abs(du).max() <= 4
    u1 = np.array([r.project(point, eye, float(th), CAM)[0] for th in p[:, 2]])
    np.testing.assert_allclose(u1 - u0, du, atol=0.05)
    torch.testing.assert_close(p[:, :2], poses[:, :2])   # the position label stays


def test_photometric_augmentation_is_seeded_and_bounded():
    images = torch.full((16, 8, 8, 3), 128, dtype=torch.uint8)
    aug = Augmentation(brightness=0.2, contrast=0.2, colour=0.1, noise_std=4.0)
    a, _ = augment_batch(images, torch.zeros(16, 3), aug, CAM.focal, torch.Generator().manual_seed(1))
    b, _ = augment_batch(images, torch.zeros(16, 3), aug, CAM.focal, torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    means = a.mean(dim=(2, 3))
    grey = 128 / 255
    assert float(means.min()) > grey * np.exp(-0.3) - 0.02 and float(means.max()) < grey * np.exp(0.3) + 0.02
    assert float(means.std()) > 0.01 and float(a.min()) >= 0.0 and float(a.max()) <= 1.0


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")
def test_the_training_loss_adds_the_weighted_landmark_term_to_the_paper_loss():
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8))
    poses = torch.from_numpy(rng.uniform(-1, 4, (6, 3)).astype(np.float32))
    spec = LocalizerSpec(widths=(8, 16), feat_dim=16, stem="stride4", dropout=0.0,
                         anchors=((0.0, 0.0), (3.0, 0.0), (1.5, 2.6)))
    losses = []
    for weight in (0.0, 2.5):
        torch.manual_seed(0)
        module = LocalizerModule(spec, TrainSettings(landmark_weight=weight), "m")
        module.on_fit_start()
        losses.append(module.training_step((images, poses), 0))
    codes = module.model.codes(to_input(images))
    torch.testing.assert_close(losses[0], module.loss(module.model.decode(codes), poses))
    torch.testing.assert_close(losses[1] - losses[0], 2.5 * module.model.landmark_nll(codes, poses[:, :2]))


def test_a_diverging_loss_is_one_error_naming_the_learning_rate(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (16, 32, 32, 3), dtype=np.uint8)
    poses = rng.uniform(-1, 1, (16, 3))
    data = PoseDataModule((frames, poses), (frames[:4], poses[:4]), 8, 0)
    spec = LocalizerSpec(widths=(8, 16), feat_dim=16, stem="stride4")
    with pytest.raises(TrainingDiverged, match=r"localizer\.learning_rate"):
        settings = TrainSettings(learning_rate=1e12, batch_size=8, max_epochs=3)
        fit_localizer(spec, data, settings, tmp_path, "m", accelerator="cpu", progress_bar=False)


def test_augmentation_is_the_documented_formula_on_every_pixel():
    """Replays the generator's draws (in augment_batch's order) and builds the documented
    augmentation in float64 with a replicate-padded shift: the CPU-tuned batch must equal it."""
    rng = np.random.default_rng(5)
    images = torch.from_numpy(rng.integers(0, 256, (6, 20, 24, 3), dtype=np.uint8))
    poses = torch.rand(6, 3, dtype=torch.float64)
    aug = Augmentation(brightness=0.2, contrast=0.3, colour=0.1, shift_px=3, noise_std=8.0)
    x, p = augment_batch(images, poses, aug, CAM.focal, torch.Generator().manual_seed(11))

    gen = torch.Generator().manual_seed(11)
    b, s = len(images), aug.shift_px
    du, dv = torch.randint(-s, s + 1, (2, b), generator=gen)
    c = torch.exp(aug.contrast * (torch.rand(b, 1, 1, 1, generator=gen) * 2 - 1))
    gain = torch.exp(aug.brightness * (torch.rand(b, 1, 1, 1, generator=gen) * 2 - 1)
                     + aug.colour * (torch.rand(b, 3, 1, 1, generator=gen) * 2 - 1))
    std = aug.noise_std / 255.0 * torch.rand(b, 1, 1, 1, generator=gen)
    noise = torch.randn((b, 1, 20, 24), generator=gen)
    frames = images.permute(0, 3, 1, 2).double() / 255
    padded = torch.nn.functional.pad(frames, (s, s, s, s), mode="replicate")
    ref = torch.stack([padded[i, :, s - int(dv[i]):s - int(dv[i]) + 20, s - int(du[i]):s - int(du[i]) + 24]
                       for i in range(b)])
    mean = ref.mean(dim=(1, 2, 3), keepdim=True)
    ref = (((ref - mean) * c.double() + mean) * gain.double() + std.double() * noise.double()).clamp(0, 1)
    torch.testing.assert_close(x.double(), ref, atol=2e-6, rtol=0)
    assert x.is_contiguous(memory_format=torch.channels_last) and x.dtype == torch.float32
    torch.testing.assert_close(p[:, 2], torch.atan2(torch.sin(poses[:, 2] + torch.atan(du / CAM.focal)),
                                                    torch.cos(poses[:, 2] + torch.atan(du / CAM.focal))))
