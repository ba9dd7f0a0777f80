"""Which part of the training sampler's loads pushes the residuals' fault-free excursions out.

The robust-residuals issue asks that no fault-free 2-s window of a residual go beyond 10 times
its spread over 1,000 training-condition runs; the runs with a load hold the worst windows
(``residual_robustness.py``).  A sampled load has four parts: a force fixed in the world (the
sampler's slope, applied as a level push: no tilt), a force along the body (soft soil), a yaw
moment and a slow sinusoidal variation of the whole.  This benchmark draws runs that each carry
a load, from seeds the spreads' runs do not use, and runs them as drawn, without their load's
variation, with each part alone and without a load (the same paths, noise and mismatch).  For
each it prints how many residuals stay within 10 spreads, and the worst window and the 99th
percentile of the residuals that go furthest.  Spreads are those of the training conditions
(``residual_robustness.py``'s method and seeds).

    python benchmarks/load_kinds.py            # 256 loaded runs, spreads from 1,000 runs
    python benchmarks/load_kinds.py --quick    # 64 loaded runs, spreads from 128 runs
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable

import numpy as np
import residual_robustness as robustness  # this folder: run as a script

from rover_fdir_env import Disturbance
from rover_fdir_env.scenarios import Scenario, ScenarioSampler

SUITE = robustness.SUITES["new"]
LOADED_SEED = 20_000  # loaded run k is the sampler's scenario LOADED_SEED + k
TAIL_QUANTILE = 0.99  # 256 runs hold 3,328 windows: 33 beyond it (3 beyond the 99.9th)
SHOWN = {
    "state.surge_velocity:invsim_imu-invsim_encoder": "surge imu-enc",
    "process.torque_1:invsim_imu-invsim_encoder": "torque imu-enc",
    "process.torque_1:invsim_imu-forward": "torque imu-fwd",
    "input.voltage_left:invsim_imu-measured": "voltage imu-meas",
}
"""The IMU module's residuals that the loads move furthest, one of each kind, and their column
headings."""


def load_variants(loaded: list[Scenario]) -> dict[str, list[Scenario]]:
    """The same scenarios with no load, their load as drawn, and in parts."""

    def with_load(make: Callable[[Disturbance], Disturbance]) -> list[Scenario]:
        return [dataclasses.replace(s, disturbance=make(s.disturbance)) for s in loaded]

    return {
        "no load": with_load(lambda d: Disturbance()),
        "as drawn": loaded,
        "without variation": with_load(lambda d: dataclasses.replace(d, variation=0.0)),
        "world force alone": with_load(lambda d: Disturbance(world_force=d.world_force)),
        "body force alone": with_load(lambda d: Disturbance(body_force_x=d.body_force_x)),
        "yaw moment alone": with_load(lambda d: Disturbance(yaw_moment=d.yaw_moment)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=256, help="loaded runs per variant")
    parser.add_argument("--nominal", type=int, default=1000, help="runs the spreads come from")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--quick", action="store_true", help="64 loaded runs, spreads from 128")
    args = parser.parse_args()
    if args.quick:
        args.runs, args.nominal = 64, 128

    names, nominal, _, _ = robustness.run_nominal(
        robustness.TRAINING, args.nominal, args.batch, SUITE, "spreads"
    )
    spread = robustness.robust_spread(nominal)
    usable = spread > robustness.SILENT_SPREAD
    column = {name: k for k, name in enumerate(np.array(names)[usable])}
    every_run_loaded = dataclasses.replace(
        robustness.TRAINING, no_fault_probability=1.0, disturbance_probability=1.0
    )
    sampler = ScenarioSampler(every_run_loaded)
    loaded = [sampler.sample(LOADED_SEED + k) for k in range(args.runs)]
    print(
        f"# Fault-free excursions by load part: {args.runs} runs, each with a load, spreads "
        f"from {args.nominal} training-condition runs; {int(usable.sum())} residuals\n"
    )
    header = "".join(f" {heading:>17s}" for heading in SHOWN.values())
    print(
        f"{'loads':20s} {'within 10x':>10s}{header}   (worst / {100 * TAIL_QUANTILE:g}th "
        "percentile, spreads)"
    )
    for label, scenarios in load_variants(loaded).items():
        _, runs, _ = robustness.batch_windows(scenarios, args.batch, SUITE, label)
        worst = robustness.excursions(runs, spread)[usable]
        tail = robustness.excursions(runs, spread, TAIL_QUANTILE)[usable]
        shown = "".join(f" {worst[column[n]]:8.0f} / {tail[column[n]]:4.0f}  " for n in SHOWN)
        print(f"{label:20s} {int((worst <= 10).sum()):>4d} of {usable.sum()}{shown}")
    print(
        "\ncolumns: " + "; ".join(SHOWN) + ".  'within 10x': residuals whose worst window over "
        "these runs is at most 10 spreads."
    )


if __name__ == "__main__":
    main()
