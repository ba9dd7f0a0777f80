"""The ``rover-fdir`` command: a thin layer over the library.

Every failure a user can cause (a bad fault, a bad path, a bad option) prints one line on stderr
and exits with status 2; nothing is written.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{self.prog}: {message}")


class UsageError(Exception):
    """A mistake in the command line or its inputs, reported as one line."""


def _simulate(args: argparse.Namespace) -> None:
    from .faults import parse_fault
    from .noise import SensorNoise
    from .simulation import simulate
    from .storage import save_npz

    faults = [parse_fault(text) for text in args.fault]
    noise = SensorNoise.realistic().scaled(args.noise) if args.noise > 0 else None
    run = simulate(faults, duration=args.duration, seed=args.seed, noise=noise)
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
    print(f"wrote {args.out}: {len(run.time)} steps x {len(run.names)} residuals")


def _paper(args: argparse.Namespace) -> None:
    from .paper import run_paper_cases
    from .plots import paper_figures

    started = time.perf_counter()
    runs, merits = run_paper_cases()
    for merit in merits:
        print(merit)
    for path in paper_figures(runs, args.out):
        print(f"wrote {path}")
    failed = [m for m in merits if not m.passed]
    print(f"{len(merits) - len(failed)}/{len(merits)} figures of merit within bounds "
          f"({time.perf_counter() - started:.1f} s)")
    if failed:
        raise SystemExit(1)


COMMANDS: dict[str, tuple[str, Callable[[argparse.Namespace], None]]] = {
    "simulate": ("simulate one episode and write its residuals (.npz)", _simulate),
    "paper": ("redraw the paper's Figs 8-11 and print each case's figures of merit", _paper),
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = _Parser(prog="rover-fdir", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    simulate = commands.add_parser("simulate", help=COMMANDS["simulate"][0])
    simulate.add_argument(
        "--fault", action="append", default=[], metavar="LOCATION.CHANNEL=MAGNITUDE@ONSET[:PROFILE]",
        help="a fault, e.g. input.voltage_left=1@15 (repeatable)",
    )
    simulate.add_argument("--duration", type=float, default=30.0, help="seconds (default 30)")
    simulate.add_argument("--seed", type=int, default=0, help="seed of the noise draws (default 0)")
    simulate.add_argument(
        "--noise", type=float, default=0.0,
        help="sensor noise as a multiple of SensorNoise.realistic() (default 0: exact sensors)",
    )
    simulate.add_argument("--out", type=Path, required=True, help="output .npz file")

    paper = commands.add_parser("paper", help=COMMANDS["paper"][0])
    paper.add_argument("--out", type=Path, default=Path("out/paper"), help="folder for the PNGs")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rover-fdir`` console script."""
    try:
        args = build_parser().parse_args(argv)
        COMMANDS[args.command][1](args)
    except (UsageError, ValueError, OSError) as error:
        print(f"rover-fdir: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rover-fdir: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
