"""Lightning glue for the Section 3.4 localizer: data module, training module, fit.

The model and loss are pure torch (``models.localizer``, ``models.pose_loss``); this module
adds what Lightning needs: a :class:`PoseDataModule` over in-memory uint8 frames and world
poses, a :class:`LocalizerModule` that trains the network and the loss weights
``alpha, beta, gamma`` jointly with Adam on augmented batches (:func:`augment_batch`), and
:func:`fit_localizer`, which runs a seeded, deterministic ``Trainer`` (``accelerator="auto"``)
with checkpointing on the validation error and early stopping, and returns the best model
with its per-epoch history. With a tracking URI, Lightning's ``MLFlowLogger`` writes the
curves, loss weights and learning rate into the stage's MLflow run, and the best checkpoint
as an artifact.
"""

from __future__ import annotations

import logging
import math
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import pandas as pd
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping, LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, SequentialSampler, TensorDataset

from models.localizer import Localizer, LocalizerSpec, channel_rows, to_input
from models.pose_loss import LearnedWeightPoseLoss, orientation_error_deg, position_error
from pipeline.errors import TrainingDiverged

# Lightning's hints that do not apply to an in-memory, single-device run
for _msg in (r".*does not have many workers.*", r".*GPU available but not used.*",
             r".*Trying to infer the `batch_size`.*", r".*LeafSpec.*", r".*TPU available.*"):
    warnings.filterwarnings("ignore", message=_msg)


@dataclass(frozen=True)
class Augmentation:
    """In-loop augmentation of each training batch (seeded; identity when all are 0).

    Per image: brightness gain ``e^u``, u in ``[-brightness, brightness]``; contrast about the
    image mean by ``e^u``, u in ``[-contrast, contrast]``; per-channel gain ``e^u``, u in
    ``[-colour, colour]``; a shift by up to ``shift_px`` pixels in each axis (edges
    repeated): horizontally the heading label turns with it (a camera yaw of
    ``atan(du / f)``), vertically it is a small pitch and the label stays; zero-mean
    Gaussian noise of standard deviation up to ``noise_std`` grey levels.
    """

    brightness: float = 0.0
    contrast: float = 0.0
    colour: float = 0.0
    shift_px: int = 0
    noise_std: float = 0.0


def augment_batch(images: torch.Tensor, poses: torch.Tensor, aug: Augmentation, focal_px: float,
                  gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """An augmented batch: uint8 frames (B, H, W, 3) -> float input (B, 3, H, W) in [0, 1],
    channels-last like :func:`models.localizer.to_input`, and poses (B, 3) with the heading
    turned by the horizontal shifts.

    Written for CPU cost (it runs on every training batch; ``bench/bench_localizer.py``
    times it): the frames never change layout. The shift is one window per frame into an
    edge-replicated border (uint8), the conversion to float is one pass, and the photometric
    gains (with the 1/255 scale folded in) are one multiply-add along the frames' rows
    (:func:`models.localizer.channel_rows`); the sensor noise, shared by the channels, is
    one in-place add."""
    b, h, w, c = images.shape
    dev = images.device

    def u(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=gen, device=dev) * 2 - 1

    if aug.shift_px > 0:
        s = aug.shift_px
        du, dv = torch.randint(-s, s + 1, (2, b), generator=gen, device=dev)
        # output pixel j shows input pixel j - shift (edges repeat): the window at s - shift
        # of the frame with s replicated pixels on every side; content moving right by du is
        # the camera turning left (counter-clockwise) by atan(du / f)
        rim = torch.cat([images[:, :1].expand(b, s, w, c), images, images[:, -1:].expand(b, s, w, c)], dim=1)
        rim = torch.cat([rim[:, :, :1].expand(b, h + 2 * s, s, c), rim,
                         rim[:, :, -1:].expand(b, h + 2 * s, s, c)], dim=2)
        images = torch.stack([rim[i, s - y:s - y + h, s - x:s - x + w]
                              for i, (x, y) in enumerate(zip(du.tolist(), dv.tolist()))])
        turn = torch.atan(du.to(poses.dtype) / focal_px)
        poses = torch.cat([poses[:, :2], torch.atan2(torch.sin(poses[:, 2:] + turn[:, None]),
                                                     torch.cos(poses[:, 2:] + turn[:, None]))], dim=1)
    x = images.reshape(b, h, w * c).float()     # grey levels 0..255, one row of W x C values per image row
    if aug.contrast > 0 or aug.brightness > 0 or aug.colour > 0:
        # ((x - m) k + m) g = x (k g) + m (1 - k) g: contrast k about the image mean m, then
        # the brightness and per-channel gains g, in one multiply-add
        k = torch.exp(aug.contrast * u(b, 1))
        g = torch.exp(aug.brightness * u(b, 1) + aug.colour * u(b, c))
        mean = x.mean(dim=(1, 2)).unsqueeze(1) / 255.0
        x = torch.addcmul(channel_rows(mean * (1 - k) * g, w), x, channel_rows(k * g / 255.0, w))
    else:
        x.div_(255.0)
    if aug.noise_std > 0:
        std = aug.noise_std / 255.0 * (u(b, 1, 1) + 1) / 2
        x.view(b, h, w, c).add_(torch.randn((b, h, w), generator=gen, device=dev).mul_(std).unsqueeze(3))
    return x.clamp_(0.0, 1.0).view(b, h, w, c).permute(0, 3, 1, 2), poses


@dataclass(frozen=True)
class TrainSettings:
    """Optimiser and loop settings (the stage's config supplies them)."""

    loss_init: tuple[float, float, float] = (0.0, 0.0, -2.0)   # alpha0, beta0, gamma0 (Sec. 3.4)
    learning_rate: float = 1e-3                                # Sec. 3.4
    lr_schedule: str = "constant"    # or "cosine": decay to 0 over max_epochs (per step)
    weight_decay: float = 0.0
    batch_size: int = 64
    max_epochs: int = 30
    patience: int = 6
    heading_length_m: float = 0.8   # metres per radian of heading error in the validation error
    landmark_weight: float = 0.0    # weight of the landmark cross-entropy added to the Sec. 3.4 loss
    augmentation: Augmentation = Augmentation()
    focal_px: float = 83.1          # the camera's focal length (pixels): shifts -> heading
    seed: int = 0


def _loader(ds: TensorDataset, batch_size: int, shuffle: bool, seed: int) -> DataLoader:
    # batch_size=None + a BatchSampler: one fancy index per batch instead of per-item collation
    sampler = (RandomSampler(ds, generator=torch.Generator().manual_seed(seed)) if shuffle
               else SequentialSampler(ds))
    return DataLoader(ds, batch_size=None, sampler=BatchSampler(sampler, batch_size, drop_last=shuffle),
                      num_workers=0)


class PoseDataModule(L.LightningDataModule):
    """Train and validation frames (uint8 (N, H, W, 3)) with poses (N, 3), held in memory."""

    def __init__(self, train: tuple[np.ndarray, np.ndarray], val: tuple[np.ndarray, np.ndarray],
                 batch_size: int, seed: int) -> None:
        super().__init__()
        self.batch_size, self.seed = batch_size, seed
        self.train_set, self.val_set = (
            TensorDataset(torch.from_numpy(np.ascontiguousarray(images)),
                          torch.tensor(np.asarray(poses), dtype=torch.float32))
            for images, poses in (train, val))

    def xy_stats(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Mean and standard deviation of the training positions (the heads' standardisation)."""
        xy = self.train_set.tensors[1][:, :2].double()
        std = xy.std(dim=0).clamp_min(1e-3)
        return (float(xy[:, 0].mean()), float(xy[:, 1].mean())), (float(std[0]), float(std[1]))

    def train_dataloader(self) -> DataLoader:
        return _loader(self.train_set, self.batch_size, True, self.seed)

    def val_dataloader(self) -> DataLoader:
        return _loader(self.val_set, self.batch_size, False, self.seed)


class LocalizerModule(L.LightningModule):
    """The localizer and the learned-weight loss, optimised together (Adam, Sec. 3.4)."""

    def __init__(self, spec: LocalizerSpec, settings: TrainSettings, name: str) -> None:
        super().__init__()
        self.model = Localizer(spec)
        self.loss = LearnedWeightPoseLoss(*settings.loss_init)
        self.settings, self.name = settings, name
        self.history: list[dict[str, float]] = []
        self._sums: dict[str, float] = {}
        self._gen: torch.Generator | None = None

    def _add(self, **values: float) -> None:
        for k, v in values.items():
            self._sums[k] = self._sums.get(k, 0.0) + float(v)

    def on_fit_start(self) -> None:
        self._gen = torch.Generator(device=self.device).manual_seed(self.settings.seed + 1)

    def training_step(self, batch, batch_idx):
        images, poses = batch
        x, poses = augment_batch(images, poses, self.settings.augmentation, self.settings.focal_px, self._gen)
        codes = self.model.codes(x)
        loss = self.loss(self.model.decode(codes), poses)
        if self.settings.landmark_weight > 0:
            loss = loss + self.settings.landmark_weight * self.model.landmark_nll(codes, poses[:, :2])
        if not torch.isfinite(loss):
            raise TrainingDiverged(
                f"localizer: training diverged ({self.name}, epoch {self.current_epoch + 1}, step "
                f"{self.global_step}: loss {loss.item()}); lower localizer.learning_rate "
                f"(now {self.settings.learning_rate:g})")
        self._add(train_loss_sum=loss.detach() * len(poses), train_n=len(poses))
        self.log("loss", loss, prog_bar=True, batch_size=len(poses), logger=False)
        return loss

    def validation_step(self, batch, batch_idx):
        images, poses = batch
        pred = self.model(to_input(images))
        self._add(val_loss_sum=self.loss(pred, poses) * len(poses), val_n=len(poses),
                  val_pos_sum=position_error(pred, poses).sum(),
                  val_rot_sum=orientation_error_deg(pred, poses).sum())

    def on_validation_epoch_end(self) -> None:
        s, self._sums = self._sums, {}
        if self.trainer.sanity_checking or "train_n" not in s:
            return
        pos, rot = s["val_pos_sum"] / s["val_n"], s["val_rot_sum"] / s["val_n"]
        row = {"epoch": float(self.current_epoch), "train_loss": s["train_loss_sum"] / s["train_n"],
               "val_loss": s["val_loss_sum"] / s["val_n"], "val_position_m": pos,
               "val_orientation_deg": rot,
               "val_error": pos + self.settings.heading_length_m * math.radians(rot),
               **self.loss.weights()}
        self.history.append(row)
        self.log_dict({k: v for k, v in row.items() if k != "epoch"})

    def configure_optimizers(self):
        # fused: one kernel for all parameters (the per-tensor loop costs ~10 % of a CPU step)
        opt = torch.optim.Adam([
            {"params": self.model.parameters(), "weight_decay": self.settings.weight_decay},
            {"params": self.loss.parameters(), "weight_decay": 0.0}],
            lr=self.settings.learning_rate, fused=True)
        if self.settings.lr_schedule == "constant":
            return opt
        steps = int(self.trainer.estimated_stepping_batches)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class _EpochTicks(Callback):
    """Calls ``tick(1)`` after every training epoch (progress of the stage)."""

    def __init__(self, tick: Callable[[int], object]) -> None:
        self.tick = tick

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self.tick(1)


@dataclass(frozen=True)
class Tracking:
    """The stage's MLflow run to log into (Lightning's ``MLFlowLogger``); metric names
    carry ``prefix`` (several models train into one run)."""

    uri: str
    run_id: str
    prefix: str


def _mlflow_logger(tracking: Tracking):
    from lightning.pytorch.loggers import MLFlowLogger

    class StageRunLogger(MLFlowLogger):
        """Logs into a run the stage's tracker owns, so it never ends it."""

        def finalize(self, status: str = "success") -> None:
            return None

    return StageRunLogger(tracking_uri=tracking.uri, run_id=tracking.run_id, prefix=tracking.prefix)


def quiet_lightning() -> None:
    """Lightning's INFO lines (device summary, tips) down to warnings, in this process."""
    for name in ("lightning.pytorch", "lightning.fabric", "lightning"):
        logging.getLogger(name).setLevel(logging.WARNING)


@dataclass(frozen=True)
class FitResult:
    model: Localizer             # the best checkpoint (lowest validation error), eval mode, CPU
    history: pd.DataFrame        # one row per epoch
    best_epoch: int
    train_s: float
    train_images_per_s: float


def fit_localizer(spec: LocalizerSpec, data: PoseDataModule, settings: TrainSettings, log_dir: Path,
                  name: str, tick: Callable[[int], object] | None = None, tracking: Tracking | None = None,
                  accelerator: str = "auto", progress_bar: bool | None = None) -> FitResult:
    """Train one localizer; CSV metrics go to ``log_dir/name``; returns the best epoch's model.

    ``tick(1)`` is called after each epoch; ``progress_bar`` (default: stderr is a TTY)
    shows Lightning's own bar; ``accelerator`` is Lightning's (``auto``: a GPU where one
    is visible). Raises :class:`TrainingDiverged` on a NaN/inf loss.
    """
    quiet_lightning()
    L.seed_everything(settings.seed, workers=True, verbose=False)
    module = LocalizerModule(spec, settings, name)
    ckpt_dir = Path(tempfile.mkdtemp(prefix=f"ckpt-{name}-"))
    loggers: list = [CSVLogger(save_dir=log_dir, name=name, version="")]
    if tracking is not None:
        loggers.append(_mlflow_logger(tracking))
    callbacks: list = [ModelCheckpoint(dirpath=ckpt_dir, monitor="val_error", mode="min", save_top_k=1,
                                       filename="best"),
                       EarlyStopping(monitor="val_error", mode="min", patience=settings.patience)]
    if tracking is not None:
        callbacks.append(LearningRateMonitor(logging_interval="epoch"))
    if tick is not None:
        callbacks.append(_EpochTicks(tick))
    try:
        trainer = L.Trainer(
            accelerator=accelerator, devices=1, max_epochs=settings.max_epochs, deterministic=True,
            callbacks=callbacks, logger=loggers,
            enable_progress_bar=sys.stderr.isatty() if progress_bar is None else progress_bar,
            enable_model_summary=False, num_sanity_val_steps=0,
            log_every_n_steps=max(1, min(50, len(data.train_set) // settings.batch_size)))
        t0 = time.perf_counter()
        # deterministic mode also fills every new tensor with NaN to expose reads of
        # uninitialised memory (a debugging aid, ~5 % of a CPU step); results do not depend on it
        fill = torch.utils.deterministic.fill_uninitialized_memory
        torch.utils.deterministic.fill_uninitialized_memory = False
        try:
            trainer.fit(module, datamodule=data)
        finally:
            torch.utils.deterministic.fill_uninitialized_memory = fill
        train_s = time.perf_counter() - t0
        best_path = callbacks[0].best_model_path
        if tracking is not None:
            loggers[1].experiment.log_artifact(tracking.run_id, best_path,
                                               artifact_path=f"checkpoints/{tracking.prefix}")
        state = torch.load(best_path, map_location="cpu", weights_only=False)["state_dict"]
    finally:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    best = Localizer(spec)
    best.load_state_dict({k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")})
    history = pd.DataFrame(module.history)
    seen = len(history) * (len(data.train_set) // settings.batch_size) * settings.batch_size
    return FitResult(model=best.eval(), history=history,
                     best_epoch=int(history["val_error"].idxmin()) if len(history) else 0,
                     train_s=train_s, train_images_per_s=seen / max(train_s, 1e-9))
