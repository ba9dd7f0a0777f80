"""The rover's structural model and the structure of each residual (Frisk & Krysander).

The structural model (paper Fig. 6: voltages -> motors -> wheel torques -> rigid body -> IMU and
motion capture; motors -> encoders) is read off the model code itself, by perturbing its
right-hand side and sensor functions at random points of the plane the ground contact holds the
rover on.  Wheel torques that enter the body identically (the two of a side: the body sees their
sum) are lumped into one variable.  Each residual's equation set is what its two estimators pass
through (forward: the model from the measured voltages; an InvSim module: the inversion of its
two driving channels, then the model from the voltages it found; measured: the sensor or the
actuator equation); :func:`overdetermined_part` (Dulmage-Mendelsohn, one maximum matching) keeps
the equations a residual can check.  ``classifiers.signatures`` turns this into signature
matrices.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import maximum_bipartite_matching

from .fault_classes import FAULT_CLASSES
from .faults import PAIRED_TORQUES
from .invsim import InvSimModule, measured_quantities_row
from .model import (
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
from .parameters import RoverParameters
from .residuals import parse_residual_name

MEASURED, FORWARD, REDUNDANT = "measured", "forward", "redundant"
"""Estimator names the structure treats specially (``residuals.SuiteConfig.estimator_names``)."""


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


def load_equivalent_classes(
    parameters: RoverParameters | None = None, n_points: int = 8, seed: int = 0
) -> tuple[str, ...]:
    """Input and process fault classes whose effect on the rover an external load reproduces.

    At each of ``n_points`` random points of the plane (random voltages), the change a fault
    makes to the right-hand side and the sensor outputs is compared with the changes of the six
    body-frame load components (:class:`~rover_fdir_env.disturbances.Disturbance`'s force and
    moment).  A class whose change lies in their span at every point (least-squares residual
    below 1e-9 of its size) acts on the rover as some load does, so no residual of these
    sensors can tell the two apart; only the time course can (a fault's onset against a load's
    slow variation).  The wheel torques are such a class: they enter only the body's force and
    yaw moment (the motors are not loaded by the body), and so does a load.  Output faults are
    not tested: they change the sensors alone, where a load always changes the motion.
    """
    p = (parameters or RoverParameters()).to_vector()
    constant = {
        STATE_NAMES.index(name) for name in derive_structural_model(parameters).constant_states
    }
    rng = np.random.default_rng(seed)
    states = _random_points(rng, n_points, constant)
    voltages = rng.uniform(-6.0, 6.0, (n_points, 2))

    def response(
        volts: np.ndarray, offset: np.ndarray | None = None, load: np.ndarray | None = None
    ) -> np.ndarray:
        """``(n, states + outputs)``: right-hand side and sensor outputs at the points."""
        derivative = state_derivative(states, volts, p, torque_offset=offset, disturbance=load)
        outputs = sensor_outputs(states, p, torque_offset=offset, disturbance=load)
        return np.concatenate([derivative, outputs], axis=1)

    base = response(voltages)
    loads = np.stack(
        [response(voltages, load=np.tile(np.eye(6)[k], (n_points, 1))) - base for k in range(6)],
        axis=-1,
    )
    effects = {}
    for side, name in enumerate(INPUT_NAMES):
        shifted = voltages.copy()
        shifted[:, side] += 0.5
        effects[f"input.{name}"] = response(shifted) - base
    for channel, motors in PAIRED_TORQUES.items():
        offset = np.zeros((n_points, N_MOTORS))
        offset[:, [PROCESS_NAMES.index(m) for m in motors]] = 0.01
        effects[f"process.{channel}"] = response(voltages, offset=offset) - base
    equivalent = []
    for name, effect in effects.items():
        residuals = [
            np.linalg.norm(
                loads[k] @ np.linalg.lstsq(loads[k], effect[k], rcond=None)[0] - effect[k]
            )
            for k in range(n_points)
        ]
        if max(residuals) <= 1e-9 * np.abs(effect).max():
            equivalent.append(name)
    return tuple(name for name in FAULT_CLASSES if name in equivalent)


def _matching(equations: Sequence[Equation], unknowns: Sequence[str]) -> np.ndarray:
    """A maximum matching of the equations-by-unknowns bipartite graph: ``matched[r]`` is the
    unknown (index into ``unknowns``) equation ``r`` is matched to, ``-1`` where none."""
    index = {v: k for k, v in enumerate(unknowns)}
    rows = [r for r, eq in enumerate(equations) for _ in eq.unknowns]
    cols = [index[v] for eq in equations for v in eq.unknowns]
    graph = scipy.sparse.csr_matrix(
        (np.ones(len(rows)), (rows, cols)), shape=(len(equations), len(unknowns))
    )
    return maximum_bipartite_matching(graph, perm_type="column")


def overdetermined_part(equations: Sequence[Equation]) -> tuple[Equation, ...]:
    """The structurally overdetermined part M+ of an equation set (Dulmage-Mendelsohn).

    With a maximum matching of equations to unknowns, M+ is every equation reachable from an
    unmatched equation along alternating paths (equation -> any of its unknowns -> the equation
    matched to it).  Empty when the set is just-determined (no redundancy, no residual).
    """
    unknowns = sorted(set().union(*(eq.unknowns for eq in equations)) if equations else set())
    if not unknowns:
        return tuple(equations)
    matched = _matching(equations, unknowns)
    index = {v: k for k, v in enumerate(unknowns)}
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
    matched = _matching(equations, unknowns)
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
