"""What resumable RL training costs: checkpoints of the whole state against none, and a resume.

    python benchmarks/rl_resume.py            # FROM_REWARD's DQN, 200k steps, 2 rounds
    python benchmarks/rl_resume.py --quick    # 60k steps, 1 round

``training.presets.FROM_REWARD`` (DQN, 256 envs, the residuals' window features, its 500k-row
replay buffer) trains on the training sampler without an output folder (no checkpoints) and
with one (a checkpoint every ``--every`` steps: the policy and ``training-state.pt``, DQN's
replay rows as chunks), alternately in the same process, so the machine's load moves both
alike.  Then a run with checkpoints is interrupted after 60 % of its steps and called again: the
time it takes to read and restore the state, and whether its policy is bit for bit the one of
the run never interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from stable_baselines3.common.callbacks import BaseCallback

import training.reinforcement as reinforcement
from training.presets import FROM_REWARD, TRAIN_SAMPLER
from training.rl_state import REPLAY_FOLDER, STATE_FILE


class _Interrupt(BaseCallback):
    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at:
            raise KeyboardInterrupt
        return True


class _Timed:
    """Wraps a function of :mod:`training.reinforcement`, summing its wall time and calls."""

    def __init__(self, name: str, measure=None) -> None:
        self.name, self.function = name, getattr(reinforcement, name)
        self.seconds, self.calls, self.measure, self.largest = 0.0, 0, measure, 0
        setattr(reinforcement, name, self)

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        result = self.function(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        if self.measure is not None:
            self.largest = max(self.largest, self.measure(*args))
        return result


def _folder_bytes(out: Path, *_) -> int:
    """Bytes of the state file and the replay chunks in ``out``."""
    files = [out / STATE_FILE, *(out / REPLAY_FOLDER).glob("*.npz")]
    return sum(f.stat().st_size for f in files if f.exists())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="60k steps, 1 round")
    parser.add_argument("--steps", type=int, default=None, help="timesteps a run (200k)")
    parser.add_argument("--every", type=int, default=FROM_REWARD.checkpoint_every)
    parser.add_argument("--rounds", type=int, default=None, help="alternating rounds (2)")
    args = parser.parse_args()
    steps = args.steps or (60_000 if args.quick else 200_000)
    rounds = args.rounds or (1 if args.quick else 2)
    config = dataclasses.replace(FROM_REWARD, total_timesteps=steps, checkpoint_every=args.every)
    writes = _Timed("write_state", measure=_folder_bytes)
    reads, restores = _Timed("read_state"), _Timed("restore_state")
    print("rover-fdir resumable RL training benchmark")
    print(f"  FROM_REWARD (DQN, {config.num_envs} envs), {steps:,} steps, checkpoints every")
    print(f"  {args.every:,}; training sampler; {rounds} alternating round(s)\n")
    reinforcement.train_policy(
        TRAIN_SAMPLER, dataclasses.replace(config, total_timesteps=512), progress=False
    )  # compiles and warms up
    plain, checkpointed = [], []
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(rounds):
            start = time.perf_counter()
            reinforcement.train_policy(TRAIN_SAMPLER, config, progress=False)
            plain.append(time.perf_counter() - start)
            out = Path(scratch) / f"whole-{round_}"
            writes.seconds = writes.calls = 0
            start = time.perf_counter()
            reinforcement.train_policy(TRAIN_SAMPLER, config, out, progress=False)
            checkpointed.append(time.perf_counter() - start)
        per_write, n_writes, peak = writes.seconds / writes.calls, writes.calls, writes.largest
        cut = Path(scratch) / "cut"
        try:
            interrupt = [_Interrupt(int(0.6 * steps))]
            reinforcement.train_policy(TRAIN_SAMPLER, config, cut, False, callbacks=interrupt)
        except KeyboardInterrupt:
            pass
        start = time.perf_counter()
        reinforcement.train_policy(TRAIN_SAMPLER, config, cut, progress=False)
        resumed = time.perf_counter() - start
        same = (cut / "policy/policy.pt").read_bytes() == (out / "policy/policy.pt").read_bytes()
    best_plain, best_checkpointed = min(plain), min(checkpointed)
    print(f"  {'measure':<52} {'figure':>12}")
    print(f"  {'-' * 52} {'-' * 12}")
    rows = [
        ("training without an output folder [s] (best)", f"{best_plain:.1f}"),
        ("training with checkpoints [s] (best)", f"{best_checkpointed:.1f}"),
        ("ratio (checkpoints / none)", f"{best_checkpointed / best_plain:.3f}x"),
        ("state writes a run, and [s] each", f"{n_writes}, {per_write:.2f}"),
        ("largest state on disk (file + replay chunks) [MB]", f"{peak / 1e6:.0f}"),
        (
            "the interrupted run's state read and restored [s]",
            f"{reads.seconds + restores.seconds:.2f}",
        ),
        ("resumed run, its remaining 40 % included [s]", f"{resumed:.1f}"),
        ("resumed policy.pt bit for bit the uninterrupted one", "yes" if same else "NO"),
    ]
    for label, figure in rows:
        print(f"  {label:<52} {figure:>12}")
    print(
        f"\n  runs without: {', '.join(f'{t:.1f}' for t in plain)} s; with: "
        f"{', '.join(f'{t:.1f}' for t in checkpointed)} s (wall clock, this machine's load)"
    )


if __name__ == "__main__":
    main()
