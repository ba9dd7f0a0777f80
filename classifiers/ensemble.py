"""The ``ensemble`` isolator: the mean of several fitted isolators' per-sample probabilities.

Each member is a :class:`~classifiers.protocol.ProbabilisticIsolator`: per sample it gives a
detection score in [0, 1] and ``p(class | fault)``.  The ensemble's score is the members' mean
score in log-odds (a geometric mean of their odds), and its class the most probable under their
mean class probabilities; the magnitude of an input or process class it names comes from that
class's InvSim residuals (:mod:`classifiers.magnitude`), as for every built-in method.  The
benchmark's ``ensemble`` averages ``features`` and ``supervised`` (the GRU).

Why, and why this rule: the two strongest methods miss different faults.  Chosen on the tuning
split (the test split's in-distribution, loads, smaller-faults and double-noise conditions drawn
from another seed: 1,400 faulty episodes, 95 % intervals about +-0.018; each member trained as
in the default benchmark, every threshold at 1 false alarm per hour on validation driving):

=======================================================  ========  ==============
rule                                                     isolated  test alarms/h
=======================================================  ========  ==============
gradient boosting alone                                  0.832     6.9
GRU alone (seed 0; seed 1: 0.844)                        0.844     2.7
mean of the two classes' probabilities, the GRU's score  0.846     2.7
mean score, mean class probabilities                     0.859     3.6
**mean log-odds, mean class probabilities** (kept)       0.866     4.5
the same with a second GRU (seed 1) as a third member    0.866     2.9
two GRUs (seeds 0 and 1), mean log-odds                  0.857     2.3
=======================================================  ========  ==============

So the gain is in detection (more faults caught at the same validation alarm rate), not in the
classes.  The third member would cost a second GRU's training (13-16 minutes of the default
run) for no accuracy.  The test alarms come from the loads-on-every-run condition (15 an hour;
0.0 in distribution).

Re-checked on the same tuning split once the gradient boosting had its CUSUM feature and was the
stronger member (``41b9fd4``; the default run's GRU checkpoint, the default training): gradient
boosting 0.871, GRU 0.844, **equal weights 0.879** (kept), 0.6 of the log-odds to the gradient
boosting 0.879, 0.7 0.872; class probabilities 0.7 / 0.3 0.874; a second gradient boosting (seed
1) as a third member 0.881, or halving its share 0.879; the gradient boosting fitted on twice
the episodes (32,768) 0.881.  None gains more than 2 of the 1,400 episodes over the kept rule
(the others lose up to 10): the members miss what the residuals do not show (the default run's
misses are final ``no_fault`` decisions on faults that peak far below the threshold,
``training.operating_point``).  The GRU trained on new episodes every epoch
(``SupervisedConfig.fresh_episodes``, the benchmark's since it was measured here) isolates 0.857
alone and 0.881 in the ensemble.

A member the caller has fitted already (``fitted``) is reused, and the
benchmark has its members remember what they read (:func:`classifiers.protocol.remembered`), so
there the ensemble costs almost nothing: 0.2 s of the quick run against 42 s when it read its
members' outputs again, for about 0.2 GB of kept probabilities (0.6 GB in the default run, by
the arrays' shapes).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from scipy.special import expit, logit

from classifiers.features import PROBABILITY_FLOOR
from classifiers.magnitude import MagnitudeEstimator, probability_output
from classifiers.protocol import Episodes, IsolatorOutput, ProbabilisticIsolator, detection_score


class EnsembleIsolator:
    """The mean of its members' score log-odds and class probabilities (module docstring)."""

    name = "ensemble"

    def __init__(self, members: Sequence[ProbabilisticIsolator]) -> None:
        if len(members) < 2 or not all(isinstance(m, ProbabilisticIsolator) for m in members):
            raise ValueError(
                "EnsembleIsolator.members must be two or more isolators with fitted and "
                "class_probabilities (classifiers.protocol.ProbabilisticIsolator)"
            )
        self.members = tuple(members)
        self.magnitudes = MagnitudeEstimator()
        self._fitted = False

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run."""
        return self._fitted

    def fit(self, train: Episodes, validation: Episodes) -> None:
        """Fit the magnitude estimator and every member not fitted yet."""
        self.magnitudes.fit(train)
        for member in self.members:
            if not member.fitted:
                member.fit(train, validation)
        self._fitted = True

    def class_probabilities(self, arrays: Episodes) -> tuple[np.ndarray, np.ndarray]:
        """The members' mean detection score (in log-odds) and mean ``p(class | fault)``."""
        if not self._fitted:
            raise RuntimeError("EnsembleIsolator.output before fit")
        scores, probabilities = zip(
            *(member.class_probabilities(arrays) for member in self.members), strict=True
        )
        return _mean_in_log_odds(scores), sum(probabilities) / len(self.members)

    def detection_score(self, arrays: Episodes) -> np.ndarray:
        """``(E, T)`` the score of :meth:`output` alone, each member's from its
        ``detection_score`` where it has that cheaper one."""
        if not self._fitted:
            raise RuntimeError("EnsembleIsolator.detection_score before fit")
        return _mean_in_log_odds(
            detection_score(member, arrays)
            if hasattr(member, "detection_score")
            else member.class_probabilities(arrays)[0]
            for member in self.members
        )

    def output(self, arrays: Episodes) -> IsolatorOutput:
        """Per sample, the mean score, the most probable class and its magnitude."""
        return probability_output(self, arrays)


def _mean_in_log_odds(scores: Iterable[np.ndarray]) -> np.ndarray:
    """The scores' mean in log-odds, back to [0, 1] (each clipped to ``[floor, 1 - floor]``)."""
    log_odds = [
        logit(np.clip(np.asarray(s, dtype=np.float64), PROBABILITY_FLOOR, 1 - PROBABILITY_FLOOR))
        for s in scores
    ]
    return expit(sum(log_odds) / len(log_odds))
