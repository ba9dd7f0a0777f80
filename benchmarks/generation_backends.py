"""Dataset generation on each backend against one local process, in one run.

It generates the same dataset (30 s episodes, 8 per shard) with

* ``LocalBackend()``: this process, its kernel on every core (the baseline);
* ``LocalBackend(workers=N)``: N spawned processes of one kernel thread each;
* ``RayBackend(workers=N)``: N Ray tasks at once on a local instance that the run starts
  (the Ray extra; left out when Ray is not installed);

each into a fresh folder, checks that every backend's files equal the baseline's byte for byte,
and prints wall time, episodes/s and the ratio to the baseline.  Kernels are compiled (or loaded)
before the first timing; a Ray instance's start-up is timed apart from its generation.

    python benchmarks/generation_backends.py [--quick] [--workers 2]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import tempfile
import time
from pathlib import Path

from rover_fdir_env.scenarios import SamplerConfig
from training.datasets import DatasetConfig, LocalBackend, generate_dataset, warm_up


def files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def timed_generation(folder: Path, config: DatasetConfig, backend) -> float:
    start = time.perf_counter()
    generate_dataset(folder, config, backend=backend, progress=False)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="256 episodes instead of 1024")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    config = DatasetConfig(
        sampler=SamplerConfig(duration=30.0), n_episodes=256 if args.quick else 1024, shard_size=8
    )
    warm_up(config)
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch)
        baseline = timed_generation(root / "baseline", config, LocalBackend())
        rows.append(("local, 1 process", baseline, ""))
        reference = files(root / "baseline")
        seconds = timed_generation(root / "pool", config, LocalBackend(args.workers))
        assert files(root / "pool") == reference, "the process pool wrote other bytes"
        rows.append((f"local, {args.workers} processes", seconds, ""))
        if importlib.util.find_spec("ray") is None:
            rows.append(("ray", float("nan"), "Ray not installed"))
        else:
            from training.distributed import RayBackend, ray_session

            start = time.perf_counter()
            with ray_session(num_cpus=args.workers):
                started = time.perf_counter() - start
                seconds = timed_generation(root / "ray", config, RayBackend(workers=args.workers))
            assert files(root / "ray") == reference, "the Ray backend wrote other bytes"
            rows.append((f"ray, {args.workers} tasks", seconds, f"+ {started:.1f} s Ray start-up"))
    print(f"{config.n_episodes} episodes of 30 s in {config.n_shards} shards; files identical")
    print(f"{'backend':<22}{'wall s':>9}{'episodes/s':>12}{'vs 1 process':>14}")
    for name, seconds, note in rows:
        if seconds != seconds:  # not run
            print(f"{name:<22}{'-':>9}{'-':>12}{'-':>14}  {note}")
            continue
        print(
            f"{name:<22}{seconds:>9.1f}{config.n_episodes / seconds:>12.1f}"
            f"{baseline / seconds:>13.2f}x  {note}"
        )


if __name__ == "__main__":
    main()
