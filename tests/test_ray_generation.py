"""The Ray backend of dataset generation, on a local Ray instance (``ray.init`` with 2 CPUs,
the ``ray_instance`` fixture) and on a cluster started as users start one (``ray start --head``),
at which the sweep command is pointed too.

Its shards equal the local backend's byte for byte whatever the number of workers, after a
worker is killed mid-shard, when it finishes a partial dataset, and through every kind of
address; an address where nothing answers is refused at once.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from rover_fdir_env.plumbing import ClusterError
from rover_fdir_env.scenarios import SamplerConfig
from training.datasets import DatasetConfig, generate_dataset
from training.distributed import RayBackend

from support import ROOT, ROVER_FDIR, TOML_OF_SUPERVISED_SWEEP, files, killing_one_worker

pytest.importorskip("ray")

SMALL = DatasetConfig(
    sampler=SamplerConfig(duration=4.0, onset=(1.0, 3.0)), n_episodes=5, seed=0, shard_size=2
)
# Shards of about a second each, so that a worker can be caught in the middle of one.
LONGER = DatasetConfig(
    sampler=SamplerConfig(duration=20.0, onset=(2.0, 15.0)), n_episodes=48, seed=4, shard_size=8
)


@pytest.fixture(scope="module")
def small_reference(tmp_path_factory) -> Path:
    return generate_dataset(tmp_path_factory.mktemp("local"), SMALL, workers=1, progress=False)


# --- generation -------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2])
def test_ray_shards_equal_the_local_backend_byte_for_byte(
    ray_instance, small_reference, tmp_path, workers
):
    folder = generate_dataset(
        tmp_path / "ray", SMALL, backend=RayBackend(workers=workers), progress=False
    )
    assert files(folder) == files(small_reference)


def _generate_killing_one_worker(folder: Path, backend: RayBackend) -> list[int]:
    """Generate LONGER while one worker is SIGKILLed mid-shard."""
    return killing_one_worker(
        b"ray::make_shard",
        lambda: generate_dataset(folder, LONGER, backend=backend, progress=False),
    )


@pytest.fixture(scope="module")
def longer_reference(tmp_path_factory) -> Path:
    return generate_dataset(tmp_path_factory.mktemp("longer"), LONGER, workers=1, progress=False)


def test_a_worker_killed_mid_shard_is_retried_and_the_output_is_identical(
    ray_instance, longer_reference, tmp_path
):
    killed = _generate_killing_one_worker(tmp_path / "ray", RayBackend())
    assert len(killed) == 1, "no worker was caught mid-shard"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)  # it really died
    assert files(tmp_path / "ray") == files(longer_reference)  # nothing lost or duplicated
    assert len(files(longer_reference)) == 4 + LONGER.n_shards  # and manifest, card, sums, labels


def test_a_shard_out_of_retries_fails_the_run_but_keeps_every_other_shard(
    ray_instance, longer_reference, tmp_path
):
    folder = tmp_path / "ray"
    with pytest.raises(ClusterError, match=r"1 shard\(s\) lost their Ray worker more than 0 times"):
        _generate_killing_one_worker(folder, RayBackend(max_retries=0))
    stored = files(folder)
    shards = [name for name in stored if name.startswith("data/")]
    assert len(shards) == LONGER.n_shards - 1  # all but the lost shard, no .tmp
    assert sorted(set(stored) - set(shards)) == ["SHA256SUMS", "manifest.json"]
    assert all(stored[name] == files(longer_reference)[name] for name in shards)
    generate_dataset(folder, LONGER, backend=RayBackend(), progress=False)  # makes only that one
    assert files(folder) == files(longer_reference)


def test_ray_backend_finishes_a_partial_local_dataset(ray_instance, small_reference, tmp_path):
    folder = Path(shutil.copytree(small_reference, tmp_path / "partial"))
    (folder / "data" / "shard-00001.parquet").unlink()
    (folder / "data" / "shard-00002.parquet").write_bytes(b"half a shard")
    generate_dataset(folder, SMALL, backend=RayBackend(), progress=False)
    assert files(folder) == files(small_reference)


def test_cli_generate_on_its_own_local_ray_instance(small_reference, tmp_path):
    """Without a session in the calling process the CLI starts (and stops) a local instance."""
    sampler = tmp_path / "sampler.toml"
    sampler.write_text("duration = 4.0\nonset = [1.0, 3.0]\n")
    folder = tmp_path / "cli"
    argv = ["generate", "--backend", "ray", "--workers", "2", "--out", folder, "--episodes", "5",
            "--seed", "0", "--shard-size", "2", "--sampler", sampler]  # fmt: skip
    environment = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    result = subprocess.run(
        [*ROVER_FDIR, *map(str, argv)], cwd=ROOT, env=environment, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert "5 episodes in 3 shards" in result.stdout
    assert files(folder) == files(small_reference)


@pytest.mark.parametrize("kind", ["gcs", "ray-client"])
def test_cli_generate_on_an_existing_cluster(head_node, small_reference, tmp_path, kind):
    """``--address HOST:PORT`` (a node's driver) and ``--address ray://HOST:PORT`` (Ray
    Client, from afar) on a cluster that ``ray start`` made: the same bytes."""
    address = head_node[0] if kind == "gcs" else head_node[1]
    sampler = tmp_path / "sampler.toml"
    sampler.write_text("duration = 4.0\nonset = [1.0, 3.0]\n")
    folder = tmp_path / "data"
    argv = ["generate", "--backend", "ray", "--address", address, "--out", folder,
            "--episodes", "5", "--seed", "0", "--shard-size", "2",
            "--sampler", sampler]  # fmt: skip
    result = subprocess.run(
        [*ROVER_FDIR, *map(str, argv)], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    assert files(folder) == files(small_reference)


def test_cli_sweep_on_an_existing_cluster(head_node, tmp_path):
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(
        TOML_OF_SUPERVISED_SWEEP.replace("samples = 3", "samples = 2").replace(
            "epochs = 3", "epochs = 1"
        )
    )
    out = tmp_path / "out"
    result = subprocess.run(
        [
            *ROVER_FDIR,
            "sweep",
            "--config",
            str(sweep_file),
            "--address",
            head_node[0],
            "--out",
            str(out),
        ],  # fmt: skip
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    said = [  # less the progress lines (no terminal here)
        line
        for line in result.stdout.splitlines()
        if not (line.endswith(" shards") or line.startswith("sweep: "))
    ]
    assert said[0].startswith("best of 2 trials (0 failed): classification_accuracy ")
    trials = json.loads((out / "trials.json").read_text())
    assert [t["error"] for t in trials] == [None, None]
    assert sorted(p.name for p in (out / "trials").iterdir()) == [
        "trial-00000.json",
        "trial-00001.json",
    ]


@pytest.mark.parametrize("address", ["127.0.0.1:1", "ray://127.0.0.1:1"])
def test_an_address_where_no_cluster_answers_is_refused_at_once(tmp_path, address):
    folder = tmp_path / "never"
    result = subprocess.run(
        [*ROVER_FDIR, "generate", "--backend", "ray", "--address", address, "--out", str(folder)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,  # ray.init alone would retry for minutes
    )
    assert result.returncode == 2
    (line,) = result.stderr.splitlines()
    assert line.startswith(f"rover-fdir generate: error: no Ray cluster answers at {address}: ")
    assert "refused" in line
    assert not folder.exists()  # connected before writing anything
