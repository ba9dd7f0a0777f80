"""The learned-vs-analytic benchmark (training.benchmark, training.report).

One tiny end-to-end run (12 s episodes, a few dozen of them, two supervised epochs, 2000 PPO
steps) checks the files and their form; the threshold helpers are checked on hand-made scores.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

import training.reinforcement
from rover_fdir_env.envs.episodes import RewardConfig
from rover_fdir_env.fault_classes import CLASSES_WITH_NO_FAULT, FAULT_CLASSES, NO_FAULT
from rover_fdir_env.scenarios import SamplerConfig
from training.benchmark import (
    DEFAULT_CONDITIONS,
    TRAIN_SAMPLER,
    BenchmarkConfig,
    _records,
    fault_to_noise_ratio,
    latched_decisions,
    matched_threshold,
    persistent,
    read_scenarios_file,
    run_benchmark,
)
from training.datasets import EpisodeArrays
from training.metrics import evaluate
from training.reinforcement import RLConfig
from training.supervised import SupervisedConfig

SHORT_TRAIN = dataclasses.replace(TRAIN_SAMPLER, duration=12.0, onset=(2.0, 9.0))
CONDITIONS = {
    "in_distribution": {},
    "double_noise": {"noise_level": 2.0},
    "unseen_intermittent": {"profiles": ["intermittent"]},
}
HEADLINE = (
    "isolation_accuracy",
    "false_alarm_rate",
    "missed_detection_rate",
    "mean_detection_delay_s",
    "mean_isolation_delay_s",
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


REWARD = RewardConfig(false_alarm_penalty=1.7)
ENV_REWARDS: list[RewardConfig] = []  # the reward of every env the RL training made


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    config = BenchmarkConfig.quick(
        train_episodes=24,
        validation_episodes=16,
        test_episodes_per_condition=2,
        supervised=SupervisedConfig(epochs=2),
        rl=RLConfig(total_timesteps=2000, num_envs=8),
        rl_reward=REWARD,
        train_sampler=SHORT_TRAIN,
        conditions=CONDITIONS,
    )

    class EnvSpy(training.reinforcement.RoverFDIRSB3VecEnv):
        def __init__(self, **kwargs):
            ENV_REWARDS.append(kwargs["reward"])
            super().__init__(**kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(training.reinforcement, "RoverFDIRSB3VecEnv", EnvSpy)
        results = run_benchmark(out, config, workers=1, progress=False)
    return out, config, results


def test_the_rl_policy_trains_on_the_configured_reward(benchmark):
    assert ENV_REWARDS == [REWARD]
    assert benchmark[2]["config"]["rl_reward"] == dataclasses.asdict(REWARD)


# --- the end-to-end run --------------------------------------------------------------------------


def strict_json(text: str):
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def test_metrics_json_is_strict_and_complete(benchmark):
    out, config, results = benchmark
    metrics = strict_json((out / "metrics.json").read_text())
    assert metrics == results
    assert metrics["test_episodes"] == 3 * 2 == config.test_episodes
    assert set(metrics["methods"]) == {"analytic", "supervised", "rl"}
    for method, values in metrics["methods"].items():
        assert values["n_episodes"] == 6
        for key in HEADLINE:
            assert key in values, (method, key)
        for key in ("isolation_accuracy", "false_alarm_rate", "missed_detection_rate"):
            assert values[key] is None or 0.0 <= values[key] <= 1.0, (method, key)
        for key in ("mean_detection_delay_s", "mean_isolation_delay_s"):
            assert values[key] is None or values[key] >= 0.0, (method, key)
        assert set(metrics["conditions"][method]) == set(CONDITIONS)
    assert metrics["target_false_alarm_rate"] == 0.05
    assert metrics["config"]["train_sampler"]["duration"] == 12.0
    assert set(metrics["config"]["conditions"]) == set(CONDITIONS)


def test_thresholds_meet_the_false_alarm_target_on_validation(benchmark):
    _, config, results = benchmark
    for method, point in results["operating_points"].items():
        assert point["validation_false_alarm_rate"] <= config.target_false_alarm_rate, method


def test_report_references_png_files_that_exist(benchmark):
    out, _, _ = benchmark
    report = (out / "report.md").read_text()
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert len(figures) == 4
    for name in figures:
        assert name.endswith(".png")
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for condition in CONDITIONS:
        assert f"| {condition} |" in report
    for method in ("analytic", "supervised", "rl"):
        assert method in report
    assert not re.search(r"\bnan\b|\binf\b", report, flags=re.IGNORECASE)


def test_benchmark_keeps_its_datasets_and_checkpoints(benchmark):
    out, _, _ = benchmark
    names = {p.name for p in (out / "datasets").iterdir()}
    assert names == {"train", "validation", *(f"test-{c}" for c in CONDITIONS)}
    assert all((out / "datasets" / n / "manifest.json").exists() for n in names)
    assert (out / "supervised" / "classifier-cnn.pt").exists()
    assert (out / "rl" / "policy" / "policy.pt").exists()


# --- scenarios files -----------------------------------------------------------------------------


def write(tmp_path, text: str):
    path = tmp_path / "scenarios.toml"
    path.write_text(text)
    return path


def test_scenarios_file_parses_train_and_test_tables(tmp_path):
    path = write(
        tmp_path,
        """
[train]
noise_level = 0.5
duration = 12.0
onset = [2.0, 9.0]
profiles = ["step", "ramp"]

[test.double_noise]
noise_level = 2.0

[test.unseen_intermittent]
profiles = ["intermittent"]
""",
    )
    changes = read_scenarios_file(path)
    assert set(changes) == {"train_sampler", "conditions"}
    train = changes["train_sampler"]
    assert isinstance(train, SamplerConfig)
    assert train.noise_level == 0.5 and train.profiles == ("step", "ramp")
    assert train.onset == (2.0, 9.0) and train.duration == 12.0
    assert train.mismatch_level == TRAIN_SAMPLER.mismatch_level  # the rest from TRAIN_SAMPLER
    assert changes["conditions"] == {
        "double_noise": {"noise_level": 2.0},
        "unseen_intermittent": {"profiles": ["intermittent"]},
    }
    config = BenchmarkConfig(**changes)
    assert config.condition_sampler("double_noise").noise_level == 2.0
    assert config.condition_sampler("double_noise").profiles == ("step", "ramp")
    assert config.condition_sampler("unseen_intermittent").profiles == ("intermittent",)
    assert config.condition_sampler("unseen_intermittent").noise_level == 0.5
    assert config.test_episodes == 2 * config.test_episodes_per_condition


def test_scenarios_file_without_tables_changes_nothing(tmp_path):
    assert read_scenarios_file(write(tmp_path, "")) == {}
    assert BenchmarkConfig().conditions == DEFAULT_CONDITIONS


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[trian]\nnoise_level = 1.0\n", r"unknown tables \['trian'\]"),
        ("[train]\nnoise_levle = 1.0\n", r"unknown SamplerConfig keys \['noise_levle'\]"),
        ("[test.x]\nnoise_levle = 2.0\n", r"\[test.x\]: unknown SamplerConfig keys"),
        ("[test.x]\nnoise_level = -2.0\n", r"\[test.x\]: SamplerConfig.noise_level"),
        ("[train]\nduration = 10.0\n", "SamplerConfig.onset must satisfy"),
        ("[test]\nnoise_level = 2.0\n", r"\[test.NAME\] tables"),
        ("train = 3\n", r"\[train\] table"),
        ("test = [1, 2]\n", r"\[test.NAME\] tables"),
        ("[train\nnoise_level = 1\n", "is not valid TOML"),
    ],
    ids=[
        "unknown-table",
        "unknown-train-key",
        "unknown-test-key",
        "bad-test-value",
        "onset-past-duration",
        "test-without-name",
        "train-not-a-table",
        "test-not-a-table",
        "broken-toml",
    ],
)
def test_bad_scenarios_files_are_refused(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ValueError, match=message):
        read_scenarios_file(path)


def test_bad_benchmark_configs_are_refused():
    with pytest.raises(ValueError, match="target_false_alarm_rate"):
        BenchmarkConfig(target_false_alarm_rate=1.5)
    with pytest.raises(ValueError, match="BenchmarkConfig.persistence"):
        BenchmarkConfig(persistence=0)
    with pytest.raises(ValueError, match="at least one held-out condition"):
        BenchmarkConfig(conditions={})
    with pytest.raises(ValueError, match="SamplerConfig.onset"):  # onset past a 12 s episode
        BenchmarkConfig(train_sampler=SHORT_TRAIN, conditions={"late": {"onset": (20.0, 27.0)}})
    with pytest.raises(ValueError, match="unknown SamplerConfig keys"):
        BenchmarkConfig(conditions={"typo": {"noise": 2.0}})


# --- thresholds on hand-made scores --------------------------------------------------------------

TIME = np.arange(1, 21) * 0.1  # 20 samples, 0.1 .. 2.0 s


def hand_made(onsets: list[float | None]) -> EpisodeArrays:
    """Episodes on TIME, fault-free where the onset is None (residuals are not used)."""
    n = len(onsets)
    episodes = [
        {
            "episode": k,
            "fault_class": NO_FAULT if onset is None else FAULT_CLASSES[k % len(FAULT_CLASSES)],
            "onset": math.nan if onset is None else onset,
        }
        for k, onset in enumerate(onsets)
    ]
    return EpisodeArrays(
        np.zeros((n, len(TIME), 1), np.float32),
        np.zeros((n, len(TIME)), np.int64),
        TIME,
        ("r",),
        CLASSES_WITH_NO_FAULT,
        episodes,
    )


def false_alarm_share(scores: np.ndarray, arrays: EpisodeArrays, threshold: float) -> float:
    alarms = []
    for row, episode in zip(scores, arrays.episodes, strict=True):
        faulty = episode["fault_class"] != NO_FAULT
        quiet = episode["onset"] > TIME if faulty else np.ones(len(TIME), dtype=bool)
        alarms.append(bool(np.any(row[quiet] >= threshold)))
    return float(np.mean(alarms))


@pytest.mark.parametrize("ties", [False, True], ids=["continuous", "tied"])
def test_matched_threshold_meets_the_target_and_is_the_lowest(ties):
    rng = np.random.default_rng(3)
    onsets = [None] * 10 + list(rng.uniform(0.3, 1.7, 29)) + [0.05]  # the last: no quiet sample
    arrays = hand_made(onsets)
    scores = rng.gamma(2.0, 1.0, (len(onsets), len(TIME)))
    if ties:
        scores = np.round(scores)
    classes = rng.integers(0, len(FAULT_CLASSES), scores.shape)
    for target in (0.0, 0.05, 0.1, 0.25, 0.5, 0.9):
        threshold = matched_threshold(scores, arrays, target)
        share = false_alarm_share(scores, arrays, threshold)
        assert share <= target + 1e-12, (target, threshold, share)
        # the same rate as the metrics count it, from the benchmark's own decisions
        decisions = latched_decisions(scores, classes, threshold, follow=True)
        assert evaluate(_records(arrays, decisions))["false_alarm_rate"] == pytest.approx(share)
        if not ties:
            # any lower threshold (down to the next pre-fault peak) would break the target
            lower = np.nextafter(threshold, -np.inf)
            assert false_alarm_share(scores, arrays, lower) > target
    assert matched_threshold(scores, arrays, 1.0) == -np.inf


def test_matched_threshold_ignores_scores_after_the_onset():
    arrays = hand_made([None, 1.0])
    scores = np.zeros((2, len(TIME)))
    scores[1, TIME >= 1.0] = 100.0  # the fault: not a false alarm
    scores[0, 4] = 0.5
    threshold = matched_threshold(scores, arrays, 0.0)
    assert 0.5 < threshold < 0.5 + 1e-9
    decisions = latched_decisions(scores, np.zeros_like(scores, dtype=int), threshold, False)
    assert np.all(decisions[0] == NO_FAULT)
    assert np.all(decisions[1][TIME < 1.0] == NO_FAULT)
    assert np.all(decisions[1][TIME >= 1.0] == FAULT_CLASSES[0])


def test_latched_decisions_follow_or_latch_the_class():
    scores = np.array([[0.1, 0.2, 0.9, 0.3, 0.95, 0.4], [0.0, 0.1, 0.2, 0.3, 0.4, 0.45]])
    classes = np.array([[0, 1, 2, 3, 4, 5], [5, 4, 3, 2, 1, 0]])
    names = np.array(FAULT_CLASSES)
    latched = latched_decisions(scores, classes, 0.5, follow=False)
    followed = latched_decisions(scores, classes, 0.5, follow=True)
    assert latched.shape == followed.shape == scores.shape
    # episode 0 first passes 0.5 at step 2, and stays alarmed even where the score drops
    assert list(latched[0]) == [NO_FAULT, NO_FAULT, *[names[2]] * 4]
    assert list(followed[0]) == [NO_FAULT, NO_FAULT, *names[[2, 3, 4, 5]]]
    # episode 1 never passes it
    assert list(latched[1]) == list(followed[1]) == [NO_FAULT] * 6


def brute_force_persistent(scores: np.ndarray, persistence: int) -> np.ndarray:
    out = np.full(scores.shape, -np.inf)
    for t in range(persistence - 1, scores.shape[1]):
        out[:, t] = scores[:, t - persistence + 1 : t + 1].min(axis=1)
    return out


@pytest.mark.parametrize("persistence", [1, 2, 3, 7])
def test_persistent_is_the_causal_sliding_minimum(persistence):
    rng = np.random.default_rng(persistence)
    scores = rng.normal(size=(4, 15))
    result = persistent(scores, persistence)
    np.testing.assert_array_equal(result, brute_force_persistent(scores, persistence))
    if persistence == 1:
        np.testing.assert_array_equal(result, scores)
    changed = scores.copy()
    changed[:, 9:] = 50.0  # the future does not move the past
    np.testing.assert_array_equal(persistent(changed, persistence)[:, :9], result[:, :9])


def test_persistent_needs_the_score_held_for_persistence_samples():
    scores = np.array([[0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0]])
    held = persistent(scores, 3)
    assert list(held[0] >= 1.0) == [False] * 6 + [True]


def test_fault_to_noise_ratio():
    additive = {"fault_class": "input.voltage_left", "fault_mode": "input.voltage_left",
                "profile": "step", "magnitude": -0.5}  # fmt: skip
    assert fault_to_noise_ratio(additive, 1.0) == pytest.approx(10.0)  # 0.5 V / 1 V / 0.05
    assert fault_to_noise_ratio(additive, 2.0) == pytest.approx(5.0)
    gain = {**additive, "profile": "gain"}
    assert math.isnan(fault_to_noise_ratio(gain, 1.0))
    assert math.isnan(fault_to_noise_ratio({**additive, "fault_class": NO_FAULT}, 1.0))
