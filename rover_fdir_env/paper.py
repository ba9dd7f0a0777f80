"""The paper's three cases (section 5, Figs 8-11), their figures of merit and their bounds.

Each case is a 30 s run on the default path with a step fault from t = 15 s, no noise and an
exact model (``paper-cases.md``).  :func:`run_paper_cases` runs them in one batch and returns,
for each, the runs and a list of :class:`Merit` lines (a measured figure beside its bound).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .faults import Fault
from .model import OUTPUT_NAMES
from .scenarios import Scenario
from .simulation import Run, simulate_batch

ONSET = 15.0


@dataclass(frozen=True)
class Merit:
    """One figure of merit: what was measured, its value, and the bound it must stay under."""

    case: str
    description: str
    value: float
    bound: float
    unit: str

    @property
    def passed(self) -> bool:
        """True when the figure is finite and within its bound."""
        return bool(np.isfinite(self.value) and self.value <= self.bound)

    def __str__(self) -> str:
        verdict = "ok  " if self.passed else "FAIL"
        figure = f"{self.value:11.3g} {self.unit} <= {self.bound:g} {self.unit}"
        return f"{verdict} {self.case:<10} {self.description:<58} {figure}"


PAPER_FAULTS: dict[str, Fault] = {
    "case1": Fault("output", "accel_x", 0.5, onset=ONSET),
    "case2": Fault("input", "voltage_left", 1.0, onset=ONSET),
    "case3": Fault("process", "torque_left", 0.05, onset=ONSET),
    "case3_peak": Fault("process", "torque_left", 0.1, onset=ONSET),
}


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def output_case_merits(run: Run, case: str = "case1") -> list[Merit]:
    """Case 1: the faulted channel's output residual equals the fault; the others stay at zero."""
    fault = run.scenario.faults[0]
    own = run.residual(f"output.{fault.channel}:measured-forward")
    others = max(
        float(np.max(np.abs(run.residual(f"output.{c}:measured-forward"))))
        for c in OUTPUT_NAMES
        if c != fault.channel
    )
    return [
        Merit(
            case,
            f"max |r_{fault.channel} - fault|",
            float(np.max(np.abs(own - fault.value(run.time)))),
            1e-9,
            "",
        ),
        Merit(case, "max |other output residuals|", others, 1e-9, ""),
    ]


def input_case_merits(run: Run, case: str = "case2") -> list[Merit]:
    """Case 2: both InvSim input residuals are ~0 before the fault and follow it after."""
    fault = run.scenario.faults[0]
    before = (run.time > 1.0) & (run.time < fault.onset)
    after = run.time >= fault.onset + 0.5
    merits = []
    for module in run.module_names:
        residual = run.residual(f"input.{fault.channel}:{module}-measured")
        merits.append(
            Merit(
                case,
                f"{module}: max |r| before the fault",
                float(np.max(np.abs(residual[before]))),
                0.01,
                "V",
            )
        )
        error = residual[after] - fault.value(run.time[after])
        merits.append(
            Merit(
                case,
                f"{module}: RMS(r - fault) from {fault.onset + 0.5:g} s",
                _rms(error),
                0.01,
                "V",
            )
        )
    return merits


def process_case_merits(run: Run, case: str = "case3") -> list[Merit]:
    """Case 3: IMU-driven torque residuals follow the fault; encoder-driven ones stay at zero."""
    fault = run.scenario.faults[0]
    after = run.time >= fault.onset + 1.0
    faulted = {"torque_left": ("torque_1", "torque_2"), "torque_right": ("torque_3", "torque_4")}[
        fault.channel
    ]
    magnitude = abs(fault.magnitude)
    merits = []
    for torque in ("torque_1", "torque_2", "torque_3", "torque_4"):
        expected = fault.magnitude if torque in faulted else 0.0
        imu = run.residual(f"process.{torque}:invsim_imu-forward")[after]
        encoder = run.residual(f"process.{torque}:invsim_encoder-forward")[after]
        bound = 5.0 if torque in faulted else 2.0
        merits.append(
            Merit(
                case,
                f"invsim_imu {torque}: RMS error / fault",
                100 * _rms(imu - expected) / magnitude,
                bound,
                "%",
            )
        )
        merits.append(
            Merit(
                case,
                f"invsim_encoder {torque}: RMS / fault",
                100 * _rms(encoder) / magnitude,
                1.0,
                "%",
            )
        )
    return merits


def peak_case_merits(run: Run, case: str = "case3_peak") -> list[Merit]:
    """Case 3 at 0.1 N m: InvSim reports steps it cannot match; every residual stays finite."""
    unconverged = sum(int(np.sum(run.diagnostic(m, "converged") == 0)) for m in run.module_names)
    merits = [
        Merit(
            case, "non-finite residual samples", float(np.sum(~np.isfinite(run.residuals))), 0.0, ""
        )
    ]
    merits.append(
        Merit(
            case, "unconverged InvSim steps (reported, not bounded)", float(unconverged), np.inf, ""
        )
    )
    return merits


MERIT_FUNCTIONS = {
    "case1": output_case_merits,
    "case2": input_case_merits,
    "case3": process_case_merits,
    "case3_peak": peak_case_merits,
}


def run_paper_cases(duration: float = 30.0) -> tuple[dict[str, Run], list[Merit]]:
    """Run every paper case in one batch; return the runs by case name and all merits."""
    scenarios = [Scenario(faults=(fault,), duration=duration) for fault in PAPER_FAULTS.values()]
    runs = dict(zip(PAPER_FAULTS, simulate_batch(scenarios, record_estimates=True), strict=True))
    merits = [merit for case, run in runs.items() for merit in MERIT_FUNCTIONS[case](run, case)]
    return runs, merits
