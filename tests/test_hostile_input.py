"""Hostile and careless input: refused in one line naming the field, before anything is written.

Each test here failed on the tree before its fix (the red-team issue lists the defects).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rover_fdir_env import Fault, SamplerConfig, Scenario, simulate, simulate_batch
from rover_fdir_env.envs import RoverFDIREnv
from rover_fdir_env.envs.vector import RoverFDIRVectorEnv
from rover_fdir_env.residuals import SuiteConfig
from training import cli
from training.benchmark import BenchmarkConfig
from training.datasets import DatasetConfig, generate_dataset, load_dataset
from training.supervised import SupervisedConfig, train_classifier

SHORT = SamplerConfig(duration=4.0, onset=(1.0, 3.0))


def run_cli(capsys, argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_line_refusal(capsys, argv, pattern: str) -> None:
    code, out, err = run_cli(capsys, argv)
    assert code == 2 and out == "" and len(err.splitlines()) == 1, err
    assert pattern in err, err


# --- silent non-finite results ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("fault", "limit"),
    [
        (("process", "torque_left", 100.0), "|magnitude| <= 1"),
        (("input", "voltage_left", 1e6), "|magnitude| <= 24"),
        (("output", "accel_x", 1e9), "|magnitude| <= 100"),
    ],
)
def test_fault_magnitudes_the_model_cannot_represent_are_refused(fault, limit):
    with pytest.raises(ValueError, match=r"Fault.magnitude .* beyond what the model represents"):
        Fault(*fault, onset=1.0)
    with pytest.raises(ValueError, match=limit.replace("|", r"\|")):
        Fault(*fault, onset=1.0)


def test_cli_refuses_a_runaway_torque_fault_and_writes_nothing(capsys, tmp_path):
    out = tmp_path / "t.npz"
    argv = ["simulate", "--fault", "process.torque_left=100@15", "--out", out]
    one_line_refusal(capsys, argv, "beyond what the model represents")
    assert not out.exists()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("disturbance_level", 1e300),
        ("noise_level", 1e3),
        ("mismatch_level", 0.99),
        ("process_magnitude", (1.0, 1e6)),
        ("duration", 1e9),
        ("n_waypoints", (1, 10**9)),
    ],
)
def test_sampler_fields_are_bounded(field, value):
    with pytest.raises(ValueError, match=f"SamplerConfig.{field}"):
        SamplerConfig(**{field: value})


def test_a_diverged_run_is_flagged_not_passed_off_as_a_result():
    run = simulate([], duration=1.0)
    assert run.divergence_time is None
    states = run.true_states.copy()
    states[40:, 6] = np.nan
    broken = dataclasses.replace(run, true_states=states)
    assert broken.divergence_time == pytest.approx(run.time[40])


def test_dataset_episodes_carry_a_divergence_flag(tmp_path):
    config = DatasetConfig(sampler=SHORT, n_episodes=2, shard_size=2)
    folder = generate_dataset(tmp_path / "d", config, progress=False)
    import pyarrow.parquet as pq

    table = pq.read_table(folder / "episodes.parquet")
    assert table.column("diverged").to_pylist() == [False, False]


# --- paths --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["x/../../../../escaped", "..", "a b", "", ".hidden", "é"])
def test_condition_names_cannot_leave_the_output_folder(name):
    with pytest.raises(ValueError, match="is not a condition name"):
        BenchmarkConfig(conditions={name: {}})


def test_benchmark_refuses_a_traversing_condition_from_a_scenarios_file(capsys, tmp_path):
    scenarios = tmp_path / "s.toml"
    scenarios.write_text('[test."x/../../escaped"]\nnoise_level = 2.0\n')
    out = tmp_path / "deep" / "out"
    one_line_refusal(
        capsys, ["benchmark", "--quick", "--scenarios", scenarios, "--out", out], "condition name"
    )
    assert not (tmp_path / "escaped").exists() and not out.exists()


def test_benchmark_refuses_a_foreign_non_empty_folder(capsys, tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    one_line_refusal(capsys, ["benchmark", "--quick", "--out", tmp_path], "holds no benchmark run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_simulate_out_must_name_a_file(capsys, tmp_path):
    one_line_refusal(capsys, ["simulate", "--duration", "1", "--out", ""], "--out must name a file")
    one_line_refusal(
        capsys, ["simulate", "--duration", "1", "--out", tmp_path], "--out must name a file"
    )


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
@pytest.mark.parametrize("command", [["simulate", "--duration", "1"], ["paper"]])
def test_an_out_nobody_can_write_in_is_refused_before_the_work(capsys, command):
    """/proc takes no new file, even from root (whom permission bits would not stop)."""
    target = "/proc/rover-fdir.npz" if command[0] == "simulate" else "/proc/rover-fdir"
    one_line_refusal(capsys, [*command, "--out", target], "cannot write in /proc")  # no output


# --- files checked before they are trusted --------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    config = DatasetConfig(sampler=SHORT, n_episodes=4, shard_size=2)
    return generate_dataset(tmp_path_factory.mktemp("hostile") / "d", config, progress=False)


def copy(dataset, tmp_path):
    return shutil.copytree(dataset, tmp_path / "copy")


def test_a_shard_copied_over_another_with_its_checksum_is_refused(dataset, tmp_path):
    folder = copy(dataset, tmp_path)
    shutil.copyfile(folder / "data/shard-00000.parquet", folder / "data/shard-00001.parquet")
    sums = (folder / "SHA256SUMS").read_text().splitlines()
    digest = hashlib.sha256((folder / "data/shard-00001.parquet").read_bytes()).hexdigest()
    sums = [f"{digest}  data/shard-00001.parquet" if "shard-00001" in s else s for s in sums]
    (folder / "SHA256SUMS").write_text("\n".join(sums) + "\n")
    with pytest.raises(ValueError, match="holds shard 0 of this dataset"):
        load_dataset(folder)
    config = DatasetConfig(sampler=SHORT, n_episodes=4, shard_size=2)
    generate_dataset(folder, config, progress=False)  # not "complete": the shard is made again
    assert load_dataset(folder).episodes == load_dataset(dataset).episodes


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m["config"].update(n_episodes=2), "changed after generation"),
        (lambda m: m["config"].update(stride=5), "changed after generation"),
        (lambda m: m.pop("config"), "no config"),
        (lambda m: m.pop("fingerprint"), "no fingerprint"),
    ],
)
def test_a_hand_edited_or_malformed_manifest_is_refused(dataset, tmp_path, edit, message):
    folder = copy(dataset, tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    edit(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=message):
        load_dataset(folder)


def test_an_edited_manifest_with_its_checksum_updated_is_refused_by_its_fingerprint(
    dataset, tmp_path
):
    folder = copy(dataset, tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["config"]["sampler"]["noise_level"] = 2.0
    (folder / "manifest.json").write_text(json.dumps(manifest))
    lines = (folder / "SHA256SUMS").read_text().splitlines()
    kept = [line for line in lines if not line.endswith("manifest.json")]
    (folder / "SHA256SUMS").write_text("".join(f"{line}\n" for line in kept))
    with pytest.raises(ValueError, match="does not match its fingerprint"):
        load_dataset(folder)


def test_a_non_utf8_checksum_file_names_itself(dataset, tmp_path):
    folder = copy(dataset, tmp_path)
    (folder / "SHA256SUMS").write_bytes(b"\xff\xfe garbage")
    with pytest.raises(ValueError, match="SHA256SUMS is not a text checksum file"):
        load_dataset(folder)


# --- wrong types and nesting ---------------------------------------------------------------------


@pytest.mark.parametrize("field", ["locations", "profiles", "mismatch_parameters", "channels"])
def test_a_number_where_a_list_belongs_names_the_field(field):
    with pytest.raises(ValueError, match=f"SamplerConfig.{field} must be a list of names"):
        SamplerConfig(**{field: 5})


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: simulate([], noise=1.0), "Scenario.noise must be a SensorNoise"),
        (lambda: simulate([], disturbance=0.2), "Scenario.disturbance must be a Disturbance"),
        (
            lambda: simulate(Fault("input", "voltage_left", 1.0, onset=0.5)),
            "faults must be a sequence of Fault objects",
        ),
        (lambda: simulate_batch([1, 2]), "simulate_batch needs a sequence of Scenario objects"),
        (lambda: simulate_batch(Scenario()), "simulate_batch needs a sequence of Scenario"),
        (
            lambda: gym.make("RoverFDIR-v0", suite_config={"noise_levels": True}),
            "suite_config must be a SuiteConfig",
        ),
        (lambda: SuiteConfig(identify_motors="no"), "SuiteConfig.identify_motors must be True"),
        (lambda: SuiteConfig(fit_nominal=1), "SuiteConfig.fit_nominal must be True or False"),
        (
            lambda: SuiteConfig(identify_motors=True, identification_time=0.0),
            "SuiteConfig.identification_time must be a positive number of seconds",
        ),
        (lambda: SuiteConfig(fit_block="0.5"), "SuiteConfig.fit_block must be a positive number"),
        (  # in float32 arithmetic it would pass as 0.1 and then miss the episode's grid
            lambda: gym.make("RoverFDIR-v0", decision_period=np.float32(0.1)),
            "decision_period is 0.10000000149011612 s, not a whole multiple of the 0.01 s step",
        ),
    ],
)
def test_an_argument_of_the_wrong_kind_is_named(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_numpy_scalars_are_numbers():
    fault = Fault("input", "voltage_left", np.float32(1.0), onset=np.int64(2))
    assert fault.magnitude == 1.0 and isinstance(fault.magnitude, float)
    assert SamplerConfig(noise_level=np.float64(0.5)).noise_level == 0.5


def test_deeply_nested_toml_is_one_line(capsys, tmp_path):
    sampler = tmp_path / "deep.toml"
    sampler.write_text("noise_level = " + "[" * 5000 + "]" * 5000 + "\n")
    one_line_refusal(
        capsys, ["generate", "--sampler", sampler, "--out", tmp_path / "d"], "nested too deeply"
    )


@pytest.mark.parametrize(
    ("content", "message"),
    [(None, ": No such file"), (b"\xff\xfe = 1\n", " is not UTF-8 text")],
)
def test_a_missing_or_binary_sampler_file_names_the_flag_and_the_file(
    capsys, tmp_path, content, message
):
    sampler = tmp_path / "sampler.toml"
    if content is not None:
        sampler.write_bytes(content)
    argv = ["generate", "--sampler", sampler, "--out", tmp_path / "d"]
    one_line_refusal(capsys, argv, f"--sampler {sampler}{message}")


def test_deeply_nested_json_is_one_line(capsys, tmp_path):
    best = tmp_path / "best.json"
    best.write_text("[" * 100_000 + "]" * 100_000)
    one_line_refusal(
        capsys,
        [
            "train-supervised",
            "--train",
            tmp_path,
            "--validation",
            tmp_path,
            "--config",
            best,
            "--out",
            tmp_path / "o",
        ],  # fmt: skip
        "nested too deeply",
    )


# --- empty, rounded and oversized runs -----------------------------------------------------------


def test_a_stride_that_leaves_no_sample_is_refused(capsys, tmp_path):
    with pytest.raises(ValueError, match="DatasetConfig.stride 5000 leaves no sample"):
        DatasetConfig(stride=5000)
    one_line_refusal(
        capsys, ["generate", "--stride", "5000", "--out", tmp_path / "d"], "leaves no sample"
    )
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("noise", ["-1", "1e9", "nan"])
def test_simulate_noise_is_bounded_as_the_samplers(capsys, tmp_path, noise):
    argv = ["simulate", "--noise", noise, "--duration", "1", "--out", tmp_path / "r.npz"]
    one_line_refusal(capsys, argv, "--noise must be in [0, 10]")
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize("duration", ["0.001", "0.015"])
def test_durations_off_the_step_grid_are_refused(capsys, tmp_path, duration):
    one_line_refusal(
        capsys,
        ["simulate", "--duration", duration, "--out", tmp_path / "r.npz"],
        f"--duration (Scenario.duration) is {duration} s, not a whole multiple of the 0.01 s step",
    )


def test_sizes_are_bounded_with_their_limit():
    with pytest.raises(ValueError, match=r"Scenario.duration must be in \(0, 3600\] s"):
        Scenario(duration=1e7)
    with pytest.raises(ValueError, match="DatasetConfig.n_episodes must be an integer <= "):
        DatasetConfig(n_episodes=10**12)
    with pytest.raises(ValueError, match=r"shard_size 1000000 .* GB"):
        DatasetConfig(shard_size=10**6, n_episodes=10**6)
    with pytest.raises(ValueError, match="num_envs 1000000 is more than one batch holds"):
        RoverFDIRVectorEnv(num_envs=10**6)
    with pytest.raises(ValueError, match="Scenario.waypoints holds"):
        Scenario(waypoints=[(float(k), 0.0) for k in range(20_000)])


@pytest.mark.parametrize("seed", ["-1", str(2**70), "x"])
def test_seeds_out_of_range_are_one_line(capsys, tmp_path, seed):
    one_line_refusal(
        capsys,
        ["simulate", "--duration", "1", "--seed", seed, "--out", tmp_path / "r.npz"],
        "--seed: must be an integer in [0, 2**63 - 1]",
    )


# --- training on bad data -------------------------------------------------------------------------


def test_training_refuses_non_finite_data_and_writes_nothing(dataset, tmp_path):
    arrays = load_dataset(dataset)
    arrays.residuals[1, 5, 3] = np.nan
    with pytest.raises(ValueError, match="training data hold non-finite residuals in 1 episodes"):
        train_classifier(
            arrays, arrays, SupervisedConfig(epochs=1), log_dir=tmp_path / "tb", progress=False
        )
    assert not (tmp_path / "tb").exists()


# --- envs -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("action", [1.7, True, 0.0])
def test_the_vector_env_refuses_what_the_single_env_refuses(action):
    envs = RoverFDIRVectorEnv(num_envs=2, sampler=SHORT)
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="actions must be 2 integers"):
        envs.step(np.array([action, action]))


def test_stepping_before_reset_raises():
    with pytest.raises(gym.error.ResetNeeded):
        RoverFDIREnv(sampler=SHORT).step(0)


# --- validation before any work --------------------------------------------------------------


def test_benchmark_refuses_episodes_off_the_decision_grid_before_any_work(capsys, tmp_path):
    scenarios = tmp_path / "s.toml"
    scenarios.write_text("[train]\nduration = 30.05\n")
    one_line_refusal(
        capsys,
        ["benchmark", "--quick", "--scenarios", scenarios, "--out", tmp_path / "o"],
        "not a whole number of RLConfig.decision_period",
    )
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("net_arch", ["abc", (64, 0), (True,)])
def test_a_bad_network_shape_is_refused_at_once(net_arch):
    from training.reinforcement import RLConfig

    with pytest.raises(ValueError, match="RLConfig.net_arch must be a list of layer widths"):
        RLConfig(net_arch=net_arch)


OUT_COMMANDS = {
    "simulate": ["--duration", "600"],
    "paper": [],
    "signatures": [],
    "generate": ["--episodes", "2"],
    "train-rl": ["--timesteps", "10"],
    "benchmark": ["--quick"],
}


@pytest.mark.parametrize("command", sorted(OUT_COMMANDS))
def test_an_out_under_a_file_is_refused_before_any_work(capsys, tmp_path, command):
    """Not after a 600 s simulation or a benchmark, and naming --out, not an errno."""
    blocker = tmp_path / "run.npz"
    blocker.write_text("x")
    out = blocker / "deeper" / ("x.npz" if command == "simulate" else "results")
    code, stdout, err = run_cli(capsys, [command, *OUT_COMMANDS[command], "--out", out])
    assert code == 2 and stdout == "" and len(err.splitlines()) == 1, err
    assert err.startswith(f"rover-fdir {command}: error: --out {out}: {blocker} is a file"), err
    if command != "simulate":  # a folder output named by a file
        code, stdout, err = run_cli(capsys, [command, *OUT_COMMANDS[command], "--out", blocker])
        assert code == 2 and f"--out {blocker} is a file, not a folder" in err, err
    assert blocker.read_text() == "x"


def test_sweep_bounds_are_checked_before_ray_starts(tmp_path):
    from training.trials import SweepConfig

    with pytest.raises(ValueError, match="randint needs integer bounds within 64 bits"):
        SweepConfig.from_mapping(
            {"method": "supervised", "search": {"epochs": {"randint": [1, 2**70]}}}
        )
    with pytest.raises(ValueError, match="sweep samples must be an integer <= 10000"):
        SweepConfig.from_mapping({"method": "supervised", "samples": 10**22})


def test_a_second_generate_into_the_same_folder_is_refused(tmp_path):
    """While one generation holds the folder, another is refused (it used to delete the first
    one's temporary files)."""
    from training.datasets import _writing

    config = DatasetConfig(sampler=SHORT, n_episodes=2, shard_size=2)
    folder = generate_dataset(tmp_path / "d", config, progress=False)
    with _writing(folder):
        (folder / "data" / ".shard-00000.parquet.x.tmp").write_bytes(b"in flight")
        with pytest.raises(ValueError, match="another rover-fdir generate is writing into"):
            generate_dataset(folder, config, progress=False)
        assert (folder / "data" / ".shard-00000.parquet.x.tmp").exists()


@pytest.mark.parametrize("command", ["paper", "signatures"])
def test_an_out_that_is_a_file_is_one_line(capsys, tmp_path, command):
    out = tmp_path / "file"
    out.write_text("x")
    code, stdout, err = run_cli(capsys, [command, "--out", out])
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err


def test_a_training_error_does_not_land_on_the_progress_bars_line(capsys, monkeypatch, tmp_path):
    """The bar is closed (its line ended) however training stops, so the CLI's one-line error
    starts a line of its own."""
    import training.reinforcement as reinforcement

    class Failing:
        tensorboard_log = None
        num_timesteps = 0

        def learn(self, total, callback, tb_log_name, reset_num_timesteps):
            progress = callback.callbacks[0]  # the bar, before any callback the caller adds
            progress.bar.update(5)
            progress.bar.refresh()
            raise ValueError("boom")

    monkeypatch.setattr(reinforcement, "_build", lambda config, venv: Failing())
    config = reinforcement.RLConfig(num_envs=2, total_timesteps=100)
    with pytest.raises(ValueError, match="boom"):
        reinforcement.train_policy(SHORT, config, tmp_path / "rl", progress=True)
    err = capsys.readouterr().err
    assert "train rl" in err and err.endswith("\n")
