"""Localizer inference for the closed loop: the same poses as
:func:`models.localizer.predict_with_confidence`, bit for bit, at under half its cost per call.

The loop calls the network once per measurement instant, on one frame in a single-draw
run: there the cost is per-operation Python (module calls, hooks, mode switches) and
memory layout, not arithmetic. A :func:`torch.jit.trace` of :meth:`Localizer.codes`
and :meth:`Localizer.decode` records the same aten operations once and replays them
without that overhead (no fusion, no folding); the confidence stays in eager mode (the
direct head's has the batch's size, which a trace would fix). The frames arrive
height-width-channel, so the network's input is channels-last already, the layout of its
weights (:class:`models.localizer.Localizer`); the poses are identical to the eager pass
(checked on the stage's checkpoints and in the tests).
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import nn

from models.localizer import Localizer, to_input


class _CodesAndPoses(nn.Module):
    def __init__(self, model: Localizer) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        code = self.model.codes(x)
        return code, self.model.decode(code)


class TracedLocalizer:
    """``predict(images) -> (poses (N, 3), confidences (N,))`` of an eval-mode CPU localizer
    for uint8 frames (N, height, width, 3), one forward pass per call. The trace holds for
    frames of the size it was made with (the encoder's shape tests are fixed by it): the
    camera's, the only size the loop renders; any N."""

    def __init__(self, model: Localizer, height: int, width: int) -> None:
        self.model, self.size = model.eval(), (height, width)
        example = self._input(np.zeros((1, height, width, 3), np.uint8))
        with torch.inference_mode(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape tests: fixed, as said above
            self.run = torch.jit.trace(_CodesAndPoses(self.model), example, check_trace=False)
            for _ in range(2):  # the profiling executor optimises the graph on its first calls
                self.run(example)

    @staticmethod
    def _input(images: np.ndarray) -> torch.Tensor:
        """The network's (channels-last) input of uint8 frames."""
        return to_input(torch.from_numpy(np.ascontiguousarray(images)))

    def __call__(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if images.shape[1:3] != self.size:
            raise ValueError(f"frames of {images.shape[1:3]} px, but the network was traced for {self.size}")
        with torch.inference_mode():
            code, poses = self.run(self._input(images))
            return poses.numpy().astype(np.float64), self.model.confidence(code).numpy().astype(np.float64)
