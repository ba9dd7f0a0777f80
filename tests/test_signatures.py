"""Fault signature matrices: structural against the paper's section 5, empirical, isolability."""

from __future__ import annotations

import numpy as np
import pytest

from classifiers.signatures import (
    EmpiricalConfig,
    SignatureMatrix,
    compare_signatures,
    empirical_signature,
    isolability_matrix,
    merged_classes,
    signature_figure,
    signature_report,
    structural_signature,
)
from rover_fdir_env import ResidualSuite, SuiteConfig
from rover_fdir_env.fault_classes import MERGED_MODES, NO_FAULT, all_fault_modes
from rover_fdir_env.model import (
    INPUT_NAMES,
    N_MOTORS,
    N_STATES,
    OUTPUT_NAMES,
    STATE_NAMES,
    VELOCITY,
    sensor_outputs,
    state_derivative,
)
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.plots import save_figure
from rover_fdir_env.structure import (
    Equation,
    derive_structural_model,
    load_equivalent_classes,
    overdetermined_part,
)

NAMES = ResidualSuite().names
FORWARD_OUTPUTS = [n for n in NAMES if n.startswith("output.") and n.endswith(":measured-forward")]


@pytest.fixture(scope="module")
def structural() -> SignatureMatrix:
    return structural_signature(NAMES)


@pytest.fixture(scope="module")
def empirical() -> SignatureMatrix:
    return empirical_signature()


def _rows(sig: SignatureMatrix, mode: str, names: list[str]) -> dict[str, int]:
    column = sig.for_residuals(names).column(mode)
    return dict(zip(names, column.tolist(), strict=True))


def _deviation(sig: SignatureMatrix, mode: str, residual: str) -> float:
    """Empirical deviation in residual units."""
    row = sig.residual_names.index(residual)
    return float(sig.strength[row, sig.modes.index(mode)] * sig.scale[row])


def test_structure_is_read_off_the_model() -> None:
    model = derive_structural_model()
    assert set(model.constant_states) == {
        "position_z",
        "roll",
        "pitch",
        "heave_velocity",
        "roll_rate",
        "pitch_rate",
    }
    assert model.lumped_torques == (("torque_1", "torque_2"), ("torque_3", "torque_4"))
    motor = model.equation("dynamics.motor_current_3").unknowns
    assert "input.voltage_right" in motor and "input.voltage_left" not in motor
    assert model.equation("sensor.encoder_2").unknowns == {"state.motor_speed_2"}


def test_overdetermined_part_of_small_sets() -> None:
    chain = [Equation("e1", frozenset({"x"})), Equation("e2", frozenset({"x", "y"}))]
    assert overdetermined_part(chain) == ()  # just-determined: no residual
    redundant = [*chain, Equation("e3", frozenset({"y"}), frozenset({"f"}))]
    assert {e.name for e in overdetermined_part(redundant)} == {"e1", "e2", "e3"}
    extra = [*redundant, Equation("e4", frozenset({"y", "z"}))]  # e4 only computes z
    assert {e.name for e in overdetermined_part(extra)} == {"e1", "e2", "e3"}


@pytest.mark.parametrize("view", ["structural", "empirical"])
def test_output_fault_shows_only_in_its_own_forward_output_residual(view, request) -> None:
    sig = request.getfixturevalue(view)
    for channel in OUTPUT_NAMES:
        rows = _rows(sig, f"output.{channel}", FORWARD_OUTPUTS)
        assert [n for n, s in rows.items() if s] == [f"output.{channel}:measured-forward"]


def test_input_fault_shows_in_both_invsim_input_residuals(structural, empirical) -> None:
    for voltage, other in (INPUT_NAMES, INPUT_NAMES[::-1]):
        mode = f"input.{voltage}"
        for module in ("invsim_imu", "invsim_encoder"):
            assert structural.column(mode)[NAMES.index(f"input.{voltage}:{module}-measured")]
            assert not structural.column(mode)[NAMES.index(f"input.{other}:{module}-measured")]
        # Noise-free, both InvSim estimates of the voltage follow the 1 V step; the other side
        # stays put.
        for module in ("invsim_imu", "invsim_encoder"):
            assert _deviation(empirical, mode, f"input.{voltage}:{module}-measured") > 0.9
            assert _deviation(empirical, mode, f"input.{other}:{module}-measured") < 1e-6
    assert empirical.column("input.voltage_left")[
        NAMES.index("input.voltage_left:invsim_encoder-measured")
    ]


def test_process_fault_shows_in_imu_process_residuals_not_encoder_ones(structural, empirical):
    magnitude = EmpiricalConfig().magnitude("process.torque_1")
    for side, other in (
        (("torque_1", "torque_2"), ("torque_3", "torque_4")),
        (("torque_3", "torque_4"), ("torque_1", "torque_2")),
    ):
        for mode in (f"process.{t}" for t in side):
            for torque in side:
                assert structural.column(mode)[NAMES.index(f"process.{torque}:invsim_imu-forward")]
                # one wheel of the pair: the IMU InvSim shares the extra torque over the side
                imu = _deviation(empirical, mode, f"process.{torque}:invsim_imu-forward")
                assert imu > 0.3 * magnitude
            for torque in other:
                name = f"process.{torque}:invsim_imu-forward"
                assert not structural.column(mode)[NAMES.index(name)]
                assert _deviation(empirical, mode, name) < 0.05 * magnitude
            for torque in side + other:
                name = f"process.{torque}:invsim_encoder-forward"
                assert not structural.column(mode)[NAMES.index(name)]
                assert not empirical.column(mode)[NAMES.index(name)]
                assert _deviation(empirical, mode, name) < 1e-9


def test_torque_pairs_are_not_isolable_and_merge_as_the_class_list_says(structural, empirical):
    expected = sorted(
        tuple(sorted(m for m in MERGED_MODES if MERGED_MODES[m] == c))
        for c in set(MERGED_MODES.values())
    )
    modes = structural.fault_modes
    im = isolability_matrix(structural)
    t1, t2 = modes.index("process.torque_1"), modes.index("process.torque_2")
    assert im[t1, t2] == im[t2, t1] == 1
    assert np.all(np.diag(im) == 1)
    for view in (structural, empirical):
        for exoneration in (False, True):
            assert sorted(merged_classes(view, exoneration)) == expected


def test_isolability_of_a_hand_made_matrix() -> None:
    modes = (NO_FAULT, *all_fault_modes())
    matrix = np.zeros((3, len(modes)), dtype=np.int8)
    a, b, c = (modes.index(m) for m in ("output.yaw", "output.gyro_z", "input.voltage_left"))
    matrix[0, [a, b]] = 1  # r0 sees a and b
    matrix[1, a] = 1  # r1 sees a only
    matrix[2, c] = 1
    sig = SignatureMatrix(("r0", "r1", "r2"), modes, matrix)
    im = isolability_matrix(sig)
    ia, ib, ic = a - 1, b - 1, c - 1
    # a is isolable from b (r1), b is not isolable from a without exoneration (b's column is
    # inside a's), but is with it.
    assert im[ia, ib] == 0 and im[ib, ia] == 1
    assert isolability_matrix(sig, exoneration=True)[ib, ia] == 0
    assert im[ic, ia] == 0 and im[ia, ic] == 0
    undetectable = modes.index("output.roll") - 1
    assert np.all(im[undetectable] == 1)


def test_disagreements_are_reported(structural, empirical, tmp_path) -> None:
    disagreements = compare_signatures(structural, empirical)
    assert len(disagreements) == int(np.sum(structural.matrix != empirical.matrix))
    found = {(d.residual, d.mode): (d.structural, d.empirical) for d in disagreements}
    # The IMU module ties its body velocity to the motion-capture rates: structurally a position
    # fault enters it, but a step has no rate, so the exact runs cannot see it.
    assert found["input.voltage_left:invsim_imu-measured", "output.position_x"] == (1, 0)
    # A torque step changes the yaw acceleration at once; the module can follow only through the
    # motor currents, so its yaw rate lags the gyro for a moment: dynamics, not structure.
    assert found["output.gyro_z:invsim_imu-measured", "process.torque_1"] == (0, 1)
    report = signature_report(structural, empirical)
    assert f"{len(disagreements)} disagreements" in report
    assert "process.torque_1 ~ process.torque_2" in report
    path = tmp_path / "signature.png"
    save_figure(signature_figure(structural, "structural"), path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_wheel_torque_faults_act_as_an_external_load_does() -> None:
    """By hand (the model's eqs 13-15): a wheel torque offset d enters only the propulsion d / r
    along the traction and the yaw moment side x arm x d / r; with no sway the traction is along
    the body, so a body-frame load (2 d / r, 0, 0, 0, 0, 2 d arm / r) moves the rover exactly as
    a left-side offset d on both motors.  No load reproduces a voltage fault (it acts on the
    motors, which the body does not load)."""
    parameters = RoverParameters()
    p = parameters.to_vector()
    rng = np.random.default_rng(3)
    states = np.zeros((5, N_STATES))
    states[:, VELOCITY] = rng.uniform(0.1, 0.5, 5)  # surge only: no slip angle
    states[:, STATE_NAMES.index("yaw_rate")] = rng.uniform(-1.0, 1.0, 5)
    states[:, -2 * N_MOTORS :] = rng.uniform(-3.0, 3.0, (5, 2 * N_MOTORS))  # currents, speeds
    offset, voltages = 0.01, rng.uniform(-6.0, 6.0, (5, 2))
    torque = np.zeros((5, N_MOTORS))
    torque[:, :2] = offset
    push = 2 * offset / parameters.wheel_radius
    load = np.tile([push, 0.0, 0.0, 0.0, 0.0, push * parameters.wheel_moment_arm], (5, 1))
    for function, args in (
        (state_derivative, (states, voltages, p)),
        (sensor_outputs, (states, p)),
    ):
        np.testing.assert_allclose(
            function(*args, torque_offset=torque), function(*args, disturbance=load), atol=1e-12
        )
    assert load_equivalent_classes() == ("process.torque_left", "process.torque_right")


def test_a_noise_level_answers_to_its_own_sensor_only() -> None:
    """``noise.<channel>:measured-early`` reads one sensor's noise: its signature is that
    sensor's fault, every other column zero."""
    robust = ResidualSuite(SuiteConfig.for_measurements(True)).names
    noise_names = [n for n in robust if n.startswith("noise.")]
    assert noise_names
    signature = structural_signature(robust)
    for name in noise_names:
        channel = name.split(".", 1)[1].split(":")[0]
        row = signature.matrix[robust.index(name)]
        assert [signature.modes[k] for k in np.flatnonzero(row)] == [f"output.{channel}"]
