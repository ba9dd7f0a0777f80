"""The Ray extra on a local Ray instance this module starts (``ray.init`` with 2 CPUs).

Generation: the Ray backend's shards equal the local backend's byte for byte, whatever the
number of workers, after a worker is killed mid-shard, and when it finishes a partial dataset.
Sweeps: trials draw within their bounds, each trial's score is what the metrics module gives the
same training outside Ray, and a rerun reports the trials it finished instead of training them.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from rover_fdir_env import cli
from rover_fdir_env.scenarios import SamplerConfig
from training.datasets import DatasetConfig, generate_dataset, load_dataset
from training.sweep import REPORTED, SweepConfig, run_sweep, run_trial

ray = pytest.importorskip("ray")
from rover_fdir_env.errors import ClusterError  # noqa: E402
from training.distributed import RayBackend  # noqa: E402  (needs Ray)

ROOT = Path(__file__).resolve().parents[1]
_SCRIPT = Path(sys.executable).with_name("rover-fdir")
ROVER_FDIR = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "rover_fdir_env.cli"]
SMALL = DatasetConfig(
    sampler=SamplerConfig(duration=4.0, onset=(1.0, 3.0)), n_episodes=5, seed=0, shard_size=2
)
# Shards of about a second each, so that a worker can be caught in the middle of one.
LONGER = DatasetConfig(
    sampler=SamplerConfig(duration=20.0, onset=(2.0, 15.0)), n_episodes=48, seed=4, shard_size=8
)


def files(folder: Path) -> dict[str, bytes]:
    """Every entry of a folder (hidden ones included) with its bytes."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def cluster():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # as rover-fdir's own sessions
    ray.init(
        address="local",  # a new instance, whatever `ray start` left behind on this machine
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=200 * 2**20,
        log_to_driver=False,
        logging_level=logging.WARNING,
    )
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def small_reference(tmp_path_factory) -> Path:
    return generate_dataset(tmp_path_factory.mktemp("local"), SMALL, workers=1, progress=False)


# --- generation -------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2])
def test_ray_shards_equal_the_local_backend_byte_for_byte(
    cluster, small_reference, tmp_path, workers
):
    folder = generate_dataset(
        tmp_path / "ray", SMALL, backend=RayBackend(workers=workers), progress=False
    )
    assert files(folder) == files(small_reference)


def _parent(pid: int) -> int:
    # /proc/PID/stat: "pid (name) state ppid ..."; the name may hold spaces, not ")"
    return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])


def _descends_from_this_process(pid: int) -> bool:
    while pid > 1:
        pid = _parent(pid)
        if pid == os.getpid():
            return True
    return False


def _busy_workers(title: bytes) -> list[int]:
    """Pids of this test's Ray workers running ``title`` now (Ray titles a busy worker after
    its task, ``ray::make_shard``; the workers descend from the raylet this process started)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if (entry / "cmdline").read_bytes().split(b"\0")[0] == title and (
                _descends_from_this_process(int(entry.name))
            ):
                pids.append(int(entry.name))
        except (OSError, ValueError):
            continue  # gone meanwhile, or not a process
    return pids


def _killing_one_worker(title: bytes, work) -> list[int]:
    """Run ``work()`` while a thread SIGKILLs the first worker it catches running ``title``;
    returns the killed pid (none if it caught none)."""
    killed: list[int] = []
    stop = threading.Event()

    def kill_first() -> None:
        while not stop.is_set():
            busy = _busy_workers(title)
            if busy:
                os.kill(busy[0], signal.SIGKILL)
                killed.append(busy[0])
                return
            time.sleep(0.005)

    killer = threading.Thread(target=kill_first)
    killer.start()
    try:
        work()
    finally:
        stop.set()
        killer.join()
    return killed


def _generate_killing_one_worker(folder: Path, backend: RayBackend) -> list[int]:
    """Generate LONGER while one worker is SIGKILLed mid-shard."""
    return _killing_one_worker(
        b"ray::make_shard",
        lambda: generate_dataset(folder, LONGER, backend=backend, progress=False),
    )


@pytest.fixture(scope="module")
def longer_reference(tmp_path_factory) -> Path:
    return generate_dataset(tmp_path_factory.mktemp("longer"), LONGER, workers=1, progress=False)


def test_a_worker_killed_mid_shard_is_retried_and_the_output_is_identical(
    cluster, longer_reference, tmp_path
):
    killed = _generate_killing_one_worker(tmp_path / "ray", RayBackend())
    assert len(killed) == 1, "no worker was caught mid-shard"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)  # it really died
    assert files(tmp_path / "ray") == files(longer_reference)  # nothing lost or duplicated
    assert len(files(longer_reference)) == 1 + 2 * LONGER.n_shards


def test_a_shard_out_of_retries_fails_the_run_but_keeps_every_other_shard(
    cluster, longer_reference, tmp_path
):
    folder = tmp_path / "ray"
    with pytest.raises(ClusterError, match=r"1 shard\(s\) lost their Ray worker more than 0 times"):
        _generate_killing_one_worker(folder, RayBackend(max_retries=0))
    stored = files(folder)
    assert len(stored) == 1 + 2 * (LONGER.n_shards - 1)  # all but the lost shard, no .tmp
    assert all(stored[name] == files(longer_reference)[name] for name in stored)
    generate_dataset(folder, LONGER, backend=RayBackend(), progress=False)  # makes only that one
    assert files(folder) == files(longer_reference)


def test_ray_backend_finishes_a_partial_local_dataset(cluster, small_reference, tmp_path):
    folder = Path(shutil.copytree(small_reference, tmp_path / "partial"))
    (folder / "shard-00001.parquet").unlink()
    (folder / "shard-00002.parquet").write_bytes(b"half a shard")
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


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _answers(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
        return True
    except OSError:
        return False


@pytest.fixture(scope="module")
def head_node():
    """An existing cluster, as the README has users start one: ``ray start --head`` (blocking,
    so that SIGTERM stops it and no other Ray on the machine); yields its two addresses."""
    port, client_port = _free_port(), _free_port()
    head = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("ray")),
            "start",
            "--head",
            f"--port={port}",
            f"--ray-client-server-port={client_port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
            "--block",
        ],  # fmt: skip
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120.0
        while not (_answers(port) and _answers(client_port)):
            assert head.poll() is None and time.monotonic() < deadline, "ray start failed"
            time.sleep(0.2)
        yield f"127.0.0.1:{port}", f"ray://127.0.0.1:{client_port}"
    finally:
        head.terminate()
        head.wait(timeout=60)
        # what `ray stop` would also remove: the pointer a bare ray.init() follows
        pointer = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if pointer.exists() and pointer.read_text().strip().endswith(f":{port}"):
            pointer.unlink()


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
    assert result.stdout.startswith("best of 2 trials (0 failed): classification_accuracy ")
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
    assert line.startswith(f"rover-fdir: error: no Ray cluster answers at {address}: ")
    assert "refused" in line
    assert not folder.exists()  # connected before writing anything


# --- sweeps -----------------------------------------------------------------------------------

TOML_OF_SUPERVISED_SWEEP = """\
method = "supervised"
samples = 3
metric = "classification_accuracy"
seed = 7
[data]
train_episodes = 24
validation_episodes = 12
[data.sampler]
duration = 10.0
onset = [2.0, 8.0]
[fixed]
epochs = 3
[search]
learning_rate = { loguniform = [1e-3, 1e-2] }
model = { choice = ["cnn", "gru"] }
"""

SUPERVISED_SWEEP = tomllib.loads(TOML_OF_SUPERVISED_SWEEP)


@pytest.fixture(scope="module")
def supervised_sweep(cluster, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("sweep")
    best = run_sweep(out, SweepConfig.from_mapping(SUPERVISED_SWEEP), progress=False)
    return out, best


def test_sweep_draws_every_trial_within_its_search_space(supervised_sweep):
    out, best = supervised_sweep
    trials = json.loads((out / "trials.json").read_text())
    assert [t["trial"] for t in trials] == ["trial-00000", "trial-00001", "trial-00002"]
    assert all(t["error"] is None for t in trials)
    for trial in trials:
        assert 1e-3 <= trial["params"]["learning_rate"] <= 1e-2
        assert trial["params"]["model"] in ("cnn", "gru")
        assert set(trial["metrics"]) == set(REPORTED)
        assert 0.0 <= trial["metrics"]["classification_accuracy"] <= 1.0
    assert len({t["params"]["learning_rate"] for t in trials}) == 3


def test_best_json_holds_the_best_trial_and_its_full_config(supervised_sweep):
    out, best = supervised_sweep
    trials = json.loads((out / "trials.json").read_text())
    values = [t["metrics"]["classification_accuracy"] for t in trials]
    assert best == json.loads((out / "best.json").read_text())
    assert best["value"] == max(values)
    winner = next(t for t in trials if t["trial"] == best["trial"])
    assert winner["metrics"]["classification_accuracy"] == max(values)
    assert best["config"]["learning_rate"] == winner["params"]["learning_rate"]
    assert best["config"]["model"] == winner["params"]["model"]
    assert best["config"]["epochs"] == 3 and best["config"]["seed"] == 7
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    trial_folder = out / "tune" / "sweep" / best["trial"]
    assert (trial_folder / f"classifier-{best['config']['model']}.pt").exists()


def test_a_trial_scores_what_the_same_training_scores_outside_ray(supervised_sweep, tmp_path):
    out, best = supervised_sweep
    config = SweepConfig.from_mapping(SUPERVISED_SWEEP)
    train = load_dataset(out / "datasets" / "train")
    validation = load_dataset(out / "datasets" / "validation")
    threads = torch.get_num_threads()
    torch.set_num_threads(config.cpus_per_trial)  # as the trial ran
    try:
        metrics = run_trial(config, best["params"], train, validation, tmp_path)
    finally:
        torch.set_num_threads(threads)
    recorded = {k: np.nan if v is None else v for k, v in best["metrics"].items()}
    np.testing.assert_array_equal(list(metrics.values()), [recorded[k] for k in metrics])


def test_a_rerun_reports_finished_trials_and_trains_only_the_missing_one(
    supervised_sweep, tmp_path
):
    out = Path(shutil.copytree(supervised_sweep[0], tmp_path / "rerun"))
    first = json.loads((out / "trials.json").read_text())
    # A record says what the trial scored: a marked one must come back as it is, untrained.
    marked = json.loads((out / "trials" / "trial-00000.json").read_text())
    marked["metrics"]["classification_accuracy"] = 0.123
    (out / "trials" / "trial-00000.json").write_text(json.dumps(marked))
    (out / "trials" / "trial-00002.json").unlink()  # as if interrupted during trial 2
    run_sweep(out, SweepConfig.from_mapping(SUPERVISED_SWEEP), progress=False)
    again = json.loads((out / "trials.json").read_text())
    assert again[0]["metrics"]["classification_accuracy"] == 0.123
    assert again[1:] == first[1:]  # trial 2 trained again to the same draw and the same score
    assert (out / "trials" / "trial-00002.json").exists()


def test_cli_sweep_prints_the_best_trial(supervised_sweep, tmp_path, capsys):
    """The CLI in this process (it joins the open Ray session), on a copy of a finished sweep."""
    out = Path(shutil.copytree(supervised_sweep[0], tmp_path / "cli"))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(TOML_OF_SUPERVISED_SWEEP)
    assert cli.main(["sweep", "--config", str(sweep_file), "--out", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    best = supervised_sweep[1]
    assert printed[0] == (
        f"best of 3 trials (0 failed): classification_accuracy {best['value']:.3f} "
        f"with {best['params']}"
    )
    assert json.loads((out / "best.json").read_text()) == best


def test_a_sweep_through_ray_client_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"does not run through Ray Client \(ray://\)"):
        run_sweep(tmp_path, SweepConfig.from_mapping(SUPERVISED_SWEEP), address="ray://h:10001")
    assert list(tmp_path.iterdir()) == []


def test_a_trial_whose_worker_is_killed_runs_again_to_the_same_score(supervised_sweep, tmp_path):
    """SIGKILL a trial's worker while it trains: Tune runs the trial again (FailureConfig) and
    the sweep ends as the uninterrupted one did."""
    out = tmp_path / "killed"
    config = SweepConfig.from_mapping(SUPERVISED_SWEEP)
    killed = _killing_one_worker(
        b"ray::ImplicitFunc.train", lambda: run_sweep(out, config, progress=False)
    )
    assert len(killed) == 1, "no trial was caught training"
    assert (out / "trials.json").read_bytes() == (supervised_sweep[0] / "trials.json").read_bytes()
    assert json.loads((out / "best.json").read_text()) == supervised_sweep[1]


def test_a_folder_holding_another_sweep_is_refused(supervised_sweep):
    other = SweepConfig.from_mapping({**SUPERVISED_SWEEP, "seed": 8})
    with pytest.raises(ValueError, match="holds another sweep"):
        run_sweep(supervised_sweep[0], other, progress=False)


def test_rl_sweep_draws_reward_weights_and_trains_a_policy_per_trial(cluster, tmp_path):
    config = SweepConfig.from_mapping(
        {
            "method": "rl",
            "samples": 2,
            "seed": 1,
            "data": {
                "train_episodes": 8,
                "validation_episodes": 8,
                "sampler": {"duration": 6.0, "onset": [1.0, 4.0]},
            },
            "fixed": {
                "total_timesteps": 256,
                "num_envs": 4,
                "n_steps": 32,
                "batch_size": 64,
                "n_epochs": 1,
                "demonstration_epochs": 1,
            },  # fmt: skip
            "search": {
                "learning_rate": {"loguniform": [1e-5, 1e-4]},
                "reward": {"false_alarm_penalty": {"uniform": [0.5, 2.0]}},
            },
        }
    )
    best = run_sweep(tmp_path, config, progress=False)
    trials = json.loads((tmp_path / "trials.json").read_text())
    assert len(trials) == 2 and all(t["error"] is None for t in trials)
    for trial in trials:
        assert 0.5 <= trial["params"]["reward.false_alarm_penalty"] <= 2.0
        assert (tmp_path / "tune" / "sweep" / trial["trial"] / "policy" / "policy.pt").exists()
    winner = next(t for t in trials if t["trial"] == best["trial"])
    assert best["reward"]["false_alarm_penalty"] == winner["params"]["reward.false_alarm_penalty"]
    assert best["reward"]["correct_bonus"] == 1.0  # the weights not drawn keep their defaults
    assert best["config"]["learning_rate"] == winner["params"]["learning_rate"]
