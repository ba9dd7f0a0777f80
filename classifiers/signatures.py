"""Fault signature matrices and isolability of the residual suite (Frisk & Krysander's toolbox).

A :class:`SignatureMatrix` is residuals x fault modes, 0/1, with ``no_fault`` as column 0 (always
zero).  It is derived two ways:

* **structurally** (:func:`structural_signature`): a structural model of the rover (paper Fig. 6:
  voltages -> motors -> wheel torques -> rigid body -> IMU and motion capture; motors ->
  encoders) is read off the model code itself, by perturbing its right-hand side and sensor
  functions at random points of the plane the ground contact holds the rover on.  Wheel torques
  that enter the body identically (the two of a side: the body sees their sum) are lumped into
  one variable.  Each residual's equation set is what its two estimators pass through (forward:
  the model from the measured voltages; an InvSim module: the inversion of its two driving
  channels, then the model from the voltages it found; measured: the sensor or the actuator
  equation).  A fault is in the signature when its equation lies in the structurally
  overdetermined part of that set (Dulmage-Mendelsohn).  The result holds for any trajectory,
  controller and fault size, but is generic: it cannot see transients, saturation, or an
  inversion that separates only approximately.
* **empirically** (:func:`empirical_signature`): step faults of moderate size on the exact,
  noise-free rover in closed loop, a few onsets; a residual is sensitive when the fault moves it
  (against the same run without the fault) by more than ``relative_threshold`` of its nominal
  spread, the robust standard deviation over fault-free runs with realistic sensors.  This is what
  a detector can see; it depends on the magnitudes chosen.  (The exact suite's fault-free
  residuals stay below 1e-11, and the closed loop moves no residual whose equations lack the
  fault: feedback changes the excitation, not the sensitivity.  A threshold relative to the exact
  fault-free run would count every numerical leak, such as the 1-3 % of a torque fault the IMU
  inversion puts on the other side, and merge all four torques.)

:func:`compare_signatures` lists where they disagree; :func:`signature_report` prints it.

Which view each decision uses: isolability and the class merges use the structural matrix
(magnitude-free, and a structural zero is a guarantee).  ``classifiers.analytic`` reads a column
as "cannot / may / is expected to respond": *may* is structural OR empirical (any alarm outside
it rejects a fault, so a zero must be safe in both views), *expected* is the empirical response
large enough to trip the calibrated detector (only such a residual, staying silent, exonerates).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
from matplotlib.figure import Figure
from scipy.sparse.csgraph import maximum_bipartite_matching

from rover_fdir_env import Fault, Scenario, SensorNoise, SuiteConfig, simulate_batch
from rover_fdir_env.fault_classes import MERGED_MODES, NO_FAULT, all_fault_modes
from rover_fdir_env.invsim import InvSimModule, measured_quantities_row
from rover_fdir_env.model import (
    INPUT_NAMES,
    N_MOTORS,
    N_STATES,
    OUTPUT_NAMES,
    PROCESS_NAMES,
    STATE_NAMES,
    process_torques_row,
    sensor_outputs,
    state_derivative,
)
from rover_fdir_env.parameters import RoverParameters
from rover_fdir_env.plots import new_figure
from rover_fdir_env.redundancy import SENSORS_READ
from rover_fdir_env.residuals import parse_residual_name

MEASURED, FORWARD, REDUNDANT = "measured", "forward", "redundant"


@dataclass(frozen=True)
class SignatureMatrix:
    """Residuals x fault modes, 0/1; column 0 is ``no_fault``.

    ``strength`` (same shape, optional) is the evidence behind each entry: the empirical
    deviation in units of ``scale``, each residual's nominal spread (``(R,)``, residual units).
    """

    residual_names: tuple[str, ...]
    modes: tuple[str, ...]
    matrix: np.ndarray  # (R, 1 + M) int8
    strength: np.ndarray | None = None
    scale: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.modes[0] != NO_FAULT:
            raise ValueError(f"SignatureMatrix.modes must start with {NO_FAULT!r}")
        if self.matrix.shape != (len(self.residual_names), len(self.modes)):
            raise ValueError("SignatureMatrix.matrix must be (residuals, modes)")
        if np.any(self.matrix[:, 0]):
            raise ValueError("the no_fault column of a signature matrix must be zero")

    @property
    def fault_modes(self) -> tuple[str, ...]:
        """The modes without ``no_fault``."""
        return self.modes[1:]

    def column(self, mode: str) -> np.ndarray:
        """The 0/1 signature of one mode over the residuals."""
        return self.matrix[:, self.modes.index(mode)]

    def for_residuals(self, names: Sequence[str]) -> SignatureMatrix:
        """The rows of ``names``, in that order."""
        rows = [self.residual_names.index(n) for n in names]
        strength = None if self.strength is None else self.strength[rows]
        scale = None if self.scale is None else self.scale[rows]
        return SignatureMatrix(tuple(names), self.modes, self.matrix[rows], strength, scale)

    def union(self, other: SignatureMatrix) -> SignatureMatrix:
        """Entry-wise OR with another matrix over the same residuals and modes."""
        other = other.for_residuals(self.residual_names)
        if other.modes != self.modes:
            raise ValueError("signature matrices must share their modes")
        return SignatureMatrix(self.residual_names, self.modes, self.matrix | other.matrix)

    def merged(self, merges: dict[str, str] | None = None) -> SignatureMatrix:
        """Columns merged into classes (OR of their modes, largest strength).

        ``merges`` maps mode -> class; default: the project's ``fault_classes.MERGED_MODES``.
        """
        merges = MERGED_MODES if merges is None else merges
        classes = list(dict.fromkeys(merges.get(m, m) for m in self.modes))
        matrix = np.zeros((len(self.residual_names), len(classes)), dtype=np.int8)
        strength = None if self.strength is None else np.zeros(matrix.shape)
        for k, mode in enumerate(self.modes):
            column = classes.index(merges.get(mode, mode))
            matrix[:, column] |= self.matrix[:, k]
            if strength is not None:
                strength[:, column] = np.maximum(strength[:, column], self.strength[:, k])
        return SignatureMatrix(self.residual_names, tuple(classes), matrix, strength, self.scale)


# --------------------------------------------------------------------------------------------
# Structural model, read off the model code
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Equation:
    """One equation of the structural model: its unknowns, its faults, the unknown it computes."""

    name: str
    unknowns: frozenset[str]
    faults: frozenset[str] = frozenset()
    defines: str | None = None  # the unknown it computes in forward (causal) use


@dataclass(frozen=True)
class StructuralModel:
    """Equations of the rover over unknowns ``state.*``, ``input.*`` (applied voltages) and
    ``process.*`` (wheel torques and lumped sums).  Known: commanded voltages, measurements and
    the states the ground contact holds at zero (``constant_states``)."""

    equations: tuple[Equation, ...]
    constant_states: tuple[str, ...]
    lumped_torques: tuple[tuple[str, ...], ...]

    def equation(self, name: str) -> Equation:
        """The equation called ``name``."""
        for eq in self.equations:
            if eq.name == name:
                return eq
        raise KeyError(name)

    def definer(self, unknown: str) -> Equation:
        """The equation that computes ``unknown`` in forward use."""
        for eq in self.equations:
            if eq.defines == unknown:
                return eq
        raise KeyError(unknown)


def _random_points(rng: np.random.Generator, n: int, constant: set[int]) -> np.ndarray:
    points = rng.uniform(0.3, 1.5, (n, N_STATES)) * rng.choice([-1.0, 1.0], (n, N_STATES))
    points[:, sorted(constant)] = 0.0
    return points


def _model_values(states, voltages, torques, parameters) -> tuple[np.ndarray, np.ndarray]:
    """Right-hand side and sensor outputs with the wheel torques as free inputs [N m]."""
    gain = -np.ones((len(states), N_MOTORS))  # tau = nominal * (1 + gain) + offset = offset
    return (
        state_derivative(states, voltages, parameters, torque_gain=gain, torque_offset=torques),
        sensor_outputs(states, parameters, torque_gain=gain, torque_offset=torques),
    )


def _wheel_torques(states: np.ndarray, parameters: np.ndarray) -> np.ndarray:
    zeros = np.zeros(N_MOTORS)
    out = np.empty((len(states), N_MOTORS))
    for k, state in enumerate(states):
        process_torques_row(state, zeros, zeros, parameters, out[k])
    return out


def derive_structural_model(
    parameters: RoverParameters | None = None, n_points: int = 4, seed: int = 0
) -> StructuralModel:
    """Read the rover's structure off ``model.state_derivative`` and ``model.sensor_outputs``.

    Constant states: the largest set whose derivatives stay exactly zero while the set is zero
    (the ground contact's roll, pitch, heave and their rates); the rover starts with them at
    zero, so they are known.  A function depends on a variable when perturbing that variable
    changes its value at any of ``n_points`` random points on that plane.
    """
    p = (parameters or RoverParameters()).to_vector()
    rng = np.random.default_rng(seed)
    constant = set(range(N_STATES))
    while True:
        states = _random_points(rng, n_points, constant)
        voltages = rng.uniform(-6.0, 6.0, (n_points, 2))
        torques = rng.uniform(-0.2, 0.2, (n_points, N_MOTORS))
        derivative, _ = _model_values(states, voltages, torques, p)
        moving = {i for i in constant if np.any(derivative[:, i] != 0.0)}
        if not moving:
            break
        constant -= moving
    driven = [i for i in range(N_STATES) if i not in constant]

    # Perturbed copies: one block per perturbed variable (driven states, voltages, torques).
    probes = [(("state", j)) for j in driven] + [("input", j) for j in range(2)]
    probes += [("process", j) for j in range(N_MOTORS)]
    f_base, h_base = _model_values(states, voltages, torques, p)
    tau_base = _wheel_torques(states, p)
    f_dep: dict[tuple[str, int], np.ndarray] = {}
    h_dep: dict[tuple[str, int], np.ndarray] = {}
    f_shift: dict[int, np.ndarray] = {}
    h_shift: dict[int, np.ndarray] = {}
    tau_dep: dict[int, np.ndarray] = {}
    for kind, j in probes:
        s, u, t = states.copy(), voltages.copy(), torques.copy()
        if kind == "state":
            s[:, j] += 0.37 * (1.0 + np.abs(s[:, j]))
            tau_dep[j] = np.any(_wheel_torques(s, p) != tau_base, axis=0)
        elif kind == "input":
            u[:, j] += 0.73
        else:
            t[:, j] += 0.011
        f, h = _model_values(s, u, t, p)
        f_dep[kind, j] = np.any(f != f_base, axis=0)
        h_dep[kind, j] = np.any(h != h_base, axis=0)
        if kind == "process":
            f_shift[j], h_shift[j] = f - f_base, h - h_base

    # Torques that move every equation identically enter only through their sum: lump them.
    groups: list[list[int]] = []
    for m in range(N_MOTORS):
        for group in groups:
            n = group[0]
            if np.allclose(f_shift[m], f_shift[n], rtol=1e-9, atol=1e-12) and np.allclose(
                h_shift[m], h_shift[n], rtol=1e-9, atol=1e-12
            ):
                group.append(m)
                break
        else:
            groups.append([m])
    torque_variable = {}
    equations: list[Equation] = []
    for group in groups:
        names = [PROCESS_NAMES[m] for m in group]
        variable = "process." + "+".join(names)
        for m in group:
            torque_variable[m] = variable
        if len(group) > 1:
            members = frozenset(f"process.{n}" for n in names)
            equations.append(
                Equation(f"sum.{'+'.join(names)}", members | {variable}, defines=variable)
            )

    def incidence(deps: dict[tuple[str, int], np.ndarray], row: int) -> frozenset[str]:
        unknowns = {f"state.{STATE_NAMES[j]}" for j in driven if deps["state", j][row]}
        unknowns |= {f"input.{INPUT_NAMES[j]}" for j in range(2) if deps["input", j][row]}
        unknowns |= {torque_variable[j] for j in range(N_MOTORS) if deps["process", j][row]}
        return frozenset(unknowns)

    for v in INPUT_NAMES:
        equations.append(
            Equation(
                f"actuator.{v}", frozenset({f"input.{v}"}), frozenset({f"input.{v}"}), f"input.{v}"
            )
        )
    for m, torque in enumerate(PROCESS_NAMES):
        states_used = {f"state.{STATE_NAMES[j]}" for j in driven if tau_dep[j][m]}
        equations.append(
            Equation(
                f"torque.{torque}",
                frozenset(states_used | {f"process.{torque}"}),
                frozenset({f"process.{torque}"}),
                f"process.{torque}",
            )
        )
    for i in driven:
        name = f"state.{STATE_NAMES[i]}"
        equations.append(
            Equation(f"dynamics.{STATE_NAMES[i]}", incidence(f_dep, i) | {name}, defines=name)
        )
    for c, channel in enumerate(OUTPUT_NAMES):
        equations.append(
            Equation(f"sensor.{channel}", incidence(h_dep, c), frozenset({f"output.{channel}"}))
        )
    return StructuralModel(
        equations=tuple(equations),
        constant_states=tuple(STATE_NAMES[i] for i in sorted(constant)),
        lumped_torques=tuple(tuple(PROCESS_NAMES[m] for m in g) for g in groups if len(g) > 1),
    )


def overdetermined_part(equations: Sequence[Equation]) -> tuple[Equation, ...]:
    """The structurally overdetermined part M+ of an equation set (Dulmage-Mendelsohn).

    With a maximum matching of equations to unknowns, M+ is every equation reachable from an
    unmatched equation along alternating paths (equation -> any of its unknowns -> the equation
    matched to it).  Empty when the set is just-determined (no redundancy, no residual).
    """
    unknowns = sorted(set().union(*(eq.unknowns for eq in equations)) if equations else set())
    if not unknowns:
        return tuple(equations)
    index = {v: k for k, v in enumerate(unknowns)}
    rows = [r for r, eq in enumerate(equations) for _ in eq.unknowns]
    cols = [index[v] for eq in equations for v in eq.unknowns]
    graph = scipy.sparse.csr_matrix(
        (np.ones(len(rows)), (rows, cols)), shape=(len(equations), len(unknowns))
    )
    matched = maximum_bipartite_matching(graph, perm_type="column")
    owner = {int(c): r for r, c in enumerate(matched) if c >= 0}
    frontier = [r for r, c in enumerate(matched) if c < 0]
    reached = set(frontier)
    while frontier:
        row = frontier.pop()
        for variable in equations[row].unknowns:
            other = owner.get(index[variable])
            if other is not None and other not in reached:
                reached.add(other)
                frontier.append(other)
    return tuple(eq for r, eq in enumerate(equations) if r in reached)


def _ancestors(
    model: StructuralModel, unknowns: frozenset[str], through_actuators: bool
) -> set[str]:
    """Equations a forward (causal) computation of ``unknowns`` passes through."""
    used: set[str] = set()
    stack, seen = list(unknowns), set()
    while stack:
        variable = stack.pop()
        if variable in seen:
            continue
        seen.add(variable)
        eq = model.definer(variable)
        if eq.name.startswith("actuator.") and not through_actuators:
            continue  # an InvSim module solves for the applied voltage itself
        used.add(eq.name)
        stack.extend(eq.unknowns - {variable})
    return used


def _needed(equations: Sequence[Equation], targets: frozenset[str]) -> set[Equation]:
    """The equations of a just-determined set that computing ``targets`` needs.

    An InvSim module solves its inversion and the model after it as one square system; under a
    perfect matching each unknown is computed by one equation, and the targets need the
    equations that compute them and, recursively, every unknown those use (the blocks below
    them in the Dulmage-Mendelsohn order: the encoder module's left voltage needs encoder_1 only).
    """
    equations = list(equations)
    unknowns = sorted(set().union(*(eq.unknowns for eq in equations)))
    index = {v: k for k, v in enumerate(unknowns)}
    rows = [r for r, eq in enumerate(equations) for _ in eq.unknowns]
    cols = [index[v] for eq in equations for v in eq.unknowns]
    graph = scipy.sparse.csr_matrix(
        (np.ones(len(rows)), (rows, cols)), shape=(len(equations), len(unknowns))
    )
    matched = maximum_bipartite_matching(graph, perm_type="column")
    if len(unknowns) != len(equations) or np.any(matched < 0):
        raise ValueError("an InvSim module's equations must be just-determined")
    computed_by = {unknowns[c]: equations[r] for r, c in enumerate(matched)}
    needed: set[Equation] = set()
    stack, seen = list(targets), set()
    while stack:
        variable = stack.pop()
        if variable not in seen:
            seen.add(variable)
            eq = computed_by[variable]
            needed.add(eq)
            stack.extend(eq.unknowns - {variable})
    return needed


def driving_equations(module: InvSimModule, model: StructuralModel) -> tuple[Equation, ...]:
    """The module's two matching conditions, one equation each.

    Model side: the unknowns of the driving channel's sensor equation.  Measured side: every
    output whose value or rate changes the module's measured quantity (``measured_quantities_row``
    perturbed at random points), so the IMU module's accelerometer condition, which ties the body
    velocity to the motion-capture one, carries the pose sensors' faults too.
    """
    rng = np.random.default_rng(0)
    vector = module.to_vector()
    base, probe = np.empty(2), np.empty(2)
    measured: list[set[str]] = [set(), set()]
    for _ in range(4):
        output, rate = rng.uniform(0.3, 1.5, (2, len(OUTPUT_NAMES)))
        measured_quantities_row(vector, output, rate, base)
        for c, channel in enumerate(OUTPUT_NAMES):
            for k in range(2):
                signals = [output.copy(), rate.copy()]
                signals[k][c] += 0.37
                measured_quantities_row(vector, *signals, probe)
                for j in range(2):
                    if probe[j] != base[j]:
                        measured[j].add(f"output.{channel}")
    return tuple(
        Equation(
            f"drive.{module.name}.{channel}",
            model.equation(f"sensor.{channel}").unknowns,
            frozenset(measured[j]),
        )
        for j, channel in enumerate(module.channels)
    )


def residual_equations(
    name: str, model: StructuralModel, modules: Sequence[InvSimModule]
) -> tuple[Equation, ...]:
    """The equations a residual's two estimators pass through, from its name alone."""
    group, variable, estimate, reference = parse_residual_name(name)
    by_name = {m.name: m for m in modules}
    if group == "output":
        target = model.equation(f"sensor.{variable}").unknowns
    elif group == "state" and variable in model.constant_states:
        target = frozenset()
    else:
        target = frozenset({f"{'state' if group == 'state' else group}.{variable}"})

    def estimator_equations(estimator: str) -> set[Equation]:
        if estimator == MEASURED:
            if group not in ("output", "input"):
                raise ValueError(f"{name}: only outputs and inputs are measured")
            kind = "sensor" if group == "output" else "actuator"
            return {model.equation(f"{kind}.{variable}")}
        if estimator == FORWARD:
            return {model.equation(n) for n in _ancestors(model, target, through_actuators=True)}
        if estimator not in by_name:
            raise ValueError(
                f"{name}: unknown estimator {estimator!r}; modules: {', '.join(by_name)}"
            )
        drive = driving_equations(by_name[estimator], model)
        driving = frozenset().union(*(eq.unknowns for eq in drive))
        solved = _ancestors(model, driving, False) | _ancestors(model, target, False)
        return _needed([*drive, *(model.equation(n) for n in sorted(solved))], target)

    used = estimator_equations(estimate) | estimator_equations(reference)
    return tuple(sorted(used, key=lambda eq: eq.name))


def structural_signature(
    names: Sequence[str],
    modules: Sequence[InvSimModule] | None = None,
    model: StructuralModel | None = None,
) -> SignatureMatrix:
    """Structural fault signature of the named residuals (see the module docstring)."""
    modules = SuiteConfig().modules if modules is None else modules
    model = model or derive_structural_model()
    modes = (NO_FAULT, *all_fault_modes())
    matrix = np.zeros((len(names), len(modes)), dtype=np.int8)
    for r, name in enumerate(names):
        group, variable, _, reference = parse_residual_name(name)
        if reference == REDUNDANT:  # model-free: its structure is the sensors it reads
            sensors = SENSORS_READ[variable]
            for sensor in sensors if len(sensors) > 1 else ():  # one sensor alone: no structure
                matrix[r, modes.index(f"output.{sensor}")] = 1
            continue
        for eq in overdetermined_part(residual_equations(name, model, modules)):
            for fault in eq.faults:
                matrix[r, modes.index(fault)] = 1
    return SignatureMatrix(tuple(names), modes, matrix)


# --------------------------------------------------------------------------------------------
# Empirical signature, from simulated faults
# --------------------------------------------------------------------------------------------

DEFAULT_MAGNITUDES: dict[str, float] = {
    "position": 0.05,  # m
    "roll": 0.02,  # rad
    "pitch": 0.02,
    "yaw": 0.02,
    "accel": 0.2,  # m/s^2 (the paper's 0.5 already drives the IMU InvSim to the torque limit)
    "gyro": 0.02,  # rad/s
    "encoder": 0.5,  # rad/s
    "voltage": 1.0,  # V, the paper's input fault
    "torque": 0.05,  # N m, the paper's process fault (motor peak 0.237)
}
"""Moderate step sizes by channel prefix: the paper's where it gives one, else 10-100 times the
realistic sensor noise."""


@dataclass(frozen=True)
class EmpiricalConfig:
    """How :func:`empirical_signature` simulates: onsets [s], run length [s], step sizes, and the
    threshold in units of each residual's nominal spread (robust std over ``n_nominal_runs``
    fault-free runs with ``noise``, after ``warmup_s``)."""

    onsets: tuple[float, ...] = (8.0, 16.0)
    duration: float = 24.0
    magnitudes: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_MAGNITUDES))
    relative_threshold: float = 1.0
    noise: SensorNoise = field(default_factory=SensorNoise.realistic)
    n_nominal_runs: int = 8
    nominal_seed: int = 1000
    warmup_s: float = 1.0

    def magnitude(self, mode: str) -> float:
        """The step size of a mode, by its channel's prefix."""
        channel = mode.split(".", 1)[1]
        for prefix, value in self.magnitudes.items():
            if channel.startswith(prefix):
                return value
        raise KeyError(f"EmpiricalConfig.magnitudes has no entry for {mode!r}")


def robust_scale(samples: np.ndarray, axis: int = 0, floor: float = 1e-12) -> np.ndarray:
    """Robust standard deviation: 1.4826 x median absolute deviation (floored)."""
    median = np.median(samples, axis=axis, keepdims=True)
    return np.maximum(1.4826 * np.median(np.abs(samples - median), axis=axis), floor)


def empirical_signature(config: EmpiricalConfig | None = None) -> SignatureMatrix:
    """Empirical signature; ``strength`` holds the largest deviation over the onsets, in units
    of the residual's nominal spread."""
    config = config or EmpiricalConfig()
    modes = all_fault_modes()
    # The noisy runs give each residual's scale, so they run the fault runs' suite (the paper's,
    # on filtered derivatives), not the robust one, whose residual list differs.
    nominal = simulate_batch(
        [
            Scenario(duration=config.duration, seed=config.nominal_seed + k, noise=config.noise)
            for k in range(config.n_nominal_runs)
        ],
        SuiteConfig(derivatives="filter"),
    )
    warm = nominal[0].time >= config.warmup_s
    scale = robust_scale(np.concatenate([run.residuals[warm] for run in nominal]))
    scenarios = [Scenario(duration=config.duration)]
    for onset, mode in itertools.product(config.onsets, modes):
        location, channel = mode.split(".")
        fault = Fault(location, channel, config.magnitude(mode), onset=onset)
        scenarios.append(Scenario(faults=(fault,), duration=config.duration))
    runs = simulate_batch(scenarios)
    reference, time = runs[0].residuals, runs[0].time
    strength = np.zeros((len(runs[0].names), 1 + len(modes)))
    for run in runs[1:]:
        fault = run.scenario.faults[0]
        after = time >= fault.onset
        deviation = np.abs(run.residuals[after] - reference[after]).max(axis=0) / scale
        column = 1 + modes.index(fault.name)
        strength[:, column] = np.maximum(strength[:, column], np.nan_to_num(deviation, nan=np.inf))
    matrix = (strength > config.relative_threshold).astype(np.int8)
    return SignatureMatrix(runs[0].names, (NO_FAULT, *modes), matrix, strength, scale)


# --------------------------------------------------------------------------------------------
# Comparison, isolability, plots, report
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Disagreement:
    """One entry where two signature matrices differ."""

    residual: str
    mode: str
    structural: int
    empirical: int
    strength: float | None  # the empirical evidence, in nominal-spread units


def compare_signatures(
    structural: SignatureMatrix, empirical: SignatureMatrix
) -> list[Disagreement]:
    """Every (residual, mode) where the two matrices differ, residual by residual."""
    empirical = empirical.for_residuals(structural.residual_names)
    out = []
    for r, m in zip(*np.nonzero(structural.matrix != empirical.matrix), strict=True):
        strength = None if empirical.strength is None else float(empirical.strength[r, m])
        out.append(
            Disagreement(
                structural.residual_names[r],
                structural.modes[m],
                int(structural.matrix[r, m]),
                int(empirical.matrix[r, m]),
                strength,
            )
        )
    return out


def isolability_matrix(signature: SignatureMatrix, exoneration: bool = False) -> np.ndarray:
    """``im[i, j] = 1`` where single fault i cannot be told from fault j (over the fault modes).

    Without exoneration (consistency-based reasoning) fault i is isolable from j when some
    residual is sensitive to i and not to j; with exoneration, when their columns differ.  A mode
    with an empty column is not detectable and cannot be told from anything.
    """
    s = signature.matrix[:, 1:].astype(bool)
    if exoneration:
        im = ~np.any(s[:, :, None] != s[:, None, :], axis=0)
    else:
        im = ~np.any(s[:, :, None] & ~s[:, None, :], axis=0)
    undetectable = ~s.any(axis=0)
    im[undetectable, :] = True
    return im.astype(np.int8)


def isolability_classes(
    signature: SignatureMatrix, exoneration: bool = False
) -> list[tuple[str, ...]]:
    """Modes grouped into classes of mutually non-isolable faults, in catalogue order."""
    im = isolability_matrix(signature, exoneration).astype(bool)
    mutual = im & im.T
    modes = signature.fault_modes
    classes: list[tuple[str, ...]] = []
    assigned: set[int] = set()
    for i in range(len(modes)):
        if i not in assigned:
            members = [j for j in range(len(modes)) if mutual[i, j] and j not in assigned]
            assigned.update(members)
            classes.append(tuple(modes[j] for j in members))
    return classes


def merged_classes(signature: SignatureMatrix, exoneration: bool = False) -> list[tuple[str, ...]]:
    """Only the classes with more than one mode: the merges the matrix forces."""
    return [c for c in isolability_classes(signature, exoneration) if len(c) > 1]


def signature_figure(signature: SignatureMatrix, title: str = "") -> Figure:
    """Signature matrix and isolability matrix side by side, labels legible at 100 dpi."""
    im = isolability_matrix(signature)
    n_res, n_modes = signature.matrix.shape
    figure = new_figure(20, max(9.0, 0.16 * n_res + 3.0))
    left, right = figure.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.1]})
    left.imshow(signature.matrix, aspect="auto", cmap="Greys", vmin=0, vmax=1, interpolation="none")
    left.set_xticks(range(n_modes), signature.modes, rotation=90, fontsize=8)
    left.set_yticks(range(n_res), signature.residual_names, fontsize=7.5)
    left.set_title(f"fault signature matrix ({title})" if title else "fault signature matrix")
    left.set_xlabel("fault mode (black: the residual responds)")
    right.imshow(im, cmap="Greys", vmin=0, vmax=1, interpolation="none")
    right.set_xticks(range(n_modes - 1), signature.fault_modes, rotation=90, fontsize=8)
    right.set_yticks(range(n_modes - 1), signature.fault_modes, fontsize=8)
    right.set_title("isolability (black: row fault not isolable from column fault)")
    return figure


def signature_report(structural: SignatureMatrix, empirical: SignatureMatrix) -> str:
    """A plain-text report: merges in each view, then every disagreement with its evidence."""
    lines = []
    for label, sig in (("structural", structural), ("empirical", empirical)):
        ones = int(sig.matrix.sum())
        merges = merged_classes(sig)
        lines.append(
            f"{label}: {ones} sensitive entries; merged classes: "
            + ("; ".join(" ~ ".join(c) for c in merges) or "none")
        )
        for zero_row in [
            n for n, row in zip(sig.residual_names, sig.matrix, strict=True) if not row.any()
        ]:
            lines.append(f"  {label}: {zero_row} is sensitive to no fault")
    disagreements = compare_signatures(structural, empirical)
    lines.append(
        f"{len(disagreements)} disagreements (S = structural, E = empirical; "
        "evidence in units of the residual's nominal spread):"
    )
    for d in disagreements:
        evidence = "" if d.strength is None else f"  [{d.strength:.3g}]"
        lines.append(f"  S={d.structural} E={d.empirical}  {d.mode:24s} {d.residual}{evidence}")
    return "\n".join(lines)
