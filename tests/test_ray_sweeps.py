"""Sweeps on Ray Tune, on a local Ray instance (``ray.init`` with 2 CPUs, the ``ray_instance``
fixture).

Trials draw within their bounds, each trial's score is what the metrics module gives the same
training outside Ray, a rerun reports the trials it finished instead of training them, and a
trial whose worker is killed runs again to the same score (an RL trial from its last
checkpoint).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rover_fdir_env.plumbing import json_ready
from training import cli
from training.datasets import load_dataset
from training.sweep import run_sweep
from training.trials import REPORTED, SweepConfig, run_trial

from support import SUPERVISED_SWEEP, TOML_OF_SUPERVISED_SWEEP, killing_one_worker

pytest.importorskip("ray")


@pytest.fixture(scope="module")
def supervised_sweep(ray_instance, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("sweep")
    best = run_sweep(out, SweepConfig.from_mapping(SUPERVISED_SWEEP), progress=False)
    return out, best


def same_json(first, second) -> bool:
    """Equal as the JSON documents the sweep writes (a NaN metric is written as null)."""
    return json.dumps(json_ready(first), sort_keys=True) == json.dumps(
        json_ready(second), sort_keys=True
    )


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
    assert same_json(best, json.loads((out / "best.json").read_text()))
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
    printed = [  # less the progress lines (no terminal here)
        line for line in capsys.readouterr().out.splitlines() if not line.startswith("sweep: ")
    ]
    best = supervised_sweep[1]
    assert printed[0] == (
        f"best of 3 trials (0 failed): classification_accuracy {best['value']:.3f} "
        f"with {best['params']}"
    )
    assert same_json(json.loads((out / "best.json").read_text()), best)


def test_a_sweep_through_ray_client_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"does not run through Ray Client \(ray://\)"):
        run_sweep(tmp_path, SweepConfig.from_mapping(SUPERVISED_SWEEP), address="ray://h:10001")
    assert list(tmp_path.iterdir()) == []


def test_a_trial_whose_worker_is_killed_runs_again_to_the_same_score(supervised_sweep, tmp_path):
    """SIGKILL a trial's worker while it trains: Tune runs the trial again (FailureConfig) and
    the sweep ends as the uninterrupted one did."""
    out = tmp_path / "killed"
    config = SweepConfig.from_mapping(SUPERVISED_SWEEP)
    killed = killing_one_worker(
        b"ray::ImplicitFunc.train", lambda: run_sweep(out, config, progress=False)
    )
    assert len(killed) == 1, "no trial was caught training"
    assert (out / "trials.json").read_bytes() == (supervised_sweep[0] / "trials.json").read_bytes()
    assert same_json(json.loads((out / "best.json").read_text()), supervised_sweep[1])


def test_a_folder_holding_another_sweep_is_refused(supervised_sweep):
    other = SweepConfig.from_mapping({**SUPERVISED_SWEEP, "seed": 8})
    with pytest.raises(ValueError, match="holds another sweep"):
        run_sweep(supervised_sweep[0], other, progress=False)


RL_SWEEP = {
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
    },
    "search": {
        "learning_rate": {"loguniform": [1e-5, 1e-4]},
        "reward": {"false_alarm_cost": {"uniform": [0.5, 2.0]}},
    },
}
"""A small sweep of the RL method: reward weights drawn beside a config field."""


def test_rl_sweep_draws_reward_weights_and_trains_a_policy_per_trial(ray_instance, tmp_path):
    config = SweepConfig.from_mapping(RL_SWEEP)
    best = run_sweep(tmp_path, config, progress=False)
    trials = json.loads((tmp_path / "trials.json").read_text())
    assert len(trials) == 2 and all(t["error"] is None for t in trials)
    for trial in trials:
        assert 0.5 <= trial["params"]["reward.false_alarm_cost"] <= 2.0
        assert (tmp_path / "tune" / "sweep" / trial["trial"] / "policy" / "policy.pt").exists()
    winner = next(t for t in trials if t["trial"] == best["trial"])
    assert best["reward"]["false_alarm_cost"] == winner["params"]["reward.false_alarm_cost"]
    assert best["reward"]["right_class_reward"] == 0.1  # weights not drawn keep their defaults
    assert best["config"]["learning_rate"] == winner["params"]["learning_rate"]


def test_an_rl_trial_whose_worker_is_killed_resumes_from_its_checkpoint(ray_instance, tmp_path):
    """SIGKILL an RL trial's worker after its first checkpoint: Tune's retry resumes the
    training from the state in the trial's folder (its TensorBoard run goes on; a fresh start
    would open a second one) and ends on the policy and score of a training never
    interrupted."""
    fixed = {**RL_SWEEP["fixed"], "total_timesteps": 20480, "checkpoint_every": 512}
    config = SweepConfig.from_mapping({**RL_SWEEP, "samples": 1, "fixed": fixed})
    trial = tmp_path / "sweep" / "tune" / "sweep" / "trial-00000"
    killed = killing_one_worker(
        b"ray::ImplicitFunc.train",
        lambda: run_sweep(tmp_path / "sweep", config, progress=False),
        ready=(trial / "training-state.pt").exists,
    )
    assert len(killed) == 1, "no trial was caught training after a checkpoint"
    assert [p.name for p in (trial / "tensorboard").iterdir()] == ["ppo_1"]
    assert len(list((trial / "tensorboard" / "ppo_1").iterdir())) == 2  # two processes wrote it
    (record,) = json.loads((tmp_path / "sweep" / "trials.json").read_text())
    assert record["error"] is None
    train = load_dataset(tmp_path / "sweep" / "datasets" / "train")
    validation = load_dataset(tmp_path / "sweep" / "datasets" / "validation")
    threads = torch.get_num_threads()
    torch.set_num_threads(config.cpus_per_trial)  # as the trial ran
    try:
        metrics = run_trial(config, record["params"], train, validation, tmp_path / "plain")
    finally:
        torch.set_num_threads(threads)
    policy = Path("policy", "policy.pt")
    assert (trial / policy).read_bytes() == (tmp_path / "plain" / policy).read_bytes()
    assert same_json(record["metrics"], metrics)


def test_a_sweep_without_a_bar_logs_its_finished_trials(tmp_path, caplog, monkeypatch):
    """Where no bar shows (no terminal), each finished or failed trial is a log line with the
    best score so far (here every one: the lines' interval set to 0)."""
    from types import SimpleNamespace

    from rover_fdir_env import plumbing
    from training.tuning import TrialProgress

    monkeypatch.setattr(plumbing, "PROGRESS_LINE_INTERVAL_S", 0.0)
    config = SweepConfig.from_mapping(SUPERVISED_SWEEP)
    progress = TrialProgress(config, tmp_path, show=False)
    progress.setup()
    scores = {"classification_accuracy": 0.5, **{name: 0.0 for name in REPORTED[1:]}}
    with caplog.at_level("INFO", logger="training.tuning"):
        for index, accuracy in enumerate((0.5, 0.75)):
            trial = SimpleNamespace(
                trial_id=f"x_{index:05d}",
                config={"learning_rate": 1e-3},
                last_result={**scores, "classification_accuracy": accuracy},
            )
            progress.on_trial_complete(index, [], trial)
        progress.on_trial_error(2, [], trial)
    progress.on_experiment_end([])
    metric = config.metric
    assert [r.getMessage() for r in caplog.records] == [
        f"sweep: 1 of 3 trials, best {metric} 0.500",
        f"sweep: 2 of 3 trials, best {metric} 0.750",
        f"sweep: 3 of 3 trials, best {metric} 0.750",
    ]
