"""Fault signature matrices and isolability of the residual suite (Frisk & Krysander's toolbox).

A :class:`SignatureMatrix` is residuals x fault modes, 0/1, with ``no_fault`` as column 0 (always
zero).  It is derived two ways:

* **structurally** (:func:`structural_signature`, on :mod:`rover_fdir_env.structure`): a
  structural model of the rover (paper Fig. 6:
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
(magnitude-free, and a structural zero is a guarantee); it also says which faults each residual
must catch in the analytic baseline's trip report.  ``classifiers.analytic`` isolates by response
patterns learned from training faults, not by these 0/1 columns (its docstring says why).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from matplotlib.figure import Figure

from rover_fdir_env import Fault, Scenario, SensorNoise, SuiteConfig, simulate_batch
from rover_fdir_env.fault_classes import MERGED_MODES, NO_FAULT, all_fault_modes
from rover_fdir_env.invsim import InvSimModule
from rover_fdir_env.plots import new_figure
from rover_fdir_env.redundancy import SENSORS_READ
from rover_fdir_env.residuals import parse_residual_name
from rover_fdir_env.structure import (
    REDUNDANT,
    StructuralModel,
    derive_structural_model,
    overdetermined_part,
    residual_equations,
)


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
# Structural signature, from the structural model (rover_fdir_env.structure)
# --------------------------------------------------------------------------------------------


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
        if group == "noise":  # its sensor's own noise level: only that sensor moves it
            matrix[r, modes.index(f"output.{variable}")] = 1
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
