"""Waypoint guidance and the heading/speed controller in closed loop with the true rover."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rover_fdir_env import guidance
from rover_fdir_env.guidance import DEFAULT_PATH, WAYPOINT_INDEX, ControllerConfig
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.rover import RoverBatch
from rover_fdir_env.scenarios import Scenario

DT = 0.01
CHUNK = 10  # steps between looks at the controller state


def closed_loop(scenario: Scenario):
    """Run a scenario in chunks; return times, inputs, true states and the waypoint index."""
    rovers = RoverBatch([scenario], dt=DT)
    n_chunks = int(round(scenario.duration / DT)) // CHUNK
    inputs, states, index = [], [], []
    for _ in range(n_chunks):
        measured = rovers.advance(CHUNK)
        inputs.append(measured.inputs[0])
        states.append(measured.true_states[0])
        index.append(rovers.controller_states[0, WAYPOINT_INDEX])
    time = np.arange(1, n_chunks * CHUNK + 1) * DT
    return time, np.concatenate(inputs), np.concatenate(states), np.array(index)


@pytest.fixture(scope="module")
def default_run():
    return closed_loop(Scenario(duration=35.0))


def longest_run(mask: np.ndarray) -> int:
    best = current = 0
    for flag in mask:
        current = current + 1 if flag else 0
        best = max(best, current)
    return best


def test_default_path_shape():
    assert DEFAULT_PATH == ((2.0, 0.0), (4.0, 1.5), (6.0, 0.0), (5.0, -3.0), (2.0, -3.5))


def test_default_path_is_visited_in_about_30_s(default_run):
    time, _, states, index = default_run
    assert index[-1] == len(DEFAULT_PATH) == 5
    assert np.all(np.diff(index) >= 0) and set(np.diff(index)) <= {0.0, 1.0}
    chunk_time = time[CHUNK - 1 :: CHUNK]
    finished = chunk_time[np.argmax(index >= 5)]
    print(f"all waypoints reached at {finished:.2f} s")
    assert 25.0 < finished <= 32.0
    # Independently of the controller's bookkeeping: the true path passes within the acceptance
    # radius of every waypoint, in order.
    start = 0
    for waypoint in DEFAULT_PATH:
        distance = np.hypot(states[start:, 0] - waypoint[0], states[start:, 1] - waypoint[1])
        hits = np.flatnonzero(distance < 0.175)
        assert hits.size, waypoint
        start += hits[0]
    assert time[start] <= 32.0


def test_cruise_speed_and_stop_at_the_end(default_run):
    time, _, states, index = default_run
    velocity = np.gradient(states[:, :2], DT, axis=0)
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    cruising = (time > 3.0) & (time < 28.0)
    assert np.median(speed[cruising]) == pytest.approx(0.45, abs=0.03)
    assert speed[-1] < 0.02  # path finished: the rover stops
    assert index[-1] == 5


def test_voltages_do_not_saturate_for_long(default_run):
    _, inputs, _, _ = default_run
    limit = RoverParameters().voltage_limit
    saturated = np.any(np.abs(inputs) >= limit - 1e-9, axis=1)
    print(
        f"max |V| = {np.abs(inputs).max():.3f} V, "
        f"longest saturation {longest_run(saturated) * DT:.2f} s"
    )
    assert longest_run(saturated) * DT <= 0.2
    assert np.all(np.abs(inputs) <= limit)


def test_voltages_are_smooth(default_run):
    _, inputs, _, _ = default_run
    steps = np.abs(np.diff(inputs, axis=0))
    print(f"largest voltage step per 10 ms: {steps.max():.3f} V")
    assert steps.max() < 0.5
    # The first command out of rest is small too (no kick at start).
    assert np.all(np.abs(inputs[0]) < 0.5)


def test_mars_rover_visits_the_path_too():
    _, inputs, _, index = closed_loop(Scenario(duration=35.0, parameters=RoverParameters.mars()))
    assert index[-1] == 5
    assert np.abs(np.diff(inputs, axis=0)).max() < 0.5


def test_other_start_pose_and_path():
    """A short path behind the rover: it turns round and reaches it."""
    scenario = Scenario(
        duration=20.0, waypoints=((-1.0, 0.5), (-2.0, -1.0)), start_pose=(0.0, 0.0, 0.3)
    )
    _, inputs, states, index = closed_loop(scenario)
    assert index[-1] == 2
    assert np.hypot(states[-1, 0] + 2.0, states[-1, 1] + 1.0) < 0.3
    assert np.abs(np.diff(inputs, axis=0)).max() < 0.5


@pytest.mark.parametrize("angle", [0.0, 3.0, -3.5, 7.0, -20.0, math.pi])
def test_wrap_angle(angle):
    wrapped = guidance.wrap_angle(angle)
    assert -math.pi <= wrapped < math.pi
    assert math.isclose(math.cos(wrapped), math.cos(angle), abs_tol=1e-12)
    assert math.isclose(math.sin(wrapped), math.sin(angle), abs_tol=1e-12)


def test_wrap_angle_is_the_modulo_formula_bit_for_bit():
    """The in-range shortcut gives exactly ``(a + pi) % (2 pi) - pi`` (Python's float modulo),
    at the range's edges and on either side of them as well."""
    rng = np.random.default_rng(0)
    edges = [math.pi, -math.pi, math.nextafter(math.pi, 0.0), math.nextafter(-math.pi, -4.0)]
    for angle in [*rng.uniform(-20.0, 20.0, 2000), *rng.uniform(-3.2, 3.2, 2000), *edges]:
        reference = (angle + math.pi) % (2.0 * math.pi) - math.pi
        assert guidance.wrap_angle(angle) == reference, angle


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("cruise_speed", 0.0),
        ("acceptance_radius", -0.1),
        ("heading_prefilter_frequency", math.nan),
        ("heading_gains", (45.0, -3.0, 0.75)),
        ("speed_gains", (3.0, math.inf)),
    ],
)
def test_controller_config_validation(field, value):
    with pytest.raises(ValueError, match=rf"ControllerConfig\.{field}"):
        ControllerConfig(**{field: value})
