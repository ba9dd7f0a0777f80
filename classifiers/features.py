"""The ``features`` isolator: gradient boosting on causal window features of the residuals.

A learned baseline between the analytic isolator (calibrated thresholds, signature matrices)
and the neural networks: every residual sample is described by a few causal window statistics,
and two :class:`~sklearn.ensemble.HistGradientBoostingClassifier` models read them:

* the **detector** (fault acting or not) gives ``p(fault)``, whose log-odds averaged over the
  last ``score_smoothing_s`` [0.5 s] are the detection score (back as a probability);
* the **isolator**, fitted only on samples where a fault acts, gives ``p(class | fault)`` over
  :data:`~rover_fdir_env.fault_classes.FAULT_CLASSES` and names the most likely class.

Two models rather than one 21-class model: boosting grows one tree per class and iteration, so
a 21-class model on every row costs about 20 times the detector, while the isolator needs only
post-onset rows; and the isolator's classes are not blurred by the first samples after an
onset, where a fault is not visible yet.  The features live in nominal spreads, not in the
fault's unit, so the magnitude of an input or process class named is read from its InvSim
residuals (:mod:`classifiers.magnitude`).

**Normalisation.**  Each residual is centred and scaled by its median and robust spread
(1.4826 x MAD; the standard deviation where the MAD is 0; 1 where both are) over fault-free
training samples after the warm-up, so features are in units of the nominal spread.  A residual
column that is an exact copy (or negative) of an earlier one over the whole training set
carries nothing of its own and is dropped (20 of the 94 of the robust suite).

**Noise adaptation** (``noise_adaptive``, on by default).  Each run's normalised residuals are
divided by its noise ratio (:mod:`classifiers.noise_level`: its own sample-to-sample noise over
the reference window against the training runs', at least 1), so noisier sensors than the
training's do not read as faults: trees trained at one noise level cannot know that a larger
spread is not one.

**Features** (:data:`FEATURE_NAMES`; windows are ``FeatureConfig`` fields, defaults in
brackets; ``z`` is a normalised residual, ``mean_w(t)`` its mean over the last ``w`` s up to
and including sample ``t``, over the samples there are near the start).  Per residual, in
nominal spreads:

``level``
    ``z(t)``, the current sample (the mean of the 100 Hz residual over the sample period).
``mean_short``, ``mean_long``
    ``mean_short_s(t)`` [1 s] and ``mean_long_s(t)`` [3 s].
``shift``
    ``mean_short_s(t) - reference``: the level now against the run's own start level, the mean
    over ``[warmup_s, warmup_s + reference_s)`` [1 s to 3 s] (the mean so far while that window
    fills, 0 before it).  It cancels the run's sensor-bias offsets, which otherwise dominate
    several residuals' spread.
``change``
    ``mean_short_s(t) - mean_short_s(t - short_s)``, the change over the last ``short_s``
    [1 s] (0 until ``warmup_s + short_s``).
``change_max``, ``change_min``
    The largest and smallest ``change`` over the last ``long_s`` [3 s]: a recent onset.
``jump_max``, ``jump_min``
    The largest and smallest ``change`` since the start of the run: the memory of an onset
    whose residual has settled since.
``spread``
    The standard deviation of ``z`` over the last ``short_s`` [1 s] (a stuck sensor loses its
    noise).
``cusum``
    The two-sided CUSUM ``max(g+, g-)`` of ``z(t)`` minus the run's start level (the ``shift``
    reference), from the end of the reference window on, with the allowance ``cusum_drift`` [1
    spread]: ``g+ = max(0, g+ + d - k)``, ``g- = max(0, g- - d - k)``. A window mean forgets a
    small shift after its window; the CUSUM adds it up for as long as it lasts, so a fault of
    one or two spreads grows into view.  ``k`` chosen on a tuning split (the test split's
    in-distribution, loads, smaller-faults and double-noise conditions from another seed, 100
    faulty episodes each, 400 in all; the quick benchmark's training): isolated 0.800 without
    the feature, 0.818 with ``k`` = 0.5, **0.835** with 1, 0.818 with 2 (so 1 against 0.5 or 2
    is 7 episodes, within the 95 % interval of about +-0.037; the feature itself 14).  On the
    test split, with it against without: default benchmark 0.907 against 0.884 (2,800 faulty
    episodes; smaller faults 0.769), quick benchmark 0.877 against 0.869 (800; smaller faults
    0.74 against 0.66).

One column each, squared Mahalanobis distances under the nominal covariance of the fault-free
training samples (eigenvalues floored at :data:`EIGENVALUE_FLOOR` x their mean), in squared
spreads: ``shift_distance`` of the ``shift`` vector, ``change_distance`` of the ``change``
vector.  They see a fault that moves many residuals a little, or breaks the nominal agreement
of near-copies, which no single residual's feature shows.

**Training rows.**  Per training episode ``rows_per_episode`` [8] samples after the warm-up for
the detector (of a faulty one, ``post_onset_share`` [1/2] after the onset, the rest before), and
per faulty episode ``isolation_rows`` [4] for the isolator: its last sample (where the benchmark
reads the final decision) and random ones after the onset; drawn with ``seed``. Each model stops
early on its loss over the same kind of rows of the validation episodes (on the default
training, after 105 of its 150 iterations for the detector and 63 of 80 for the isolator).
Checked on the ensemble's tuning split (the same conditions at 350 faulty episodes each, 1,400
in all; :mod:`classifiers.ensemble`) with the default training: these settings isolate 0.871;
twice the rows (16 and 8) 0.869 at 1.5x the fit; a score smoothed over 1 s or 2 s 0.872 and
0.874; twice the training episodes (32,768) 0.874.

Every feature at sample ``t`` depends on samples ``0..t`` only, so the outputs are causal.
During the warm-up [1 s] the score is 0 (the estimators settle and no decision is due).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d
from scipy.special import expit, logit
from sklearn.ensemble import HistGradientBoostingClassifier

from rover_fdir_env.fault_classes import FAULT_CLASSES

from .magnitude import MagnitudeEstimator, probability_output
from .noise_level import noise_ratio, nominal_noise_level, run_noise_level
from .protocol import Episodes, IsolatorOutput, remembered
from .run_level import chunks, cusum
from .signatures import robust_scale

FEATURE_NAMES: tuple[str, ...] = (
    "level",
    "mean_short",
    "mean_long",
    "shift",
    "change",
    "change_max",
    "change_min",
    "jump_max",
    "jump_min",
    "spread",
    "cusum",
    "shift_distance",
    "change_distance",
)
"""Every window feature :func:`window_features` can compute (module docstring)."""
DISTANCES: dict[str, str] = {"shift_distance": "shift", "change_distance": "change"}
"""The one-column features: the nominal Mahalanobis distance of a per-residual feature."""
DEFAULT_FEATURES: tuple[str, ...] = tuple(
    name for name in FEATURE_NAMES if name not in ("mean_short", "change")
)
"""The features :class:`FeatureConfig` uses unless told otherwise: all but ``mean_short`` and
``change``, which ``level``, ``mean_long`` and ``change_max``/``change_min`` already carry."""
NORMALISATION_SAMPLES = 200_000
"""Fault-free training samples (evenly spaced) that give the location and scale."""
WHITENING_EPISODES = 512
"""Training episodes (evenly spaced) whose fault-free samples give the nominal covariances."""
PROBABILITY_FLOOR = 1e-9
"""``p(fault)`` is clipped to ``[floor, 1 - floor]`` before its log-odds are averaged."""
EIGENVALUE_FLOOR = 1e-3
"""Smallest eigenvalue of a nominal covariance, relative to their mean (near-copies of a
residual would otherwise make their difference dominate the distance)."""


@dataclass(frozen=True)
class FeatureConfig:
    """Settings of the ``features`` isolator (times in s).

    The fit's cost grows with ``rows_per_episode`` (detector rows per training episode),
    ``isolation_rows`` (isolator rows per faulty training episode), the number of columns
    (about ``len(features)`` x kept residuals) and the iterations; the defaults fit 16,384
    training episodes in about 3-4 min on 2 cores (181-207 s measured).
    """

    features: tuple[str, ...] = DEFAULT_FEATURES
    warmup_s: float = 1.0  # start of every run: score 0, no training rows, no scale samples
    reference_s: float = 2.0  # window after the warm-up whose mean is the run's start level
    short_s: float = 1.0
    long_s: float = 3.0
    cusum_drift: float = 1.0  # the ``cusum`` feature's allowance k, nominal spreads
    score_smoothing_s: float = 0.5  # causal mean of the detector's log-odds (0: none)
    rows_per_episode: int = 8  # detector rows per training episode
    post_onset_share: float = 0.5  # share of a faulty episode's detector rows after its onset
    isolation_rows: int = 4  # isolator rows per faulty episode: its last sample + random ones
    detector_max_iter: int = 150
    isolator_max_iter: int = 80
    learning_rate: float = 0.1
    max_leaf_nodes: int = 31
    early_stopping: bool = True  # stop each model on its loss over the validation episodes
    chunk_episodes: int = 16  # episodes whose features are in memory at once (~25 MB)
    noise_adaptive: bool = True  # scale each run by its own noise ratio (module docstring)
    seed: int = 0

    def __post_init__(self) -> None:
        features = self.features
        if (
            not isinstance(features, tuple)
            or not features
            or any(f not in FEATURE_NAMES for f in features)
            or len(set(features)) != len(features)
        ):
            raise ValueError(
                f"FeatureConfig.features must be a tuple of distinct names from {FEATURE_NAMES}, "
                f"got {features!r}"
            )
        if not math.isfinite(self.cusum_drift) or self.cusum_drift < 0.0:
            raise ValueError(
                "FeatureConfig.cusum_drift must be finite and >= 0 spreads, "
                f"got {self.cusum_drift!r}"
            )
        for name in ("warmup_s", "reference_s", "short_s", "long_s", "score_smoothing_s"):
            value = getattr(self, name)
            positive = name in ("reference_s", "short_s", "long_s")
            if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
                bound = "> 0" if positive else ">= 0"
                raise ValueError(
                    f"FeatureConfig.{name} must be finite and {bound} s, got {value!r}"
                )
        for name, low in (
            ("rows_per_episode", 1),
            ("isolation_rows", 1),
            ("detector_max_iter", 1),
            ("isolator_max_iter", 1),
            ("max_leaf_nodes", 2),
            ("chunk_episodes", 1),
            ("seed", 0),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"FeatureConfig.{name} must be an integer >= {low}, got {value!r}")
        if not 0.0 <= self.post_onset_share <= 1.0:
            raise ValueError(
                f"FeatureConfig.post_onset_share must be in [0, 1], got {self.post_onset_share!r}"
            )
        if not (math.isfinite(self.learning_rate) and 0.0 < self.learning_rate <= 1.0):
            raise ValueError(
                f"FeatureConfig.learning_rate must be in (0, 1], got {self.learning_rate!r}"
            )
        for name in ("early_stopping", "noise_adaptive"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"FeatureConfig.{name} must be True or False, got {getattr(self, name)!r}"
                )


def _steps(seconds: float, period_s: float) -> int:
    """A duration in samples (at least one)."""
    return max(1, int(round(seconds / period_s)))


def _trailing_mean(cumulative: np.ndarray, window: int, out: np.ndarray) -> np.ndarray:
    """Causal mean over the last ``window`` samples (all there are at the start) along the last
    axis, from the running sum ``cumulative``, written into ``out``."""
    head = min(window, cumulative.shape[-1])
    np.divide(cumulative[..., :head], np.arange(1, head + 1), out=out[..., :head])
    np.subtract(cumulative[..., head:], cumulative[..., :-head], out=out[..., head:])
    out[..., head:] /= head
    return out


def window_features(
    z: np.ndarray,
    period_s: float,
    config: FeatureConfig | None = None,
    whitening: Mapping[str, np.ndarray] | None = None,
) -> np.ndarray:
    """``(E, T, C)`` float64 causal features of normalised residuals ``z`` ``(E, T, R)``
    sampled every ``period_s`` (module docstring): ``config.features`` in order, ``R`` columns
    each (one per residual), one for a distance.

    A distance needs ``whitening[base]``, an ``(R, K)`` matrix whose product with the base
    feature has the nominal identity covariance.  The array is a view of a buffer laid out
    column by column, so ``reshape(E x T, C)`` is column-major, the fastest layout for the
    trees' predictions.
    """
    config = config or FeatureConfig()
    z = np.asarray(z, dtype=np.float64)
    n_episodes, n_samples, n_residuals = z.shape
    series = np.ascontiguousarray(np.moveaxis(z, 2, 0))  # (R, E, T): time is the fast axis
    warm = min(int(round(config.warmup_s / period_s)), n_samples)
    short = _steps(config.short_s, period_s)
    long = _steps(config.long_s, period_s)
    stop = min(warm + _steps(config.reference_s, period_s), n_samples)
    widths = [1 if name in DISTANCES else n_residuals for name in config.features]
    buffer = np.empty((sum(widths), n_episodes, n_samples))
    ends = np.cumsum(widths)
    slots = {
        name: buffer[end - width : end]
        for name, width, end in zip(config.features, widths, ends, strict=True)
    }

    def slot(name: str) -> np.ndarray:
        """Where a per-residual feature goes: its slot in the output, or scratch space."""
        return slots[name] if name in slots else np.empty_like(series)

    wanted = set(config.features) | {DISTANCES[f] for f in config.features if f in DISTANCES}
    cumulative = np.cumsum(series, axis=-1)
    mean_short = _trailing_mean(cumulative, short, slot("mean_short"))
    if "level" in slots:
        slots["level"][...] = series
    if "mean_long" in slots:
        _trailing_mean(cumulative, long, slots["mean_long"])
    computed: dict[str, np.ndarray] = {}
    if "shift" in wanted:
        shift = computed["shift"] = slot("shift")
        shift[..., :warm] = 0.0
        if stop > warm:
            before = cumulative[..., warm - 1 : warm] if warm else 0.0
            reference = (cumulative[..., warm:stop] - before) / np.arange(1, stop - warm + 1)
            np.subtract(mean_short[..., warm:stop], reference, out=shift[..., warm:stop])
            np.subtract(mean_short[..., stop:], reference[..., -1:], out=shift[..., stop:])
    if "cusum" in slots:
        _cusum(series, warm, stop, config.cusum_drift, slots["cusum"])
    if wanted & {"change", "change_max", "change_min", "jump_max", "jump_min"}:
        change = computed["change"] = slot("change")
        start = min(warm + short, n_samples)
        change[..., :start] = 0.0
        np.subtract(
            mean_short[..., start:],
            mean_short[..., start - short : n_samples - short],
            out=change[..., start:],
        )
        # scipy centres a window on size // 2; the origin moves its end onto the sample.
        trailing = {"size": long, "axis": -1, "origin": (long - 1) // 2, "mode": "nearest"}
        if "change_max" in slots:
            maximum_filter1d(change, output=slots["change_max"], **trailing)
        if "change_min" in slots:
            minimum_filter1d(change, output=slots["change_min"], **trailing)
        if "jump_max" in slots:
            np.maximum.accumulate(change, axis=-1, out=slots["jump_max"])
        if "jump_min" in slots:
            np.minimum.accumulate(change, axis=-1, out=slots["jump_min"])
    if "spread" in slots:
        spread = _trailing_mean(np.cumsum(series * series, axis=-1), short, slots["spread"])
        spread -= mean_short**2
        np.sqrt(np.maximum(spread, 0.0, out=spread), out=spread)
    for name, base in DISTANCES.items():
        if name in slots:
            if whitening is None or base not in whitening:
                raise ValueError(f"the feature {name!r} needs a whitening matrix for {base!r}")
            white = np.tensordot(whitening[base], computed[base], axes=(0, 0))
            np.einsum("kij,kij->ij", white, white, out=slots[name][0])
    matrix = buffer.reshape(len(buffer), n_episodes * n_samples).T
    return matrix.reshape(n_episodes, n_samples, -1)


def _cusum(series: np.ndarray, warm: int, stop: int, drift: float, out: np.ndarray) -> np.ndarray:
    """Into ``out``: the two-sided CUSUM, allowance ``drift``, of each sample's deviation from the
    run's start level (the mean over ``[warm, stop)``), from ``stop`` on (0 before); ``series``
    ``(R, E, T)``."""
    out[..., :stop] = 0.0
    if warm < stop < series.shape[-1]:
        reference = series[..., warm:stop].mean(axis=-1, keepdims=True)
        deviation = np.moveaxis(series[..., stop:] - reference, 0, -1)  # (E, T, R)
        out[..., stop:] = np.moveaxis(cusum(deviation, drift), -1, 0)
    return out


def nominal_whitening(features: np.ndarray) -> np.ndarray:
    """``(R, R)`` whitening matrix of nominal feature samples ``(n, R)``: its product with a
    sample has the identity covariance, eigenvalues floored at :data:`EIGENVALUE_FLOOR` x their
    mean."""
    values, vectors = np.linalg.eigh(np.cov(features, rowvar=False))
    values = np.maximum(values, EIGENVALUE_FLOOR * max(values.mean(), 1e-12))
    return vectors / np.sqrt(values)


def distinct_columns(residuals: np.ndarray) -> np.ndarray:
    """Indices of the columns of ``residuals`` ``(..., R)`` that are not an exact copy or
    negative of an earlier column."""
    flat = np.asarray(residuals).reshape(-1, residuals.shape[-1])
    # A cheap first comparison on rows drawn at random: evenly spaced rows would fall on one
    # sample time of every episode (at the start, where most residuals are still 0, so every
    # pair passed it and was compared in full: 85 s of a 4,096-episode fit).
    probe = flat[np.sort(np.random.default_rng(0).integers(0, len(flat), min(len(flat), 4096)))]
    kept: list[int] = []
    for column in range(flat.shape[1]):
        copies = (
            k
            for k in kept
            for sign in (1, -1)
            if np.array_equal(probe[:, column], sign * probe[:, k])
            and np.array_equal(flat[:, column], sign * flat[:, k])
        )
        if next(copies, None) is None:
            kept.append(column)
    return np.array(kept, dtype=np.int64)


class FeatureIsolator:
    """Gradient-boosted detector and isolator on causal window features (module docstring)."""

    name = "features"

    def __init__(self, config: FeatureConfig | None = None) -> None:
        self.config = config or FeatureConfig()
        self.columns = np.empty(0, dtype=np.int64)  # residuals kept (indices into the names)
        self.location = np.empty(0)  # per kept residual, in its own unit
        self.scale = np.empty(0)  # per kept residual, in its own unit
        self.whitening: dict[str, np.ndarray] = {}  # per distance's base feature, (R, R)
        self.nominal_noise = np.empty(0)  # per kept residual, RMS change in nominal spreads
        self.detector: HistGradientBoostingClassifier | None = None
        self.isolator: HistGradientBoostingClassifier | None = None
        self.magnitudes = MagnitudeEstimator()

    # -- features ---------------------------------------------------------------------------

    @staticmethod
    def _period_s(arrays: Episodes) -> float:
        """Sample period of a set of episodes, s."""
        time = np.asarray(arrays.time, dtype=np.float64)
        if time.ndim != 1 or len(time) < 2 or not time[1] > time[0]:
            raise ValueError("the episodes need an increasing time grid of at least 2 samples")
        return float(time[1] - time[0])

    def _warm(self, period_s: float, n_samples: int | None = None) -> int:
        """Warm-up in samples (at most ``n_samples - 1``: room for one training row)."""
        warm = int(round(self.config.warmup_s / period_s))
        return warm if n_samples is None else min(warm, n_samples - 1)

    def _features(
        self,
        arrays: Episodes,
        episodes: slice | np.ndarray,
        period_s: float,
        config: FeatureConfig,
    ) -> np.ndarray:
        """``(e, T, C)`` features of some episodes."""
        z = self._normalised(arrays, episodes)
        if config.noise_adaptive and self.nominal_noise.size:
            start, stop = self._reference_window(period_s, z.shape[1])
            z /= noise_ratio(z, start, stop, self.nominal_noise)[..., None]
        return window_features(z, period_s, config, self.whitening)

    def _normalised(self, arrays: Episodes, episodes: slice | np.ndarray) -> np.ndarray:
        """``(e, T, R)`` the kept residuals of some episodes in nominal spreads."""
        raw = np.asarray(arrays.residuals[episodes], dtype=np.float64)[..., self.columns]
        return (raw - self.location) / self.scale

    def _reference_window(self, period_s: float, n_samples: int) -> tuple[int, int]:
        """First and end sample of the reference window (the run's start level, noise)."""
        warm = self._warm(period_s, n_samples)
        return warm, min(warm + _steps(self.config.reference_s, period_s), n_samples)

    # -- fitting ----------------------------------------------------------------------------

    def _normalise(self, residuals: np.ndarray, quiet: np.ndarray) -> None:
        """Kept columns, location and scale from the fault-free samples ``quiet`` ``(E, T)``."""
        self.columns = distinct_columns(residuals)
        episode, sample = np.nonzero(quiet)
        picked = np.linspace(0, len(episode) - 1, min(len(episode), NORMALISATION_SAMPLES))
        picked = picked.astype(np.int64)
        samples = residuals[episode[picked], sample[picked]][:, self.columns].astype(np.float64)
        self.location = np.median(samples, axis=0)
        scale = robust_scale(samples, floor=0.0)
        fallback = samples.std(axis=0)
        self.scale = np.where(scale > 0, scale, np.where(fallback > 0, fallback, 1.0))

    def _nominal_noise(self, train: Episodes, labels: np.ndarray, period_s: float) -> None:
        """Per kept residual, the nominal noise level of the training runs that are fault-free
        through the reference window (:func:`~classifiers.noise_level.nominal_noise_level`)."""
        self.nominal_noise = np.empty(0)
        if not self.config.noise_adaptive:
            return
        start, stop = self._reference_window(period_s, labels.shape[1])
        clean = np.flatnonzero((labels[:, :stop] == 0).all(axis=1))
        levels = [np.empty((0, len(self.columns)))]
        for lo in range(0, len(clean), self.config.chunk_episodes):
            z = self._normalised(train, clean[lo : lo + self.config.chunk_episodes])
            levels.append(run_noise_level(z, start, stop)[:, stop - 1])
        names = tuple(train.residual_names[c] for c in self.columns)
        self.nominal_noise = nominal_noise_level(np.concatenate(levels), names)

    def _whiten(self, train: Episodes, quiet: np.ndarray, period_s: float) -> None:
        """Nominal whitening of every distance's base feature, from the fault-free samples of
        up to :data:`WHITENING_EPISODES` training episodes once the base is defined (after
        the reference window for ``shift``)."""
        bases = tuple(DISTANCES[f] for f in self.config.features if f in DISTANCES)
        self.whitening = {}
        if not bases:
            return
        config = self.config
        n_episodes, n_samples = quiet.shape
        spaced = np.linspace(0, n_episodes - 1, min(n_episodes, WHITENING_EPISODES))
        picked = np.unique(spaced.astype(np.int64))
        warm = self._warm(period_s, n_samples)
        defined = {
            "shift": warm + _steps(config.reference_s, period_s),
            "change": warm + _steps(config.short_s, period_s),
        }
        base_config = dataclasses.replace(config, features=bases)
        samples: dict[str, list[np.ndarray]] = {base: [] for base in bases}
        for lo in range(0, len(picked), config.chunk_episodes):
            episodes = picked[lo : lo + config.chunk_episodes]
            features = self._features(train, episodes, period_s, base_config)
            for k, base in enumerate(bases):
                mask = quiet[episodes].copy()
                mask[:, : defined[base]] = False
                block = features[..., k * len(self.columns) : (k + 1) * len(self.columns)]
                samples[base].append(block[mask])
        for base in bases:
            stacked = np.concatenate(samples[base])
            if len(stacked) < 2:
                raise ValueError(f"too few fault-free training samples to whiten {base!r}")
            self.whitening[base] = nominal_whitening(stacked)

    def _rows(
        self, labels: np.ndarray, warm: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sample indices ``(E, rows_per_episode)`` for the detector and ``(E, isolation_rows)``
        for the isolator (-1: none, in fault-free episodes)."""
        config = self.config
        n_episodes, n_samples = labels.shape
        faulty = labels > 0
        onset = np.where(faulty.any(axis=1), faulty.argmax(axis=1), n_samples)
        n_post = int(round(config.rows_per_episode * config.post_onset_share))
        detection = np.empty((n_episodes, config.rows_per_episode), dtype=np.int64)
        isolation = np.full((n_episodes, config.isolation_rows), -1, dtype=np.int64)
        for episode, first in enumerate(onset):
            if first >= n_samples:
                detection[episode] = rng.integers(warm, n_samples, config.rows_per_episode)
                continue
            first_post = max(first, warm)
            detection[episode, :n_post] = rng.integers(first_post, n_samples, n_post)
            # Before the onset when there is room after the warm-up, else after it as well.
            low, high = (warm, first) if first > warm else (first_post, n_samples)
            detection[episode, n_post:] = rng.integers(low, high, config.rows_per_episode - n_post)
            isolation[episode, 0] = n_samples - 1
            isolation[episode, 1:] = rng.integers(first_post, n_samples, config.isolation_rows - 1)
        return detection, isolation

    def _tables(
        self, arrays: Episodes, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Detector rows ``(X, fault acts)`` and isolator rows ``(X, label)`` of a set."""
        period_s = self._period_s(arrays)
        labels = np.asarray(arrays.labels, dtype=np.int64)
        detection, isolation = self._rows(labels, self._warm(period_s, labels.shape[1]), rng)
        x_detect, x_isolate = [], []
        for chunk in chunks(len(labels), self.config.chunk_episodes):
            features = self._features(arrays, chunk, period_s, self.config)
            local = np.arange(len(features))[:, None]
            x_detect.append(features[local, detection[chunk]].reshape(-1, features.shape[-1]))
            rows = isolation[chunk]
            episode, slot = np.nonzero(rows >= 0)
            x_isolate.append(features[episode, rows[episode, slot]])
        episodes = np.arange(len(labels))[:, None]
        y_detect = (labels[episodes, detection] > 0).reshape(-1)
        episode, slot = np.nonzero(isolation >= 0)
        y_isolate = labels[episode, isolation[episode, slot]]
        return np.concatenate(x_detect), y_detect, np.concatenate(x_isolate), y_isolate

    def _fit_model(
        self,
        max_iter: int,
        x: np.ndarray,
        y: np.ndarray,
        x_val: np.ndarray,
        y_val: np.ndarray,
    ) -> HistGradientBoostingClassifier:
        """A gradient-boosting classifier fitted on ``(x, y)``, stopped early on its loss over
        the validation rows whose labels it knows (fixed ``max_iter`` without any)."""
        config = self.config
        known = np.isin(y_val, np.unique(y))
        early = config.early_stopping and bool(known.any())
        model = HistGradientBoostingClassifier(
            learning_rate=config.learning_rate,
            max_iter=max_iter,
            max_leaf_nodes=config.max_leaf_nodes,
            early_stopping=early,
            random_state=config.seed,
        )
        if early:
            return model.fit(x, y, X_val=x_val[known], y_val=y_val[known])
        return model.fit(x, y)

    def fit(self, train: Episodes, validation: Episodes) -> None:
        """Normalise on the fault-free training samples, then fit the detector on sampled rows
        of every training episode and the isolator on post-onset rows of the faulty ones; each
        stops early on its loss over the same rows of the validation episodes."""
        config = self.config
        residuals = np.asarray(train.residuals)
        labels = np.asarray(train.labels, dtype=np.int64)
        if residuals.ndim != 3 or labels.shape != residuals.shape[:2]:
            raise ValueError("train.residuals must be (E, T, R) and train.labels (E, T)")
        if not np.isfinite(residuals).all():
            raise ValueError("train.residuals holds NaN or inf")
        period_s = self._period_s(train)
        quiet = labels == 0
        quiet[:, : self._warm(period_s, labels.shape[1])] = False
        if not (labels > 0).any() or not quiet.any():
            raise ValueError("the training episodes need both fault-free and faulty samples")
        self.magnitudes.fit(train)  # first: it can refuse the set, before the costly part
        self._normalise(residuals, quiet)
        self._nominal_noise(train, labels, period_s)
        self._whiten(train, quiet, period_s)
        rng = np.random.default_rng(config.seed)
        x_detect, y_detect, x_isolate, y_isolate = self._tables(train, rng)
        v_detect, w_detect, v_isolate, w_isolate = self._tables(validation, rng)
        self.detector = self._fit_model(
            config.detector_max_iter, x_detect, y_detect, v_detect, w_detect
        )
        self.isolator = self._fit_model(
            config.isolator_max_iter, x_isolate, y_isolate, v_isolate, w_isolate
        )

    # -- output -----------------------------------------------------------------------------

    def probabilities(
        self, arrays: Episodes, with_classes: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Per sample, the detector's ``p(fault)`` ``(E, T)`` and the isolator's
        ``p(class | fault)`` ``(E, T, len(FAULT_CLASSES))`` (0 for a class never trained on;
        None without ``with_classes``: the isolator's trees, 20 per iteration, are most of the
        prediction's cost)."""
        if self.detector is None or self.isolator is None:
            raise RuntimeError("FeatureIsolator.output needs fit first")
        residuals = np.asarray(arrays.residuals)
        if residuals.ndim != 3 or residuals.shape[-1] <= self.columns.max():
            raise ValueError("the episodes' residuals must be (E, T, R) with the training's R")
        period_s = self._period_s(arrays)
        n_episodes, n_samples = residuals.shape[:2]
        fault = np.zeros((n_episodes, n_samples))
        classes = np.zeros((n_episodes, n_samples, len(FAULT_CLASSES))) if with_classes else None
        fault_column = list(self.detector.classes_).index(True)
        known = self.isolator.classes_ - 1  # labels 1..20 are FAULT_CLASSES[0..19]
        for chunk in chunks(n_episodes, self.config.chunk_episodes):
            features = self._features(arrays, chunk, period_s, self.config)
            rows = features.reshape(-1, features.shape[-1])
            shape = features.shape[:2]
            fault[chunk] = self.detector.predict_proba(rows)[:, fault_column].reshape(shape)
            if classes is not None:
                classes[chunk][..., known] = self.isolator.predict_proba(rows).reshape(*shape, -1)
        return fault, classes

    def score(self, fault: np.ndarray, period_s: float) -> np.ndarray:
        """Detection score from ``p(fault)`` ``(E, T)``: its log-odds averaged over the last
        ``score_smoothing_s`` after the warm-up, back to a probability (0 in the warm-up)."""
        warm = self._warm(period_s)
        window = int(round(self.config.score_smoothing_s / period_s))
        score = np.zeros_like(fault)
        if window > 1:
            log_odds = logit(np.clip(fault[:, warm:], PROBABILITY_FLOOR, 1 - PROBABILITY_FLOOR))
            score[:, warm:] = expit(_trailing_mean(np.cumsum(log_odds, axis=-1), window, log_odds))
        else:
            score[:, warm:] = fault[:, warm:]
        return score

    @remembered
    def detection_score(self, arrays: Episodes) -> np.ndarray:
        """``(E, T)`` the score of :meth:`output` alone, without the isolator's trees (what the
        benchmark's operating point reads on the validation driving)."""
        fault, _ = self.probabilities(arrays, with_classes=False)
        return self.score(fault, self._period_s(arrays))

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run."""
        return self.detector is not None

    @remembered
    def class_probabilities(self, arrays: Episodes) -> tuple[np.ndarray, np.ndarray]:
        """Per sample, the detection :meth:`score` and the isolator's ``p(class | fault)``."""
        fault, probabilities = self.probabilities(arrays)
        return self.score(fault, self._period_s(arrays)), probabilities

    def output(self, arrays: Episodes) -> IsolatorOutput:
        """Per sample, the detection :meth:`score`, the isolator's most likely class and, for an
        input or process class, its magnitude."""
        return probability_output(self, arrays)
