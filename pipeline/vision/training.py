"""Lightning glue for the Section 3.4 localizer: data module, training module, fit.

The model and loss are pure torch (``models.localizer``, ``models.pose_loss``); this module
adds what Lightning needs: a :class:`PoseDataModule` over in-memory uint8 frames and world
poses, a :class:`LocalizerModule` that trains the network and the loss weights
``alpha, beta, gamma`` jointly with Adam, and :func:`fit_localizer`, which runs a seeded,
deterministic CPU ``Trainer`` with checkpointing on the validation error and early stopping,
and returns the best model with its per-epoch history.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import pandas as pd
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torch.utils.data import BatchSampler, DataLoader, RandomSampler, SequentialSampler, TensorDataset

from models.localizer import Localizer, LocalizerSpec, to_input
from models.pose_loss import LearnedWeightPoseLoss, orientation_error_deg, position_error

# Lightning's hints that do not apply to a 2-core, in-memory, single-process run
for _msg in (r".*does not have many workers.*", r".*GPU available but not used.*",
             r".*Trying to infer the `batch_size`.*", r".*LeafSpec.*", r".*TPU available.*"):
    warnings.filterwarnings("ignore", message=_msg)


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

    def __init__(self, spec: LocalizerSpec, settings: TrainSettings) -> None:
        super().__init__()
        self.model = Localizer(spec)
        self.loss = LearnedWeightPoseLoss(*settings.loss_init)
        self.settings = settings
        self.history: list[dict[str, float]] = []
        self._sums: dict[str, float] = {}
        self._epoch_start = time.perf_counter()

    def _add(self, **values: float) -> None:
        for k, v in values.items():
            self._sums[k] = self._sums.get(k, 0.0) + float(v)

    def training_step(self, batch, batch_idx):
        images, poses = batch
        loss = self.loss(self.model(to_input(images)), poses)
        self._add(train_loss_sum=loss.detach() * len(poses), train_n=len(poses))
        self.log("loss", loss, prog_bar=True, batch_size=len(poses))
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
               **self.loss.weights(), "epoch_s": time.perf_counter() - self._epoch_start}
        self.history.append(row)
        self.log_dict({k: v for k, v in row.items() if k != "epoch"}, prog_bar=False)
        self._epoch_start = time.perf_counter()

    def configure_optimizers(self):
        opt = torch.optim.Adam([
            {"params": self.model.parameters(), "weight_decay": self.settings.weight_decay},
            {"params": self.loss.parameters(), "weight_decay": 0.0}], lr=self.settings.learning_rate)
        if self.settings.lr_schedule == "constant":
            return opt
        steps = int(self.trainer.estimated_stepping_batches)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


@dataclass(frozen=True)
class FitResult:
    model: Localizer             # the best checkpoint (lowest validation error), eval mode
    history: pd.DataFrame        # one row per epoch
    best_epoch: int
    train_s: float
    train_images_per_s: float


def fit_localizer(spec: LocalizerSpec, data: PoseDataModule, settings: TrainSettings,
                  log_dir: Path, name: str) -> FitResult:
    """Train one localizer; CSV metrics go to ``log_dir/name``; returns the best epoch's model."""
    L.seed_everything(settings.seed, workers=True, verbose=False)
    module = LocalizerModule(spec, settings)
    ckpt_dir = Path(tempfile.mkdtemp(prefix=f"ckpt-{name}-"))
    try:
        checkpoint = ModelCheckpoint(dirpath=ckpt_dir, monitor="val_error", mode="min", save_top_k=1,
                                     filename="best")
        trainer = L.Trainer(
            accelerator="auto", devices=1, max_epochs=settings.max_epochs, deterministic=True,
            callbacks=[checkpoint,
                       EarlyStopping(monitor="val_error", mode="min", patience=settings.patience)],
            logger=CSVLogger(save_dir=log_dir, name=name, version=""), enable_progress_bar=True,
            enable_model_summary=False, num_sanity_val_steps=0,
            log_every_n_steps=max(1, min(50, len(data.train_set) // settings.batch_size)))
        t0 = time.perf_counter()
        trainer.fit(module, datamodule=data)
        train_s = time.perf_counter() - t0
        state = torch.load(checkpoint.best_model_path, map_location="cpu", weights_only=False)["state_dict"]
    finally:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    best = Localizer(spec)
    best.load_state_dict({k.removeprefix("model."): v for k, v in state.items() if k.startswith("model.")})
    history = pd.DataFrame(module.history)
    seen = len(history) * (len(data.train_set) // settings.batch_size) * settings.batch_size
    return FitResult(model=best.eval(), history=history,
                     best_epoch=int(history["val_error"].idxmin()) if len(history) else 0,
                     train_s=train_s, train_images_per_s=seen / max(train_s, 1e-9))
