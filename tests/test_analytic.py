"""The analytic baseline (classifiers.analytic), against independent references, on synthetic
residual arrays built here (white noise of a known spread per residual, with run offsets and
faults that shift exactly the residuals of their structural column)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.stats import binom, norm

from classifiers.analytic import AnalyticBaseline, AnalyticConfig, window_glr
from classifiers.magnitude import TORQUE_ESTIMATE, VOLTAGE_ESTIMATE
from classifiers.protocol import Isolator, detection_score
from classifiers.run_level import cusum, window_mean
from classifiers.signatures import structural_signature
from rover_fdir_env.fault_classes import FAULT_CLASSES, NO_FAULT
from rover_fdir_env.residuals import ResidualSuite, SuiteConfig
from training.operating_point import decisions, persistent

NAMES = ResidualSuite(SuiteConfig.for_measurements(True)).names  # the datasets' residuals
R = len(NAMES)
PERIOD = 0.1  # s, the datasets' sample period
TIME = PERIOD * np.arange(1, 301)  # a 30 s episode
SCALE = 10.0 ** np.random.default_rng(0).uniform(-4.0, 0.0, R)  # each residual's spread
SIGNATURE = structural_signature(NAMES).merged()
COLUMNS = SIGNATURE.matrix[:, [SIGNATURE.modes.index(c) for c in FAULT_CLASSES]].astype(bool)
TWINS = {"output.position_x", "output.position_y"}  # the one pair of equal structural columns


@dataclass
class Arrays:
    """Episodes as isolators read them (``classifiers.protocol.Episodes``)."""

    residuals: np.ndarray
    labels: np.ndarray
    time: np.ndarray
    residual_names: tuple[str, ...]
    episodes: list[dict]


def synthetic(
    rng: np.random.Generator,
    faults: list[str | None],
    offset: np.ndarray | None = None,
    sizes: tuple[float, float] = (4.0, 10.0),
    rows: np.ndarray | None = None,
    noise: float = 1.0,
) -> Arrays:
    """One episode per entry of ``faults`` (a class, or None for none) over the residuals
    ``rows`` (default all): white noise of spread ``noise`` x ``SCALE``, plus a run offset
    ``N(0, offset)`` spreads per residual; a fault, from an onset in [5, 20) s, shifts exactly
    its structural column by ``s`` spreads, ``|s|`` uniform in ``sizes``, random sign
    (``magnitude = s``)."""
    rows = np.arange(R) if rows is None else rows
    n, width = len(faults), len(rows)
    offset = np.zeros(width) if offset is None else offset
    z = noise * rng.standard_normal((n, len(TIME), width))
    z += offset * rng.standard_normal((n, 1, width))
    labels = np.zeros((n, len(TIME)), dtype=np.int64)
    episodes = []
    for k, fault in enumerate(faults):
        if fault is None:
            episodes.append({"fault_class": NO_FAULT, "onset": None, "magnitude": 0.0})
            continue
        c = FAULT_CLASSES.index(fault)
        onset = rng.uniform(5.0, 20.0)
        size = rng.choice([-1.0, 1.0]) * rng.uniform(*sizes)
        acting = onset <= TIME
        z[k, acting] += size * COLUMNS[rows, c]
        labels[k, acting] = c + 1
        episodes.append(
            {
                "fault_class": fault,
                "fault_mode": fault,
                "onset": onset,
                "magnitude": size,
                "profile": "step",
            }
        )
    names = tuple(NAMES[i] for i in rows)
    return Arrays((z * SCALE[rows]).astype(np.float32), labels, TIME, names, episodes)


def _some_faults(n_each: int) -> list[str | None]:
    return [c for c in FAULT_CLASSES for _ in range(n_each)]


def test_cusum_matches_the_recursion_by_hand() -> None:
    z = np.random.default_rng(1).normal(0.5, 2.0, (2, 60, 3))
    drift = 0.7
    expected = np.empty_like(z)
    for e in range(2):
        for i in range(3):
            up = down = 0.0
            for t in range(60):
                up = max(0.0, up + z[e, t, i] - drift)
                down = max(0.0, down - z[e, t, i] - drift)
                expected[e, t, i] = max(up, down)
    np.testing.assert_allclose(cusum(z, drift), expected, rtol=1e-12)


def test_windowed_glr_and_mean_match_the_sums_by_hand() -> None:
    z = np.random.default_rng(2).standard_normal((2, 40, 3))
    n = 7
    for t in range(40):
        window = z[:, max(0, t - n + 1) : t + 1]
        np.testing.assert_allclose(window_mean(z, n)[:, t], window.mean(axis=1), atol=1e-12)
        np.testing.assert_allclose(
            window_glr(z, n)[:, t], np.abs(window.sum(axis=1)) / math.sqrt(window.shape[1])
        )


def test_trips_meet_the_joint_rate_on_gaussian_noise() -> None:
    """With the statistic |z| (a one-sample window, no hold) on independent Gaussian residuals,
    every trip is the |N(0, 1)| quantile of the per-sample share p at which the runs alarm at
    the target rate: the sum over runs of 1 - (1 - p)^(residuals x samples) = allowed alarms."""
    rng = np.random.default_rng(3)
    rows = np.array([NAMES.index(f"output.gyro_{a}:measured-forward") for a in "xyz"])
    faults = ["output.gyro_x", "output.gyro_y", "output.gyro_z"]
    train = synthetic(rng, [None] * 400 + faults, rows=rows)
    config = AnalyticConfig(
        statistic="window",
        window_s=PERIOD,
        hold_samples=1,
        target_false_alarms_per_hour=40.0,
        noise_adaptive=False,  # z is the Gaussian itself, not scaled by the runs' noise
    )
    iso = AnalyticBaseline(config)
    iso.fit(train, train)
    live = (train.labels == 0) & (config.warmup_s <= TIME)  # samples where z is not held at 0
    hours = (train.labels == 0).sum() * PERIOD / 3600.0
    allowed = math.floor(config.target_false_alarms_per_hour * hours)
    per_run = live.sum(axis=1) * len(rows)

    def excess(p: float) -> float:
        return float(np.sum(1.0 - (1.0 - p) ** per_run)) - allowed

    p = brentq(excess, 1e-12, 0.1)
    np.testing.assert_allclose(iso.trips, norm.isf(p / 2.0), rtol=0.05)
    # Fresh fault-free runs alarm at the rate the allocation predicts.
    fresh = synthetic(rng, [None] * 400, rows=rows)
    alarmed = int((iso.output(fresh).score >= 1.0).any(axis=1).sum())
    expected = 1.0 - (1.0 - p) ** ((config.warmup_s <= TIME).sum() * len(rows))
    low, high = binom.interval(0.999, 400, expected)
    assert low <= alarmed <= high


def test_run_offsets_are_referred_to_the_early_level() -> None:
    """Residuals with per-run offsets of 30 spreads get weight 1 (their early level is
    subtracted), the others about 0; fresh runs with such offsets stay below their trips."""
    rng = np.random.default_rng(4)
    biased = np.zeros(R)
    biased[::3] = 30.0
    train = synthetic(rng, [None] * 200 + _some_faults(1), offset=biased)
    iso = AnalyticBaseline()
    iso.fit(train, train)
    assert np.all(iso.level.weight[biased > 0] > 0.95)
    assert np.median(iso.level.weight[biased == 0]) < 0.2
    # The spread is the noise's (sqrt(1 + 1/20) with the level's noise), not the offsets'.
    np.testing.assert_allclose(iso.scale[biased > 0] / SCALE[biased > 0], 1.025, rtol=0.05)
    fresh = synthetic(rng, [None] * 100, offset=biased)
    assert (persistent(iso.output(fresh).score, 3) >= 1.0).any(axis=1).mean() <= 0.05
    pooled = train.residuals[train.labels == 0]  # the spread without the run's own level
    pooled_spread = 1.4826 * np.median(np.abs(pooled - np.median(pooled, axis=0)), axis=0)
    assert np.all(pooled_spread[biased > 0] / SCALE[biased > 0] > 10.0)


def test_sensors_noisier_than_the_training_do_not_trip() -> None:
    """Fault-free runs at twice the training's noise: scaled by their noise ratio they alarm
    as rarely as the training's; unscaled, nearly all of them trip."""
    rng = np.random.default_rng(7)
    train = synthetic(rng, [None] * 200 + _some_faults(1))
    adaptive, plain = AnalyticBaseline(), AnalyticBaseline(AnalyticConfig(noise_adaptive=False))
    adaptive.fit(train, train)
    plain.fit(train, train)
    # The nominal level is unit white noise's RMS change, sqrt(2), in spreads; the sensor noise
    # levels (noise.*) read the same at any noise, so the ratio leaves them out (NaN).
    invariant = np.array([name.startswith("noise.") for name in NAMES])
    assert invariant.any() and np.isnan(adaptive.nominal_noise[invariant]).all()
    np.testing.assert_allclose(
        adaptive.nominal_noise[~invariant],
        (math.sqrt(2.0) * SCALE / adaptive.scale)[~invariant],
        rtol=0.1,
    )
    louder = synthetic(rng, [None] * 100, noise=2.0)

    def alarmed(iso: AnalyticBaseline) -> float:
        return float((persistent(iso.output(louder).score, 3) >= 1.0).any(axis=1).mean())

    assert alarmed(plain) >= 0.5
    assert alarmed(adaptive) <= 0.05


WEAK = NAMES.index("output.gyro_x:invsim_encoder-measured")
"""A residual of the gyro_x column that gyro_x faults move by less than its spread below."""


def _weaken(arrays: Arrays) -> Arrays:
    """Gyro_x faults shift ``WEAK`` by a tenth of their size (under one spread)."""
    for k, episode in enumerate(arrays.episodes):
        if episode["fault_class"] == "output.gyro_x":
            acting = arrays.labels[k] > 0
            arrays.residuals[k, acting, WEAK] -= 0.9 * episode["magnitude"] * SCALE[WEAK]
    return arrays


@pytest.fixture(scope="module")
def fitted() -> tuple[AnalyticBaseline, Arrays, Arrays]:
    rng = np.random.default_rng(5)
    train = _weaken(synthetic(rng, [None] * 200 + _some_faults(12)))
    iso = AnalyticBaseline()
    iso.fit(train, train)
    test = _weaken(synthetic(rng, [None] * 40 + _some_faults(4)))
    return iso, train, test


def test_isolates_a_fault_that_shifts_exactly_its_signature_residuals(fitted) -> None:
    iso, _, test = fitted
    assert isinstance(iso, Isolator)
    decided = decisions(iso.output(test), 1.0, 3, declares_once=False)
    onsets = [e["onset"] if e["fault_class"] != NO_FAULT else math.inf for e in test.episodes]
    false_alarms = (decided != NO_FAULT) & (TIME[None, :] < np.array(onsets)[:, None])
    assert false_alarms.any(axis=1).sum() <= 2  # 1/h: about one in 120 runs of 30 s
    for k, episode in enumerate(test.episodes):
        truth = episode["fault_class"]
        if truth == NO_FAULT:
            continue
        if truth in TWINS:  # equal columns: structurally not isolable from each other
            assert decided[k, -1] in TWINS
        else:
            assert decided[k, -1] == truth


def test_magnitude_is_the_invsim_voltage_and_torque_deviation(fitted) -> None:
    iso, _, test = fitted
    output = iso.output(test)
    estimated = 0
    for k, episode in enumerate(test.episodes):
        named = FAULT_CLASSES[output.fault_class[k, -1]]
        if episode["fault_class"] != named:  # fault-free, or a twin named for the other
            continue
        if named.startswith("input."):
            rows = [NAMES.index(f"{named}:{VOLTAGE_ESTIMATE}")]
        elif named.startswith("process."):
            wheels = (1, 2) if named.endswith("left") else (3, 4)
            rows = [NAMES.index(f"process.torque_{w}:{TORQUE_ESTIMATE}") for w in wheels]
        else:
            assert np.isnan(output.magnitude[k, -1])
            continue
        shift = episode["magnitude"] * SCALE[rows].sum()
        noise = 5.0 * np.sqrt((SCALE[rows] ** 2).sum() / 50.0)  # 5 sd of a 5 s mean
        assert output.magnitude[k, -1] == pytest.approx(shift, abs=noise)
        estimated += 1
    assert estimated == 16  # every input and process fault (4 classes x 4 runs)


def test_detection_score_is_the_output_score(fitted) -> None:
    iso, _, test = fitted
    score = detection_score(iso, test)
    np.testing.assert_array_equal(score, iso.output(test).score)
    assert (score > 1.0).any()


def test_output_is_causal(fitted) -> None:
    iso, _, test = fitted
    full = iso.output(test)
    for stop in (25, 123, 250):
        head = Arrays(
            test.residuals[:, :stop], test.labels[:, :stop], TIME[:stop], NAMES, test.episodes
        )
        part = iso.output(head)
        np.testing.assert_allclose(part.score, full.score[:, :stop], rtol=1e-6)
        np.testing.assert_array_equal(part.fault_class, full.fault_class[:, :stop])
        np.testing.assert_allclose(part.magnitude, full.magnitude[:, :stop], rtol=1e-6)


def test_trip_levels_sit_below_the_faults_they_must_catch(fitted) -> None:
    iso, train, _ = fitted
    rows = iso.trip_levels()
    assert [row["name"] for row in rows] == list(NAMES)
    steps = round(iso.config.window_s / PERIOD)
    smallest_step = np.array(  # per class, the smallest training step [spreads]
        [
            min(abs(e["magnitude"]) for e in train.episodes if e["fault_class"] == c)
            for c in FAULT_CLASSES
        ]
    )
    must_catch = COLUMNS.copy()
    must_catch[WEAK, FAULT_CLASSES.index("output.gyro_x")] = False  # moved under one spread
    for i, row in enumerate(rows):
        step = iso.config.cusum_drift + iso.trips[i] / steps  # CUSUM: k + h / n
        assert row["trip_level"] == pytest.approx(step * iso.scale[i])
        if not must_catch[i].any():
            assert row["smallest_fault"] is None and row["smallest_fault_class"] is None
            continue
        smallest = smallest_step[must_catch[i]].min() * SCALE[i]
        assert row["smallest_fault"] == pytest.approx(smallest, rel=0.05)
        assert must_catch[i, FAULT_CLASSES.index(row["smallest_fault_class"])]
        assert row["trip_level"] < row["smallest_fault"]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("statistic", "glr"),
        ("cusum_drift", -1.0),
        ("window_s", 0.0),
        ("reference_end_s", 0.5),
        ("hold_samples", 0),
        ("hold_samples", 2.5),
        ("pattern_ridge", math.nan),
        ("target_false_alarms_per_hour", True),
        ("noise_adaptive", "yes"),
    ],
)
def test_config_names_the_bad_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"AnalyticConfig.{field} must"):
        AnalyticConfig(**{field: value})


def test_rejects_misuse() -> None:
    rng = np.random.default_rng(6)
    iso = AnalyticBaseline()
    nominal = synthetic(rng, [None] * 4)
    with pytest.raises(RuntimeError, match="fit"):
        iso.output(nominal)
    with pytest.raises(RuntimeError, match="fit"):
        iso.trip_levels()
    with pytest.raises(ValueError, match="faulty training episodes"):
        iso.fit(nominal, nominal)
    iso.fit(synthetic(rng, [None] * 4 + _some_faults(1)), nominal)
    renamed = Arrays(nominal.residuals, nominal.labels, TIME, NAMES[::-1], nominal.episodes)
    with pytest.raises(ValueError, match="named as the training"):
        iso.output(renamed)
    slower = Arrays(nominal.residuals, nominal.labels, 2.0 * TIME, NAMES, nominal.episodes)
    with pytest.raises(ValueError, match="sample period"):
        iso.output(slower)
