"""Supervised classifiers (classifiers.networks, training.supervised): causality, training with
early stopping, checkpoints, config checks.  Training runs on a tiny synthetic dataset."""

from __future__ import annotations

import copy
import dataclasses
import logging
import math

import numpy as np
import pytest
import torch
from torch import nn

import training.supervised
from classifiers.networks import MODEL_KINDS, ResidualScaler, build_model
from classifiers.noise_level import noise_ratio
from rover_fdir_env import plumbing
from rover_fdir_env.scenarios import SamplerConfig
from training.datasets import DatasetConfig, EpisodeArrays, simulate_arrays
from training.supervised import (
    SupervisedConfig,
    TrainedClassifier,
    _class_weights,
    train_classifier,
)

CLASSES = ("no_fault", "fault_a", "fault_b", "fault_c")
N_RESIDUALS = 6
NAMES = tuple(f"output.r{k}:a-b" for k in range(N_RESIDUALS))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def synthetic(n: int, seed: int, wrong_labels: float = 0.0) -> EpisodeArrays:
    """Episodes of 60 steps: class ``e % 4``; from a random onset, residual ``class - 1`` steps
    up by 2 (noise std 1).  ``wrong_labels``: share of faulty episodes labelled with another
    class (a validation set an over-confident model does worse on, so early stopping stops)."""
    rng = np.random.default_rng(seed)
    steps = 60
    time = np.arange(1, steps + 1) * 0.1
    residuals = rng.normal(0.0, 1.0, (n, steps, N_RESIDUALS)).astype(np.float32)
    labels = np.zeros((n, steps), dtype=np.int64)
    episodes = []
    for e in range(n):
        label = e % 4
        onset = float(rng.uniform(1.5, 4.5))
        after = time >= onset
        if label:
            residuals[e, after, label - 1] += 2.0
            labels[e, after] = 1 + (label % 3) if rng.random() < wrong_labels else label
        episodes.append(
            {"episode": e, "fault_class": CLASSES[label], "onset": onset if label else math.nan}
        )
    names = tuple(f"residual_{i}" for i in range(N_RESIDUALS))
    return EpisodeArrays(residuals, labels, time, names, CLASSES, episodes)


TRAIN = synthetic(16, seed=0)
VALIDATION = synthetic(16, seed=1, wrong_labels=0.2)
CONFIG = SupervisedConfig(model="cnn", epochs=40, batch_size=4, patience=3, seed=0)


@pytest.fixture(scope="module")
def trained() -> dict[str, TrainedClassifier]:
    return {
        kind: train_classifier(
            TRAIN, VALIDATION, dataclasses.replace(CONFIG, model=kind), progress=False
        )
        for kind in MODEL_KINDS
    }


# --- causality -------------------------------------------------------------------------------


def fitted_model(kind: str) -> nn.Module:
    torch.manual_seed(0)
    model = build_model(kind, N_RESIDUALS, len(CLASSES))
    residuals = np.random.default_rng(0).normal(size=(4, 30, N_RESIDUALS))
    model.scaler.fit(residuals, reference=(10, 30), residual_names=NAMES)
    return model.eval()


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_output_at_t_ignores_inputs_after_t(kind):
    model = fitted_model(kind)
    generator = torch.Generator().manual_seed(1)
    inputs = torch.randn(3, 80, N_RESIDUALS, generator=generator)
    with torch.no_grad():
        reference = model(inputs)
        assert reference.shape == (3, 80, len(CLASSES))
        for t in (0, 17, 55, 78):
            changed = inputs.clone()
            changed[:, t + 1 :] = 100.0 * torch.randn(3, 79 - t, N_RESIDUALS, generator=generator)
            output = model(changed)
            torch.testing.assert_close(output[:, : t + 1], reference[:, : t + 1], rtol=0, atol=0)
            assert not torch.allclose(output[:, t + 1 :], reference[:, t + 1 :])


def test_scaler_noise_ratio_is_the_isolators_noise_ratio():
    """The torch ratio against classifiers.noise_level's numpy one (tested against a loop)."""
    rng = np.random.default_rng(3)
    spreads = np.array([1.0, 2.0, 0.5, 3.0, 1.0, 0.0])  # the last residual is silent
    nominal = rng.normal(size=(64, 50, N_RESIDUALS)) * spreads + rng.normal(size=(64, 1, 6))
    scaler = ResidualScaler(N_RESIDUALS).fit(nominal, reference=(10, 30), residual_names=NAMES)
    assert torch.isnan(scaler.nominal_noise[-1]) and torch.isfinite(scaler.nominal_noise[:-1]).all()
    runs = rng.normal(size=(8, 50, N_RESIDUALS)) * spreads * rng.uniform(0.5, 3.0, (8, 1, 1))
    runs[6, 24, 1] = np.nan  # a NaN in one residual, and in three of five: numpy's ratio is 1
    runs[7, 20, :3] = np.nan
    z = (runs - scaler.centre.double().numpy()) / scaler.scale.double().numpy()
    expected = noise_ratio(z, 10, 30, scaler.nominal_noise.double().numpy())
    got = scaler.noise_ratio(torch.as_tensor(z, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    assert (expected[:6, 30:] > 1.2).any()  # some runs are noisier than the nominal ones
    assert (expected[6:, 25:] == 1.0).all()


def test_noise_adaptive_scaler_reads_a_noisier_run_as_a_nominal_one():
    rng = np.random.default_rng(4)
    spreads = np.array([1.0, 2.0, 0.5, 3.0, 1.0, 4.0])
    nominal = rng.normal(size=(64, 50, N_RESIDUALS)) * spreads
    adaptive = ResidualScaler(N_RESIDUALS).fit(nominal, reference=(10, 30), residual_names=NAMES)
    plain = ResidualScaler(N_RESIDUALS).fit(nominal)

    def spread(scaler: ResidualScaler, noise: float) -> float:
        """Standard deviation of the scaled inputs after the reference window."""
        runs = torch.as_tensor(rng.normal(size=(32, 50, N_RESIDUALS)) * spreads * noise)
        with torch.no_grad():
            return float(scaler(runs.float())[:, 30:].std())

    assert spread(plain, 2.0) > 1.4 * spread(plain, 1.0)  # without the ratio: much wider
    assert spread(adaptive, 2.0) == pytest.approx(spread(adaptive, 1.0), rel=0.1)


def test_cnn_receptive_field_is_61_samples():
    model = fitted_model("cnn")
    inputs = torch.randn(1, 100, N_RESIDUALS, generator=torch.Generator().manual_seed(2))
    changed = inputs.clone()
    changed[:, 0] += 50.0
    with torch.no_grad():
        difference = (model(changed) - model(inputs)).abs().amax(dim=-1)[0]
    assert difference[0] > 0 and difference[60] > 0
    assert torch.all(difference[61:] == 0)


def test_unknown_model_kind_is_refused():
    with pytest.raises(ValueError, match="model kind must be one of cnn, gru; got 'mlp'"):
        build_model("mlp", N_RESIDUALS, len(CLASSES))


# --- training --------------------------------------------------------------------------------


def validation_loss(classifier: TrainedClassifier) -> float:
    loss = nn.CrossEntropyLoss(weight=_class_weights(TRAIN.labels, len(CLASSES)))
    classifier.model.eval()
    with torch.no_grad():
        logits = classifier.model(torch.as_tensor(VALIDATION.residuals))
    return float(loss(logits.reshape(-1, len(CLASSES)), torch.as_tensor(VALIDATION.labels).ravel()))


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_training_improves_validation_loss_and_stops_early(trained, kind):
    classifier = trained[kind]
    losses = [h["validation_loss"] for h in classifier.history]
    best = int(np.argmin(losses))
    assert [h["epoch"] for h in classifier.history] == list(range(len(losses)))
    assert losses[0] == pytest.approx(math.log(len(CLASSES)), abs=0.3)  # near chance at first
    assert losses[best] < 0.8 * losses[0]
    # early stopping: exactly `patience` epochs without improvement after the best one
    assert len(losses) < CONFIG.epochs
    assert len(losses) == best + 1 + CONFIG.patience
    # the best epoch's weights are the ones returned
    assert validation_loss(classifier) == pytest.approx(losses[best], rel=1e-5)
    assert classifier.history[best]["validation_step_accuracy"] > 0.6
    assert classifier.residual_names == TRAIN.residual_names
    assert classifier.class_names == CLASSES


def test_training_is_deterministic_given_the_seed(trained):
    again = train_classifier(TRAIN, VALIDATION, CONFIG, progress=False)
    assert again.history == trained["cnn"].history
    expected = trained["cnn"].probabilities(VALIDATION.residuals)
    np.testing.assert_array_equal(again.probabilities(VALIDATION.residuals), expected)


def test_training_on_windows_learns_and_is_deterministic():
    """Causal windows labelled at their last step: the loss falls, and a seed repeats it."""
    config = dataclasses.replace(CONFIG, window=20, window_stride=5, epochs=4, patience=4)
    first = train_classifier(TRAIN, VALIDATION, config, progress=False)
    again = train_classifier(TRAIN, VALIDATION, config, progress=False)
    assert first.history == again.history
    assert first.history[-1]["train_loss"] < 0.8 * first.history[0]["train_loss"]


def test_cosine_schedule_lowers_the_rate_along_half_a_cosine():
    """Each epoch's learning rate (in the history) against the closed form
    lr (1 + cos(pi e / E)) / 2; the constant schedule keeps lr."""
    config = dataclasses.replace(CONFIG, epochs=5, patience=5, schedule="cosine")
    cosine = train_classifier(TRAIN, VALIDATION, config, progress=False)
    expected = [CONFIG.learning_rate * (1 + math.cos(math.pi * e / 5)) / 2 for e in range(5)]
    np.testing.assert_allclose([h["learning_rate"] for h in cosine.history], expected, rtol=1e-9)
    constant = train_classifier(
        TRAIN, VALIDATION, dataclasses.replace(config, schedule="constant"), progress=False
    )
    assert [h["learning_rate"] for h in constant.history] == [CONFIG.learning_rate] * 5
    assert constant.history[-1]["train_loss"] != cosine.history[-1]["train_loss"]


def test_fresh_episodes_train_each_epoch_on_new_episodes_of_the_dataset(monkeypatch):
    """With ``fresh_episodes`` epoch e trains on episodes ``n + (e - 1) m`` onwards of the
    training set's dataset (n episodes in it, m in the set), and what it learns changes."""
    source = DatasetConfig(
        sampler=SamplerConfig(duration=4.0, onset=(1.0, 3.0)), n_episodes=6, seed=0, stride=10
    )
    train = simulate_arrays(source, range(6)).subset([0, 1, 2, 3])
    drawn = []

    def recording(config, episodes, *arguments):
        drawn.append(episodes)
        return simulate_arrays(config, episodes, *arguments)

    monkeypatch.setattr(training.supervised, "simulate_arrays", recording)
    config = SupervisedConfig(model="gru", width=8, epochs=3, batch_size=2, patience=3)
    fresh = train_classifier(
        train, train, dataclasses.replace(config, fresh_episodes=True), progress=False
    )
    assert drawn == [range(6, 10), range(10, 14)]
    assert [record["train_episodes"] for record in fresh.history] == [4, 4, 4]
    same = train_classifier(train, train, config, progress=False)
    assert drawn == [range(6, 10), range(10, 14)]  # not asked for: none drawn
    assert fresh.history[0] == same.history[0]  # the first epoch is the set itself
    assert fresh.history[1]["train_loss"] != same.history[1]["train_loss"]


def test_fresh_episodes_need_a_set_that_knows_its_dataset():
    with pytest.raises(ValueError, match="SupervisedConfig.fresh_episodes needs"):
        train_classifier(
            TRAIN, VALIDATION, dataclasses.replace(CONFIG, fresh_episodes=True), progress=False
        )


def test_training_writes_tensorboard_logs(tmp_path):
    config = dataclasses.replace(CONFIG, epochs=1)
    train_classifier(TRAIN, VALIDATION, config, log_dir=tmp_path / "tb", progress=False)
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_training_refuses_mismatched_residual_names():
    other = dataclasses.replace(VALIDATION, residual_names=tuple(reversed(TRAIN.residual_names)))
    with pytest.raises(ValueError, match="different residual names"):
        train_classifier(TRAIN, other, CONFIG, progress=False)


def test_training_refuses_a_validation_set_of_another_sample_period(tmp_path):
    other = dataclasses.replace(VALIDATION, time=VALIDATION.time / 10)
    with pytest.raises(ValueError, match="validation set every"):
        train_classifier(TRAIN, other, CONFIG, log_dir=tmp_path / "tb", progress=False)
    assert not (tmp_path / "tb").exists()


def test_a_window_longer_than_the_episodes_is_refused_before_any_log(tmp_path):
    config = dataclasses.replace(CONFIG, window=TRAIN.labels.shape[1] + 1)
    with pytest.raises(ValueError, match="SupervisedConfig.window is"):
        train_classifier(TRAIN, VALIDATION, config, log_dir=tmp_path / "tb", progress=False)
    assert not (tmp_path / "tb").exists()


def test_a_training_that_diverges_says_so_and_keeps_no_state(tmp_path):
    """A learning rate far too large makes every loss non-finite: a one-line error naming the
    rate, and no saved state a rerun would resume into the same blow-up."""
    config = dataclasses.replace(CONFIG, learning_rate=1e9)
    state = tmp_path / "training-state.pt"
    with pytest.raises(ValueError, match=r"diverged in epoch 0.*learning_rate \(1e\+09\)"):
        train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=state)
    assert not state.exists()


# --- resuming --------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_an_interrupted_training_resumes_to_the_same_result(tmp_path, monkeypatch, kind):
    """Killed in its third epoch (after two were saved), then run again: the same weights and
    history as a training never interrupted; a third run returns the finished one at once."""
    config = dataclasses.replace(CONFIG, model=kind, epochs=6, patience=10, schedule="cosine")
    whole = train_classifier(TRAIN, VALIDATION, config, progress=False)
    state = tmp_path / "training-state.pt"
    real_batches, calls = training.supervised._training_batches, []

    def interrupted(*args):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_batches(*args)

    monkeypatch.setattr(training.supervised, "_training_batches", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=state)
    assert torch.load(state, weights_only=True)["epoch"] == 1
    resumed = train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=state)
    assert len(calls) == 3 + 4  # the last four epochs only
    assert resumed.history == whole.history
    for name, tensor in whole.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[name], tensor), name
    again = train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=state)
    assert len(calls) == 7 and again.history == whole.history  # nothing trained again
    for run, classifier in enumerate((whole, resumed, again)):  # and the same checkpoint bytes
        classifier.save(tmp_path / f"{run}.pt")
    assert (tmp_path / "0.pt").read_bytes() == (tmp_path / "1.pt").read_bytes()
    assert (tmp_path / "0.pt").read_bytes() == (tmp_path / "2.pt").read_bytes()


def test_the_state_of_another_training_is_not_resumed(tmp_path):
    state = tmp_path / "training-state.pt"
    config = dataclasses.replace(CONFIG, epochs=2)
    train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=state)
    other = dataclasses.replace(config, learning_rate=config.learning_rate * 2)
    fresh = train_classifier(TRAIN, VALIDATION, other, progress=False, state_path=state)
    assert fresh.history == train_classifier(TRAIN, VALIDATION, other, progress=False).history
    assert torch.load(state, weights_only=True)["history"] == fresh.history  # overwritten


def test_a_training_without_a_bar_logs_its_epochs(caplog, monkeypatch):
    """Where no bar shows (no terminal), an epoch is a log line (here every one: the lines'
    interval set to 0)."""
    monkeypatch.setattr(plumbing, "PROGRESS_LINE_INTERVAL_S", 0.0)
    config = dataclasses.replace(CONFIG, epochs=2, patience=10)
    with caplog.at_level(logging.INFO, logger="training.supervised"):
        trained = train_classifier(TRAIN, VALIDATION, config, progress=False)
    assert [r.getMessage() for r in caplog.records] == [
        f"train {config.model}: epoch {r['epoch'] + 1} of 2, validation loss "
        f"{r['validation_loss']:.4f}, step accuracy {r['validation_step_accuracy']:.3f}"
        for r in trained.history
    ]


def test_a_damaged_state_starts_afresh_with_a_warning(tmp_path, caplog):
    """Cut short, foreign bytes, or this training's fingerprint without the rest: each is
    refused with a warning naming the file, and the run is the one a fresh start gives; a
    state it can use says so."""
    config = dataclasses.replace(CONFIG, epochs=2)
    fresh = train_classifier(TRAIN, VALIDATION, config, progress=False)
    state = tmp_path / "training-state.pt"
    train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=state)
    saved = torch.load(state, weights_only=True)
    assert set(saved) == set(training.supervised.STATE_KEYS)
    damaged = {
        "short": state.read_bytes()[:200],
        "foreign": b"no zip, no pickle",
        "partial": {"fingerprint": saved["fingerprint"], "epoch": 1},
    }
    for name, content in damaged.items():
        path = tmp_path / f"{name}.pt"
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            torch.save(content, path)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="training.supervised"):
            run = train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=path)
        assert run.history == fresh.history, name
        assert f"{path} not resumed, training starts afresh" in caplog.text, name
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="training.supervised"):
        train_classifier(TRAIN, VALIDATION, config, progress=False, state_path=state)
    assert f"{state}: resumed after epoch 2" in caplog.text


# --- checkpoints -----------------------------------------------------------------------------


def test_a_checkpoint_has_the_same_bytes_wherever_it_is_written(trained, tmp_path):
    """Same weights, same file: the archive inside is not named after the temporary path."""
    trained["gru"].save(tmp_path / "a.pt")
    trained["gru"].save(tmp_path / "b" / "classifier.pt")
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b" / "classifier.pt").read_bytes()


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_checkpoint_round_trips(trained, tmp_path, kind):
    classifier = trained[kind]
    path = tmp_path / f"classifier-{kind}.pt"
    classifier.save(path)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {"state_dict", "config", "residual_names", "class_names", "history"}
    loaded = TrainedClassifier.load(path)
    assert loaded.config == classifier.config
    assert loaded.residual_names == classifier.residual_names
    assert loaded.class_names == classifier.class_names
    assert loaded.history == classifier.history
    probabilities = classifier.probabilities(VALIDATION.residuals)
    assert probabilities.shape == (16, 60, len(CLASSES))
    np.testing.assert_allclose(probabilities.sum(axis=-1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(loaded.probabilities(VALIDATION.residuals), probabilities)


def test_checkpoint_from_before_noise_adaptation_loads_without_it(trained, tmp_path):
    """A checkpoint without the scaler's noise buffers (and config field) loads with the ratio
    off, computing what the same weights compute with no nominal noise level."""
    path = tmp_path / "old.pt"
    trained["gru"].save(path)
    payload = torch.load(path, weights_only=True)
    for key in ("scaler.nominal_noise", "scaler.reference"):
        del payload["state_dict"][key]
    del payload["config"]["noise_adaptive"]
    torch.save(payload, path)
    loaded = TrainedClassifier.load(path)
    assert loaded.config.noise_adaptive is False
    original = trained["gru"]
    state = {k: v.clone() for k, v in original.model.state_dict().items()}
    state["scaler.nominal_noise"].fill_(float("nan"))
    reference = copy.deepcopy(original)
    reference.model.load_state_dict(state)
    np.testing.assert_array_equal(
        loaded.probabilities(VALIDATION.residuals), reference.probabilities(VALIDATION.residuals)
    )
    assert not np.array_equal(
        loaded.probabilities(VALIDATION.residuals), original.probabilities(VALIDATION.residuals)
    )


def _write_other_torch_file(path):
    torch.save({"weights": torch.zeros(3)}, path)


def _write_npz(path):
    with open(path, "wb") as file:
        np.savez(file, a=np.zeros(3))


@pytest.mark.parametrize(
    "write",
    [
        lambda p: p.write_bytes(b"definitely not a checkpoint"),
        lambda p: p.write_bytes(b""),
        lambda p: p.write_text('{"state_dict": {}}'),
        _write_other_torch_file,
        _write_npz,
    ],
    ids=["junk", "empty", "json", "other-torch-file", "npz"],
)
def test_loading_a_non_checkpoint_raises_value_error(tmp_path, write):
    path = tmp_path / "model.pt"
    write(path)
    with pytest.raises(ValueError, match="is not a rover-fdir classifier checkpoint"):
        TrainedClassifier.load(path)


def test_checkpoint_of_another_shape_is_refused(trained, tmp_path):
    path = tmp_path / "model.pt"
    trained["cnn"].save(path)
    payload = torch.load(path, weights_only=True)
    payload["class_names"] = payload["class_names"][:2]
    torch.save(payload, path)
    with pytest.raises(ValueError, match="is not a rover-fdir classifier checkpoint"):
        TrainedClassifier.load(path)


# --- config ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("model", "mlp"),
        ("epochs", 0),
        ("batch_size", -4),
        ("patience", 0),
        ("learning_rate", math.nan),
        ("learning_rate", -1e-3),
        ("learning_rate", math.inf),
        ("weight_decay", -0.1),
        ("window", 0),
        ("window", 2.5),
        ("window_stride", 0),
        ("noise_adaptive", 1),
        ("fresh_episodes", "yes"),
        ("schedule", "linear"),
    ],
)
def test_bad_supervised_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"SupervisedConfig.{field} must"):
        SupervisedConfig(**{field: value})
