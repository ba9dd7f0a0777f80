"""Sweep files (training.trials.SweepConfig): what they may say, checked before Ray starts.

The sweeps themselves run on Ray in ``test_ray_sweeps.py``; nothing here needs Ray.
"""

from __future__ import annotations

import copy

import pytest

from rover_fdir_env.envs.tasks import DiagnoseReward
from training import cli
from training.presets import FINE_TUNING, TRAIN_SAMPLER
from training.sweep import read_best
from training.trials import SweepConfig, read_sweep_file

from support import ROOT

BASE = {
    "method": "supervised",
    "samples": 2,
    "data": {"train_episodes": 16, "validation_episodes": 8, "sampler": {"duration": 25.0}},
    "fixed": {"epochs": 3},
    "search": {
        "learning_rate": {"loguniform": [1e-4, 1e-2]},
        "model": {"choice": ["cnn", "gru"]},
        "batch_size": {"grid": [8, 16, 32]},
    },
}


def with_changes(path: tuple[str, ...], value) -> dict:
    mapping = copy.deepcopy(BASE)
    table = mapping
    for key in path[:-1]:
        table = table.setdefault(key, {})
    table[path[-1]] = value
    return mapping


def test_a_sweep_file_reads_into_its_config(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text(
        'method = "rl"\nsamples = 3\nmetric = "mean_isolation_delay_s"\n'
        "[data]\ntrain_episodes = 32\n[data.sampler]\nnoise_level = 2.0\n"
        "[fixed]\ntotal_timesteps = 1000\n"
        "[search]\nlearning_rate = { loguniform = [1e-5, 1e-3] }\n"
        "[search.reward]\nfalse_alarm_cost = { uniform = [0.5, 2.0] }\n"
        "undetected_cost = 0.05\n"
    )
    config = read_sweep_file(path)
    assert config.method == "rl" and config.samples == 3 and config.mode == "min"
    assert config.train_episodes == 32 and config.validation_episodes == 64
    assert config.sampler.noise_level == 2.0
    assert config.sampler.onset == TRAIN_SAMPLER.onset  # the rest is the benchmark's sampler
    assert config.drawn == ["learning_rate", "reward.false_alarm_cost"]
    method, reward = config.trial_configs({"learning_rate": 1e-4, "reward.false_alarm_cost": 1.5})
    assert method.learning_rate == 1e-4 and method.total_timesteps == 1000
    assert method.clip_range == FINE_TUNING.clip_range  # RL starts from the fine-tuning config
    assert reward == DiagnoseReward(false_alarm_cost=1.5, undetected_cost=0.05)


def test_grid_entries_multiply_the_trials():
    assert SweepConfig.from_mapping(BASE).n_trials == 2 * 3


def test_the_config_round_trips_through_its_mapping():
    config = SweepConfig.from_mapping(BASE)
    assert SweepConfig.from_mapping(config.to_mapping()) == config


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("method",), "xgboost", r"sweep method must be one of supervised, rl; got 'xgboost'"),
        (("metric",), "accuracy", r"sweep metric must be one of isolation_accuracy, "),
        (("samples",), 0, r"sweep samples must be an integer >= 1, got 0"),
        (("epochs",), 3, r"unknown sweep keys \['epochs'\]; allowed: "),
        (("data", "test_episodes"), 3, r"unknown sweep \[data\] keys \['test_episodes'\]"),
        (("data", "sampler", "noise"), 1.0, r"noise"),
        (("search", "lr"), {"uniform": [0.1, 0.2]}, r"sweep fields \['lr'\] are not supervised"),
        (("search", "seed"), {"choice": [1, 2]}, r"\['seed'\] are not supervised hyper-param"),
        (("search", "epochs"), {"choice": [2, 4]}, r"\['epochs'\] are both in \[search\] and"),
        (("search", "learning_rate"), {"normal": [0, 1]}, r"'learning_rate' must be one of"),
        (("search", "learning_rate"), {"loguniform": [0.0, 1e-2]}, r"low < high and low > 0"),
        (("search", "learning_rate"), {"uniform": [1e-2, 1e-3]}, r"uniform needs low < high"),
        (("search", "learning_rate"), {"uniform": [1e-3]}, r"uniform needs \[low, high\]"),
        (("search", "batch_size"), {"randint": [8.5, 16]}, r"randint needs integer bounds"),
        (("search", "batch_size"), {"choice": []}, r"choice needs a non-empty list"),
        (("search", "batch_size"), {"choice": [16, 0]}, r"batch_size must be an integer >= 1"),
        (("search", "model"), {"choice": ["cnn", "mlp"]}, r"model must be one of cnn, gru"),
        (
            ("search", "learning_rate"),
            {"choice": ["fast"]},
            r"sweep: learning_rate = 'fast' is not of the type SupervisedConfig.learning_rate",
        ),
        (("search", "reward"), {"correct_bonus": 2.0}, r"\[.reward.correct_bonus.\] are not"),
        (("search",), {}, r"sweep search must draw at least one field"),
        (("method",), ["rl"], r"sweep method must be one of supervised, rl; got \['rl'\]"),
        (("metric",), {"a": 1}, r"sweep metric must be one of isolation_accuracy"),
        (("search",), {"epochs": 4}, r"must draw at least one field .*plain values belong in"),
        (("search",), 3, r"sweep \[search\] must be a table, got 3"),
        (("fixed",), 3, r"sweep \[fixed\] must be a table, got 3"),
        (("data",), 3, r"sweep \[data\] must be a table, got 3"),
        (("search", "reward"), 3, r"sweep reward \(a table of the task.s reward weights\) must be"),
        (("seed",), True, r"sweep seed must be an integer >= 0, got True"),
        (("false_alarms_per_hour",), "x", r"false_alarms_per_hour must be a number > 0"),
        (("search", "learning_rate"), {"uniform": [True, 2]}, r"uniform needs \[low, high\]"),
    ],
)
def test_bad_sweep_files_are_refused_naming_the_field(path, value, message):
    with pytest.raises(ValueError, match=message):
        SweepConfig.from_mapping(with_changes(path, value))


def test_bad_reward_bounds_are_refused_before_any_trial():
    reward = {"undetected_cost": {"uniform": [-1.0, 0.1]}}
    mapping = {**BASE, "method": "rl", "fixed": {}, "search": {"reward": reward}}
    with pytest.raises(
        ValueError, match=r"DiagnoseReward.undetected_cost must be a finite number >= 0"
    ):
        SweepConfig.from_mapping(mapping)


def test_cli_refuses_a_bad_sweep_file_in_one_line(capsys, tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text('method = "supervised"\n[search]\nlearning_rate = { loguniform = [0, 1] }\n')
    code = cli.main(["sweep", "--config", str(path), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert captured.err.count("\n") == 1
    assert "loguniform needs low < high and low > 0" in captured.err
    assert not (tmp_path / "out").exists()
    path.write_text("method = [")
    assert cli.main(["sweep", "--config", str(path)]) == 2
    assert "is not valid TOML" in capsys.readouterr().err


def test_the_example_sweep_files_are_valid_and_the_readme_shows_one():
    examples = sorted((ROOT / "examples").glob("sweep-*.toml"))
    assert [p.name for p in examples] == ["sweep-rl.toml", "sweep-supervised.toml"]
    assert [read_sweep_file(p).method for p in examples] == ["rl", "supervised"]
    assert examples[1].read_text() in (ROOT / "README.md").read_text()


def test_a_missing_best_json_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"best.json: no such file \(a sweep's best.json\)"):
        read_best(tmp_path / "best.json", "supervised")
    with pytest.raises(ValueError, match=r": Is a directory \(a sweep's best.json\)"):
        read_best(tmp_path, "supervised")
