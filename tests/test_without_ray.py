"""Ray is an optional extra: without it everything else works, and asking for it says how to
install it, in one line.  Each case runs in a fresh interpreter where ``import ray`` fails."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HINT = "pip install 'rover-fdir[ray]'"


def without_ray(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a new interpreter whose ``import ray`` raises ImportError."""
    prelude = "import sys\nsys.modules['ray'] = None\nsys.modules['ray.tune'] = None\n"
    return subprocess.run(
        [sys.executable, "-c", prelude + textwrap.dedent(code)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )


def cli(argv: list[str]) -> subprocess.CompletedProcess:
    return without_ray(f"from training.cli import main\nsys.exit(main({argv!r}))")


@pytest.mark.parametrize(
    "argv",
    [
        ["generate", "--backend", "ray", "--episodes", "2"],
        ["sweep", "--config", str(ROOT / "examples" / "sweep-supervised.toml")],
    ],
    ids=["generate", "sweep"],
)
def test_the_ray_commands_say_how_to_install_ray(tmp_path, argv):
    out = tmp_path / "out"
    result = cli([*argv, "--out", str(out)])
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.count("\n") == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert HINT in result.stderr
    assert not out.exists()  # refused before anything was written


def test_everything_else_works(tmp_path):
    out = tmp_path / "data"
    result = without_ray(
        f"""
        import training.distributed, training.sweep  # importable, Ray or not
        from training.cli import main
        code = main(["generate", "--out", {str(out)!r}, "--episodes", "2", "--shard-size", "1"])
        from training.datasets import load_dataset
        assert load_dataset({str(out)!r}).residuals.shape[0] == 2
        assert "ray" not in sys.modules or sys.modules["ray"] is None
        sys.exit(code)
        """
    )
    assert result.returncode == 0, result.stderr
    assert "2 episodes in 2 shards" in result.stdout
