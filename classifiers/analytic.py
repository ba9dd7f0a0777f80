"""The analytic baseline: residual evaluation (thresholds, CUSUM) and signature-matrix decisions.

:class:`AnalyticIsolator` consumes plain residual arrays ``(T, R)`` and the residual names, so it
scores simulated runs and stored datasets alike.

1. **Normalisation** from fault-free calibration runs: per residual, location = median and
   scale = 1.4826 x MAD of the pooled samples after the warm-up.
2. **Run offsets.**  Sensor biases are drawn once per run, so a residual's level differs from run
   to run (gyro_x reads its bias; the IMU InvSim turns the accelerometer's into an offset of
   about bias / k in velocity and what follows from it).  The spread
   of the calibration runs' medians, ``sigma_b``, gives each residual an allowance of
   ``bias_allowance * sigma_b`` that a level may sit off zero without being a fault.
3. **Evaluation**, on ``z = (r - location) / scale``: either a fixed threshold on
   ``|EWMA(z)| - allowance`` with a persistence counter (``persistence_steps`` consecutive
   exceedances), or a two-sided CUSUM ``g+ = max(0, g+ + z - k)``, ``g- = max(0, g- - z - k)``
   with ``k = cusum_drift + allowance``.  Either statistic on a run whose offset is within the
   allowance is bounded by the same statistic, without allowance, on the de-biased run.
4. **Thresholds** for a target false-alarm rate of the whole detector, from calibration runs only:
   the de-biased statistic's maxima get Gumbel fits per residual, once over blocks of ``block_s``
   (the tail within a run) and once over whole runs (what varies between runs beyond an
   offset, such as a drift), and each residual gets ``1 / R`` of the rate (Bonferroni); a
   threshold is the larger of the two and never below the largest calibration value.
5. **Decisions** over the fault classes of :data:`~rover_fdir_env.fault_classes.FAULT_CLASSES`
   (the signature's modes are merged into them), from a ternary view of each column: a residual
   *cannot* respond to a class (0 in ``signature``), *may* respond (1 in ``signature``), or is
   *expected* to trip the calibrated detector (``response``: the empirical deviation of a
   moderate fault, converted to this detector's units, clears the residual's trip level):

   * ``column_matching`` (with exoneration): the candidates are the classes nearest the latched
     alarm pattern, counting alarms a class cannot explain plus, once ``exoneration_delay_s``
     has passed since the detection, expected residuals that stayed silent.
   * ``consistency`` (without exoneration): a class survives while every alarmed residual may
     respond to it; when none does, the minimal hitting sets of the conflicts (up to
     ``max_cardinality`` classes) are the multiple-fault diagnoses.

   Pass ``signature`` = structural OR empirical (a zero must be safe in both views, since any
   alarm there rejects) and ``response`` = the empirical matrix (only a residual the fault
   visibly moves may exonerate it).  Both rules give a diagnosis set per step (the classes of
   every minimal diagnosis) and a decision: ``no_fault`` before detection, a class once the set
   has been the same singleton for ``isolation_persistence_steps``, ``unknown`` otherwise.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.signal import lfilter
from scipy.stats import chi2

from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT

from .signatures import SignatureMatrix, robust_scale

UNKNOWN = "unknown"
STATISTICS = ("cusum", "threshold")
DECISIONS = ("column_matching", "consistency")
EULER_GAMMA = 0.5772156649015329


@dataclass(frozen=True)
class AnalyticConfig:
    """Settings of the analytic baseline (times in s; statistics in units of the robust scale)."""

    statistic: str = "threshold"
    decision: str = "column_matching"
    target_false_alarms_per_hour: float = 1.0  # whole detector, extrapolated from calibration
    dt: float = 0.01  # s, residual sample period
    warmup_s: float = 1.0  # s ignored at the start of every run (estimators settle)
    bias_allowance: float = 3.0  # run offsets tolerated, in units of the run-median spread
    smoothing_s: float = 0.05  # s, EWMA time constant before the fixed threshold
    persistence_steps: int = 10  # consecutive exceedances the fixed threshold needs
    cusum_drift: float = 1.0  # k of the CUSUM before the allowance
    block_s: float = 5.0  # s, block length of the extreme-value fit
    exoneration_delay_s: float = 2.0  # s after detection before a silent residual exonerates
    isolation_persistence_steps: int = 50  # steps a singleton must last to become a decision
    max_cardinality: int = 2  # largest multiple-fault diagnosis of the consistency rule
    latch: bool = True  # a residual that alarmed stays alarmed
    min_scale: float = 1e-9  # floor of the robust scale (exact, noise-free runs)

    def __post_init__(self) -> None:
        if self.statistic not in STATISTICS:
            raise ValueError(
                f"AnalyticConfig.statistic must be one of {STATISTICS}, got {self.statistic!r}"
            )
        if self.decision not in DECISIONS:
            raise ValueError(
                f"AnalyticConfig.decision must be one of {DECISIONS}, got {self.decision!r}"
            )
        for name in ("target_false_alarms_per_hour", "dt", "smoothing_s", "block_s", "min_scale"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"AnalyticConfig.{name} must be positive, got {value!r}")
        for name in ("warmup_s", "bias_allowance", "cusum_drift", "exoneration_delay_s"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"AnalyticConfig.{name} must be >= 0, got {value!r}")
        for name in ("persistence_steps", "isolation_persistence_steps", "max_cardinality"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"AnalyticConfig.{name} must be an integer >= 1")

    @property
    def warmup_steps(self) -> int:
        """Samples ignored at the start of a run."""
        return int(round(self.warmup_s / self.dt))


@dataclass(frozen=True)
class Diagnosis:
    """Per-step output of :meth:`AnalyticIsolator.diagnose` for one run of ``T`` steps."""

    classes: tuple[str, ...]  # the columns of ``candidates``
    score: np.ndarray  # (T,) largest statistic / threshold over the residuals (> 1: alarm)
    alarms: np.ndarray  # (T, R) bool
    detected: np.ndarray  # (T,) bool
    candidates: np.ndarray  # (T, C) bool, the diagnosis set
    decisions: np.ndarray  # (T,) str: no_fault, unknown or a class

    @property
    def detection_step(self) -> int | None:
        """First alarmed step, or None."""
        hits = np.flatnonzero(self.detected)
        return int(hits[0]) if hits.size else None


def _class_columns(
    signature: SignatureMatrix, names: Sequence[str]
) -> tuple[np.ndarray, np.ndarray | None]:
    """``(R, C)`` 0/1 columns and strengths of the classes, rows in the order of ``names``."""
    merged = signature.merged().for_residuals(names)
    missing = set(FAULT_CLASSES) - set(merged.modes)
    if missing:
        raise ValueError(f"the signature lacks the classes {sorted(missing)}")
    columns = [merged.modes.index(c) for c in FAULT_CLASSES]
    strength = None if merged.strength is None else merged.strength[:, columns]
    return merged.matrix[:, columns].astype(bool), strength


def _gumbel_quantile(maxima: np.ndarray, p_exceed: float) -> np.ndarray:
    """Level a Gumbel fit (by moments) of ``maxima`` ``(n, R)`` exceeds with probability
    ``p_exceed``."""
    beta = np.sqrt(6.0) / math.pi * maxima.std(axis=0)
    mu = maxima.mean(axis=0) - EULER_GAMMA * beta
    return mu - beta * math.log(-math.log1p(-min(p_exceed, 0.5)))


def _offset_spread(offsets: np.ndarray) -> np.ndarray:
    """Spread of the runs' offsets ``(n_runs, R)``: their standard deviation, raised to its 95 %
    upper confidence bound (chi-square, n - 1 degrees of freedom) since a few runs are few draws
    of the sensor biases."""
    n = len(offsets)
    if n < 2:
        return np.zeros(offsets.shape[1])
    return offsets.std(axis=0, ddof=1) * math.sqrt((n - 1) / chi2.ppf(0.05, n - 1))


class AnalyticIsolator:
    """Residual evaluation and signature-matrix isolation, calibrated on fault-free runs.

    ``signature``: which residuals may respond to each mode (0/1); ``response``: an empirical
    matrix with ``strength`` and ``scale`` saying how far a moderate fault moves each residual
    (default: every possible response is expected).
    """

    def __init__(
        self,
        signature: SignatureMatrix,
        config: AnalyticConfig | None = None,
        response: SignatureMatrix | None = None,
    ) -> None:
        self.config = config or AnalyticConfig()
        if response is not None and (response.strength is None or response.scale is None):
            raise ValueError(
                "AnalyticIsolator.response needs an empirical matrix with strength and scale"
            )
        self.signature = signature
        self.response = response
        self.names: tuple[str, ...] = ()
        self.location = self.scale = self.allowance = self.thresholds = np.empty(0)
        self.may = np.empty((0, 0), dtype=bool)

    # -- calibration ------------------------------------------------------------------------

    def fit(
        self, nominal_residuals: Sequence[np.ndarray], names: Sequence[str]
    ) -> AnalyticIsolator:
        """Calibrate location, scale, allowances and thresholds on fault-free runs ``(T_n, R)``."""
        names = tuple(names)
        runs = [np.asarray(r, dtype=np.float64) for r in nominal_residuals]
        if not runs or any(r.ndim != 2 or r.shape[1] != len(names) for r in runs):
            raise ValueError(f"fit needs a list of (T, {len(names)}) residual arrays")
        warm = self.config.warmup_steps
        if any(len(r) <= warm for r in runs):
            raise ValueError("every calibration run must be longer than the warm-up")
        samples = np.concatenate([r[warm:] for r in runs])
        if not np.all(np.isfinite(samples)):
            raise ValueError("calibration residuals must be finite")
        self.names = names
        self.location = np.median(samples, axis=0)
        self.scale = robust_scale(samples, floor=self.config.min_scale)
        z_runs = [self.normalise(r) for r in runs]
        offsets = np.array([np.median(z[warm:], axis=0) for z in z_runs])
        self.allowance = self.config.bias_allowance * _offset_spread(offsets)
        block = max(1, int(round(self.config.block_s / self.config.dt)))
        block_maxima, run_maxima, run_steps = [], [], []
        for z, offset in zip(z_runs, offsets, strict=True):
            stat = self._statistic(z - offset, np.zeros(len(names)))[warm:]
            n_blocks = len(stat) // block
            block_maxima.append(stat[: n_blocks * block].reshape(n_blocks, block, -1).max(axis=1))
            run_maxima.append(stat.max(axis=0))
            run_steps.append(len(stat))
        block_maxima = np.concatenate(block_maxima)
        if len(block_maxima) < 2 or len(runs) < 2:
            raise ValueError("calibration needs two runs and two blocks of block_s")
        rate = self.config.target_false_alarms_per_hour / len(names)  # per residual, per hour
        hours = self.config.dt / 3600.0
        self.thresholds = np.maximum.reduce(
            [
                _gumbel_quantile(block_maxima, rate * block * hours),
                _gumbel_quantile(np.array(run_maxima), rate * np.mean(run_steps) * hours),
                block_maxima.max(axis=0),
                np.full(len(names), 1e-12),
            ]
        )
        self.may, _ = _class_columns(self.signature, self.names)
        return self

    @property
    def expected(self) -> np.ndarray:
        """``(R, C)`` residuals expected to trip the detector under each class (from
        ``response`` and the current thresholds); every possible one without ``response``."""
        if self.response is None:
            return self.may
        _, strength = _class_columns(self.response, self.names)
        scale = self.response.for_residuals(self.names).scale
        shift = strength * (scale / self.scale)[:, None]
        return self.may & (shift > self.trip_level()[:, None])

    def trip_level(self) -> np.ndarray:
        """Size of a step in ``z`` [robust-scale units] that trips each residual's detector
        within ``exoneration_delay_s``."""
        if self.config.statistic == "threshold":
            return self.allowance + self.thresholds
        steps = max(1.0, self.config.exoneration_delay_s / self.config.dt)
        return self.config.cusum_drift + self.allowance + self.thresholds / steps

    # -- evaluation -------------------------------------------------------------------------

    def normalise(self, residuals: np.ndarray) -> np.ndarray:
        """``(r - location) / scale``, zero during the warm-up (NaN -> inf: a failed estimate
        is an alarm)."""
        z = (np.asarray(residuals, dtype=np.float64) - self.location) / self.scale
        z[: self.config.warmup_steps] = 0.0
        return np.nan_to_num(z, nan=np.inf)

    def _statistic(self, z: np.ndarray, allowance: np.ndarray) -> np.ndarray:
        config = self.config
        if config.statistic == "threshold":
            alpha = 1.0 - math.exp(-config.dt / config.smoothing_s)
            smooth = np.abs(lfilter([alpha], [1.0, alpha - 1.0], z, axis=0)) - allowance
            n = config.persistence_steps
            padded = np.concatenate([np.zeros((n - 1, z.shape[1])), smooth])
            return np.maximum(sliding_window_view(padded, n, axis=0).min(axis=-1), 0.0)
        k = config.cusum_drift + allowance
        up = np.zeros(z.shape[1])
        down = np.zeros(z.shape[1])
        out = np.empty_like(z)
        for t, row in enumerate(z):
            up = np.maximum(0.0, up + row - k)
            down = np.maximum(0.0, down - row - k)
            out[t] = np.maximum(up, down)
        return out

    def statistic(self, residuals: np.ndarray) -> np.ndarray:
        """The per-residual detection statistic ``(T, R)``, compared with ``thresholds``."""
        return self._statistic(self.normalise(residuals), self.allowance)

    def detection_score(self, residuals: np.ndarray) -> np.ndarray:
        """``max_i statistic_i / threshold_i`` per step ``(T,)``: the detector alarms above 1."""
        return (self.statistic(residuals) / self.thresholds).max(axis=1)

    # -- decisions --------------------------------------------------------------------------

    def diagnose(self, residuals: np.ndarray) -> Diagnosis:
        """Alarms, diagnosis sets and decisions for one run ``(T, R)`` of residuals."""
        if not self.names:
            raise RuntimeError("call AnalyticIsolator.fit() before diagnose()")
        residuals = np.asarray(residuals, dtype=np.float64)
        if residuals.ndim != 2 or residuals.shape[1] != len(self.names):
            raise ValueError(f"diagnose needs a (T, {len(self.names)}) residual array")
        ratio = self.statistic(residuals) / self.thresholds
        alarms = ratio > 1.0
        if self.config.latch:
            alarms = np.logical_or.accumulate(alarms, axis=0)
        detected = alarms.any(axis=1)
        n_steps = len(residuals)
        candidates = np.zeros((n_steps, len(FAULT_CLASSES)), dtype=bool)
        first = np.flatnonzero(detected)
        delay = int(round(self.config.exoneration_delay_s / self.config.dt))
        exonerate_from = first[0] + delay if first.size else n_steps
        expected = self.expected
        cache: dict[tuple[bytes, bool], np.ndarray] = {}
        for t in first:
            key = (alarms[t].tobytes(), bool(t >= exonerate_from))
            if key not in cache:
                cache[key] = self._candidates(alarms[t], expected if key[1] else None)
            candidates[t] = cache[key]
        decisions = np.where(detected, UNKNOWN, NO_FAULT).astype(object)
        run_length = 0
        for t in range(n_steps):
            single = candidates[t].sum() == 1
            same = t > 0 and np.array_equal(candidates[t], candidates[t - 1])
            run_length = run_length + 1 if single and same else int(single)
            if run_length >= self.config.isolation_persistence_steps:
                decisions[t] = FAULT_CLASSES[int(np.argmax(candidates[t]))]
        return Diagnosis(
            classes=FAULT_CLASSES,
            score=ratio.max(axis=1),
            alarms=alarms,
            detected=detected,
            candidates=candidates,
            decisions=decisions.astype(str),
        )

    def _candidates(self, alarmed: np.ndarray, expected: np.ndarray | None) -> np.ndarray:
        """Diagnosis set for one alarm pattern; ``expected`` is given once exoneration applies."""
        if self.config.decision == "column_matching":
            distance = (~self.may[alarmed]).sum(axis=0)
            if expected is not None:
                distance = distance + expected[~alarmed].sum(axis=0)
            return distance == distance.min()
        consistent = self.may[alarmed].all(axis=0)
        if consistent.any():
            return consistent
        return self._hitting_set_classes(self.may[alarmed])

    def _hitting_set_classes(self, conflicts: np.ndarray) -> np.ndarray:
        """Classes in any minimal hitting set (<= max_cardinality) of the conflict rows."""
        conflicts = np.unique(conflicts, axis=0)
        found: list[tuple[int, ...]] = []
        for size in range(1, self.config.max_cardinality + 1):
            for combo in itertools.combinations(range(conflicts.shape[1]), size):
                if any(set(f) <= set(combo) for f in found):
                    continue
                if conflicts[:, list(combo)].any(axis=1).all():
                    found.append(combo)
        out = np.zeros(conflicts.shape[1], dtype=bool)
        for combo in found:
            out[list(combo)] = True
        return out
