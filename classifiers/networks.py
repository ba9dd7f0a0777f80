"""Torch models that read causal windows of residuals and name the fault class at every step.

Both models map residuals ``(batch, time, residuals)`` to logits ``(batch, time, classes)``
where the output at step ``t`` depends only on inputs up to ``t`` (causal), so they run on board
step by step as the residual suite does.  Class 0 is ``no_fault``.

Residuals span many orders of magnitude (volts, newton-metres, and huge values when InvSim
cannot match), so every model starts with :class:`ResidualScaler`: a per-residual robust
normalisation fitted on training data (kept in the checkpoint) followed by ``asinh``, which is
linear near zero and logarithmic for outliers.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

MODEL_KINDS = ("cnn", "gru")


class ResidualScaler(nn.Module):
    """``asinh((x - centre) / scale)`` per residual; centre and scale are buffers."""

    def __init__(self, n_residuals: int) -> None:
        super().__init__()
        self.register_buffer("centre", torch.zeros(n_residuals))
        self.register_buffer("scale", torch.ones(n_residuals))

    def fit(self, residuals: np.ndarray) -> ResidualScaler:
        """Median and a robust spread (the larger of the IQR/1.349 and a floor) per residual."""
        flat = residuals.reshape(-1, residuals.shape[-1]).astype(np.float64)
        centre = np.median(flat, axis=0)
        q25, q75 = np.percentile(flat, [25, 75], axis=0)
        spread = (q75 - q25) / 1.349
        scale = np.maximum(spread, 1e-6 + 1e-3 * np.abs(flat).mean(axis=0))
        self.centre.copy_(torch.as_tensor(centre, dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
        return self

    def forward(self, residuals: torch.Tensor) -> torch.Tensor:
        return torch.asinh((residuals - self.centre) / self.scale)


class CausalConvClassifier(nn.Module):
    """Stack of dilated causal 1-D convolutions (a small TCN).

    With ``kernel_size`` 5 and dilations 1, 2, 4, 8 the receptive field is 61 samples (6.1 s
    at the datasets' 0.1 s sampling).
    """

    def __init__(
        self,
        n_residuals: int,
        n_classes: int,
        channels: int = 64,
        kernel_size: int = 5,
        n_layers: int = 4,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.scaler = ResidualScaler(n_residuals)
        layers: list[nn.Module] = []
        width = n_residuals
        for layer in range(n_layers):
            dilation = 2**layer
            layers += [
                nn.ConstantPad1d(((kernel_size - 1) * dilation, 0), 0.0),
                nn.Conv1d(width, channels, kernel_size, dilation=dilation),
                nn.GELU(),
                nn.Dropout(dropout),
            ]
            width = channels
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv1d(channels, n_classes, 1)

    def forward(self, residuals: torch.Tensor) -> torch.Tensor:
        features = self.body(self.scaler(residuals).transpose(1, 2))
        return self.head(features).transpose(1, 2)


class RecurrentClassifier(nn.Module):
    """A GRU over the scaled residuals, one logit vector per step."""

    def __init__(
        self, n_residuals: int, n_classes: int, hidden: int = 64, n_layers: int = 1
    ) -> None:
        super().__init__()
        self.scaler = ResidualScaler(n_residuals)
        self.gru = nn.GRU(n_residuals, hidden, num_layers=n_layers, batch_first=True)
        self.head = nn.Linear(hidden, n_classes)

    def forward(self, residuals: torch.Tensor) -> torch.Tensor:
        features, _ = self.gru(self.scaler(residuals))
        return self.head(features)


def build_model(kind: str, n_residuals: int, n_classes: int, width: int = 64) -> nn.Module:
    """A fresh model of ``kind`` (``cnn`` or ``gru``), ``width`` channels or state units."""
    if kind == "cnn":
        return CausalConvClassifier(n_residuals, n_classes, channels=width)
    if kind == "gru":
        return RecurrentClassifier(n_residuals, n_classes, hidden=width)
    raise ValueError(f"model kind must be one of {', '.join(MODEL_KINDS)}; got {kind!r}")
