"""The ``rover-fdir`` command: the application layer over all three packages.

It sits in the top package (``rover_fdir_env`` < ``classifiers`` < ``training``), so no library
module imports upward to reach it.

Messages go through :mod:`logging` (loggers ``rover_fdir_env``, ``classifiers``, ``training``) to
stdout: ``--quiet`` keeps only warnings, ``--verbose`` adds debug messages.  What a command
computes for the reader (the signature matrices, the paper's figures of merit) is its result, not
a message, and goes to stdout even with ``--quiet``.  Progress bars go to
stderr and show only on a terminal unless ``--progress`` (or ``--no-progress``) says otherwise.
Every failure a user can cause (a bad fault, a bad path, a bad option, a missing optional extra,
a cluster that lost work) prints one line on stderr and exits with status 2.  Refused input
writes nothing; work that fails midway (a shard lost for good, a sweep trial that did not
finish) keeps what had finished, and running the command again completes it.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import logging
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from rover_fdir_env.envs.tasks import TASKS
from rover_fdir_env.plumbing import ClusterError, MissingExtraError, reason


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{self.prog}: error: {message}")


class UsageError(Exception):
    """A mistake in the command line or its inputs, reported as one line."""


def _folder(path: Path, command: str) -> Path:
    """An output folder: refused at once if it or a folder above it is a file (not after the
    work it would hold)."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"rover-fdir {command}: error: --out {path} is a file, not a folder")
    _check_parents(path, command)
    return path


def _check_parents(path: Path, command: str) -> None:
    """Refuse ``--out`` at once when the nearest existing folder above it (or the folder it
    names) is a file or one this process cannot create files in: the files are written through
    a temporary file beside each, so the error would otherwise come after the work and name
    that temporary file."""
    for folder in (path, *path.parents):
        if folder.exists():
            if not folder.is_dir():
                raise UsageError(
                    f"rover-fdir {command}: error: --out {path}: {folder} is a file, not a folder"
                )
            try:  # os.access says yes for root on read-only pseudo-filesystems (/sys, /proc)
                with tempfile.NamedTemporaryFile(dir=folder, prefix=".rover-fdir-probe-"):
                    pass
            except OSError as error:
                raise UsageError(
                    f"rover-fdir {command}: error: --out {path}: cannot write in {folder} "
                    f"({error.strerror or reason(error)})"
                ) from None
            return


def _seed(text: str) -> int:
    """A ``--seed`` value: an integer in [0, 2**63 - 1] (what numpy and torch both take)."""
    from rover_fdir_env.plumbing import SEED_LIMIT

    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2**63 - 1], got {text!r}")
    return value


def _count(text: str) -> int:
    """A count such as ``--workers``: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


log = logging.getLogger(__name__)
LOGGERS = ("rover_fdir_env", "classifiers", "training")


class _ReaderGone(Exception):
    """stdout's reader has closed the pipe."""


class _StdoutHandler(logging.StreamHandler):
    """Log lines on stdout.  When the reader has gone (``rover-fdir paper | head -3``) the
    command stops, as Unix tools do, instead of logging's traceback for every later line.  Only
    a broken stdout counts: a broken pipe elsewhere (a worker's) stays an error."""

    def handleError(self, record: logging.LogRecord) -> None:
        if isinstance(sys.exc_info()[1], BrokenPipeError):
            raise _ReaderGone from None
        super().handleError(record)


def _result(text: str) -> None:
    """A command's result on stdout, whatever the log level (``--quiet`` silences only the
    messages around it); a reader that has gone stops the command as a log line does."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        raise _ReaderGone from None


def _configure_output(args: argparse.Namespace) -> None:
    """Route the packages' log messages to stdout at the chosen level; decide on progress bars."""
    level = logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    handler = _StdoutHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(message)s"))
    for name in LOGGERS:
        logger = logging.getLogger(name)
        for old in list(logger.handlers):
            logger.removeHandler(old)
        logger.addHandler(handler)
        logger.setLevel(level)
        logger.propagate = False
    if args.progress is None:
        args.progress = not args.quiet and sys.stderr.isatty()


def _simulate(args: argparse.Namespace) -> None:
    from rover_fdir_env.faults import parse_fault
    from rover_fdir_env.noise import SensorNoise
    from rover_fdir_env.plumbing import save_npz
    from rover_fdir_env.scenarios import SAMPLER_LIMITS
    from rover_fdir_env.simulation import simulate

    if str(args.out) in ("", ".") or args.out.is_dir():
        raise UsageError(
            f"rover-fdir simulate: error: --out must name a file, got {str(args.out)!r}"
        )
    _check_parents(args.out, "simulate")
    top = SAMPLER_LIMITS["noise_level"]  # the sampler's and the env's bound
    if not 0.0 <= args.noise <= top:
        raise UsageError(
            f"rover-fdir simulate: error: --noise must be in [0, {top:g}] (a multiple of "
            f"SensorNoise.realistic()), got {args.noise:g}"
        )
    faults = [parse_fault(text) for text in args.fault]
    noise = SensorNoise.realistic().scaled(args.noise) if args.noise != 0 else None
    try:
        run = simulate(faults, duration=args.duration, seed=args.seed, noise=noise)
    except ValueError as error:
        raise _naming_the_flag(error, "Scenario", ("duration",)) from None
    if run.divergence_time is not None:
        raise UsageError(
            f"rover-fdir simulate: error: the simulated rover diverged at "
            f"t = {run.divergence_time:.2f} s; nothing written"
        )
    save_npz(
        args.out,
        time=run.time,
        residuals=run.residuals,
        names=np.array(run.names, dtype=np.str_),
        diagnostics=run.diagnostics,
        module_names=np.array(run.module_names, dtype=np.str_),
        diagnostic_names=np.array(("iterations", "converged", "mismatch"), dtype=np.str_),
        inputs=run.inputs,
        outputs=run.outputs,
    )
    log.info(f"wrote {args.out}: {len(run.time)} steps x {len(run.names)} residuals")


def _compile(args: argparse.Namespace) -> None:
    import numba

    from rover_fdir_env.simulation import compile_kernels

    started = time.perf_counter()
    cold = compile_kernels()
    seconds = time.perf_counter() - started
    what = "compiled the kernels" if cold else "the kernels were compiled already; loaded them"
    log.info(f"{what} in {seconds:.1f} s (cache {numba.config.CACHE_DIR})")


def _paper(args: argparse.Namespace) -> None:
    _folder(args.out, "paper")
    from rover_fdir_env.paper import run_paper_cases
    from rover_fdir_env.plots import paper_figures

    started = time.perf_counter()
    runs, merits = run_paper_cases()
    for merit in merits:
        _result(str(merit))
    for path in paper_figures(runs, args.out):
        log.info(f"wrote {path}")
    failed = [m for m in merits if not m.passed]
    log.info(
        f"{len(merits) - len(failed)}/{len(merits)} figures of merit within bounds "
        f"({time.perf_counter() - started:.1f} s)"
    )
    if failed:
        raise SystemExit(1)


def _sampler(path: Path | None):
    from rover_fdir_env.scenarios import SamplerConfig

    if path is None:
        return SamplerConfig()
    from rover_fdir_env.plumbing import read_toml

    return SamplerConfig.from_mapping(read_toml(path, "--sampler"))


def _generate(args: argparse.Namespace) -> None:
    _folder(args.out, "generate")
    from training.datasets import DatasetConfig, generate_dataset

    config = _with_flags(
        DatasetConfig(sampler=_sampler(args.sampler)),
        n_episodes=args.episodes,
        seed=args.seed,
        stride=args.stride,
        shard_size=args.shard_size,
        scenarios_only=args.scenarios_only,
    )
    if args.backend == "local":
        if args.address is not None:
            raise UsageError("rover-fdir generate: error: --address needs --backend ray")
        folder = generate_dataset(args.out, config, workers=args.workers, progress=args.progress)
    else:
        from training.distributed import RayBackend, ray_session

        backend = RayBackend(address=args.address, workers=args.workers)
        with ray_session(args.address, args.workers):  # connect before writing anything
            folder = generate_dataset(args.out, config, backend=backend, progress=args.progress)
    log.info(
        f"dataset in {folder}: {config.n_episodes} episodes in {config.n_shards} shards"
        + (" (scenarios only)" if config.scenarios_only else "")
    )


FLAG_OF_FIELD = {"n_episodes": "--episodes", "total_timesteps": "--timesteps"}
"""The flags not spelt as their config field (``--num-envs`` sets ``num_envs``)."""


def _with_flags(config, **flags):
    """``config`` with the flags that were given on the command line (not None); a value the
    config refuses is reported under the flag typed and the field (``--episodes
    (DatasetConfig.n_episodes) must be ...``)."""
    import dataclasses

    given = {field: value for field, value in flags.items() if value is not None}
    try:
        return dataclasses.replace(config, **given)
    except ValueError as error:
        raise _naming_the_flag(error, type(config).__name__, given) from None


def _naming_the_flag(error: ValueError, owner: str, fields: Iterable[str]) -> ValueError:
    """``error`` with the flag of the field it starts with (``Owner.field ...``) put first."""
    text = str(error)
    for field in fields:
        name = f"{owner}.{field}"
        if text.startswith(f"{name} "):
            flag = FLAG_OF_FIELD.get(field, "--" + field.replace("_", "-"))
            return ValueError(f"{flag} ({name}){text[len(name) :]}")
    return error


def _train_supervised(args: argparse.Namespace) -> None:
    _folder(args.out, "train-supervised")
    from training.supervised import SupervisedConfig, train_classifier
    from training.sweep import read_best

    config = (
        SupervisedConfig() if args.config is None else read_best(args.config, "supervised").config
    )
    config = _with_flags(
        config,
        model=args.model,
        epochs=args.epochs,
        seed=args.seed,
        window=args.window,
        fresh_episodes=args.fresh_episodes,
    )
    train, validation = _dataset(args.train, "--train"), _dataset(args.validation, "--validation")
    classifier = train_classifier(
        train,
        validation,
        config,
        log_dir=args.out / "tensorboard",
        progress=args.progress,
        state_path=args.out / "training-state.pt",  # an interrupted run resumes from it
    )
    path = args.out / f"classifier-{config.model}.pt"
    classifier.save(path)
    best = min(classifier.history, key=lambda h: h["validation_loss"])
    log.info(
        f"wrote {path}: best validation loss {best['validation_loss']:.4f} at epoch "
        f"{best['epoch'] + 1} of {len(classifier.history)}"  # history counts from 0
    )


def _dataset(path: Path, flag: str):
    """The dataset folder a flag names, or an error that says which flag."""
    from training.datasets import load_dataset

    try:
        return load_dataset(path)
    except OSError as error:
        raise ValueError(f"{flag} {path}: not a dataset folder ({error.strerror})") from None
    except ValueError as error:
        raise ValueError(f"{flag}: {reason(error)}") from None


def _train_rl(args: argparse.Namespace) -> None:
    from training.presets import rl_preset
    from training.reinforcement import RLConfig, check_device, train_policy
    from training.sweep import read_best

    _folder(args.out, "train-rl")
    # A sweep's winner was trained on its sweep's sampler and cloned from its training episodes;
    # both are the defaults with --config, so the command repeats the winning trial.
    best = None if args.config is None else read_best(args.config, "rl")
    demonstrations = args.demonstrations
    if demonstrations is None and best is not None:
        demonstrations = best.train_dataset
    if best is None:
        task = args.task or RLConfig.task
        # The learner that works for the task (training.presets.FROM_REWARD): DQN for a
        # diagnosis learnt from the reward alone, PPO for declare and for cloning; then the
        # preset that trains it (the benchmark's).
        alone = task == "diagnose" and demonstrations is None
        algorithm = args.algorithm or ("dqn" if alone else "ppo")
        config = rl_preset(algorithm, task, cloned=demonstrations is not None)
    else:
        config = best.config
    observation = args.observation
    if observation is None and args.window not in (None, 1):
        observation = "residuals"  # a window is a memory of its own; features need window 1
    config = _with_flags(
        config,
        algorithm=args.algorithm,
        total_timesteps=args.timesteps,
        num_envs=args.num_envs,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        task=args.task,
        device=args.device,
        window=args.window,
        observation=observation,
    )
    try:  # here, not when the model is built after the announcement below
        check_device(config.device)
    except ValueError as error:
        raise _naming_the_flag(error, "RLConfig", ["device"]) from None
    episodes = None if demonstrations is None else _dataset(demonstrations, "--demonstrations")
    if args.sampler is not None:
        sampler = _sampler(args.sampler)
    elif best is not None and best.sampler is not None:
        sampler = best.sampler
    elif episodes is not None and episodes.source is not None:
        sampler = episodes.source.sampler  # the env draws what the demonstrations were drawn from
    else:
        sampler = _sampler(None)
    reference = None
    if args.noise_reference is not None:
        from training.isolators import nominal_noise

        reference = nominal_noise(_dataset(args.noise_reference, "--noise-reference"))
    cloned = "" if episodes is None else f", cloned from {demonstrations} first"
    if config.algorithm != "dqn":  # SB3's PPO learns from whole rollouts only
        rollout = config.n_steps * config.num_envs
        trained = -(-config.total_timesteps // rollout) * rollout
        if trained != config.total_timesteps:
            log.warning(
                f"PPO learns from whole rollouts of {rollout:,} steps (n_steps {config.n_steps} "
                f"x {config.num_envs} envs), so it trains {trained:,} steps, not "
                f"{config.total_timesteps:,}; --num-envs or --timesteps changes that"
            )
    log.info(
        f"training {config.algorithm} ({config.task}) for {config.total_timesteps:,} steps on "
        f"{config.num_envs} envs, observing {config.observation}{cloned}; checkpoints every "
        f"{config.checkpoint_every:,} steps in {args.out}"
    )
    policy = train_policy(
        sampler,
        config,
        args.out,
        demonstrations=episodes,
        reward=None if best is None else best.reward,
        progress=args.progress,
        nominal_noise=reference,
    )
    rewards = policy.episode_rewards[-200:]
    if not rewards:
        log.info(f"wrote {policy.checkpoint}: no episode ended within the training steps")
        return
    log.info(
        f"wrote {policy.checkpoint}: mean return of the last {len(rewards)} episodes "
        f"{sum(rewards) / len(rewards):.3f}"
    )


def _benchmark(args: argparse.Namespace) -> None:
    _folder(args.out, "benchmark")
    from training.benchmark import BenchmarkConfig, read_scenarios_file, run_benchmark

    changes = read_scenarios_file(args.scenarios) if args.scenarios else {}
    if args.supervised_config is not None or args.rl_config is not None:
        from training.sweep import read_best

        if args.supervised_config is not None:
            changes["supervised"] = read_best(args.supervised_config, "supervised").config
        if args.rl_config is not None:
            best = read_best(args.rl_config, "rl")
            changes["rl"] = best.config
            if best.reward is not None:
                changes["rl_reward"] = best.reward
    if args.methods:
        changes["methods"] = tuple(args.methods)
    if args.false_alarms_per_hour is not None:
        changes["false_alarms_per_hour"] = args.false_alarms_per_hour
    config = BenchmarkConfig.quick(**changes) if args.quick else BenchmarkConfig(**changes)
    results = run_benchmark(args.out, config, workers=args.workers, progress=args.progress)
    width = max(map(len, results["methods"]))
    for method, metrics in results["methods"].items():
        low, high = metrics["isolation_accuracy_ci95"] or (math.nan, math.nan)
        log.info(
            f"{method:<{width}}  isolation accuracy {metrics['isolation_accuracy']:.3f} "
            f"[{low:.3f}, {high:.3f}]  false alarms {metrics['false_alarms_per_hour']:.2f}/h  "
            f"missed {metrics['missed_detection_rate']:.3f}"
        )
    log.info(
        f"wrote {args.out / 'metrics.json'} and {args.out / 'report.md'} "
        f"({results['test_episodes']} test episodes, {results['timings_s']['total']:.0f} s)"
    )


def _sweep(args: argparse.Namespace) -> None:
    _folder(args.out, "sweep")
    from training.sweep import run_sweep
    from training.trials import read_sweep_file

    config = read_sweep_file(args.config)
    best = run_sweep(args.out, config, address=args.address, progress=args.progress)
    log.info(
        f"best of {best['n_trials']} trials ({best['n_failed']} failed): {best['metric']} "
        f"{best['value']:.3f} with {best['params']}"
    )
    log.info(
        f"wrote {args.out / 'best.json'}, {args.out / 'trials.json'} and {args.out / 'summary.png'}"
    )


def _signatures(args: argparse.Namespace) -> None:
    _folder(args.out, "signatures")
    from classifiers.signatures import (
        empirical_signature,
        signature_figure,
        signature_report,
        structural_signature,
    )
    from rover_fdir_env.plots import save_figure

    empirical = empirical_signature()
    structural = structural_signature(empirical.residual_names)
    _result(signature_report(structural, empirical))
    args.out.mkdir(parents=True, exist_ok=True)
    for label, signature in (("structural", structural), ("empirical", empirical)):
        save_figure(signature_figure(signature, label), args.out / f"signature_{label}.png")
    log.info(f"wrote the structural and empirical signature/isolability plots into {args.out}")


# What an interrupted run of these keeps: dataset shards, training states (each epoch, each RL
# checkpoint), finished trials; the same command again makes only what is missing.
RESUMABLE = ("generate", "train-supervised", "train-rl", "benchmark", "sweep")
COMMANDS: dict[str, tuple[str, Callable[[argparse.Namespace], None]]] = {
    "simulate": ("simulate one episode and write its residuals (.npz)", _simulate),
    "compile": (
        "compile the kernels into the cache now (else the first simulation does)",
        _compile,
    ),
    "paper": ("redraw the paper's Figs 8-11 and print each case's figures of merit", _paper),
    "signatures": (
        "fault signature and isolability matrices, structural and simulated",
        _signatures,
    ),
    "generate": ("generate a dataset of residual episodes (Parquet shards, resumable)", _generate),
    "train-supervised": ("train a torch classifier on two datasets", _train_supervised),
    "train-rl": ("train an SB3 policy on RoverFDIR-v0", _train_rl),
    "benchmark": ("analytic vs supervised vs RL on the same held-out episodes", _benchmark),
    "sweep": ("hyper-parameter search on Ray Tune, scored on validation episodes", _sweep),
}


BEST_CONFIG_HELP = "a sweep's best.json: train with its config (flags given here override it)"
FROM_CONFIG = "default: --config's, else %sConfig's"
RAY_ADDRESS_HELP = (
    "Ray cluster to run on: auto, HOST:6379 or ray://HOST:10001 "
    "(default: RAY_ADDRESS, else a new local Ray instance)"
)


def _add_out(parser: argparse.ArgumentParser, what: str, default: str | None = None) -> None:
    """The command's ``--out``: required, or with a default folder that the help names."""
    if default is None:
        parser.add_argument("--out", type=Path, required=True, help=what)
    else:
        parser.add_argument(
            "--out", type=Path, default=Path(default), help=f"{what} (default {default})"
        )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = _Parser(prog="rover-fdir", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--version",
        action="version",
        version=f"rover-fdir {importlib.metadata.version('rover-fdir')}",
    )
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    output = argparse.ArgumentParser(add_help=False)  # what every subcommand takes
    loudness = output.add_mutually_exclusive_group()
    loudness.add_argument(
        "-q", "--quiet", action="store_true", help="print warnings and errors only"
    )
    loudness.add_argument("-v", "--verbose", action="store_true", help="print debug messages too")
    output.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bars on stderr (default: only when stderr is a terminal)",
    )

    simulate = commands.add_parser("simulate", help=COMMANDS["simulate"][0], parents=[output])
    simulate.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="LOCATION.CHANNEL=MAGNITUDE@ONSET[:PROFILE]",
        help="a fault, e.g. input.voltage_left=1@15 (repeatable; default: none)",
    )
    simulate.add_argument("--duration", type=float, default=30.0, help="seconds (default 30)")
    simulate.add_argument(
        "--seed", type=_seed, default=0, help="seed of the noise draws (default 0)"
    )
    simulate.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="sensor noise as a multiple of SensorNoise.realistic() (default 0: exact sensors)",
    )
    _add_out(simulate, "output .npz file")

    commands.add_parser("compile", help=COMMANDS["compile"][0], parents=[output])
    paper = commands.add_parser("paper", help=COMMANDS["paper"][0], parents=[output])
    _add_out(paper, "folder for the PNGs", default="out/paper")

    signatures = commands.add_parser("signatures", help=COMMANDS["signatures"][0], parents=[output])
    _add_out(signatures, "PNG folder", default="out/signatures")

    generate = commands.add_parser("generate", help=COMMANDS["generate"][0], parents=[output])
    _add_out(generate, "dataset folder")
    generate.add_argument("--episodes", type=int, default=256, help="episodes (default 256)")
    generate.add_argument(
        "--seed",
        type=_seed,
        default=0,
        help="dataset seed: episode k draws from (seed, k) (default 0)",
    )
    generate.add_argument("--sampler", type=Path, help="TOML file of SamplerConfig fields")
    generate.add_argument(
        "--stride", type=int, default=10, help="store the mean of every N 0.01 s steps (default 10)"
    )
    generate.add_argument(
        "--shard-size", type=int, default=32, help="episodes per shard (default 32)"
    )
    generate.add_argument(
        "--workers",
        type=_count,
        help="local: processes (default 1, whose kernel uses every core); ray: shards at once "
        "(default: every CPU of the cluster) and the CPUs of a local Ray instance",
    )
    generate.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="where shards are made: this machine (default) or Ray tasks (the ray extra)",
    )
    generate.add_argument(
        "--address",
        help=RAY_ADDRESS_HELP,
    )
    generate.add_argument(
        "--scenarios-only",
        action="store_true",
        help="store only the manifest; episodes are regenerated on the fly",
    )

    supervised = commands.add_parser(
        "train-supervised", help=COMMANDS["train-supervised"][0], parents=[output]
    )
    supervised.add_argument("--train", type=Path, required=True, help="training dataset folder")
    supervised.add_argument(
        "--validation", type=Path, required=True, help="validation dataset folder"
    )
    supervised.add_argument("--config", type=Path, help=BEST_CONFIG_HELP)
    supervised.add_argument("--model", choices=("cnn", "gru"), help=FROM_CONFIG % "Supervised")
    supervised.add_argument("--epochs", type=int, help=FROM_CONFIG % "Supervised")
    supervised.add_argument("--seed", type=_seed, help=FROM_CONFIG % "Supervised")
    supervised.add_argument(
        "--window",
        type=int,
        help="train on causal windows of this many samples, labelled at their last step "
        "(default: whole episodes)",
    )
    supervised.add_argument(
        "--fresh-episodes",
        action=argparse.BooleanOptionalAction,
        help="train each epoch after the first on as many new episodes of the training "
        "dataset's sampler and seed, simulated as the epoch starts (default: the config's, else "
        "off)",
    )
    _add_out(supervised, "folder for checkpoint and logs")

    rl = commands.add_parser("train-rl", help=COMMANDS["train-rl"][0], parents=[output])
    rl.add_argument(
        "--config",
        type=Path,
        help=BEST_CONFIG_HELP + ", reward weights, sampler and (as demonstrations) training set",
    )
    rl.add_argument(
        "--algorithm",
        choices=("ppo", "dqn", "recurrent-ppo"),  # classifiers.policies.ALGORITHMS (a test)
        help="default: --config's, else dqn for --task diagnose from the reward alone (the "
        "learner that works there), ppo for declare or with --demonstrations",
    )
    rl.add_argument("--timesteps", type=int, help=FROM_CONFIG % "RL")
    rl.add_argument("--num-envs", type=int, help=FROM_CONFIG % "RL")
    rl.add_argument("--seed", type=_seed, help=FROM_CONFIG % "RL")
    rl.add_argument(
        "--checkpoint-every",
        type=int,
        metavar="STEPS",
        help="timesteps between checkpoints (the policy and the whole training state, which a "
        "rerun resumes from); " + FROM_CONFIG % "RL",
    )
    rl.add_argument(
        "--task",
        choices=TASKS,
        help="diagnose (say at every step what is wrong) or declare (once); " + FROM_CONFIG % "RL",
    )
    rl.add_argument("--device", help="torch device of the policy: cpu, cuda, cuda:N, auto")
    rl.add_argument(
        "--window", type=int, help="decision steps the policy observes; " + FROM_CONFIG % "RL"
    )
    rl.add_argument(
        "--observation",
        choices=("residuals", "features"),  # rover_fdir_env.observations.OBSERVATIONS (a test)
        help="what the policy observes: each step's residuals, or their causal window features "
        "(a memory for a memoryless policy; the default for --task diagnose from the reward "
        "alone); " + FROM_CONFIG % "RL",
    )
    rl.add_argument("--sampler", type=Path, help="TOML file of SamplerConfig fields")
    rl.add_argument(
        "--demonstrations",
        type=Path,
        help="dataset folder to clone the policy from before PPO (default: learn from the "
        "reward alone)",
    )
    rl.add_argument(
        "--noise-reference",
        type=Path,
        help="dataset folder at the decision period whose fault-free runs set the noise "
        "reference: the env then divides each run's residuals by its noise ratio "
        "(rover_fdir_env.noise_adaptation; default: no adaptation)",
    )
    _add_out(rl, "folder for checkpoints and logs")

    benchmark = commands.add_parser("benchmark", help=COMMANDS["benchmark"][0], parents=[output])
    benchmark.add_argument("--quick", action="store_true", help="the small default (< 10 min)")
    benchmark.add_argument("--scenarios", type=Path, help="TOML: [train] and [test.NAME] tables")
    benchmark.add_argument(
        "--workers", type=_count, help="dataset processes (default 1, whose kernel uses every core)"
    )
    benchmark.add_argument(
        "--supervised-config", type=Path, help="a supervised sweep's best.json to train with"
    )
    benchmark.add_argument(
        "--rl-config", type=Path, help="an RL sweep's best.json (config and reward weights)"
    )
    benchmark.add_argument(
        "--method",
        action="append",
        dest="methods",
        metavar="NAME",
        help="a method to score (repeat for several): analytic, features, supervised, rl, "
        "rl_from_reward, ensemble, or module:Class for your own isolator (default: every "
        "built-in one)",
    )
    benchmark.add_argument(
        "--false-alarms-per-hour",
        type=float,
        help="the operating point every threshold is matched to on validation driving (default 1)",
    )
    _add_out(benchmark, "folder for the results")

    sweep = commands.add_parser("sweep", help=COMMANDS["sweep"][0], parents=[output])
    sweep.add_argument("--config", type=Path, required=True, help="sweep file (TOML)")
    _add_out(sweep, "folder for results", default="out/sweep")
    sweep.add_argument(
        "--address",
        help=RAY_ADDRESS_HELP,
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rover-fdir`` console script."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:  # a bare call: what the command takes, on one line
        print(" ".join(parser.format_usage().split()), file=sys.stderr)
        return 2
    args = None
    try:
        args = parser.parse_args(argv)
        _configure_output(args)
        COMMANDS[args.command][1](args)
    except UsageError as error:
        print(reason(error), file=sys.stderr)  # "rover-fdir <command>: error: ..."
        return 2
    except _ReaderGone:  # stop quietly, as SIGPIPE would
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        return 141  # 128 + SIGPIPE (13), what a shell reports for such a command
    except (ValueError, OSError, MissingExtraError, ClusterError) as error:
        command = "rover-fdir" if args is None else f"rover-fdir {args.command}"
        print(f"{command}: error: {reason(error)}", file=sys.stderr)  # one line, always
        return 2
    except KeyboardInterrupt:
        resumes = args is not None and args.command in RESUMABLE
        hint = "; the same command again goes on from where it stopped" if resumes else ""
        print(f"rover-fdir: interrupted{hint}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
