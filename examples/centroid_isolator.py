"""A user's isolator in 50 lines: score it beside the built-in ones with

    rover-fdir benchmark --quick --method analytic --method examples.centroid_isolator:Centroid \
        --out out/mine

Any class with ``name``, ``fit(train, validation)`` and ``output(arrays)`` will do
(``classifiers.protocol.Isolator``).  This one normalises each residual by its fault-free spread,
smooths it over the last second, scores the largest normalised deviation, and names the class
whose mean deviation pattern (learnt from the training faults) is nearest.  It reports no
fault magnitude (``IsolatorOutput.magnitude`` is optional); ``classifiers.magnitude``'s
``MagnitudeEstimator`` would give one from the InvSim residuals, as the built-in methods do.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from classifiers.protocol import Episodes, IsolatorOutput
from rover_fdir_env.fault_classes import FAULT_CLASSES

SMOOTHING = 10  # samples (1 s at the datasets' 0.1 s)


class Centroid:
    """Nearest class centroid of smoothed, normalised residuals."""

    name = "centroid"

    def _deviation(self, residuals: np.ndarray) -> np.ndarray:
        z = (residuals - self.centre) / self.scale
        return lfilter(np.ones(SMOOTHING) / SMOOTHING, [1.0], z, axis=1)  # causal mean

    def fit(self, train: Episodes, validation: Episodes) -> None:
        quiet = train.residuals[train.labels == 0]
        self.centre = np.median(quiet, axis=0)
        self.scale = np.percentile(np.abs(quiet - self.centre), 68, axis=0) + 1e-9
        deviation = self._deviation(train.residuals)
        seen = [(train.labels == k + 1).any() for k in range(len(FAULT_CLASSES))]
        self.centroids = np.stack(
            [
                deviation[train.labels == k + 1].mean(axis=0) if seen[k] else 0.0 * self.centre
                for k in range(len(FAULT_CLASSES))
            ]
        )
        self.unseen = np.where(seen, 0.0, np.inf)  # a class never trained on is never named

    def output(self, arrays: Episodes) -> IsolatorOutput:
        deviation = self._deviation(arrays.residuals)
        # squared distance to each centroid, less the |deviation|^2 all classes share
        distance = -2.0 * deviation @ self.centroids.T + (self.centroids**2).sum(axis=1)
        classes = np.argmin(distance + self.unseen, axis=-1)
        return IsolatorOutput(np.abs(deviation).max(axis=-1), classes)
