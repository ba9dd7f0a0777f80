"""The ``rover-fdir`` command: outputs that read without pickle, and one-line refusals.

Most cases call ``cli.main`` in-process (fast); a few run the installed console script to show
the real exit status and that no traceback reaches the terminal.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import rover_fdir_env
from rover_fdir_env import Fault, SensorNoise, simulate
from rover_fdir_env.envs.tasks import DiagnoseReward
from rover_fdir_env.scenarios import SamplerConfig
from training import cli
from training.benchmark import BenchmarkConfig
from training.datasets import DatasetConfig, generate_dataset, load_dataset, read_manifest
from training.presets import FINE_TUNING, FROM_REWARD, FROM_REWARD_PPO
from training.reinforcement import RLConfig
from training.supervised import SupervisedConfig, TrainedClassifier

from support import N_NOISY, ROOT, ROVER_FDIR


def run_main(capsys, argv: list[str]) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_refusal(code: int, out: str, err: str) -> None:
    assert code == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    # "rover-fdir generate: error: ..." (or "rover-fdir: error: ..." before a command is known)
    assert re.match(r"rover-fdir( [a-z-]+)?: error: ", lines[0]), lines[0]
    assert "Traceback" not in err


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# --- the command itself ----------------------------------------------------------------------


def test_bare_call_prints_the_usage_line(capsys):
    code, out, err = run_main(capsys, [])
    assert code == 2 and out == ""
    assert len(err.splitlines()) == 1 and err.startswith("usage: rover-fdir ")
    assert "simulate" in err and "benchmark" in err


def test_version_and_module_entry_point():
    version = subprocess.run(
        [sys.executable, "-m", "rover_fdir_env", "--version"], capture_output=True, text=True
    )
    assert version.returncode == 0
    assert version.stdout.strip() == f"rover-fdir {rover_fdir_env.__version__}"


@pytest.mark.parametrize(("command", "resumes"), [("train-rl", True), ("simulate", False)])
def test_an_interrupt_prints_one_line_that_says_whether_a_rerun_resumes(
    command, resumes, capsys, monkeypatch
):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setitem(cli.COMMANDS, command, (cli.COMMANDS[command][0], interrupted))
    assert cli.main([command, "--out", "unused"]) == 130
    err = capsys.readouterr().err
    assert err.startswith("rover-fdir: interrupted") and err.count("\n") == 1
    assert ("goes on from where it stopped" in err) is resumes


def test_compile_on_a_warm_cache_says_it_only_loaded_the_kernels(capsys):
    """This process has run the closed loop, so its kernels are in the cache (the cold path runs
    in ``test_cold_start.py``, in a fresh process)."""
    simulate(duration=0.1)
    code, out, err = run_main(capsys, ["compile"])
    assert code == 0 and err == ""
    assert re.fullmatch(
        r"the kernels were compiled already; loaded them in [0-9.]+ s \(cache .+\)\n", out
    ), out


def test_benchmark_help_names_every_built_in_method(capsys):
    from training.isolators import BUILT_IN

    with pytest.raises(SystemExit):
        cli.main(["benchmark", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    listed = text.split("a method to score", 1)[1].split("--false-alarms-per-hour", 1)[0]
    for method in BUILT_IN:
        assert re.search(rf"\b{method}\b", listed), method


def test_a_bad_option_names_its_subcommand(capsys):
    code, out, err = run_main(capsys, ["simulate", "--duration", "x", "--out", "run.npz"])
    assert_one_line_refusal(code, out, err)
    assert err.startswith("rover-fdir simulate: error: argument --duration: invalid float")


def test_a_reader_that_goes_away_stops_the_command_quietly(tmp_path):
    """``rover-fdir paper | head -1``: once the reader has closed the pipe (here after the
    first line, before the figures are drawn) the next line ends the command with the shell's
    SIGPIPE status, and no traceback (logging printed one per later line)."""
    command = subprocess.Popen(
        [*ROVER_FDIR, "paper", "--out", str(tmp_path / "figures")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    first = command.stdout.readline()
    command.stdout.close()
    status = command.wait(timeout=300)
    assert first.startswith("ok ")
    assert status == 141
    assert command.stderr.read() == ""
    command.stderr.close()


def test_a_broken_pipe_that_is_not_stdout_stays_an_error(capsys, monkeypatch):
    """A worker's pipe breaking is a failure to report, not a reader that went away."""

    def broken(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setitem(cli.COMMANDS, "compile", (cli.COMMANDS["compile"][0], broken))
    code, out, err = run_main(capsys, ["compile"])
    assert_one_line_refusal(code, out, err)
    assert err.startswith("rover-fdir compile: error: ") and "Broken pipe" in err


def test_quiet_progress_and_verbose(tmp_path):
    """Messages on stdout unless --quiet; bars on stderr only on a terminal or with --progress;
    with --verbose a resumed dataset says what it kept."""
    folder = tmp_path / "data"
    base = [*ROVER_FDIR, "generate", "--episodes", "2", "--shard-size", "1", "--out", str(folder)]
    plain = subprocess.run(base, capture_output=True, text=True, check=True)
    assert plain.stdout.startswith("dataset in") and plain.stderr == ""  # no bar in a pipe
    (folder / "data" / "shard-00001.parquet").unlink()
    quiet = subprocess.run([*base, "--quiet"], capture_output=True, text=True, check=True)
    assert quiet.stdout == "" and quiet.stderr == ""
    (folder / "data" / "shard-00001.parquet").unlink()
    shown = subprocess.run(
        [*base, "--progress", "--verbose"], capture_output=True, text=True, check=True
    )
    assert "shard" in shown.stderr and "1 of 2 shards already complete" in shown.stdout


def test_quiet_keeps_a_commands_result(tmp_path):
    """``signatures --quiet`` still prints the matrices' report (it printed nothing: the report
    was a log message), and only it: the 'wrote ...' message around it is gone."""
    command = [*ROVER_FDIR, "signatures", "--out", str(tmp_path / "signatures")]
    plain = subprocess.run(command, capture_output=True, text=True, check=True)
    quiet = subprocess.run([*command, "--quiet"], capture_output=True, text=True, check=True)
    assert plain.stdout.startswith("structural: ") and "wrote the structural" in plain.stdout
    assert quiet.stdout == plain.stdout[: plain.stdout.index("wrote the structural")]
    assert "disagreements" in quiet.stdout and quiet.stderr == ""


# --- simulate --------------------------------------------------------------------------------


def test_simulate_writes_an_npz_that_loads_without_pickle(capsys, tmp_path):
    path = tmp_path / "run.npz"
    argv = ["simulate", "--fault", "input.voltage_left=1@1", "--fault",
            "output.accel_x=0.5@1.5:ramp", "--duration", "2", "--seed", "3", "--noise", "1",
            "--out", path]  # fmt: skip
    code, out, err = run_main(capsys, argv)
    assert code == 0, err
    assert out.strip() == f"wrote {path}: 200 steps x {N_NOISY} residuals"
    expected = simulate(
        [Fault("input", "voltage_left", 1.0, onset=1.0),
         Fault("output", "accel_x", 0.5, onset=1.5, profile="ramp")],
        duration=2.0, seed=3, noise=SensorNoise.realistic(),
    )  # fmt: skip
    with np.load(path, allow_pickle=False) as data:
        assert {"time", "residuals", "names", "diagnostics", "inputs", "outputs"} <= set(data.files)
        assert data["time"].shape == (200,) and data["residuals"].shape == (200, N_NOISY)
        assert data["names"].dtype.kind == "U"
        assert tuple(data["names"]) == expected.names
        np.testing.assert_array_equal(data["time"], expected.time)
        np.testing.assert_array_equal(data["residuals"], expected.residuals)
        assert tuple(data["module_names"]) == expected.module_names
    assert listing(tmp_path) == ["run.npz"]


BAD_SIMULATE = {
    "unknown-location": ["--fault", "engine.voltage_left=1@1"],
    "unknown-channel": ["--fault", "input.voltage_middle=1@1"],
    "nan-magnitude": ["--fault", "input.voltage_left=nan@1"],
    "inf-magnitude": ["--fault", "input.voltage_left=inf@1"],
    "negative-onset": ["--fault", "input.voltage_left=1@-1"],
    "onset-past-end": ["--fault", "input.voltage_left=1@5", "--duration", "2"],
    "unknown-profile": ["--fault", "input.voltage_left=1@1:wobble"],
    "profile-not-for-location": ["--fault", "process.torque_1=0.1@1:stuck"],
    "malformed-no-magnitude": ["--fault", "input.voltage_left"],
    "malformed-no-onset": ["--fault", "input.voltage_left=1"],
    "malformed-no-dot": ["--fault", "voltage_left=1@1"],
    "malformed-text-magnitude": ["--fault", "input.voltage_left=big@1"],
    "zero-duration": ["--duration", "0"],
    "duration-not-a-number": ["--duration", "long"],
    "negative-noise": ["--noise", "-1"],
    "nan-noise": ["--noise", "nan"],
}


@pytest.mark.parametrize("extra", list(BAD_SIMULATE.values()), ids=list(BAD_SIMULATE))
def test_bad_simulate_input_is_one_line_exit_2_and_no_file(capsys, tmp_path, extra):
    out_path = tmp_path / "out" / "run.npz"
    code, out, err = run_main(capsys, ["simulate", *extra, "--out", out_path])
    assert_one_line_refusal(code, out, err)
    assert listing(tmp_path) == []


def test_simulate_without_out_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = run_main(capsys, ["simulate", "--fault", "input.voltage_left=1@1"])
    assert_one_line_refusal(code, out, err)
    assert "--out" in err
    assert listing(tmp_path) == []


@pytest.mark.parametrize("argv", [["fly"], ["simulate", "--bogus", "1"]], ids=["unknown", "option"])
def test_bad_command_lines_are_one_line(capsys, argv):
    assert_one_line_refusal(*run_main(capsys, argv))


def test_console_script_refuses_in_one_line_without_traceback(tmp_path):
    out_path = tmp_path / "run.npz"
    result = subprocess.run(
        [*ROVER_FDIR, "simulate", "--fault", "input.voltage_left=nan@1", "--out", out_path],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert_one_line_refusal(result.returncode, result.stdout, result.stderr)
    assert "Fault.magnitude must be a finite number" in result.stderr
    assert listing(tmp_path) == []


def test_console_script_simulates(tmp_path):
    out_path = tmp_path / "run.npz"
    result = subprocess.run(
        [*ROVER_FDIR, "simulate", "--fault", "input.voltage_left=1@0.5", "--duration", "1",
         "--out", out_path],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    with np.load(out_path, allow_pickle=False) as data:
        assert data["residuals"].shape == (100, len(data["names"]))


# --- generate --------------------------------------------------------------------------------


def test_generate_scenarios_only(capsys, tmp_path):
    sampler = tmp_path / "sampler.toml"
    sampler.write_text('duration = 3.0\nonset = [1.0, 2.0]\nlocations = ["input", "process"]\n')
    folder = tmp_path / "data"
    argv = ["generate", "--out", folder, "--episodes", "3", "--seed", "2", "--sampler", sampler,
            "--scenarios-only"]  # fmt: skip
    code, out, err = run_main(capsys, argv)
    assert code == 0, err
    assert out.strip() == f"dataset in {folder}: 3 episodes in 1 shards (scenarios only)"
    assert listing(folder) == ["README.md", "SHA256SUMS", "episodes.parquet", "manifest.json"]
    manifest = read_manifest(folder)
    assert manifest["config"]["scenarios_only"] is True
    assert manifest["config"]["sampler"]["locations"] == ["input", "process"]
    arrays = load_dataset(folder)  # simulated from the manifest
    assert arrays.residuals.shape == (3, 30, N_NOISY)
    assert all(e["fault_class"].split(".")[0] in ("input", "process", "no_fault")
               for e in arrays.episodes)  # fmt: skip


@pytest.mark.parametrize(
    ("extra", "sampler_text"),
    [
        (["--episodes", "0"], None),
        (["--shard-size", "0"], None),
        ([], "noise_levle = 1.0\n"),
        ([], "duration = 3.0\n"),  # the default onset range does not fit
        ([], "duration = [3.0\n"),
        (["--address", "auto"], None),
        (["--backend", "spark"], None),
        (["--backend", "ray", "--workers", "0"], None),
    ],
    ids=[
        "no-episodes",
        "no-shard-size",
        "unknown-key",
        "onset-past-end",
        "broken-toml",
        "address-without-ray",
        "unknown-backend",
        "no-ray-workers",
    ],  # fmt: skip
)
def test_bad_generate_input_writes_nothing(capsys, tmp_path, extra, sampler_text):
    folder = tmp_path / "data"
    argv = ["generate", "--out", folder, "--scenarios-only", *extra]
    if sampler_text is not None:
        sampler = tmp_path / "sampler.toml"
        sampler.write_text(sampler_text)
        argv += ["--sampler", sampler]
    assert_one_line_refusal(*run_main(capsys, argv))
    assert not folder.exists()


@pytest.mark.parametrize(
    ("argv", "start"),
    [
        (["generate", "--episodes", "0"], "--episodes (DatasetConfig.n_episodes) must be"),
        (["generate", "--shard-size", "0"], "--shard-size (DatasetConfig.shard_size) must be"),
        (["generate", "--workers", "0"], "argument --workers: must be an integer >= 1"),
        (["train-rl", "--timesteps", "0"], "--timesteps (RLConfig.total_timesteps) must be"),
        (["train-rl", "--num-envs", "0"], "--num-envs (RLConfig.num_envs) must be"),
        (  # before its announcement, not when the env batch is built
            ["train-rl", "--num-envs", "100001"],
            "--num-envs (RLConfig.num_envs) must be at most 100,000",
        ),
        (  # before its announcement, not when the model is built
            ["train-rl", "--device", "cuda:9999"],
            "--device (RLConfig.device) is 'cuda:9999', but torch sees",
        ),
        (["simulate", "--duration", "0.005"], "--duration (Scenario.duration) is 0.005 s"),
    ],
)
def test_a_refused_value_is_named_by_the_flag_typed(capsys, tmp_path, argv, start):
    """The flag the user typed comes first, then the field it sets."""
    code, out, err = run_main(capsys, [*argv, "--out", tmp_path / "out"])
    assert_one_line_refusal(code, out, err)
    assert err.startswith(f"rover-fdir {argv[0]}: error: {start}"), err
    assert not (tmp_path / "out").exists()


def test_generate_refuses_a_folder_of_another_dataset(capsys, tmp_path):
    folder = tmp_path / "data"
    sampler = tmp_path / "sampler.toml"
    sampler.write_text("duration = 3.0\nonset = [1.0, 2.0]\n")
    base = ["generate", "--out", folder, "--sampler", sampler, "--scenarios-only"]
    assert run_main(capsys, [*base, "--episodes", "2"])[0] == 0
    before = (folder / "manifest.json").read_bytes()
    code, out, err = run_main(capsys, [*base, "--episodes", "3"])
    assert_one_line_refusal(code, out, err)
    assert "holds another dataset" in err
    assert (folder / "manifest.json").read_bytes() == before


@pytest.mark.parametrize(
    ("flag", "argv"),
    [
        ("--train", ["train-supervised", "--train", "{bad}", "--validation", "{bad}"]),
        ("--validation", ["train-supervised", "--train", "{good}", "--validation", "{bad}"]),
        ("--demonstrations", ["train-rl", "--demonstrations", "{bad}"]),
        ("--noise-reference", ["train-rl", "--noise-reference", "{bad}"]),
    ],
)
@pytest.mark.parametrize("bad", ["empty", "a-file"])
def test_a_non_dataset_is_one_line_naming_its_flag(
    capsys, tmp_path, tiny_datasets, flag, argv, bad
):
    (tmp_path / "empty").mkdir()
    (tmp_path / "a-file").write_text("not a dataset")
    paths = {"{bad}": str(tmp_path / bad), "{good}": str(tiny_datasets / "train")}
    argv = [paths.get(arg, arg) for arg in argv]
    code, out, err = run_main(capsys, [*argv, "--out", tmp_path / "run"])
    assert_one_line_refusal(code, out, err)
    assert f"error: {flag} " in err or f"error: {flag}: " in err
    assert "not a dataset folder" in err or "is not a rover-fdir dataset" in err
    assert not (tmp_path / "run").exists()


# --- benchmark -------------------------------------------------------------------------------


@pytest.fixture
def no_benchmark_run(monkeypatch):
    """A refused scenarios file must stop the CLI before any work."""
    import training.benchmark

    def fail(*args, **kwargs):
        raise AssertionError("run_benchmark was reached")

    monkeypatch.setattr(training.benchmark, "run_benchmark", fail)


BAD_SCENARIOS = {
    "broken-toml": "[train\nnoise_level = 1.0\n",
    "unknown-table": "[tarin]\nnoise_level = 1.0\n",
    "unknown-train-key": "[train]\nnoise = 1.0\n",
    "unknown-test-key": "[test.loud]\nnoise = 2.0\n",
    "bad-test-value": '[test.loud]\nprofiles = ["wobble"]\n',
    "test-without-name": "[test]\nnoise_level = 2.0\n",
    "train-not-a-table": "train = 1\n",
    "empty-test": "[test]\n",
}


@pytest.mark.parametrize("text", list(BAD_SCENARIOS.values()), ids=list(BAD_SCENARIOS))
def test_benchmark_with_a_bad_scenarios_file_is_one_line(capsys, tmp_path, no_benchmark_run, text):
    scenarios = tmp_path / "scenarios.toml"
    scenarios.write_text(text)
    argv = ["benchmark", "--quick", "--scenarios", scenarios, "--out", tmp_path / "bench"]
    assert_one_line_refusal(*run_main(capsys, argv))
    assert not (tmp_path / "bench").exists()


def test_benchmark_with_a_missing_scenarios_file_is_one_line(capsys, tmp_path, no_benchmark_run):
    argv = ["benchmark", "--quick", "--scenarios", tmp_path / "nope.toml", "--out", tmp_path / "b"]
    assert_one_line_refusal(*run_main(capsys, argv))
    assert listing(tmp_path) == []


@pytest.mark.parametrize("method", ["no_such_module_here:X", "os:path", "datetime:date"])
def test_benchmark_with_a_bad_user_method_is_refused_before_any_work(capsys, tmp_path, method):
    out = tmp_path / "bench"
    code, stdout, err = run_main(capsys, ["benchmark", "--quick", "--method", method, "--out", out])
    assert_one_line_refusal(code, stdout, err)
    assert method in err
    assert not out.exists()  # no dataset was generated


def test_console_script_benchmark_bad_scenarios(tmp_path):
    scenarios = tmp_path / "scenarios.toml"
    scenarios.write_text("[test]\nnoise_level = 2.0\n")
    result = subprocess.run(
        [*ROVER_FDIR, "benchmark", "--quick", "--scenarios", scenarios,
         "--out", tmp_path / "bench"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert_one_line_refusal(result.returncode, result.stdout, result.stderr)
    assert not (tmp_path / "bench").exists()


# --- training from a sweep's best.json -------------------------------------------------------


def best_json(path: Path, method: str, config: dict, reward: dict | None = None) -> Path:
    """The part of a sweep's best.json that the training commands read."""
    path.write_text(json.dumps({"method": method, "config": config, "reward": reward}))
    return path


@pytest.fixture(scope="module")
def tiny_datasets(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("tiny")
    config = DatasetConfig(
        sampler=SamplerConfig(duration=4.0, onset=(1.0, 3.0)), n_episodes=4, shard_size=4
    )
    generate_dataset(folder / "train", config, progress=False)
    generate_dataset(folder / "val", dataclasses.replace(config, seed=1), progress=False)
    return folder


def test_train_supervised_takes_a_sweeps_best_config(capsys, tmp_path, tiny_datasets):
    config = {"model": "gru", "epochs": 5, "batch_size": 2, "learning_rate": 1e-3,
              "weight_decay": 0.0, "patience": 2, "seed": 3}  # fmt: skip
    path = best_json(tmp_path / "best.json", "supervised", config)
    argv = ["train-supervised", "--train", tiny_datasets / "train", "--validation",
            tiny_datasets / "val", "--config", path, "--epochs", "1",
            "--out", tmp_path / "run"]  # fmt: skip
    code, out, err = run_main(capsys, argv)
    assert code == 0, err
    trained = TrainedClassifier.load(tmp_path / "run" / "classifier-gru.pt")
    expected = {
        **config,
        "epochs": 1,
        "width": 64,
        "window": None,
        "window_stride": 1,
        "noise_adaptive": True,
        "schedule": "constant",
        "fresh_episodes": False,
    }  # flag wins; the rest defaults
    assert dataclasses.asdict(trained.config) == expected
    assert len(trained.history) == 1


def test_train_supervised_on_fresh_episodes(capsys, tmp_path, tiny_datasets):
    argv = ["train-supervised", "--train", tiny_datasets / "train", "--validation",
            tiny_datasets / "val", "--model", "gru", "--epochs", "2", "--fresh-episodes",
            "--out", tmp_path / "run"]  # fmt: skip
    code, out, err = run_main(capsys, argv)
    assert code == 0, err
    trained = TrainedClassifier.load(tmp_path / "run" / "classifier-gru.pt")
    assert trained.config.fresh_episodes
    assert [record["train_episodes"] for record in trained.history] == [4, 4]
    state = torch.load(tmp_path / "run" / "training-state.pt", weights_only=True)
    assert state["epoch"] == 1 and state["history"] == trained.history  # what a rerun resumes
    code, out, err = run_main(capsys, argv)  # finished: returned at once, the same file
    assert code == 0, err
    assert TrainedClassifier.load(tmp_path / "run" / "classifier-gru.pt").history == trained.history


def test_train_rl_repeats_a_sweeps_winner(capsys, tmp_path, tiny_datasets, monkeypatch):
    """Its config and reward weights, the sweep's sampler, and the sweep's training episodes
    (beside best.json) as demonstrations; flags given beside --config override it."""
    import training.reinforcement

    seen = {}

    class EnvSpy(training.reinforcement.RoverFDIRSB3VecEnv):
        def __init__(self, **kwargs):
            seen["env_reward"] = kwargs["reward"]
            super().__init__(**kwargs)

    def train_spy(*args, **kwargs):
        seen["demonstrations"] = kwargs["demonstrations"]
        return real_train(*args, **kwargs)

    real_train = training.reinforcement.train_policy
    monkeypatch.setattr(training.reinforcement, "RoverFDIRSB3VecEnv", EnvSpy)
    monkeypatch.setattr(training.reinforcement, "train_policy", train_spy)
    sweep = tmp_path / "sweep"
    shutil.copytree(tiny_datasets / "train", sweep / "datasets" / "train")
    config = dataclasses.asdict(
        RLConfig(n_steps=16, batch_size=32, n_epochs=1, learning_rate=1e-5, decision_period=0.1)
    )
    reward = dataclasses.asdict(DiagnoseReward(false_alarm_cost=2.5, undetected_cost=0.05))
    sampler = {"duration": 4.0, "onset": [1.0, 3.0], "noise_level": 0.5}
    path = sweep / "best.json"
    path.write_text(
        json.dumps(
            {
                "method": "rl",
                "config": config,
                "reward": reward,
                "sweep": {"data": {"sampler": sampler}},
            }  # fmt: skip
        )
    )
    argv = ["train-rl", "--config", path, "--timesteps", "64", "--num-envs", "2", "--out",
            tmp_path / "run"]  # fmt: skip
    code, out, err = run_main(capsys, argv)
    assert code == 0, err
    assert seen["env_reward"] == DiagnoseReward(**reward)  # the env PPO trained on
    assert seen["demonstrations"].residuals.shape[0] == 4  # the sweep's training episodes
    description = json.loads((tmp_path / "run" / "policy" / "policy.json").read_text())
    assert description["reward"] == reward
    expected = json.loads(json.dumps({**config, "total_timesteps": 64, "num_envs": 2}))
    assert description["config"] == expected  # the flags override the winner's two fields
    assert SamplerConfig.from_mapping(description["sampler"]) == SamplerConfig.from_mapping(sampler)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{ not json", r"is not a sweep's best.json \(unreadable JSON\)"),
        ('{"config": {}}', r"is not a sweep's best.json \(it names no method and config\)"),
        ('{"method": "rl", "config": {}}', r"holds the best rl config; this command trains super"),
        ('{"method": "supervised", "config": {"lr": 1}}', r"config: unknown fields \['lr'\]"),
        ('{"method": "supervised", "config": {"epochs": 0}}', r"SupervisedConfig.epochs must be"),
        (
            '{"method": "supervised", "config": {"learning_rate": "x"}}',
            r"config: learning_rate = 'x' is not of the type SupervisedConfig.learning_rate takes",
        ),
        ('{"method": ["supervised"], "config": {}}', r"it names no method and config"),
        ('{"method": "supervised", "config": 5}', r"it names no method and config"),
    ],  # fmt: skip
    ids=[
        "not-json",
        "not-best",
        "other-method",
        "unknown-field",
        "bad-value",
        "bad-type",
        "method-list",
        "config-number",
    ],  # fmt: skip
)
def test_train_supervised_refuses_a_bad_best_json_in_one_line(capsys, tmp_path, content, message):
    path = tmp_path / "best.json"
    path.write_text(content)
    argv = ["train-supervised", "--train", tmp_path, "--validation", tmp_path, "--config", path,
            "--out", tmp_path / "run"]  # fmt: skip
    code, out, err = run_main(capsys, argv)
    assert_one_line_refusal(code, out, err)
    assert re.search(message, err), err
    assert not (tmp_path / "run").exists()


class _Reached(Exception):
    """run_benchmark was called (with the config the test inspects)."""


@pytest.fixture
def benchmark_config(monkeypatch) -> dict:
    """Stops the CLI at run_benchmark; the dict then holds the config it was called with."""
    import training.benchmark

    seen = {}

    def capture(out, config, workers=None, progress=True):
        seen["config"] = config
        raise _Reached

    monkeypatch.setattr(training.benchmark, "run_benchmark", capture)
    return seen


def test_benchmark_trains_with_sweeps_best_configs(capsys, tmp_path, benchmark_config):
    seen = benchmark_config
    supervised = dataclasses.asdict(SupervisedConfig(model="gru", epochs=7, learning_rate=1e-3))
    rl = dataclasses.asdict(RLConfig(learning_rate=2e-5, clip_range=0.05))
    reward = dataclasses.asdict(DiagnoseReward(false_alarm_cost=3.0))
    argv = ["benchmark", "--quick", "--out", str(tmp_path / "bench"),
            "--supervised-config", str(best_json(tmp_path / "s.json", "supervised", supervised)),
            "--rl-config", str(best_json(tmp_path / "r.json", "rl", rl, reward))]  # fmt: skip
    with pytest.raises(_Reached):
        cli.main(argv)
    config = seen["config"]
    assert config.supervised == SupervisedConfig(**supervised)
    assert config.rl == RLConfig(**{**rl, "net_arch": tuple(rl["net_arch"])})
    assert config.rl_reward == DiagnoseReward(**reward)
    assert config.train_episodes == BenchmarkConfig.quick().train_episodes  # the rest is --quick's
    wrong = ["benchmark", "--out", str(tmp_path / "b"), "--rl-config", str(tmp_path / "s.json")]
    assert_one_line_refusal(*run_main(capsys, wrong))


def test_benchmark_takes_methods_and_the_operating_point(capsys, tmp_path, benchmark_config):
    seen = benchmark_config
    mine = "examples.centroid_isolator:Centroid"
    argv = ["benchmark", "--quick", "--out", str(tmp_path / "bench"), "--method", "analytic",
            "--method", mine, "--false-alarms-per-hour", "0.5"]  # fmt: skip
    with pytest.raises(_Reached):
        cli.main(argv)
    assert seen["config"].methods == ("analytic", mine)
    assert seen["config"].false_alarms_per_hour == 0.5
    for bad, message in (
        (["--method", "cnn"], "unknown method 'cnn'"),
        (["--false-alarms-per-hour", "-1"], "false_alarms_per_hour must be a number > 0"),
    ):
        code, out, err = run_main(capsys, ["benchmark", "--out", str(tmp_path / "b"), *bad])
        assert_one_line_refusal(code, out, err)
        assert message in err


@pytest.mark.parametrize(
    ("flags", "algorithm", "observation", "preset", "ppo_preset"),
    [
        ((), "dqn", "features", FROM_REWARD, FROM_REWARD_PPO),
        (("--window", "2"), "dqn", "residuals", FROM_REWARD, FROM_REWARD_PPO),  # a memory
        (("--task", "declare"), "ppo", "residuals", RLConfig(), RLConfig()),
    ],
)
def test_train_rl_picks_the_learner_that_works_for_the_task(
    capsys, tmp_path, flags, algorithm, observation, preset, ppo_preset
):
    """From the reward alone, ``diagnose`` (a contextual bandit) trains DQN on the residuals'
    window features and ``declare`` PPO on the residuals, unless ``--algorithm`` says
    otherwise; each with the benchmark's settings for it (``training.presets``), which flags
    override; the start is said in one line."""
    argv = ["train-rl", "--timesteps", "64", "--num-envs", "2", *flags, "--out", tmp_path]
    code, out, err = run_main(capsys, argv)
    assert code == 0, err
    assert f"training {algorithm} (" in out and "for 64 steps on 2 envs" in out
    description = json.loads((tmp_path / "policy" / "policy.json").read_text())
    assert description["config"]["algorithm"] == algorithm
    assert description["config"]["observation"] == observation
    assert description["config"]["learning_rate"] == preset.learning_rate
    assert description["config"]["num_envs"] == 2  # the flag wins over the preset's
    code, _, err = run_main(capsys, [*argv[:-2], "--algorithm", "ppo", "--out", tmp_path / "b"])
    assert code == 0, err
    description = json.loads((tmp_path / "b" / "policy" / "policy.json").read_text())
    assert description["config"]["algorithm"] == "ppo"
    assert description["config"]["observation"] == observation
    assert description["config"]["n_epochs"] == ppo_preset.n_epochs
    assert description["config"]["learning_rate"] == ppo_preset.learning_rate


def test_train_rl_says_when_ppo_trains_more_steps_than_asked(capsys, tmp_path):
    """SB3's PPO learns from whole rollouts (``FROM_REWARD_PPO``: 16 steps x 2 envs here), so 40
    steps train 64; the start says so (``--timesteps 10`` ran a 4,096-step rollout unsaid)."""
    argv = ["train-rl", "--algorithm", "ppo", "--timesteps", "40", "--num-envs", "2", "--out"]
    code, out, err = run_main(capsys, [*argv, tmp_path / "a"])
    assert code == 0, err
    assert "whole rollouts of 32 steps (n_steps 16 x 2 envs), so it trains 64 steps, not 40" in out
    code, out, err = run_main(capsys, [*argv[:4], "64", *argv[5:], tmp_path / "b"])
    assert code == 0, err
    assert "whole rollouts" not in out


def test_train_rl_clones_a_ppo_policy_on_the_window_features(capsys, tmp_path):
    """With ``--demonstrations`` the policy is PPO cloned on the features with the benchmark's
    fine-tuning settings, in an env that draws what the demonstrations were drawn from."""
    sampler = SamplerConfig(duration=4.0, onset=(1.0, 3.0), mismatch_level=0.01)
    generate_dataset(
        tmp_path / "demos", DatasetConfig(sampler=sampler, n_episodes=2, stride=10), progress=False
    )
    argv = ["train-rl", "--timesteps", "64", "--num-envs", "2", "--demonstrations",
            tmp_path / "demos", "--out", tmp_path / "run"]  # fmt: skip
    code, _, err = run_main(capsys, argv)
    assert code == 0, err
    description = json.loads((tmp_path / "run" / "policy" / "policy.json").read_text())
    assert description["config"]["algorithm"] == "ppo"
    assert description["config"]["observation"] == "features"
    assert description["config"]["learning_rate"] == FINE_TUNING.learning_rate
    assert description["config"]["demonstration_stride"] == FINE_TUNING.demonstration_stride
    assert SamplerConfig.from_mapping(description["sampler"]) == sampler


def test_train_rl_checkpoints_as_often_as_asked_and_a_finished_run_is_not_trained_again(
    capsys, tmp_path
):
    argv = ["train-rl", "--timesteps", "96", "--num-envs", "2", "--checkpoint-every", "32"]
    code, out, err = run_main(capsys, [*argv, "--out", tmp_path])
    assert code == 0, err
    said = [line for line in out.splitlines() if "checkpoint at" in line]  # where no bar shows
    assert said == [f"{tmp_path}: checkpoint at {n} of 96 steps" for n in (32, 64)], out
    description = json.loads((tmp_path / "policy" / "policy.json").read_text())
    assert description["config"]["checkpoint_every"] == 32
    first = (tmp_path / "policy" / "policy.pt").read_bytes()
    assert (tmp_path / "training-state.pt").is_file()
    runs = sorted(p.name for p in (tmp_path / "tensorboard").iterdir())
    code, _, err = run_main(capsys, [*argv, "--out", tmp_path])  # finished: nothing to train
    assert code == 0, err
    assert (tmp_path / "policy" / "policy.pt").read_bytes() == first
    # a run that trained again would have logged a second TensorBoard run (dqn_2)
    assert sorted(p.name for p in (tmp_path / "tensorboard").iterdir()) == runs == ["dqn_1"]


def test_train_rl_adapts_to_noise_against_a_reference_dataset(capsys, tmp_path):
    """``--noise-reference`` measures the noise of a dataset's fault-free runs; the policy's
    checkpoint keeps it: a positive level for each residual that moves in the 1-3 s reference
    window (in 4 s runs, before the nominal fit's first output, the model-free ones)."""
    config = DatasetConfig(
        sampler=SamplerConfig(duration=4.0, onset=(1.0, 3.0), no_fault_probability=1.0),
        n_episodes=4,
        shard_size=4,
        stride=10,
    )
    generate_dataset(tmp_path / "reference", config, progress=False)
    argv = ["train-rl", "--timesteps", "64", "--num-envs", "2"]
    code, _, err = run_main(
        capsys, [*argv, "--noise-reference", tmp_path / "reference", "--out", tmp_path / "run"]
    )
    assert code == 0, err
    description = json.loads((tmp_path / "run" / "policy" / "policy.json").read_text())
    reference = description["nominal_noise"]
    assert reference is not None
    levels = [level for level in reference["levels"] if level is not None]
    assert levels and all(level > 0 for level in levels)
    assert reference["decision_period"] == pytest.approx(0.1)
    code, _, err = run_main(capsys, [*argv, "--out", tmp_path / "plain"])
    assert code == 0, err
    plain = json.loads((tmp_path / "plain" / "policy" / "policy.json").read_text())
    assert plain.get("nominal_noise") is None
