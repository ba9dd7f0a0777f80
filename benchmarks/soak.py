"""Soak: many episodes at extreme settings; nothing crashes, nothing non-finite goes unflagged.

Settings (the hostile-input issue's): sensor noise 3 x realistic, +-20 % parameter mismatch, a
5 N load on every run, faults of 2-10 x ``FAULT_SCALES`` (gains up to 90 %) of every profile.
Per episode: does the rover's own state diverge (``Run.divergence_time``, the flag datasets
store), and does any residual go non-finite?  A non-finite residual in an episode that is not
flagged is a defect.  Also printed: the share of InvSim steps that did not converge, per module,
over all episodes, fault-free ones and stuck input faults (unconverged steps on fault-free runs
are false-alarm fuel).

    python benchmarks/soak.py            # 10,000 episodes
    python benchmarks/soak.py --quick    # 512
"""

from __future__ import annotations

import argparse
import collections
import sys
import time

import numpy as np
from tqdm import tqdm

from rover_fdir_env.scenarios import SamplerConfig, ScenarioSampler
from rover_fdir_env.simulation import simulate_batch

EXTREME = SamplerConfig(
    no_fault_probability=0.2,
    noise_level=3.0,
    mismatch_level=0.2,
    disturbance_probability=1.0,
    disturbance_level=5.0,
    output_magnitude=(2.0, 10.0),
    input_magnitude=(2.0, 10.0),
    process_magnitude=(2.0, 10.0),
    gain_magnitude=(0.1, 0.9),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10_000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--quick", action="store_true", help="512 episodes")
    args = parser.parse_args()
    n = 512 if args.quick else args.episodes
    sampler = ScenarioSampler(EXTREME)
    started = time.perf_counter()
    counts = collections.Counter()
    unconverged = collections.defaultdict(lambda: collections.Counter())
    modules: tuple[str, ...] = ()
    for start in tqdm(range(0, n, args.batch), unit="batch", file=sys.stderr):
        scenarios = [sampler.sample(700_000 + k) for k in range(start, min(start + args.batch, n))]
        for run in simulate_batch(scenarios):
            modules = run.module_names
            diverged = run.divergence_time is not None
            finite = bool(np.isfinite(run.residuals).all())
            counts["episodes"] += 1
            counts["diverged (flagged)"] += diverged
            counts["non-finite residuals"] += not finite
            counts["non-finite residuals, not flagged"] += (not finite) and not diverged
            fault = run.scenario.faults[0] if run.scenario.faults else None
            groups = ["all"]
            if fault is None:
                groups.append("fault-free")
            elif fault.location == "input" and fault.profile == "stuck":
                groups.append("stuck input faults")
            converged = run.diagnostics[:, :, 1]
            for group in groups:
                for m, module in enumerate(modules):
                    unconverged[group][module] += int((converged[:, m] == 0).sum())
                unconverged[group]["steps"] += converged.shape[0]
    elapsed = time.perf_counter() - started
    print(f"# Soak: {counts['episodes']} episodes at extreme settings in {elapsed:.0f} s")
    for key in ("diverged (flagged)", "non-finite residuals", "non-finite residuals, not flagged"):
        print(f"{key:40s} {counts[key]:6d}")
    print("unconverged InvSim steps (share of steps):")
    for group, table in unconverged.items():
        shares = ", ".join(f"{m} {table[m] / max(table['steps'], 1):.4f}" for m in modules)
        print(f"  {group:22s} {shares}  ({table['steps']} steps)")
    if counts["non-finite residuals, not flagged"]:
        raise SystemExit("non-finite residuals in episodes that are not flagged")


if __name__ == "__main__":
    main()
