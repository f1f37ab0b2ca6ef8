"""Config schema of stage ``localizer`` (stdlib, dataclasses and :mod:`pipeline.config` only)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pipeline.config import param

# variant name -> (uses the attention block, label in Table 3-1)
VARIANTS = {"atloc": (True, "Dwell AtLoc-style"), "posenet": (False, "Dwell PoseNet-style baseline")}
STEMS = ("pool", "stride4")   # models.localizer.Encoder
INPUT_NORMS = ("none", "gain")   # models.localizer.normalise_input
SCHEDULES = ("constant", "cosine")


def min_input_size(widths: list[int]) -> int:
    """Smallest image side the encoder maps to one feature cell: the stem divides by 4 and
    every stage after the first by 2 (models.localizer.Encoder)."""
    return 4 * 2 ** (len(widths) - 1)


@dataclass
class ModelConfig:
    widths: list[int] = param([16, 32, 64, 128], ge=1, le=1024, doc="encoder channels per stage")
    blocks: int = param(1, ge=1, le=8, doc="residual blocks per stage")
    feat_dim: int = param(256, ge=8, le=4096, doc="pooled feature vector size (AtLoc: 2048)")
    pool_grid: int = param(1, ge=1, le=8, doc="1: global average pooling (AtLoc); g: g x g average grid")
    dropout: float = param(0.5, ge=0.0, lt=1.0, doc="AtLoc's dropout rate")
    stem: str = "pool"
    anchors: bool = False   # position as a mixture over the landmark centres (models.localizer)
    input_norm: str = "none"   # none (x - 0.5) or gain (channels over their image means)

    def problems(self):
        if len(self.widths) < 2:
            yield "widths", "needs at least two stages"
        if self.stem not in STEMS:
            yield "stem", f"must be one of {', '.join(STEMS)} (got {self.stem!r})"
        if self.input_norm not in INPUT_NORMS:
            yield "input_norm", f"must be one of {', '.join(INPUT_NORMS)} (got {self.input_norm!r})"


@dataclass
class LossInit:
    alpha: float = param(0.0, ge=-20, le=20, doc="Sec. 3.4: alpha_0")
    beta: float = param(0.0, ge=-20, le=20, doc="Sec. 3.4: beta_0")
    gamma: float = param(-2.0, ge=-20, le=20, doc="Sec. 3.4: gamma_0")


@dataclass
class AugmentConfig:
    """In-loop training augmentation (pipeline.vision.training.Augmentation)."""

    brightness: float = param(0.0, ge=0, le=2, doc="log-gain range")
    contrast: float = param(0.0, ge=0, le=2, doc="log-contrast range")
    colour: float = param(0.0, ge=0, le=2, doc="per-channel log-gain range")
    shift_px: int = param(0, ge=0, le=32, doc="max shift per axis; horizontal shifts turn the heading label")
    noise_std: float = param(0.0, ge=0, le=64, doc="grey levels, max")


@dataclass
class DataConfig:
    """What the localizer is configured for, interpolated from ``landmarks`` and checked
    here (the encoder's resolution, the batch against the training frames)."""

    width: int = param(96, ge=1, le=1024, doc="pixels (landmarks.camera.width's range)")
    height: int = param(96, ge=1, le=1024, doc="pixels (landmarks.camera.height's range)")
    landmarks: list[list[float]] = param([[0.0, 0.0]], ge=-1000, le=1000, doc="m (as landmarks.landmarks)")
    sets: dict[str, Any] = field(default_factory=dict)   # landmarks.sets (validated there)

    def train_frames(self) -> int:
        """Frames the training split plans (in-view frames are at most this many)."""
        return sum(len(self.landmarks) * int(s.get("sequences", 1)) * int(s.get("frames", 1))
                   for s in self.sets.values() if s.get("split") == "train")


@dataclass
class LocalizerConfig:
    seeds: list[int] = param([0], ge=0, doc="training seeds reported (mean and spread over them)")
    tuning_seeds: list[int] = param([100], ge=0, doc="seeds the defaults were tuned with (on val)")
    variants: list[str] = field(default_factory=lambda: ["atloc", "posenet"])
    model: ModelConfig = field(default_factory=ModelConfig)
    loss_init: LossInit = field(default_factory=LossInit)
    learning_rate: float = param(1e-3, gt=0.0, le=10.0, doc="Sec. 3.4")
    lr_schedule: str = "constant"   # constant (Sec. 3.4) or cosine (decay to 0 over max_epochs)
    weight_decay: float = param(0.0, ge=0.0, le=1.0)
    batch_size: int = param(64, ge=2, le=8192)
    max_epochs: int = param(30, ge=1, le=1000)
    patience: int = param(6, ge=1, le=1000, doc="early stopping on the validation error")
    heading_length_m: float = param(0.8, gt=0.0, le=100, doc="m per rad of heading in the validation error")
    landmark_weight: float = param(0.0, ge=0.0, le=100.0, doc="weight of the landmark cross-entropy "
                                   "added to the Sec. 3.4 loss (0: the paper's loss; needs model.anchors)")
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    knn: int = param(3, ge=1, le=64, doc="pixel-kNN baseline: neighbours")
    knn_size: int = param(24, ge=2, le=128, doc="pixel-kNN baseline: frames downsampled to this side")
    saliency_per_landmark: int = param(1, ge=1, le=8)
    confidence_quantile: float = param(0.01, gt=0.0, lt=1.0, doc="landmark-confidence threshold: this "
                                       "quantile of the val frames' confidences (checkpoints.json)")
    data: DataConfig = field(default_factory=DataConfig)

    def runs(self) -> list[tuple[str, int]]:
        """The trainings, (variant, seed) in order."""
        return [(v, s) for v in self.variants for s in self.seeds]

    def problems(self):
        if not self.variants or len(set(self.variants)) != len(self.variants):
            yield "variants", f"must be a non-empty list of distinct names from {sorted(VARIANTS)}"
        for v in self.variants:
            if v not in VARIANTS:
                yield "variants", f"unknown variant {v!r} (known: {sorted(VARIANTS)})"
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or len(self.seeds) > 32:
            yield "seeds", "must be 1 to 32 distinct seeds"
        if set(self.seeds) & set(self.tuning_seeds):
            yield "seeds", f"must be disjoint from tuning_seeds {self.tuning_seeds} (report held-out seeds)"
        if self.lr_schedule not in SCHEDULES:
            yield "lr_schedule", f"must be one of {', '.join(SCHEDULES)} (got {self.lr_schedule!r})"
        if self.landmark_weight > 0 and not self.model.anchors:
            yield "landmark_weight", "needs model.anchors: true (the term trains the mixture's logits)"
        side = min_input_size(self.model.widths)
        if min(self.data.width, self.data.height) < side:
            yield "model.widths", (f"{len(self.model.widths)} stages need frames of at least {side} px; "
                                   f"landmarks.camera is {self.data.width}x{self.data.height}")
        if self.data.sets and self.batch_size > self.data.train_frames():
            yield "batch_size", (f"{self.batch_size} exceeds the {self.data.train_frames()} frames the "
                                 "training split plans (landmarks.sets)")

    def footprint(self):
        """Per training process: the training frames as uint8 and a float32 batch with its
        activations (about 40 floats per input value for this encoder, forward + backward)."""
        pixels = self.data.width * self.data.height * 3
        yield "batch_size", self.batch_size * pixels * 4 * 40
        yield "data.sets", self.data.train_frames() * pixels
