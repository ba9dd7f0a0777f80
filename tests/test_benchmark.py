"""The learned-vs-analytic benchmark (training.benchmark, training.presets, training.report).

One tiny end-to-end run (12 s episodes, a few dozen of them, two supervised epochs, 2000 PPO
steps, and a user's isolator loaded as ``module:Class``) checks the files and their form; the
frozen split is checked for what makes it frozen.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re

import numpy as np
import pytest

import training.benchmark
import training.reinforcement
from classifiers.features import FeatureConfig
from classifiers.protocol import IsolatorOutput
from rover_fdir_env.envs.tasks import DiagnoseReward
from rover_fdir_env.fault_classes import CLASSES_WITH_NO_FAULT, FAULT_CLASSES, NO_FAULT
from rover_fdir_env.scenarios import SamplerConfig
from training.benchmark import (
    BenchmarkConfig,
    fault_to_noise_ratio,
    magnitude_errors,
    read_scenarios_file,
    run_benchmark,
)
from training.datasets import episode_record, episode_scenario
from training.metrics import DECISION_LABELS
from training.presets import DEFAULT_CONDITIONS, TRAIN_SAMPLER, TestSplit
from training.reinforcement import RLConfig
from training.report import _class_lines, _visibility_lines
from training.supervised import SupervisedConfig

SHORT_TRAIN = dataclasses.replace(TRAIN_SAMPLER, duration=12.0, onset=(3.0, 9.0))
CONDITIONS = {
    "in_distribution": {},
    "double_noise": {"noise_level": 2.0},
    "unseen_intermittent": {"profiles": ["intermittent"]},
}
HEADLINE = (
    "isolation_accuracy",
    "false_alarm_rate",
    "false_alarms_per_hour",
    "missed_detection_rate",
    "mean_detection_delay_s",
    "mean_isolation_delay_s",
)
METHODS = (
    "analytic",
    "features",
    "supervised",
    "rl",
    "rl_from_reward",
    "ensemble",
    "examples.centroid_isolator:Centroid",
)
NAMES = ("analytic", "features", "supervised", "rl", "rl_from_reward", "ensemble", "centroid")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


REWARD = DiagnoseReward(false_alarm_cost=1.7)
ENV_REWARDS: list[DiagnoseReward] = []  # the reward of every env the RL training made
OUTPUTS: list[IsolatorOutput] = []  # every method's output on every condition, in order


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    out = tmp_path_factory.mktemp("benchmark")
    config = BenchmarkConfig.quick(
        train_episodes=24,
        validation_episodes=16,
        validation_driving_hours=0.05,
        faulty_per_condition=2,
        methods=METHODS,
        features=FeatureConfig(detector_max_iter=10, isolator_max_iter=10),
        supervised=SupervisedConfig(model="gru", epochs=2),
        rl=RLConfig(total_timesteps=2000, num_envs=8),
        rl_from_reward=RLConfig(total_timesteps=2000, num_envs=8),
        rl_reward=REWARD,
        rl_demonstrations=16,
        train_sampler=SHORT_TRAIN,
        conditions=CONDITIONS,
    )

    class EnvSpy(training.reinforcement.RoverFDIRSB3VecEnv):
        def __init__(self, **kwargs):
            ENV_REWARDS.append(kwargs["reward"])
            super().__init__(**kwargs)

    def errors_spy(arrays, output, decided):
        OUTPUTS.append(output)
        return magnitude_errors(arrays, output, decided)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(training.reinforcement, "RoverFDIRSB3VecEnv", EnvSpy)
        patch.setattr(training.benchmark, "magnitude_errors", errors_spy)
        results = run_benchmark(out, config, workers=1, progress=False)
    return out, config, results


def test_the_rl_policy_trains_on_the_configured_reward(benchmark):
    assert ENV_REWARDS == [REWARD, REWARD]  # rl, then rl_from_reward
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
    split = config.split
    sizes = [split.dataset_config(c, SHORT_TRAIN).n_episodes for c in CONDITIONS]
    assert metrics["test_episodes"] == sum(sizes)
    assert metrics["n_faulty"] == 2 * len(CONDITIONS)  # the split's size is counted in faults
    assert tuple(metrics["methods"]) == NAMES
    for method, values in metrics["methods"].items():
        assert values["n_episodes"] == sum(sizes) and values["n_faulty"] == 6
        for key in HEADLINE:
            assert key in values, (method, key)
        for key in ("isolation_accuracy", "false_alarm_rate", "missed_detection_rate"):
            low, high = values[f"{key}_ci95"]
            assert 0.0 <= low <= values[key] <= high <= 1.0, (method, key)
        assert values["false_alarms_per_hour"] >= 0.0
        for key in ("mean_detection_delay_s", "mean_isolation_delay_s"):
            assert values[key] is None or values[key] >= 0.0, (method, key)
        assert 0 <= values["n_visible"] <= values["n_faulty"]
        magnitude = values["magnitude"]
        if magnitude["n_estimated"]:
            low, high = magnitude["within_10_percent_ci95"]
            assert 0.0 <= low <= magnitude["within_10_percent"] <= high <= 1.0
            assert magnitude["median_relative_error"] >= 0.0
        else:
            assert magnitude["within_10_percent"] is None
        if values["n_visible"]:
            low, high = values["visible_isolation_accuracy_ci95"]
            assert 0.0 <= low <= values["visible_isolation_accuracy"] <= high <= 1.0
    visibility = metrics["visibility"]
    assert visibility["n_faulty"] == metrics["n_faulty"]
    assert visibility["n_faulty"] - visibility["n_buried"] == values["n_visible"]
    assert 0.0 <= visibility["buried_share"] <= 1.0
    assert set(metrics["conditions"]) == set(CONDITIONS)
    for condition in CONDITIONS:
        assert set(metrics["conditions"][condition]) == set(NAMES)
        assert metrics["conditions"][condition]["analytic"]["n_faulty"] == 2
    point = metrics["operating_point"]
    assert point["target_false_alarms_per_hour"] == 1.0
    assert point["split"] == {
        "name": "custom",
        "version": 1,
        "fingerprint": split.fingerprint(SHORT_TRAIN),
        "faulty_per_condition": 2,
    }
    assert metrics["config"]["train_sampler"]["duration"] == 12.0


def test_thresholds_meet_the_hourly_target_on_validation(benchmark):
    _, config, results = benchmark
    point = results["operating_point"]
    # 16 mixed episodes and 0.05 h of fault-free 12 s episodes
    assert point["validation_hours"] > config.validation_driving_hours
    for method, values in point["methods"].items():
        assert values["validation_false_alarms"] <= 1.0 * point["validation_hours"], method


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
    for method in NAMES:
        assert method in report
    assert "trip level" in report  # the analytic trips beside the faults they must catch
    assert not re.search(r"\bnan\b|\binf\b", report, flags=re.IGNORECASE)
    assert "1 false alarm per hour" in report and "alarm(s)" not in report
    assert not re.search(r"\b(\d+)-\1\b", report)  # no "350-350": one count is one number


def split_names(folder) -> dict[str, str]:
    """The benchmark's split folders in ``folder/datasets``: name -> fingerprint."""
    found = [p.name.rpartition("-") for p in (folder / "datasets").iterdir()]
    return {name: key for name, _, key in found}


def test_benchmark_keeps_its_datasets_and_checkpoints(benchmark):
    out, _, _ = benchmark
    names = split_names(out)
    tests = {f"test-{c}" for c in CONDITIONS}
    assert set(names) == {"train", "validation", "validation-driving", *tests}
    for name, key in names.items():
        manifest = json.loads((out / "datasets" / f"{name}-{key}" / "manifest.json").read_text())
        assert manifest["fingerprint"] == key  # each folder is keyed by its dataset
    assert not (out / "datasets" / f"train-{names['train']}" / "data").exists()  # on the fly
    assert (out / "supervised" / "classifier-gru.pt").exists()
    assert (out / "rl" / "policy" / "policy.pt").exists()


def test_a_run_on_other_settings_generates_beside_the_splits_it_finds(tmp_path, caplog):
    """A returning user who changes a setting (or upgrades rover-fdir) gets new splits beside
    the old ones and is told what is kept; back on the first settings no shard is made again."""
    first = BenchmarkConfig.quick(
        train_episodes=4,
        validation_episodes=4,
        validation_driving_hours=0.02,
        faulty_per_condition=1,
        methods=("analytic",),
        train_sampler=SHORT_TRAIN,
        conditions={"in_distribution": {}},
    )
    data = tmp_path / "datasets"
    run_benchmark(tmp_path, first, workers=1, progress=False)
    first_folders = {p.name for p in data.iterdir()}
    with caplog.at_level(logging.INFO, logger="training"):
        run_benchmark(
            tmp_path, dataclasses.replace(first, validation_episodes=5), workers=1, progress=False
        )
    new = {p.name for p in data.iterdir()} - first_folders
    assert len(new) == 1 and new.pop().startswith("validation-")  # the one split that changed
    (old,) = {f for f in first_folders if f.rpartition("-")[0] == "validation"}
    (note,) = [r.getMessage() for r in caplog.records if "other settings" in r.getMessage()]
    assert "1 dataset of other settings" in note and old in note
    phases = [r.getMessage() for r in caplog.records]  # what a run without a terminal says
    assert phases[0] == f"datasets: 4 splits under {data}, generating what is missing"
    assert "method 1 of 1: analytic" in phases
    assert any(m.startswith("analytic: fitted in ") for m in phases)
    shards = {p: p.stat().st_mtime_ns for p in data.rglob("shard-*.parquet")}
    assert any(old in str(p) for p in shards)
    run_benchmark(tmp_path, first, workers=1, progress=False)
    assert {p: p.stat().st_mtime_ns for p in data.rglob("shard-*.parquet")} == shards


# --- the frozen split ----------------------------------------------------------------------------


def test_the_split_holds_the_faulty_episodes_it_promises():
    split = TestSplit(faulty_per_condition=20)
    for condition in ("in_distribution", "double_noise"):
        config = split.dataset_config(condition, TRAIN_SAMPLER)
        faulty = [
            episode_record(episode_scenario(config, k), k)["fault_class"] != NO_FAULT
            for k in range(config.n_episodes)
        ]
        assert sum(faulty) == 20 and faulty[-1]  # the fewest episodes that hold 20


def test_the_split_ignores_training_seeds_and_its_quick_form_is_a_prefix():
    quick = BenchmarkConfig.quick(seed=7).split
    full = BenchmarkConfig().split
    assert quick.name == full.name == "rover-fdir-test"
    short = quick.dataset_config("larger_faults", TRAIN_SAMPLER)
    long = full.dataset_config("larger_faults", TRAIN_SAMPLER)
    assert short.seed == long.seed and short.n_episodes < long.n_episodes
    for k in (0, 5, short.n_episodes - 1):
        assert episode_scenario(short, k) == episode_scenario(long, k)
    assert quick.fingerprint(TRAIN_SAMPLER) != full.fingerprint(TRAIN_SAMPLER)
    assert full.fingerprint(TRAIN_SAMPLER) == BenchmarkConfig(seed=3).split.fingerprint(
        TRAIN_SAMPLER
    )
    other = dataclasses.replace(TRAIN_SAMPLER, noise_level=0.5)
    assert full.fingerprint(other) != full.fingerprint(TRAIN_SAMPLER)


def test_default_sizes_meet_the_protocol():
    full, quick = BenchmarkConfig(), BenchmarkConfig.quick()
    assert full.faulty_per_condition >= 350 and quick.faulty_per_condition >= 100
    for config in (full, quick):
        assert config.validation_episodes >= 512
        assert config.driving_episodes * config.train_sampler.duration >= 10 * 3600
        assert config.false_alarms_per_hour == 1.0
    assert full.train_episodes >= 16_384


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
    assert config.split.name == "custom" and set(config.split.conditions) == set(
        changes["conditions"]
    )


def test_scenarios_file_without_tables_changes_nothing(tmp_path):
    assert read_scenarios_file(write(tmp_path, "")) == {}
    assert BenchmarkConfig().conditions == DEFAULT_CONDITIONS


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[trian]\nnoise_level = 1.0\n", r"unknown top-level entries \['trian'\]"),
        ("noise_level = 1.0\n", r"entries \['noise_level'\]; allowed: the tables \[train\]"),
        (
            "[train]\nnoise_levle = 1.0\n",
            r"\[train\]: unknown SamplerConfig keys \['noise_levle'\]",
        ),
        ("[test.x]\nnoise_levle = 2.0\n", r"\[test.x\]: unknown SamplerConfig keys"),
        ("[test.x]\nnoise_level = -2.0\n", r"\[test.x\]: SamplerConfig.noise_level"),
        ("[train]\nduration = 10.0\n", "SamplerConfig.onset must satisfy"),
        ("[test]\nnoise_level = 2.0\n", r"\[test.NAME\] tables"),
        ("[test]\n", r"\[test\] holds no \[test.NAME\] table"),
        ("train = 3\n", r"\[train\] table"),
        ("test = [1, 2]\n", r"\[test.NAME\] tables"),
        ("[train\nnoise_level = 1\n", "is not valid TOML"),
    ],
    ids=[
        "unknown-table",
        "sampler-key-outside-train",
        "unknown-train-key",
        "unknown-test-key",
        "bad-test-value",
        "onset-past-duration",
        "test-without-name",
        "test-empty",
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
    with pytest.raises(ValueError, match="false_alarms_per_hour"):
        BenchmarkConfig(false_alarms_per_hour=0.0)
    with pytest.raises(ValueError, match="BenchmarkConfig.persistence"):
        BenchmarkConfig(persistence=0)
    with pytest.raises(ValueError, match="at least one held-out condition"):
        BenchmarkConfig(conditions={})
    with pytest.raises(ValueError, match="SamplerConfig.onset"):  # onset past a 12 s episode
        BenchmarkConfig(train_sampler=SHORT_TRAIN, conditions={"late": {"onset": (20.0, 27.0)}})
    with pytest.raises(ValueError, match="unknown SamplerConfig keys"):
        BenchmarkConfig(conditions={"typo": {"noise": 2.0}})
    with pytest.raises(ValueError, match="unknown method 'cnn'; allowed: analytic, features"):
        BenchmarkConfig(methods=("cnn",))
    with pytest.raises(ValueError, match="rl_from_reward.task must be 'diagnose'"):
        BenchmarkConfig(rl_from_reward=RLConfig(task="declare"))


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("nothing", "write it as module:Class"),
        ("no_such_module_here:X", "cannot import 'no_such_module_here'"),
        ("examples.centroid_isolator:Nope", "has no 'Nope'"),
        ("json:JSONDecoder", "lacks name, fit, output"),
        ("os:path", "os.path is not a class"),
        ("datetime:date", r"date\(\) failed \(TypeError"),
    ],
)
def test_bad_user_methods_are_refused_by_name(spec, message):
    from classifiers.protocol import load_isolator

    with pytest.raises(ValueError, match=message):
        load_isolator(spec)


def test_every_built_in_method_estimates_input_and_process_magnitudes(benchmark):
    """The built-in methods give a size wherever they name an input or process class and
    none for a sensor class; the user's centroid method gives none at all."""
    assert len(OUTPUTS) == len(NAMES) * len(CONDITIONS)
    for k, output in enumerate(OUTPUTS):
        if NAMES[k // len(CONDITIONS)] == "centroid":
            assert output.magnitude is None
            continue
        sized = np.array([c.startswith(("input.", "process.")) for c in FAULT_CLASSES])
        assert np.isfinite(output.magnitude[sized[output.fault_class]]).all()
        assert np.isnan(output.magnitude[~sized[output.fault_class]]).all()


def test_the_ensemble_averages_the_features_and_supervised_models_of_the_run(benchmark):
    """On every condition the ensemble's odds are the geometric mean of the two members' odds
    (scores clipped to [1e-9, 1 - 1e-9]): it read the models those methods fitted."""
    n = len(CONDITIONS)
    at = {name: NAMES.index(name) * n for name in ("features", "supervised", "ensemble")}

    def odds(score: np.ndarray) -> np.ndarray:
        clipped = np.clip(score, 1e-9, 1 - 1e-9)
        return clipped / (1 - clipped)

    for c in range(n):
        features, supervised, ensemble = (OUTPUTS[at[name] + c] for name in at)
        np.testing.assert_allclose(
            odds(ensemble.score) ** 2, odds(features.score) * odds(supervised.score), rtol=1e-9
        )


def test_magnitude_errors_compare_a_side_torque_fault_with_its_two_wheels():
    """A whole-side torque fault of 0.01 N m per wheel reads 0.02 in the side's sum: no error;
    a fault not isolated, of another profile, or whose estimate is of another class than the
    one decided, is not scored."""
    torque = {"fault_class": "process.torque_left", "fault_mode": "process.torque_left",
              "profile": "step", "magnitude": 0.01}  # fmt: skip
    episodes = [torque, {**torque, "fault_mode": "process.torque_1"}, {**torque, "profile": "ramp"}]
    arrays = dataclasses.make_dataclass("Arrays", ["episodes"])(episodes)
    c = FAULT_CLASSES.index("process.torque_left")
    output = IsolatorOutput(np.zeros((3, 2)), np.full((3, 2), c), np.full((3, 2), 0.02))
    decided = np.array([["no_fault", "process.torque_left"]] * 3)
    assert magnitude_errors(arrays, output, decided) == pytest.approx([0.0, 1.0])
    decided[0, -1] = "input.voltage_left"
    assert magnitude_errors(arrays, output, decided) == pytest.approx([1.0])
    # a declares_once method decided the torque class, but its output now names another class
    other = output.fault_class.copy()
    other[1, -1] = FAULT_CLASSES.index("input.voltage_left")
    renamed = IsolatorOutput(output.score, other, output.magnitude)
    assert magnitude_errors(arrays, renamed, decided) == []


def test_fault_to_noise_ratio():
    additive = {"fault_class": "input.voltage_left", "fault_mode": "input.voltage_left",
                "profile": "step", "magnitude": -0.5}  # fmt: skip
    assert fault_to_noise_ratio(additive, 1.0) == pytest.approx(10.0)  # 0.5 V / 1 V / 0.05
    assert fault_to_noise_ratio(additive, 2.0) == pytest.approx(5.0)
    gain = {**additive, "profile": "gain"}
    assert math.isnan(fault_to_noise_ratio(gain, 1.0))
    assert math.isnan(fault_to_noise_ratio({**additive, "fault_class": NO_FAULT}, 1.0))


def test_report_explains_a_weak_condition_with_its_buried_share():
    """A condition below 0.75 lists its weakest classes and how many of its faults no residual
    shows, with its best method's accuracy on the visible ones."""
    labels = list(DECISION_LABELS)
    matrix = [[0] * len(labels) for _ in CLASSES_WITH_NO_FAULT]
    matrix[labels.index("output.accel_x")][labels.index("output.accel_x")] = 3
    matrix[labels.index("output.accel_x")][labels.index(NO_FAULT)] = 1
    scored = {
        "confusion_labels": labels,
        "confusion_matrix": matrix,
        "isolation_accuracy": 0.6,
        "n_faulty": 20,
        "n_visible": 15,
        "visible_isolation_accuracy": 0.8,
    }
    lost = {**scored, "n_visible": 0, "visible_isolation_accuracy": None}
    results = {
        "methods": {"features": scored},
        "conditions": {"hard": {"features": scored}, "lost": {"features": lost}},
    }
    lines = _class_lines(results, ("output.accel_x:measured-redundant",))
    weak = next(line for line in lines if line.startswith("- **hard**"))
    assert "output.accel_x 0.75 of 4" in weak
    assert weak.endswith(
        "25% of its faults are buried, and on the visible ones features scores 0.80"
    )
    assert next(line for line in lines if line.startswith("- **lost**")).endswith(
        "100% of its faults are buried"
    )
    summary = {
        "n_faulty": 20,
        "n_buried": 0,
        "buried_share": 0.0,
        "buried_share_by_class": {"output.accel_x": 0.0},
        "visible_ratio": 5.0,
        "response_window_s": [0.5, 2.5],
    }
    (line,) = _visibility_lines({"visibility": summary})
    assert line.startswith("0 of 20 test faults (0.0%) are buried") and "Most buried" not in line
    summary.update(n_buried=5, buried_share=0.25, buried_share_by_class={"output.accel_x": 0.25})
    (line,) = _visibility_lines({"visibility": summary})
    assert line.endswith("Most buried: output.accel_x 25%.")
