"""The analytic baseline: a structured-residual scheme that learned methods are measured against.

:class:`AnalyticBaseline` is an isolator (``classifiers.protocol``): fitted on the training
episodes, it gives at every sample a detection score, the fault class it would name and, for
input and process faults, the fault's size.  Everything is causal (sample ``t`` reads samples
``0..t``) and vectorised over episodes.  The scheme, per residual ``i``:

1. **Deviation from the run's own level** (:class:`~classifiers.run_level.RunLevel`).  Sensor
   biases and model mismatch are drawn once per run, so each run is referred to its level
   ``L_i``, the mean of the residual over the early **reference stretch**
   ``[warmup_s, reference_end_s)``: ``d_i = r_i - w_i L_i``, with ``w_i`` in ``[0, 1]`` the
   share of the early level that persists in the later fault-free training samples.  The
   stretch must be fault-free: the datasets' faults start at 3 s or later; a fault inside it is
   partly absorbed into the level.
2. **Normalisation at the operating point.**  ``z_i = (d_i - mu_i) / sigma_i``, with ``mu_i``
   the median and ``sigma_i`` the robust spread (1.4826 x MAD) of the fault-free samples after
   the reference stretch (the rover driving, not starting off).  ``z`` is zero in the warm-up
   and bounded by ``+-z_limit`` (NaN, a failed estimate, reads as ``+z_limit``); a residual that
   never moves without a fault (the redundant encoder pairs) gets ``sigma = min_scale``.  With
   ``noise_adaptive`` (the default) each run's ``z`` is divided by its noise ratio
   (:mod:`classifiers.noise_level`: its own sample-to-sample noise over the reference stretch
   against the training runs', at least 1), so sensors noisier than the training's do not trip
   every noise-dominated residual; ``z`` is also zero at the stretch's first sample, where no
   change has been seen yet to measure the noise by.
3. **A two-sided test per residual**, in normalised units: the CUSUM
   ``g+ = max(0, g+ + z - k)``, ``g- = max(0, g- - z - k)``, statistic ``max(g+, g-)``
   (``statistic="cusum"``, ``k = cusum_drift``), or the windowed GLR of a change in mean,
   ``|sum of z over the last window_s| / sqrt(samples in it)`` (``statistic="window"``).
4. **Trips allocated jointly.**  Every residual's trip is the value its fault-free statistic
   reaches equally rarely: its ``j``-th largest over the fault-free samples of the training
   episodes, one ``j`` for all residuals.  The **detection score** is
   ``max_i statistic_i / trip_i``, and ``j`` is the largest at which that score, held for
   ``hold_samples`` samples, alarms at most ``target_false_alarms_per_hour`` times per hour of
   the training's fault-free driving.  So the score is about 1 at the target rate, and the
   benchmark's one threshold on it scales every trip together without upsetting the allocation.
5. **Isolation by the response pattern.**  The **response vector** ``x`` is ``z`` averaged over
   the last ``response_window_s``.  An additive fault moves it along a direction of its class,
   scaled by the fault's size and sign; a gain or a stuck sensor turns the direction with the
   operating point.  A class's empirical signature is the second moment ``S_c`` of its training
   response vectors scaled to unit length (taken from ``settle_s`` after the onset where the
   detection score exceeds 1, i.e. where the detector sees the fault), plus a ridge
   (``pattern_ridge``): the zero-mean Gaussian ``N(0, S_c)`` of which only the direction counts
   (the angular central Gaussian, so a fault's size and sign do not matter).  The class named is
   the most likely one, ``argmax_c -log det(S_c) / 2 - R / 2 log(x' S_c^-1 x)``: a pattern that
   moves residuals the class never moves is unlikely under it, and so is one that leaves silent
   residuals it always moves (exoneration, learned rather than assumed).  The structural
   signature (``classifiers.signatures.structural_signature``) is no mask here: it is generic
   (it misses numerical leaks and gives a residual of one sensor alone no response), and
   restricting the learned patterns to its columns named 0.74 of the detected validation faults
   right from their final response vectors, against 0.92 without; it does say which faults
   each residual must catch (:meth:`AnalyticBaseline.trip_levels`).
6. **Magnitude** of input and process faults: the InvSim residuals' deviations of the class
   named, averaged over ``response_window_s`` (:mod:`classifiers.magnitude`, which every
   built-in isolator uses); sensor classes get NaN.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from rover_fdir_env.plumbing import is_finite_number

from .magnitude import MagnitudeConfig, MagnitudeEstimator
from .noise_level import noise_ratio, nominal_noise_level, run_noise_level
from .protocol import Episodes, IsolatorOutput
from .run_level import RunLevel, chunks, cusum, sample_period, window_mean, window_sum
from .signatures import structural_signature

STATISTICS = ("cusum", "window")
PATTERN_ROWS = 8192
"""Response vectors whose class likelihoods are evaluated at once (bounds memory)."""
MAX_EXCEEDANCE = 0.05
"""Largest share of fault-free samples a trip may sit below (the allocation searches above)."""
MIN_TRIP = 1.0
"""Smallest trip, in normalised units: a residual that never moves without a fault (at
``min_scale``) trips on a deviation of its floor, not on zero."""


def _check_number(name: str, value: object, low: float, strict: bool) -> None:
    """Raise unless ``value`` is a finite number above ``low`` (``strict``) or at least it."""
    if not is_finite_number(value) or (value <= low if strict else value < low):
        bound = f"> {low:g}" if strict else f">= {low:g}"
        raise ValueError(f"AnalyticConfig.{name} must be a finite number {bound}, got {value!r}")


@dataclass(frozen=True)
class AnalyticConfig:
    """Settings of :class:`AnalyticBaseline` (times in s, statistics in normalised units).

    * ``statistic``: the per-residual two-sided test, ``"cusum"`` or ``"window"`` (windowed GLR
      of a mean change).
    * ``cusum_drift``: the CUSUM's ``k``, half the shift it is quickest for.
    * ``window_s``: the GLR's window; for either test, the time within which the step reported
      as a residual's trip level trips it (:meth:`AnalyticBaseline.trip_levels`).
    * ``warmup_s``: the start of every run, ignored (the estimators settle).
    * ``reference_end_s``: end of the fault-free reference stretch that fixes each run's level
      (``> warmup_s``; faults must start after it).
    * ``target_false_alarms_per_hour``: the joint rate the trips are allocated for.
    * ``hold_samples``: samples the score must stay at 1 or above to count as an alarm in that
      allocation (the benchmark's persistence).
    * ``response_window_s``: the average that makes the response vector and the magnitude.
    * ``settle_s``: time after a training fault's onset before its response joins its class.
    * ``pattern_ridge``: added to each class's second moment of unit response vectors, as a
      share of its trace (a direction no training fault took stays possible, if unlikely).
    * ``z_limit``: bound on ``|z|``.
    * ``min_scale``: floor of every residual's spread, in the residual's unit.
    * ``noise_adaptive``: divide each run's ``z`` by its noise ratio (module docstring, step 2).
    """

    statistic: str = "cusum"
    cusum_drift: float = 2.0
    window_s: float = 3.0
    warmup_s: float = 1.0
    reference_end_s: float = 3.0
    target_false_alarms_per_hour: float = 1.0
    hold_samples: int = 3
    response_window_s: float = 5.0
    settle_s: float = 1.0
    pattern_ridge: float = 1e-4
    z_limit: float = 1e3
    min_scale: float = 1e-9
    noise_adaptive: bool = True

    def __post_init__(self) -> None:
        if self.statistic not in STATISTICS:
            raise ValueError(
                f"AnalyticConfig.statistic must be one of {STATISTICS}, got {self.statistic!r}"
            )
        for name in (
            "window_s",
            "target_false_alarms_per_hour",
            "response_window_s",
            "pattern_ridge",
            "z_limit",
            "min_scale",
        ):
            _check_number(name, getattr(self, name), 0.0, strict=True)
        for name in ("cusum_drift", "warmup_s", "settle_s"):
            _check_number(name, getattr(self, name), 0.0, strict=False)
        _check_number("reference_end_s", self.reference_end_s, self.warmup_s, strict=True)
        if (
            isinstance(self.hold_samples, bool)
            or not isinstance(self.hold_samples, int)
            or self.hold_samples < 1
        ):
            raise ValueError(
                f"AnalyticConfig.hold_samples must be an integer >= 1, got {self.hold_samples!r}"
            )
        if not isinstance(self.noise_adaptive, bool):
            raise ValueError(
                f"AnalyticConfig.noise_adaptive must be True or False, got {self.noise_adaptive!r}"
            )


def window_glr(z: np.ndarray, n: int) -> np.ndarray:
    """Windowed GLR of a mean change ``(E, T, R)``: ``|sum of the last n samples of z|`` over
    the square root of the samples summed."""
    total, count = window_sum(z, n)
    return (np.abs(total) / np.sqrt(count)[None, :, None]).astype(z.dtype)


def _onsets(episodes: list[dict]) -> np.ndarray:
    """``(E,)`` fault onsets [s], inf for a fault-free episode."""
    return np.array([e["onset"] if e["fault_class"] != NO_FAULT else np.inf for e in episodes])


class AnalyticBaseline:
    """Structured-residual isolation: deviations from each run's level, normalised at the
    operating point, a two-sided test per residual, jointly allocated trips, and each class's
    response pattern (see the module docstring)."""

    name = "analytic"

    def __init__(self, config: AnalyticConfig | None = None) -> None:
        self.config = config or AnalyticConfig()
        self.residual_names: tuple[str, ...] = ()  # empty until fitted
        self.sample_period = 0.0  # s
        self.level = RunLevel(self.config.warmup_s, self.config.reference_end_s)  # w, mu
        self.scale = np.empty(0)  # (R,) robust spread of d, residual units
        self.nominal_noise = np.empty(0)  # (R,) RMS change of z in the reference stretch
        self.trips = np.empty(0)  # (R,) trips of the statistic, normalised units
        self.factors = np.empty((0, 0))  # (R, C * R): [L_1 ... L_C], L_c L_c' = S_c^-1
        self.log_det = np.empty(0)  # (C,) log det S_c
        self.seen = np.empty(0, dtype=bool)  # (C,) classes with a pattern (others never named)
        self.magnitudes = MagnitudeEstimator(
            MagnitudeConfig(
                self.config.warmup_s, self.config.reference_end_s, self.config.response_window_s
            )
        )
        self._trip_rows: list[dict] = []

    # -- fitting ----------------------------------------------------------------------------

    def fit(self, train: Episodes, validation: Episodes) -> None:
        """Calibrate on ``train``: its fault-free samples fix weights, locations, spreads and
        trips; its faulty episodes give each class's response pattern.  ``validation`` is not
        read: the benchmark matches its operating point there, an independent check of the
        trips."""
        config = self.config
        residuals = np.asarray(train.residuals)
        labels = np.asarray(train.labels)
        names = tuple(train.residual_names)
        if residuals.ndim != 3 or labels.shape != residuals.shape[:2]:
            raise ValueError("fit needs residuals (E, T, R) and labels (E, T)")
        if len(names) != residuals.shape[2]:
            raise ValueError("train.residual_names must name every residual column")
        time = np.asarray(train.time, dtype=np.float64)
        self.residual_names = ()
        self.sample_period = sample_period(time)
        quiet = labels == 0
        usable, later = self.level.fault_free(labels, time)
        self._fit_normalisation(residuals, time, later)
        self._fit_noise_level(residuals, time, usable, names)
        onsets = _onsets(train.episodes)
        acting = (labels > 0) & (time[None, :] >= onsets[:, None] + config.settle_s)
        statistic, response, deviation_end = self._evaluate_all(residuals, time, acting)
        self.trips = self._allocate_trips(statistic, quiet)
        detected = self._score(statistic)[acting] > 1.0
        self._fit_patterns(response, labels[acting] - 1, detected)
        self.magnitudes.fit(train)
        self._trip_rows = self._trip_level_rows(names, deviation_end, train.episodes)
        self.residual_names = names

    def _steps(self, seconds: float) -> int:
        """Samples in ``seconds`` (at least one)."""
        return max(1, int(round(seconds / self.sample_period)))

    def _fit_normalisation(
        self, residuals: np.ndarray, time: np.ndarray, later: np.ndarray
    ) -> None:
        """The run levels' weights and locations (:class:`RunLevel`), then the robust spread of
        the ``later`` fault-free samples of ``d``."""
        samples = self.level.fit(residuals, time, later)
        location = self.level.location.astype(np.float32)
        spread = 1.4826 * np.median(np.abs(samples - location[:, None]), axis=1)
        self.scale = np.maximum(np.nan_to_num(spread), self.config.min_scale)

    def _fit_noise_level(
        self, residuals: np.ndarray, time: np.ndarray, usable: np.ndarray, names: tuple[str, ...]
    ) -> None:
        """The nominal noise level of ``z`` over the training runs whose reference stretch is
        fault-free (``usable``), before any ratio divides it."""
        self.nominal_noise = np.empty(0)
        if not self.config.noise_adaptive:
            return
        start, stop = self.level.reference_bounds(time)
        rows = np.flatnonzero(usable)
        levels = [np.empty((0, residuals.shape[2]))]
        for part in chunks(len(rows)):
            z = self.level.deviation(residuals[rows[part]], time) / self.scale.astype(np.float32)
            levels.append(run_noise_level(_noise_input(z), start, stop)[:, stop - 1])
        self.nominal_noise = nominal_noise_level(np.concatenate(levels), names)

    def _normalised(self, deviation: np.ndarray, time: np.ndarray) -> np.ndarray:
        """``z`` from the deviation: zero in the warm-up, NaN -> ``+z_limit``, clipped."""
        limit = self.config.z_limit
        z = deviation / self.scale.astype(np.float32)
        if self.nominal_noise.size:
            start, stop = self.level.reference_bounds(time)
            ratio = noise_ratio(_noise_input(z), start, stop, self.nominal_noise)
            z /= ratio[..., None].astype(np.float32)
            z[:, start] = 0.0  # its noise is not measured yet: one more sample of warm-up
        z = np.nan_to_num(z, nan=limit, copy=False)
        z[:, time < self.config.warmup_s] = 0.0
        return np.clip(z, -limit, limit, out=z)

    def _statistic(self, z: np.ndarray) -> np.ndarray:
        """The per-residual test statistic ``(E, T, R)``, normalised units."""
        if self.config.statistic == "cusum":
            return cusum(z, self.config.cusum_drift)
        return window_glr(z, self._steps(self.config.window_s))

    def _score(self, statistic: np.ndarray, trips: np.ndarray | None = None) -> np.ndarray:
        """``max_i statistic_i / trip_i`` ``(E, T)``."""
        trips = (self.trips if trips is None else trips).astype(np.float32)
        score = np.empty(statistic.shape[:2])
        for part in chunks(len(statistic)):
            score[part] = (statistic[part] / trips).max(axis=2)
        return score

    def _evaluate_all(
        self, residuals: np.ndarray, time: np.ndarray, acting: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The statistic ``(E, T, R)`` (float32) of every episode, the response vectors at the
        ``acting`` samples ``(N, R)``, and the deviation averaged over the last response window
        ``(E, R)`` (residual units)."""
        statistic = np.empty(residuals.shape, dtype=np.float32)
        response = []
        deviation_end = np.empty((residuals.shape[0], residuals.shape[2]))
        n_response = self._steps(self.config.response_window_s)
        for part in chunks(len(residuals)):
            deviation = self.level.deviation(residuals[part], time)
            z = self._normalised(deviation, time)
            statistic[part] = self._statistic(z)
            response.append(window_mean(z, n_response)[acting[part]])
            deviation_end[part] = deviation[:, -n_response:].mean(axis=1)
        return statistic, np.concatenate(response), deviation_end

    def _allocate_trips(self, statistic: np.ndarray, quiet: np.ndarray) -> np.ndarray:
        """Trips at one exceedance count for every residual: the largest count at which the
        held score alarms at most at the target rate on the ``quiet`` (fault-free) samples."""
        hold = self.config.hold_samples
        values = np.ascontiguousarray(statistic[quiet].T)  # (R, N)
        n = values.shape[1]
        n_top = max(1, min(n, math.ceil(MAX_EXCEEDANCE * n)))
        values.partition(n - n_top, axis=1)
        tail = -np.sort(-values[:, -n_top:].T, axis=0)  # each residual's n_top largest, descending
        hours = quiet.sum() * self.sample_period / 3600.0
        allowed = self.config.target_false_alarms_per_hour * hours

        def trips_at(count: int) -> np.ndarray:
            """Each residual's trip with ``count`` fault-free samples at or above it."""
            top = np.nextafter(tail[0], np.inf) if count == 0 else tail[count - 1]
            return np.maximum(top, MIN_TRIP)

        def alarms(count: int) -> int:
            """Runs whose held score reaches 1 while no fault acts."""
            score = np.where(quiet, self._score(statistic, trips_at(count)), -np.inf)
            held = score[:, hold - 1 :]
            for lag in range(1, hold):
                held = np.minimum(held, score[:, hold - 1 - lag : -lag])
            return int((held >= 1.0).any(axis=1).sum())

        low, high = 0, n_top  # alarms(low) == 0: no fault-free sample reaches its trip
        if alarms(high) <= allowed:
            low = high
        while high - low > 1:
            middle = (low + high) // 2
            low, high = (middle, high) if alarms(middle) <= allowed else (low, middle)
        return trips_at(low)

    def _fit_patterns(self, vectors: np.ndarray, classes: np.ndarray, detected: np.ndarray) -> None:
        """Each class's second moment of its unit response ``vectors`` ``(N, R)`` (those the
        detector sees, or all where it sees none), kept as the precision factor and
        log-determinant of its angular Gaussian; ``classes`` ``(N,)`` index ``FAULT_CLASSES``."""
        n_residuals = vectors.shape[1]
        norms = np.linalg.norm(vectors, axis=1)
        keep = norms > 0
        vectors, classes, detected = (
            vectors[keep] / norms[keep, None],
            classes[keep],
            detected[keep],
        )
        factors = np.zeros((len(FAULT_CLASSES), n_residuals, n_residuals))
        self.log_det = np.zeros(len(FAULT_CLASSES))
        self.seen = np.zeros(len(FAULT_CLASSES), dtype=bool)
        ridge = self.config.pattern_ridge / n_residuals * np.eye(n_residuals)
        for c in range(len(FAULT_CLASSES)):
            mine = classes == c
            chosen = vectors[mine & detected] if (mine & detected).any() else vectors[mine]
            if not len(chosen):
                continue
            moment = chosen.T.astype(np.float64) @ chosen / len(chosen) + ridge
            factors[c] = np.linalg.cholesky(np.linalg.inv(moment))
            self.log_det[c] = np.linalg.slogdet(moment)[1]
            self.seen[c] = True
        if not self.seen.any():
            raise ValueError("fit needs faulty training episodes (labels > 0) beyond settle_s")
        self.factors = factors.transpose(1, 0, 2).reshape(n_residuals, -1)

    def _trip_level_rows(
        self, names: Sequence[str], deviation_end: np.ndarray, episodes: list[dict]
    ) -> list[dict]:
        """Each residual's trip level beside the smallest training step fault it must catch,
        both in its unit: among the classes whose structural column holds it and whose training
        steps move it by more than its nominal spread (median; the empirical signature's rule),
        the least deviation a class's smallest step causes there (that step's size times the
        residual's median deviation per unit of fault over the class's steps)."""
        signature = structural_signature(names).merged()
        holds = signature.matrix[:, [signature.modes.index(c) for c in FAULT_CLASSES]] > 0
        smallest = np.full((len(names), len(FAULT_CLASSES)), np.nan)
        for c, fault in enumerate(FAULT_CLASSES):
            steps = [
                k
                for k, e in enumerate(episodes)
                if e["fault_class"] == fault and e.get("profile") == "step" and e["magnitude"]
            ]
            if not steps:
                continue
            size = np.abs([episodes[k]["magnitude"] for k in steps])
            moved = np.abs(deviation_end[steps])
            responds = holds[:, c] & (np.median(moved, axis=0) > self.scale)
            per_unit = np.median(moved / size[:, None], axis=0)
            smallest[:, c] = np.where(responds, per_unit * size.min(), np.nan)
        trip_level = self._step_trip() * self.scale
        rows = []
        for i, name in enumerate(names):
            known = np.flatnonzero(np.isfinite(smallest[i]))
            least = int(known[np.argmin(smallest[i, known])]) if known.size else None
            rows.append(
                {
                    "name": name,
                    "trip_level": float(trip_level[i]),
                    "smallest_fault": None if least is None else float(smallest[i, least]),
                    "smallest_fault_class": None if least is None else FAULT_CLASSES[least],
                }
            )
        return rows

    def _step_trip(self) -> np.ndarray:
        """``(R,)`` the sustained step of ``z`` [normalised units] that brings each residual's
        statistic to its trip ``window_s`` after it starts."""
        n = self._steps(self.config.window_s)
        if self.config.statistic == "cusum":
            return self.config.cusum_drift + self.trips / n
        return self.trips / math.sqrt(n)

    # -- evaluation -------------------------------------------------------------------------

    def trip_levels(self) -> list[dict]:
        """Per residual: ``name``; ``trip_level``, the sustained step of its deviation that
        trips it within ``window_s`` at score 1 (the benchmark's threshold on the score scales
        it); ``smallest_fault``, the deviation there of the smallest training step fault it must
        catch (of the classes its structural column holds that visibly move it; None where
        none does); and that fault's ``smallest_fault_class``.  Both in the residual's unit."""
        if not self.residual_names:
            raise RuntimeError("call AnalyticBaseline.fit() before trip_levels()")
        return [dict(row) for row in self._trip_rows]

    def name_classes(self, response: np.ndarray) -> np.ndarray:
        """The most likely class (index into ``FAULT_CLASSES``) of each response vector ``x``
        ``(..., R)`` under the classes' angular Gaussians,
        ``argmax_c -log det(S_c) / 2 - R / 2 log(x' S_c^-1 x)``."""
        if not self.seen.any():
            raise RuntimeError("call AnalyticBaseline.fit() before name_classes()")
        flat = np.asarray(response, dtype=np.float32).reshape(-1, response.shape[-1])
        factors = self.factors.astype(np.float32)  # float32 names the same classes, faster
        n_residuals = flat.shape[1]
        prior = -0.5 * self.log_det
        named = np.empty(len(flat), dtype=np.int64)
        for start in range(0, len(flat), PATTERN_ROWS):
            rows = flat[start : start + PATTERN_ROWS]
            projected = (rows @ factors).reshape(len(rows), len(FAULT_CLASSES), n_residuals)
            quadratic = np.square(projected, out=projected).sum(axis=-1, dtype=np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):  # x = 0: the classes tie
                likelihood = prior - 0.5 * n_residuals * np.log(quadratic)
            likelihood[:, ~self.seen] = -np.inf
            named[start : start + PATTERN_ROWS] = np.argmax(likelihood, axis=1)
        return named.reshape(response.shape[:-1])

    def _readable(self, arrays: Episodes) -> tuple[np.ndarray, np.ndarray]:
        """The episodes' residuals and time grid, checked against the training's names and
        sample period."""
        if not self.residual_names:
            raise RuntimeError("call AnalyticBaseline.fit() before output()")
        residuals = np.asarray(arrays.residuals)
        if residuals.ndim != 3 or tuple(arrays.residual_names) != self.residual_names:
            raise ValueError("output needs (E, T, R) residuals named as the training ones")
        time = np.asarray(arrays.time, dtype=np.float64)
        if not math.isclose(sample_period(time), self.sample_period, rel_tol=1e-6):
            raise ValueError(
                f"output needs the training's sample period {self.sample_period} s, got "
                f"{sample_period(time)} s"
            )
        return residuals, time

    def _parts(self, residuals: np.ndarray, time: np.ndarray) -> Iterator[tuple[slice, np.ndarray]]:
        """Per chunk of episodes: its slice and the normalised ``z``."""
        for part in chunks(len(residuals)):
            yield part, self._normalised(self.level.deviation(residuals[part], time), time)

    def detection_score(self, arrays: Episodes) -> np.ndarray:
        """``(E, T)`` the score of :meth:`output` alone, without naming classes (what the
        benchmark's operating point reads on the validation driving)."""
        residuals, time = self._readable(arrays)
        score = np.empty(residuals.shape[:2])
        for part, z in self._parts(residuals, time):
            score[part] = self._score(self._statistic(z))
        return score

    def output(self, arrays: Episodes) -> IsolatorOutput:
        """Causal score ``(E, T)`` (``max_i statistic_i / trip_i``), the most likely class of
        the response vector, and the magnitude of input and process classes (V, N m; NaN for
        sensor classes)."""
        residuals, time = self._readable(arrays)
        shape = residuals.shape[:2]
        score, classes = np.empty(shape), np.empty(shape, dtype=np.int64)
        n_response = self._steps(self.config.response_window_s)
        for part, z in self._parts(residuals, time):
            score[part] = self._score(self._statistic(z))
            classes[part] = self.name_classes(window_mean(z, n_response))
        return IsolatorOutput(score, classes, self.magnitudes.estimate(arrays, classes))


def _noise_input(z: np.ndarray) -> np.ndarray:
    """``z`` as the noise level reads it: a failed estimate (NaN, inf) reads 0."""
    return np.nan_to_num(z, nan=0.0, posinf=0.0, neginf=0.0)
