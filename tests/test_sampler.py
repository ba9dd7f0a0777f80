"""The scenario sampler: reproducible draws from a documented, validated distribution."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from rover_fdir_env.fault_classes import FAULT_CLASSES, fault_class
from rover_fdir_env.faults import PROFILES_BY_LOCATION
from rover_fdir_env.guidance import DEFAULT_PATH, WAYPOINT_INDEX
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.scenarios import (
    DEFAULT_MISMATCH_PARAMETERS,
    FAULT_SCALES,
    MIN_FAULT_FREE_START,
    VALUE_FAULT_EXCLUSIONS,
    SamplerConfig,
    ScenarioSampler,
)


@pytest.fixture(scope="module")
def draws() -> list:
    sampler = ScenarioSampler()
    return [sampler.sample(seed) for seed in range(1500)]


def test_same_seed_same_scenario_and_different_seeds_differ() -> None:
    sampler = ScenarioSampler()
    assert sampler.sample(7) == ScenarioSampler(SamplerConfig()).sample(7)
    assert sampler.sample(7) != sampler.sample(8)
    root = np.random.SeedSequence(1234, spawn_key=(3,))
    first = sampler.sample(root)
    assert sampler.sample(root) == first  # sampling does not advance the SeedSequence
    assert sampler.sample(np.random.SeedSequence(1234, spawn_key=(3,))) == first
    assert sampler.sample(np.random.SeedSequence(1234, spawn_key=(4,))) != first


@pytest.mark.parametrize("seed", [-1, 1.5, "3", True])
def test_bad_seed_is_refused(seed) -> None:
    with pytest.raises(ValueError, match="seed"):
        ScenarioSampler().sample(seed)


def test_default_distribution(draws: list) -> None:
    config = SamplerConfig()
    faults = [s.faults[0] for s in draws if s.faults]
    assert all(len(s.faults) <= 1 for s in draws)
    assert abs(1.0 - len(faults) / len(draws) - config.no_fault_probability) < 0.05
    classes = {fault_class(f) for f in faults}
    assert classes == set(FAULT_CLASSES)  # every class, drawn uniformly
    counts = np.array([sum(fault_class(f) == c for f in faults) for c in FAULT_CLASSES])
    assert counts.min() > 0.4 * counts.mean()
    for fault in faults:
        assert MIN_FAULT_FREE_START <= config.onset[0] <= fault.onset <= config.onset[1]
        assert fault.profile in PROFILES_BY_LOCATION[fault.location]
        assert fault.profile not in VALUE_FAULT_EXCLUSIONS.get(fault.name, ())
        assert fault.duration is None
        size = abs(fault.magnitude)
        if fault.profile == "stuck":
            assert size == 0.0
        elif fault.profile == "gain":
            assert config.gain_magnitude[0] <= size <= config.gain_magnitude[1]
        else:
            low, high = getattr(config, f"{fault.location}_magnitude")
            scale = FAULT_SCALES[fault.name]
            assert low * scale * (1 - 1e-12) <= size <= high * scale * (1 + 1e-12)
    assert {f.profile for f in faults} == set(config.profiles)
    assert min(f.magnitude for f in faults) < 0.0 < max(f.magnitude for f in faults)
    small = [f for f in faults if f.profile == "step" and f.name == "output.accel_x"]
    assert small  # magnitudes reach down to the noise floor (0.028 m/s^2 for accel)
    assert FAULT_SCALES["output.accel_x"] * config.output_magnitude[0] < 0.03


def test_conditions(draws: list) -> None:
    for scenario in draws[:200]:
        assert not scenario.noise.is_silent
        assert set(scenario.parameter_mismatch) == set(DEFAULT_MISMATCH_PARAMETERS)
        assert all(abs(v) <= 0.05 for v in scenario.parameter_mismatch.values())
    disturbed = np.mean([not s.disturbance.is_none for s in draws])
    assert abs(disturbed - SamplerConfig().disturbance_probability) < 0.05
    exact = ScenarioSampler(
        SamplerConfig(noise_level=0.0, mismatch_level=0.0, disturbance_probability=1.0)
    )
    scenario = exact.sample(3)
    assert scenario.noise.is_silent and scenario.parameter_mismatch == {}
    assert not scenario.disturbance.is_none
    assert abs(scenario.disturbance.body_force_x) <= 0.5


def test_random_paths_respect_their_bounds(draws: list) -> None:
    config = SamplerConfig()
    for scenario in draws[:300]:
        points = np.array([scenario.start_pose[:2], *scenario.waypoints])
        steps = np.diff(points, axis=0)
        lengths = np.hypot(steps[:, 0], steps[:, 1])
        headings = np.arctan2(steps[:, 1], steps[:, 0])
        turns = np.angle(np.exp(1j * np.diff(np.concatenate([[0.0], headings]))))
        assert config.n_waypoints[0] <= len(scenario.waypoints) <= config.n_waypoints[1]
        assert np.all(lengths >= config.segment_length[0] - 1e-9)
        assert np.all(lengths <= config.segment_length[1] + 1e-9)
        assert np.all(np.abs(turns) <= math.radians(config.max_turn_deg) + 1e-9)
    fixed = ScenarioSampler(SamplerConfig(random_paths=False)).sample(0)
    assert fixed.waypoints == DEFAULT_PATH


def test_random_paths_are_drivable() -> None:
    """Noise-free rovers reach every waypoint of sampled paths."""
    config = SamplerConfig(
        no_fault_probability=1.0,
        noise_level=0.0,
        mismatch_level=0.0,
        duration=60.0,
        disturbance_probability=0.0,
        max_turn_deg=90.0,
    )
    sampler = ScenarioSampler(config)
    scenarios = [sampler.sample(seed) for seed in range(8)]
    rovers = RoverBatch(scenarios)
    rovers.advance(5500)
    np.testing.assert_array_equal(rovers.controller_states[:, WAYPOINT_INDEX], rovers.n_waypoints)


def test_narrowed_distribution() -> None:
    config = SamplerConfig(
        no_fault_probability=0.0,
        locations=("process",),
        profiles=("step", "stuck"),
        channels=("process.torque_left", "process.torque_3"),
    )
    sampler = ScenarioSampler(config)
    assert sampler.fault_classes == ("process.torque_left", "process.torque_right")
    faults = [sampler.sample(seed).faults[0] for seed in range(50)]
    assert {f.channel for f in faults} == {"torque_left", "torque_3"}
    assert {f.profile for f in faults} == {"step"}  # process faults cannot be stuck


BAD_CONFIGS = [
    ({"no_fault_probability": 1.5}, "no_fault_probability"),
    ({"no_fault_probability": -0.1}, "no_fault_probability"),
    ({"disturbance_probability": 2.0}, "disturbance_probability"),
    ({"profiles": ("step", "bogus")}, "profiles"),
    ({"profiles": ()}, "profiles"),
    ({"locations": ("nowhere",)}, "locations"),
    ({"channels": ("output.bogus",)}, "channels"),
    ({"locations": ("input",), "channels": ("output.accel_x",)}, "channels"),
    ({"locations": ("process",), "profiles": ("stuck",)}, "profiles"),
    ({"output_magnitude": (-1.0, 2.0)}, "output_magnitude"),
    ({"input_magnitude": (2.0, 1.0)}, "input_magnitude"),
    ({"process_magnitude": (0.1,)}, "process_magnitude"),
    ({"gain_magnitude": (0.1, 1.5)}, "gain_magnitude"),
    ({"onset": (0.5, 10.0)}, "onset"),
    ({"onset": (2.0, 40.0)}, "onset"),
    ({"ramp_time": (0.0, 1.0)}, "ramp_time"),
    ({"duty_cycle": (0.5, 1.5)}, "duty_cycle"),
    ({"noise_level": -1.0}, "noise_level"),
    ({"noise_level": math.nan}, "noise_level"),
    ({"mismatch_level": 1.0}, "mismatch_level"),
    ({"mismatch_parameters": ("bogus",)}, "mismatch_parameters"),
    ({"disturbance_level": -2.0}, "disturbance_level"),
    ({"n_waypoints": (0, 3)}, "n_waypoints"),
    ({"n_waypoints": (3.5, 4)}, "n_waypoints"),
    ({"segment_length": (0.0, 1.0)}, "segment_length"),
    ({"max_turn_deg": 200.0}, "max_turn_deg"),
    ({"duration": 0.0}, "duration"),
    ({"duration": 0.005}, "duration is 0.005 s, not a whole multiple"),  # not the onset
    ({"random_paths": "yes"}, "random_paths"),
]


@pytest.mark.parametrize(("changes", "field"), BAD_CONFIGS)
def test_bad_config_is_refused_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"SamplerConfig.{field}"):
        SamplerConfig(**changes)


@pytest.mark.parametrize("onset", [(0.5, 10.0), (20.0, 5.0), (1.0, math.inf)])
def test_every_bad_onset_states_the_same_bound(onset: tuple[float, float]) -> None:
    with pytest.raises(ValueError, match=r"SamplerConfig.onset .* 1(\.0)? <= low <= high"):
        SamplerConfig(onset=onset)


def test_from_mapping_reads_a_toml_table_strictly() -> None:
    table = tomllib.loads(
        """
        [sampler]
        no_fault_probability = 0.5
        channels = ["output.accel_x", "input.voltage_left"]
        output_magnitude = [0.1, 1.0]
        n_waypoints = [4, 5]
        noise_level = 0.0
        """
    )["sampler"]
    config = SamplerConfig.from_mapping(table)
    assert config == SamplerConfig(
        no_fault_probability=0.5,
        channels=("output.accel_x", "input.voltage_left"),
        output_magnitude=(0.1, 1.0),
        n_waypoints=(4, 5),
        noise_level=0.0,
    )
    assert ScenarioSampler(config).sample(1) == ScenarioSampler(config).sample(1)
    with pytest.raises(ValueError, match="unknown SamplerConfig keys \\['noise'\\]"):
        SamplerConfig.from_mapping({"noise": 1.0})
    with pytest.raises(ValueError, match="SamplerConfig.profiles"):
        SamplerConfig.from_mapping({"profiles": ["spike"]})
