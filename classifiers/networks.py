"""Torch models that read causal windows of residuals and name the fault class at every step.

Both models map residuals ``(batch, time, residuals)`` to logits ``(batch, time, classes)``
where the output at step ``t`` depends only on inputs up to ``t`` (causal), so they run on board
step by step as the residual suite does.  Class 0 is ``no_fault``.

Residuals span many orders of magnitude (volts, newton-metres, and huge values when InvSim
cannot match), so every model starts with :class:`ResidualScaler`: a per-residual robust
normalisation fitted on training data (kept in the checkpoint), divided by the run's own noise
ratio (:mod:`classifiers.noise_level`, as the ``features`` and ``analytic`` isolators do) and
followed by ``asinh``, which is linear near zero and logarithmic for outliers.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from rover_fdir_env.noise_adaptation import median_gaussian_rms

from .noise_level import nominal_noise_level, run_noise_level

MODEL_KINDS = ("cnn", "gru")


class ResidualScaler(nn.Module):
    """``asinh((x - centre) / scale / ratio)`` per residual; every setting is a buffer.

    ``ratio`` is the run's noise ratio over the reference window (samples ``[start, stop)``):
    :func:`classifiers.noise_level.noise_ratio`, computed causally in torch (a constant of the
    data, so no gradient flows through it).  Before :meth:`fit` is given a reference window the
    nominal levels are NaN and the ratio is 1.
    """

    def __init__(self, n_residuals: int) -> None:
        super().__init__()
        self.register_buffer("centre", torch.zeros(n_residuals))
        self.register_buffer("scale", torch.ones(n_residuals))
        self.register_buffer("nominal_noise", torch.full((n_residuals,), float("nan")))
        self.register_buffer("reference", torch.zeros(2, dtype=torch.long))

    def fit(
        self,
        residuals: np.ndarray,
        labels: np.ndarray | None = None,
        reference: tuple[int, int] | None = None,
        residual_names: tuple[str, ...] | None = None,
    ) -> ResidualScaler:
        """Median and a robust spread (the larger of the IQR/1.349 and a floor) per residual;
        with a ``reference`` window, the nominal noise levels of the runs fault-free through it
        (``labels`` 0, or all runs without labels) for the residuals ``residual_names``
        (:func:`~classifiers.noise_level.nominal_noise_level`)."""
        flat = residuals.reshape(-1, residuals.shape[-1]).astype(np.float64)
        centre = np.median(flat, axis=0)
        q25, q75 = np.percentile(flat, [25, 75], axis=0)
        spread = (q75 - q25) / 1.349
        scale = np.maximum(spread, 1e-6 + 1e-3 * np.abs(flat).mean(axis=0))
        self.centre.copy_(torch.as_tensor(centre, dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
        if reference is not None:
            if residual_names is None:
                raise ValueError("ResidualScaler.fit needs residual_names with a reference window")
            start, stop = reference
            clean = np.ones(len(residuals), bool) if labels is None else ~labels[:, :stop].any(1)
            z = (residuals[:, :stop][clean].astype(np.float64) - centre) / scale
            levels = run_noise_level(z, start, stop)[:, -1]
            nominal = nominal_noise_level(levels, residual_names)
            self.nominal_noise.copy_(torch.as_tensor(nominal))
            self.reference.copy_(torch.as_tensor(reference))
        return self

    @torch.no_grad()
    def noise_ratio(self, z: torch.Tensor) -> torch.Tensor:
        """``(B, T)`` each run's noise ratio at each sample, 1 where it is not measured yet."""
        moving = torch.isfinite(self.nominal_noise)
        n_samples = z.shape[1]
        ratio = torch.ones(z.shape[:2], dtype=z.dtype, device=z.device)
        start = min(int(self.reference[0]), n_samples)
        stop = min(max(int(self.reference[1]), start), n_samples)
        if not bool(moving.any()) or stop - start < 2:
            return ratio
        z = z[..., moving]
        squares = torch.zeros_like(z)
        squares[:, start + 1 : stop] = torch.diff(z[:, start:stop], dim=1) ** 2
        changes = np.clip(np.arange(n_samples) - start, 1, stop - start - 1)
        median_rms = median_gaussian_rms(changes)
        divisor = torch.as_tensor(np.sqrt(changes) * median_rms, dtype=z.dtype, device=z.device)
        levels = torch.sqrt(torch.cumsum(squares, dim=1)) / divisor[:, None]
        ordered = torch.sort(levels[:, start + 1 :] / self.nominal_noise[moving], dim=-1).values
        low, high = (ordered.shape[-1] - 1) // 2, ordered.shape[-1] // 2  # numpy's median
        median = (ordered[..., low] + ordered[..., high]) / 2
        # numpy's median is NaN where any level is (torch sorts NaN last) and fmax makes it 1.
        unmeasured = torch.isnan(ordered).any(dim=-1) | torch.isnan(median)
        ratio[:, start + 1 :] = torch.where(unmeasured, 1.0, torch.clamp(median, min=1.0))
        return ratio

    def forward(self, residuals: torch.Tensor) -> torch.Tensor:
        z = (residuals - self.centre) / self.scale
        return torch.asinh(z / self.noise_ratio(z)[..., None])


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
