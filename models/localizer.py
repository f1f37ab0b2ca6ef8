"""AtLoc-style camera localizer for the Section 3.4 experiment (and its PoseNet-style baseline).

The dissertation estimates the robot's pose from an onboard camera with AtLoc (Wang et al.,
AAAI 2020, ref. [60]): a ResNet encoder, global average pooling to a feature vector, a
non-local self-attention block with a residual connection, dropout, and linear pose heads.
Ours is the same pipeline written in plain torch and sized for CPU training at the
landmark dataset's resolution (96 x 96 by default):

* encoder: a stem that downsamples by 4 like ResNet's (``stem="pool"``: a stride-2 3x3
  convolution and a 2x2 max-pool; ``stem="stride4"``: one stride-4 5x5 convolution, half
  the CPU time): a 96 x 96 frame is 24 x 24 before the first residual block; then one
  stride-2 stage of basic residual blocks per further width (3 x 3 after four widths);
  average pooling (global, or a ``pool_grid`` x ``pool_grid`` grid); a linear layer + ReLU
  to ``feat_dim`` (AtLoc's ``fc``);
* attention: AtLoc's block over the *channels of the pooled vector*: three linear maps embed
  ``v`` into ``d/8`` scalars each; the ``d/8 x d/8`` softmax affinity between them re-weights
  the ``g`` embedding, which is mapped back to ``d`` and added to ``v`` (residual). This is
  what AtLoc does; attending over spatial positions would need the unpooled map and a
  different head, and would no longer be the architecture the dissertation cites;
* dropout as a module (so ``eval()`` turns it off), then two linear heads: position and
  heading. Heading as ``(cos, sin)``, decoded with ``atan2`` (wrap-safe: every heading has
  one smooth code). Position either directly, ``(x, y)`` in standardised units
  (de-standardised with the training statistics held in the spec; AtLoc's head), or, with
  ``anchors`` (the landmark centres), as a mixture over the landmarks: a softmax over one
  logit per landmark weighs each landmark's centre plus its own predicted offset,
  ``xy = sum_j p_j (c_j + s d_j)``. The mixture is differentiable, so the paper's loss
  trains it unchanged; it spares the network learning the room's coordinate frame five
  times over (each landmark's offsets share the scale ``s``, the training offsets' spread).

``attention=False`` removes the block and gives the PoseNet-style baseline with the same
encoder, dropout and heads. :func:`save_localizer` / :func:`load_localizer` store a model as
``<name>.npz`` (tensors) + ``<name>.json`` (the spec), no pickles; :func:`predict_poses` maps
uint8 frames to ``(x, y, theta)``, :func:`predict_with_confidence` adds the
landmark confidence (the largest mixture weight).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class LocalizerSpec:
    """Everything needed to rebuild a localizer (stored beside its weights)."""

    attention: bool = True                  # AtLoc-style (True) or PoseNet-style baseline
    widths: tuple[int, ...] = (16, 32, 64, 128)
    blocks: int = 1                         # residual blocks per stage
    feat_dim: int = 256
    pool_grid: int = 1                      # 1: global average pooling (AtLoc); g: a g x g grid
    dropout: float = 0.5
    stem: str = "pool"                      # "pool" (3x3 s2 conv + max-pool) or "stride4" (5x5 s4 conv)
    xy_mean: tuple[float, float] = (0.0, 0.0)   # training-set position statistics (m)
    xy_scale: tuple[float, float] = (1.0, 1.0)
    anchors: tuple[tuple[float, float], ...] = ()   # landmark centres (m): the mixture position head
    offset_scale: float = 1.0                       # m, scale s of the offsets from an anchor
    input_norm: str = "none"                # "none": x - 0.5; "gain": each channel over its image mean


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv + BN, identity (or 1x1 projection) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut = (nn.Identity() if stride == 1 and c_in == c_out else
                         nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)))

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(out)) + self.shortcut(x))


STEMS = ("pool", "stride4")
INPUT_NORMS = ("none", "gain")


def channel_rows(v: Tensor, w: int) -> Tensor:
    """Per-image, per-channel values ``v`` (B, C) as rows (B, 1, W C) that broadcast along
    the rows of channels-last frames viewed as (B, H, W C): every pass over the pixels then
    runs along contiguous memory (a (B, C, 1, 1) broadcast over channels-last strides has
    an inner loop of C = 3 elements, several times slower on CPU)."""
    return v.repeat(1, w).unsqueeze(1)


def normalise_input(x: Tensor, mode: str) -> Tensor:
    """The encoder's input from frames (B, 3, H, W) in [0, 1]. ``none``: ``x - 0.5``.
    ``gain``: each channel divided by twice its image mean, minus 0.5 (grey-world white
    balance): a per-channel gain, the appearance model's exposure and colour temperature,
    cancels exactly (up to clipping), so the encoder never sees it; a mid-grey frame gives
    the same input in both modes. Channels-last frames (the model's layout) stay so, and
    are normalised along their rows (:func:`channel_rows`)."""
    if mode == "none":
        return x - 0.5
    if mode != "gain":
        raise ValueError(f"unknown input_norm {mode!r} (known: {', '.join(INPUT_NORMS)})")
    b, c, h, w = x.shape
    xh = x.permute(0, 2, 3, 1)
    if not xh.is_contiguous():  # x / (2 m + 1e-3) - 0.5, as one multiply and one in-place shift
        return (x * (0.5 / (x.mean(dim=(2, 3), keepdim=True) + 5e-4))).sub_(0.5)
    rows = xh.reshape(b, h, w * c)
    mean = rows.mean(dim=1).view(b, w, c).mean(dim=1)        # (B, C): over rows, then columns
    return (rows * channel_rows(0.5 / (mean + 5e-4), w)).sub_(0.5).view(b, h, w, c).permute(0, 3, 1, 2)


def min_input_size(spec: LocalizerSpec) -> int:
    """The smallest image side the encoder maps to at least one feature cell."""
    return 4 * 2 ** (len(spec.widths) - 1)


class Encoder(nn.Module):
    """Stride-4 stem, one downsampling stage per width after the first, pool, fc."""

    def __init__(self, widths: tuple[int, ...], blocks: int, feat_dim: int, pool_grid: int = 1,
                 stem: str = "pool") -> None:
        super().__init__()
        if stem == "pool":
            self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 3, 2, 1, bias=False),
                                      nn.BatchNorm2d(widths[0]), nn.ReLU(), nn.MaxPool2d(2))
        elif stem == "stride4":
            self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 5, 4, 2, bias=False), nn.BatchNorm2d(widths[0]),
                                      nn.ReLU())
        else:
            raise ValueError(f"unknown stem {stem!r} (known: {', '.join(STEMS)})")
        layers: list[nn.Module] = []
        for c_in, c_out in zip(widths[:-1], widths[1:]):
            layers.append(BasicBlock(c_in, c_out, 2))
            layers += [BasicBlock(c_out, c_out, 1) for _ in range(blocks - 1)]
        self.stages = nn.Sequential(*layers)
        self.pool_grid = pool_grid
        self.pool = nn.AdaptiveAvgPool2d(pool_grid)
        self.fc = nn.Linear(widths[-1] * pool_grid**2, feat_dim)

    def forward(self, x: Tensor) -> Tensor:
        x = self.stages(self.stem(x))
        if x.shape[-2:] != (self.pool_grid, self.pool_grid):  # pooling to its own size is the identity
            x = self.pool(x)
        return F.relu(self.fc(x.flatten(1)))


class VectorSelfAttention(nn.Module):
    """AtLoc's non-local block on a feature vector ``v`` (B, d), with residual connection.

    ``theta, phi, g`` embed ``v`` into ``d/8`` scalars each; ``A = softmax(phi theta^T)``
    (``d/8 x d/8``, rows sum to one) mixes ``g``; ``W`` maps back: ``z = v + W (A g)``.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        inner = max(dim // 8, 1)
        self.theta = nn.Linear(dim, inner)
        self.phi = nn.Linear(dim, inner)
        self.g = nn.Linear(dim, inner)
        self.W = nn.Linear(inner, dim)

    def affinity(self, v: Tensor) -> Tensor:
        """The (B, d/8, d/8) attention weights."""
        return torch.softmax(self.phi(v).unsqueeze(2) @ self.theta(v).unsqueeze(1), dim=-1)

    def forward(self, v: Tensor) -> Tensor:
        y = (self.affinity(v) @ self.g(v).unsqueeze(2)).squeeze(2)
        return v + self.W(y)


class Localizer(nn.Module):
    """Image (B, 3, H, W) in [0, 1] -> pose (B, 3): x, y (m) and heading (rad, in (-pi, pi])."""

    def __init__(self, spec: LocalizerSpec) -> None:
        super().__init__()
        self.spec = spec
        self.encoder = Encoder(tuple(spec.widths), spec.blocks, spec.feat_dim, spec.pool_grid, spec.stem)
        self.attention = VectorSelfAttention(spec.feat_dim) if spec.attention else nn.Identity()
        self.dropout = nn.Dropout(spec.dropout)
        n = len(spec.anchors)
        self.head_xy = nn.Linear(spec.feat_dim, 3 * n if n else 2)
        self.head_heading = nn.Linear(spec.feat_dim, 2)
        self.register_buffer("xy_mean", torch.tensor(spec.xy_mean, dtype=torch.float32))
        self.register_buffer("xy_scale", torch.tensor(spec.xy_scale, dtype=torch.float32))
        self.register_buffer("anchor_xy", torch.tensor(spec.anchors, dtype=torch.float32).reshape(n, 2))
        # channels-last weights and inputs: oneDNN's CPU convolutions are faster in that
        # layout (the paper preset's trainings: 486-577 against 396-425 images/s a process,
        # docs/deviations/ch3_localizer.md, Results); loading keeps the layout
        self.to(memory_format=torch.channels_last)

    def codes(self, x: Tensor) -> Tensor:
        """Raw head outputs (B, P + 2): the position code (direct: standardised x, y;
        anchored: one logit per landmark, then its x, y offsets), then the (cos, sin)
        heading code."""
        x = normalise_input(x.contiguous(memory_format=torch.channels_last), self.spec.input_norm)
        f = self.dropout(self.attention(self.encoder(x)))
        return torch.cat([self.head_xy(f), self.head_heading(f)], dim=1)

    def position(self, code: Tensor) -> Tensor:
        """World positions (B, 2) from the position code (B, P)."""
        n = len(self.anchor_xy)
        if not n:
            return self.xy_mean + self.xy_scale * code
        weights = torch.softmax(code[:, :n], dim=1).unsqueeze(2)
        offsets = self.spec.offset_scale * code[:, n:].reshape(-1, n, 2)
        return (weights * (self.anchor_xy + offsets)).sum(dim=1)

    def landmark_nll(self, code: Tensor, xy: Tensor) -> Tensor:
        """Mean cross-entropy of the anchored head's mixture weights (codes (B, P + 2))
        against the landmark nearest each true position ``xy`` (B, 2): the auxiliary
        landmark term (``landmark_weight``; not in Sec. 3.4's loss)."""
        n = len(self.anchor_xy)
        if not n:
            raise ValueError("landmark_nll needs the anchored position head (spec.anchors)")
        return F.cross_entropy(code[:, :n], torch.cdist(xy, self.anchor_xy).argmin(dim=1))

    def confidence(self, code: Tensor) -> Tensor:
        """Landmark confidence (B,) from the codes (B, P + 2): the largest mixture weight
        ``max_j p_j`` of the anchored head (1 for the direct head: it weighs no landmarks)."""
        n = len(self.anchor_xy)
        return torch.softmax(code[:, :n], dim=1).amax(dim=1) if n else code.new_ones(len(code))

    def decode(self, code: Tensor) -> Tensor:
        """Poses (B, 3) from the codes (B, P + 2)."""
        return torch.cat([self.position(code[:, :-2]), torch.atan2(code[:, -1:], code[:, -2:-1])], dim=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.decode(self.codes(x))


def to_input(images: Tensor) -> Tensor:
    """uint8 frames (B, H, W, 3) -> float (B, 3, H, W) in [0, 1], channels-last (the frames'
    own layout: no transposing copy)."""
    return images.permute(0, 3, 1, 2).float().div_(255.0)


def predict_with_confidence(model: Localizer, images: np.ndarray, batch_size: int = 256
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 3) = x, y (m), heading (rad) for uint8 frames (N, H, W, 3), and each
    frame's landmark confidence (N,) (:meth:`Localizer.confidence`), in eval mode, on the
    model's device. ``batch_size`` changes speed and memory, not the result."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    poses, conf = [np.zeros((0, 3))], [np.zeros(0)]
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            batch = torch.from_numpy(np.ascontiguousarray(images[i:i + batch_size])).to(device)
            code = model.codes(to_input(batch))
            poses.append(model.decode(code).cpu().numpy().astype(np.float64))
            conf.append(model.confidence(code).cpu().numpy().astype(np.float64))
    model.train(was_training)
    return np.concatenate(poses), np.concatenate(conf)


def predict_poses(model: Localizer, images: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """The poses of :func:`predict_with_confidence`."""
    return predict_with_confidence(model, images, batch_size)[0]


def saliency(model: Localizer, images: np.ndarray) -> np.ndarray:
    """Gradient saliency (N, H, W): max over colour of |d ||codes||_1 / d pixel|, eval mode."""
    was_training = model.training
    model.eval()
    x = to_input(torch.from_numpy(np.ascontiguousarray(images))).requires_grad_(True)
    model.codes(x).abs().sum().backward()
    model.train(was_training)
    return x.grad.abs().amax(dim=1).numpy()


def save_localizer(model: Localizer, path: Path) -> None:
    """Write ``path``.npz (state dict) and ``path``.json (spec)."""
    path = Path(path)
    np.savez(path.with_suffix(".npz"), **{k: v.detach().cpu().numpy() for k, v in model.state_dict().items()})
    path.with_suffix(".json").write_text(json.dumps(asdict(model.spec), indent=2))


def _tuples(value):
    """JSON lists back to the spec's (nested) tuples."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def load_localizer(path: Path) -> Localizer:
    """The model written by :func:`save_localizer` at ``path``, in eval mode."""
    path = Path(path)
    raw = json.loads(path.with_suffix(".json").read_text())
    spec = LocalizerSpec(**{k: _tuples(v) for k, v in raw.items()})
    model = Localizer(spec)
    with np.load(path.with_suffix(".npz")) as arrays:
        model.load_state_dict({k: torch.from_numpy(arrays[k]) for k in arrays.files})
    return model.eval()
