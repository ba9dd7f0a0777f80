"""How well the residual suite stands up to model mismatch, loads and random paths.

For the old suite (the paper's, run on filtered derivatives, as the project ran noisy episodes
before the robust-residuals work), the new default (:meth:`SuiteConfig.for_measurements`) and
the new default without its nominal fit (``no fit``, what the fit buys), in one run on the same
episodes (``--suites`` picks them; ``"no open-loop yaw rate"`` is the new default without its
two open-loop ``gyro_z`` residuals):

* per residual, the nominal spread of its 2-s window means under noise only and under the full
  training conditions (noise, +-5 % mismatch, loads on 20 % of runs, random paths), their ratio,
  and the worst fault-free excursion in units of the full-condition spread;
* the share of faults *buried* in nominal behaviour, overall, by class and by profile, beside
  the share of the same faults buried under noise only (exact parameters, no loads, against the
  noise-only spreads): the suite's floor, which robustness to mismatch and loads cannot lower
  (the paper's suite, whose open-loop pose is exact there, shows how far below it the sensors
  reach with an exact model); and the share of output faults that are *unshowable*: their own
  sensor's reading moves, in the same window, by less than 5 of that sensor's noise spreads
  (:meth:`SensorNoise.window_mean_std`), so no residual that compares the sensor with an
  estimate of its value, however exact, shows them (a gain fault of an accelerometer that reads
  nearly zero while the rover cruises);
* for suites with the nominal fit, how often its change test stopped the fit of a fault-free
  run under the training conditions, when, and which residuals fired it (``Run.fit_change``):
  a stopped fit learns no more, so what it fires on in fault-free runs widens the spreads;
* and, for the faults, whether the fit had stopped before the onset, stopped at the fault's
  first 0.5 s blocks, later (the fault partly learnt as normal behaviour) or never (learnt),
  overall, by class and by profile.

The method is ``../shared/tools/buried_faults.py``'s: a residual's spread is the robust standard
deviation (1.4826 x MAD) of its 2-s window means minus the run's own 1.0-2.5 s level over
fault-free runs; each fault scenario is simulated with and without its fault, its response is the
2-s window mean of the difference from onset + 0.5 s, and it is buried when its best
``|response| / spread`` over all residuals is below 5.  Residuals that are identically zero in
nominal runs (spread below ``1e-12``) are listed apart: their ratio is not defined.

Every share comes with its 95 % Wilson interval and sample size; the default 2,048 faults give
about 100 of each class.  The worst excursion is also given over the runs without a load and
at the 99.9th percentile of the windows, and each class's buried share also among its showable
faults (output faults not unshowable; every input and process fault): the figures the
robust-residuals issue's criteria would read under the restatement its notes ask for.

    python benchmarks/residual_robustness.py            # 1,000 nominal runs per condition
    python benchmarks/residual_robustness.py --quick    # 128 nominal runs, 128 faults
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from rover_fdir_env import Disturbance, Fault, nominal_fit
from rover_fdir_env.fault_classes import fault_class
from rover_fdir_env.model import OUTPUT_NAMES, OUTPUT_STATE
from rover_fdir_env.nominal_fit import FitChange
from rover_fdir_env.residuals import SuiteConfig
from rover_fdir_env.scenarios import SamplerConfig, Scenario, ScenarioSampler
from rover_fdir_env.simulation import Run, simulate_batch
from training.metrics import wilson_interval
from training.presets import TRAIN_SAMPLER

TRAINING = TRAIN_SAMPLER
"""The benchmark's training sampler, as the robust-residuals issue measured it."""
NOISE_ONLY = dataclasses.replace(TRAIN_SAMPLER, mismatch_level=0.0, disturbance_probability=0.0)
BURIED_BELOW = 5.0
SILENT_SPREAD = 1e-12
BLOCK_STEPS = 10  # kernel steps of 0.01 s in a 0.1 s block
WINDOW_BLOCKS = 20  # a 2-s window
LEVEL_BLOCKS = slice(10, 25)  # the run's own 1.0-2.5 s level
FIRST_WINDOW_BLOCK = 30  # nominal windows from 3 s on
WINDOW_STEPS = WINDOW_BLOCKS * BLOCK_STEPS
LEVEL_STEPS = (LEVEL_BLOCKS.stop - LEVEL_BLOCKS.start) * BLOCK_STEPS
EXCURSION_QUANTILE = 0.999  # of the fault-free windows: 13 of the 13,000 of 1,000 runs beyond it
CLASS_BURIED_LIMIT = 0.25  # the robust-residuals issue's most for any class
NOMINAL_SEED = 9000  # fault-free run k is the sampler's scenario NOMINAL_SEED + k
FAULT_SEED = 5000  # fault scenario k is the sampler's scenario FAULT_SEED + k

SuiteFor = Callable[[Scenario], SuiteConfig]
SUITES: dict[str, SuiteFor] = {
    "old": lambda s: SuiteConfig(parameters=s.parameters, derivatives="filter"),
    "no fit": lambda s: dataclasses.replace(
        SuiteConfig.for_measurements(True, s.parameters), fit_nominal=False
    ),
    "new": lambda s: SuiteConfig.for_measurements(True, s.parameters),
    "no open-loop yaw rate": lambda s: dataclasses.replace(
        SuiteConfig.for_measurements(True, s.parameters), open_loop_yaw_rate=False
    ),
    "no noise levels": lambda s: dataclasses.replace(
        SuiteConfig.for_measurements(True, s.parameters), noise_levels=False
    ),
}
DEFAULT_SUITES = ("old", "no fit", "new")
"""What a plain run measures; on request ``no open-loop yaw rate`` (the default without the two
``gyro_z`` residuals its 3x criterion fails on, see :class:`SuiteConfig`) and ``no noise levels``
(the default without the sensor noise levels, the default suite of 0.1.0)."""


@dataclasses.dataclass(frozen=True)
class SuiteMeasurement:
    """What one run measures of one suite: per residual its names, nominal spreads under noise
    only and the training conditions and worst excursion; the fit's change-test stops of the
    fault-free runs; and the faults' outcomes under noise only and the training conditions."""

    names: tuple[str, ...]
    spread_quiet: np.ndarray
    spread_full: np.ndarray
    excursion: np.ndarray
    excursion_unloaded: np.ndarray  # the same over the runs without a load
    excursion_quantile: np.ndarray  # EXCURSION_QUANTILE of the windows, in spreads
    n_unloaded: int
    changes: list
    quiet_outcomes: list
    outcomes: list


NEW_ESTIMATORS = ("redundant",)
"""Estimators the old suite did not have: its figures leave their residuals out."""


def block_means(residuals: np.ndarray) -> np.ndarray:
    """0.1 s block means ``(N, T/10, R)`` of ``(N, T, R)`` residuals; non-finite made huge."""
    x = np.nan_to_num(residuals, nan=1e6, posinf=1e6, neginf=-1e6)
    n = (x.shape[1] // BLOCK_STEPS) * BLOCK_STEPS
    x = x[:, x.shape[1] - n :]
    return x.reshape(x.shape[0], n // BLOCK_STEPS, BLOCK_STEPS, -1).mean(2)


def simulate_blocks(
    scenarios: Sequence[Scenario], suite: SuiteFor
) -> tuple[tuple, np.ndarray, list[FitChange | None], list[Run]]:
    """Residual names, 0.1 s block means of a batch of scenarios under one suite, where each
    run's nominal fit was stopped, and the runs."""
    runs = simulate_batch(list(scenarios), suite(scenarios[0]))
    names = runs[0].names
    if suite is SUITES["old"]:
        keep = [i for i, n in enumerate(names) if n.rsplit("-", 1)[1] not in NEW_ESTIMATORS]
    else:
        keep = list(range(len(names)))
    residuals = np.stack([run.residuals[:, keep] for run in runs])
    changes = [run.fit_change for run in runs]
    return tuple(names[i] for i in keep), block_means(residuals), changes, runs


def nominal_windows(blocks: np.ndarray) -> np.ndarray:
    """2-s window means minus each run's 1.0-2.5 s level: ``(runs, windows, R)``, from 3 s on
    and as ``../shared/tools/buried_faults.py`` counts them (13 in a 30 s run: the window that
    ends with the run is left out)."""
    reference = blocks[:, LEVEL_BLOCKS].mean(1, keepdims=True)
    starts = range(FIRST_WINDOW_BLOCK, blocks.shape[1] - WINDOW_BLOCKS, WINDOW_BLOCKS)
    windows = [blocks[:, a : a + WINDOW_BLOCKS].mean(1) for a in starts]
    return np.stack(windows, axis=1) - reference


def robust_spread(windows: np.ndarray) -> np.ndarray:
    flat = windows.reshape(-1, windows.shape[-1])
    return 1.4826 * np.median(np.abs(flat - np.median(flat, 0)), 0)


def batch_windows(
    scenarios: Sequence[Scenario], batch: int, suite: SuiteFor, label: str
) -> tuple[tuple[str, ...], np.ndarray, list[FitChange | None]]:
    """Residual names, each run's 2-s windows (:func:`nominal_windows`) and where its fit
    stopped, simulated ``batch`` runs at a time."""
    names, windows, changes = (), [], []
    for start in tqdm(range(0, len(scenarios), batch), desc=label, leave=False, file=sys.stderr):
        names, blocks, stopped, _ = simulate_blocks(scenarios[start : start + batch], suite)
        windows.append(nominal_windows(blocks))
        changes += stopped
    return names, np.concatenate(windows), changes


def run_nominal(conditions: SamplerConfig, n_runs: int, batch: int, suite: SuiteFor, label: str):
    """Per fault-free run: its 2-s windows (:func:`nominal_windows`), where its fit stopped and
    whether it carried a load."""
    sampler = ScenarioSampler(dataclasses.replace(conditions, no_fault_probability=1.0))
    scenarios = [sampler.sample(NOMINAL_SEED + k) for k in range(n_runs)]
    names, windows, changes = batch_windows(scenarios, batch, suite, label)
    loaded = np.array([scenario.disturbance != Disturbance() for scenario in scenarios])
    return names, windows, changes, loaded


def excursions(windows: np.ndarray, spread: np.ndarray, quantile: float = 1.0) -> np.ndarray:
    """Each residual's largest ``|window|`` (or that ``quantile`` of them) over ``(runs,
    windows, R)``, in units of its ``spread`` (floored at ``SILENT_SPREAD``)."""
    flat = np.abs(windows).reshape(-1, windows.shape[-1])
    tail = flat.max(axis=0) if quantile == 1.0 else np.quantile(flat, quantile, axis=0)
    return tail / np.maximum(spread, SILENT_SPREAD)


FIT_OUTCOMES = ("before the onset", "at the onset", "later", "never")
"""Where a faulty run's nominal fit stopped (:func:`fit_outcome`)."""


def change_test_ready(config: SuiteConfig) -> float:
    """When the first block the change test can fire on starts [s]: the fit starts after the
    identification, learns ``MIN_FIT_BLOCKS`` blocks and scores ``MIN_SCORED_BLOCKS`` more."""
    blocks = nominal_fit.MIN_FIT_BLOCKS + nominal_fit.MIN_SCORED_BLOCKS
    return config.identification_time + blocks * config.fit_block


def fit_outcome(change: FitChange | None, onset: float, block: float) -> str:
    """Where a faulty run's fit stopped, by the start of the block that stopped it: before the
    fault's first block, at one of its first two blocks, later, or never."""
    if change is None:
        return "never"
    if change.time + block <= onset:
        return "before the onset"
    return "at the onset" if change.time <= onset + block else "later"


class FaultOutcome(NamedTuple):
    """What the measurement found of one fault (see the module docstring)."""

    fault_class: str
    profile: str
    best_ratio: float  # largest |response| / spread over the residuals
    fit_stopped: str  # fit_outcome
    onset: float  # s
    own_sensor_ratio: float  # own_sensor_change's window mean / the sensor's noise; NaN if none


def own_sensor_change(fault: Fault, with_fault: Run, without: Run) -> np.ndarray | None:
    """Per step, what an output fault adds to its own sensor's error (the measurement less the
    true value the sensor reads), from the same scenario run with and without the fault (same
    noise); None for input and process faults, which have no sensor of their own.

    A residual that compared the sensor with the exact true value would respond by this much,
    against the sensor noise of :meth:`SensorNoise.window_mean_std`: that ratio is what *any*
    residual of the form measurement less an estimate of it could show at most."""
    if fault.location != "output":
        return None
    channel = OUTPUT_NAMES.index(fault.channel)
    change = with_fault.outputs[:, channel] - without.outputs[:, channel]
    state = OUTPUT_STATE[channel]
    if state >= 0:  # a pose, gyro or encoder reading: the closed loop may have moved its truth
        return change - (with_fault.true_states[:, state] - without.true_states[:, state])
    if not np.array_equal(with_fault.true_states, without.true_states):
        raise RuntimeError(
            f"a fault of {fault.channel} moved the rover, yet the controller does not read it"
        )
    return change


def run_faults(
    n_faults: int,
    batch: int,
    suite: SuiteFor,
    spread: np.ndarray,
    label: str,
    conditions: SamplerConfig = TRAINING,
):
    """Per fault, a :class:`FaultOutcome`.  The faults and paths are the same under any
    ``conditions`` (the sampler draws them from their own streams)."""
    sampler = ScenarioSampler(dataclasses.replace(conditions, no_fault_probability=0.0))
    usable = spread > SILENT_SPREAD
    outcomes = []
    for start in tqdm(range(0, n_faults, batch), desc=label, leave=False, file=sys.stderr):
        stop = min(start + batch, n_faults)
        scenarios = [sampler.sample(FAULT_SEED + k) for k in range(start, stop)]
        clean = [dataclasses.replace(s, faults=()) for s in scenarios]
        _, with_fault, changes, faulty_runs = simulate_blocks(scenarios, suite)
        block = suite(scenarios[0]).fit_block
        _, without, _, clean_runs = simulate_blocks(clean, suite)
        for k, scenario in enumerate(scenarios):
            fault = scenario.faults[0]
            a = int(np.ceil((fault.onset + 0.5) * 10))
            e = min(with_fault.shape[1], a + WINDOW_BLOCKS)
            response = np.abs((with_fault[k, a:e] - without[k, a:e]).mean(0))
            # A residual that never moves nominally shows any change: use the floor as spread.
            ratio = response / np.where(usable, spread, SILENT_SPREAD)
            own = own_sensor_change(fault, faulty_runs[k], clean_runs[k])
            own_ratio = math.nan
            if own is not None:
                noise = scenario.noise.window_mean_std(WINDOW_STEPS, LEVEL_STEPS)
                own_mean = block_means(own[None, :, None])[0, a:e, 0].mean()
                own_ratio = abs(own_mean) / max(noise[OUTPUT_NAMES.index(fault.channel)], 1e-300)
            outcomes.append(
                FaultOutcome(
                    fault_class(fault),
                    fault.profile,
                    float(ratio.max()),
                    fit_outcome(changes[k], fault.onset, block),
                    fault.onset,
                    own_ratio,
                )
            )
    return outcomes


Count = tuple[int, int]
"""How many faults had a property, of how many."""


def share_table(outcomes, flags) -> tuple[Count, dict[str, Count], dict[str, Count]]:
    """How many faults have ``flags`` set, of how many: overall, by class and by profile."""
    shares = {}
    for key in ("fault_class", "profile"):
        hits, counts = collections.Counter(), collections.Counter()
        for outcome, flag in zip(outcomes, flags, strict=True):
            hits[getattr(outcome, key)] += bool(flag)
            counts[getattr(outcome, key)] += 1
        shares[key] = {k: (hits[k], counts[k]) for k in sorted(counts)}
    return (int(np.sum(flags)), len(flags)), shares["fault_class"], shares["profile"]


def share(count: Count, digits: int = 2) -> str:
    """``0.33 [0.25, 0.43] of 107``: the share with its 95 % Wilson interval and sample size."""
    hits, n = count
    if n == 0:
        return "no faults"
    low, high = wilson_interval(hits, n)
    return f"{hits / n:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}] of {n}"


def buried_table(outcomes) -> tuple[Count, dict[str, Count], dict[str, Count]]:
    return share_table(outcomes, [o.best_ratio < BURIED_BELOW for o in outcomes])


def unshowable(outcome: FaultOutcome) -> bool:
    """An output fault whose own sensor change stays below ``BURIED_BELOW`` noise spreads
    (:func:`own_sensor_change`): buried for any residual that compares the sensor with an
    estimate of its value, however exact.  Input and process faults have no such sensor."""
    return not math.isnan(outcome.own_sensor_ratio) and outcome.own_sensor_ratio < BURIED_BELOW


def unshowable_table(outcomes) -> tuple[Count, dict[str, Count], dict[str, Count]]:
    """The share of output faults that are :func:`unshowable`."""
    own = [o for o in outcomes if not math.isnan(o.own_sensor_ratio)]
    return share_table(own, [unshowable(o) for o in own])


def above_limit(table: dict[str, Count]) -> list[str]:
    """The keys of ``table`` whose share is above ``CLASS_BURIED_LIMIT``."""
    return [key for key, (hits, n) in table.items() if n and hits / n > CLASS_BURIED_LIMIT]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nominal", type=int, default=1000, help="fault-free runs per condition")
    parser.add_argument(
        "--faulty", type=int, default=2048, help="fault scenarios (about 100 of each class)"
    )
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--quick", action="store_true", help="128 nominal runs, 128 faults")
    parser.add_argument("--suites", nargs="+", default=list(DEFAULT_SUITES), choices=list(SUITES))
    args = parser.parse_args()
    if args.quick:
        args.nominal, args.faulty = 128, 128

    results = {}
    for suite_name in args.suites:
        suite = SUITES[suite_name]
        names, quiet, _, _ = run_nominal(NOISE_ONLY, args.nominal, args.batch, suite, "noise only")
        _, full, changes, loaded = run_nominal(
            TRAINING, args.nominal, args.batch, suite, "training"
        )
        spread_quiet, spread_full = robust_spread(quiet), robust_spread(full)
        excursion = excursions(full, spread_full)
        excursion_unloaded = excursions(full[~loaded], spread_full)
        excursion_quantile = excursions(full, spread_full, EXCURSION_QUANTILE)
        outcomes = run_faults(args.faulty, args.batch, suite, spread_full, "faults")
        quiet_outcomes = run_faults(
            args.faulty, args.batch, suite, spread_quiet, "faults, noise only", NOISE_ONLY
        )
        results[suite_name] = SuiteMeasurement(
            names,
            spread_quiet,
            spread_full,
            excursion,
            excursion_unloaded,
            excursion_quantile,
            int((~loaded).sum()),
            changes,
            quiet_outcomes,
            outcomes,
        )

    print(
        f"# Residual robustness: {args.nominal} fault-free runs per condition, "
        f"{args.faulty} faults, training conditions {TRAINING}\n"
    )
    for suite_name, measured in results.items():
        names, quiet, full, excursion = (
            measured.names,
            measured.spread_quiet,
            measured.spread_full,
            measured.excursion,
        )
        silent = full <= SILENT_SPREAD
        ratio = np.where(silent, np.nan, full / np.maximum(quiet, SILENT_SPREAD))
        print(f"## {suite_name} suite: {len(names)} residuals")
        print(f"{'residual':55s} {'noise only':>11s} {'training':>11s} {'ratio':>8s} {'worst':>8s}")
        for r in np.argsort(-np.nan_to_num(ratio, nan=-1.0)):
            shown = "silent" if silent[r] else f"{ratio[r]:8.2f}"
            print(
                f"{names[r]:55s} {quiet[r]:11.3g} {full[r]:11.3g} {shown:>8s} "
                f"{excursion[r] if not silent[r] else 0.0:8.1f}"
            )
        finite = ratio[~silent]
        print(
            f"\nratio training / noise-only spread: median {np.median(finite):.2f}, "
            f"max {finite.max():.1f}; residuals within 3x: {(finite <= 3).sum()} of {finite.size}; "
            f"worst excursion within 10x spread: {(excursion[~silent] <= 10).sum()} of "
            f"{finite.size} ({(measured.excursion_unloaded[~silent] <= 10).sum()} over the "
            f"{measured.n_unloaded} runs without a load; "
            f"{(measured.excursion_quantile[~silent] <= 10).sum()} at the "
            f"{100 * EXCURSION_QUANTILE:g}th percentile of the windows); identically zero: "
            f"{int(silent.sum())}\n"
        )
    fitted = {name: SUITES[name](Scenario()) for name in results}
    fitted = {name: config for name, config in fitted.items() if config.fit_nominal}
    for suite_name, measured in results.items():
        changes = measured.changes
        stopped = [change for change in changes if change is not None]
        if suite_name in fitted and stopped:
            print(
                f"## {suite_name} suite: the change test stopped the nominal fit of "
                f"{len(stopped)} of {len(changes)} fault-free training-condition runs, at a "
                f"median {np.median([c.time for c in stopped]):.1f} s; fired by"
            )
            fired_by = collections.Counter(change.residual for change in stopped)
            for residual, count in fired_by.most_common(10):
                print(f"  {residual:55s} {count}")
            print()
    for suite_name, measured in results.items():
        if suite_name not in fitted:
            continue
        outcomes = measured.outcomes
        counts = collections.Counter(o.fit_stopped for o in outcomes)
        print(
            f"## {suite_name} suite: where the nominal fit of the {len(outcomes)} faulty runs "
            "stopped: " + ", ".join(f"{where} {counts[where]}" for where in FIT_OUTCOMES)
        )
        learnt = [o.fit_stopped in ("later", "never") for o in outcomes]
        overall, by_class, by_profile = share_table(outcomes, learnt)
        ready_s = change_test_ready(fitted[suite_name])
        ready = [o.onset >= ready_s for o in outcomes]
        late = [hit for hit, r in zip(learnt, ready, strict=True) if r]
        print(
            f"faults partly or wholly learnt as normal (stopped later or never): "
            f"{share(overall, 3)}; with their onset after the change test can first fire "
            f"({ready_s:.1f} s): {share((sum(late), len(late)), 3)}"
        )
        for title, table in (("class", by_class), ("profile", by_profile)):
            print(f"by {title}:")
            for key, count in table.items():
                print(f"  {key:28s} {share(count)}")
        print()
    for suite_name, measured in results.items():
        overall, by_class, by_profile = buried_table(measured.outcomes)
        quiet_overall, quiet_class, quiet_profile = buried_table(measured.quiet_outcomes)
        own_overall, own_class, own_profile = unshowable_table(measured.outcomes)
        shown_overall, shown_class, shown_profile = buried_table(
            [o for o in measured.outcomes if not unshowable(o)]
        )
        print(
            f"## {suite_name} suite: buried {share(overall, 3)} faults; the same faults under "
            f"noise only (exact parameters, no loads, against the noise-only spreads), this "
            f"suite's floor without mismatch or loads: {share(quiet_overall, 3)}; output faults "
            f"whose own sensor changes by less than {BURIED_BELOW:g} noise spreads, buried for "
            f"any residual (unshowable): {share(own_overall, 3)}; buried of the showable "
            f"faults: {share(shown_overall, 3)}"
        )
        for title, table, quiet, own, of_showable in (
            ("class", by_class, quiet_class, own_class, shown_class),
            ("profile", by_profile, quiet_profile, own_profile, shown_profile),
        ):
            print(
                f"  {'by ' + title:22s} {'buried':24s} {'noise only':24s} {'unshowable':24s} "
                "buried of the showable"
            )
            for key, count in table.items():
                own_share = share(own[key]) if key in own else "-"
                print(
                    f"  {key:22s} {share(count):24s} {share(quiet[key]):24s} {own_share:24s} "
                    f"{share(of_showable.get(key, (0, 0)))}"
                )
            above, above_shown = above_limit(table), above_limit(of_showable)
            print(
                f"  {'classes' if title == 'class' else 'profiles'} above "
                f"{100 * CLASS_BURIED_LIMIT:g} % buried: {len(above)} of {len(table)}"
                f" ({', '.join(above) or 'none'}); of the showable faults: {len(above_shown)} of "
                f"{len(of_showable)} ({', '.join(above_shown) or 'none'})"
            )
        print()
    if {"old", "new"} <= results.keys():
        old, new = (buried_table(results[k].outcomes)[0] for k in ("old", "new"))
        print(f"buried share: old {share(old, 3)}, new {share(new, 3)}")


if __name__ == "__main__":
    main()
