"""Train the torch classifiers on residual datasets, with early stopping on whole episodes.

Training minimises the per-step cross-entropy between the model's logits and the step labels
(class 0 before onset and on fault-free episodes), on whole episodes by default or, with
``window``, on causal windows of ``window`` samples labelled at their last step
(:class:`~training.datasets.ResidualWindows`, shuffled by a seeded ``DataLoader``); with
``fresh_episodes`` each epoch after the first trains on new episodes of the same dataset.  The
validation split is made of whole episodes, never of steps of a training episode; the epoch with
the lowest validation loss is kept.  Checkpoints hold only tensors and plain values and load
with ``weights_only=True``.

Interrupted training resumes: with ``state_path``, :func:`train_classifier` writes its whole state
(weights, optimiser, schedule, early-stopping record, history and both random generators)
atomically after every epoch, and a later call with the same config and data goes on from the
last finished epoch, to the same result bit for bit as a run never interrupted (a finished
training is returned at once).  A state of another training (other config or data) is not
resumed: training starts afresh and overwrites it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import pickle
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from classifiers.networks import MODEL_KINDS, build_model
from rover_fdir_env.noise_adaptation import REFERENCE_S
from rover_fdir_env.plumbing import ProgressLines, atomic_path, reason
from training.datasets import EpisodeArrays, ResidualWindows, simulate_arrays

log = logging.getLogger(__name__)

NOISE_BUFFERS = frozenset({"scaler.nominal_noise", "scaler.reference"})
"""The scaler's noise-adaptation state; a checkpoint written before it had none and loads with
``noise_adaptive=False`` (a ratio of 1)."""
SCHEDULES = ("constant", "cosine")
"""How the learning rate moves over the epochs (``SupervisedConfig.schedule``)."""
NOISE_REFERENCE_S = REFERENCE_S
"""The window [s] whose sample-to-sample changes measure a run's noise (``noise_adaptive``): after
the estimators' first second, before the benchmark's earliest onset, as the ``features`` and
``analytic`` isolators' defaults and the env's noise adaptation."""


@dataclass(frozen=True)
class SupervisedConfig:
    """Hyper-parameters of supervised training."""

    model: str = "cnn"
    width: int = 64  # CNN channels or GRU state units
    epochs: int = 40
    batch_size: int = 16
    learning_rate: float = 3e-3
    # "constant", or "cosine": each epoch's rate follows half a cosine from learning_rate down
    # towards 0 at the end of the last epoch (torch's CosineAnnealingLR, stepped per epoch).
    schedule: str = "constant"
    weight_decay: float = 1e-4
    patience: int = 6  # epochs without validation improvement before stopping
    seed: int = 0
    window: int | None = None  # samples per training window; None: whole episodes
    window_stride: int = 1  # samples between the ends of consecutive windows
    # Divide each run by its own noise ratio (networks.ResidualScaler).  Whole episodes only: a
    # training window does not start at its run's start, where the reference window is.
    noise_adaptive: bool = True
    # Each epoch after the first trains on as many new episodes of the training set's own
    # sampler and seed (episodes past those the set holds, simulated as the epoch starts), so no
    # episode is seen twice; the training set must come from a dataset (EpisodeArrays.source).
    fresh_episodes: bool = False

    def __post_init__(self) -> None:
        if self.model not in MODEL_KINDS:
            raise ValueError(
                f"SupervisedConfig.model must be one of {', '.join(MODEL_KINDS)}; "
                f"got {self.model!r}"
            )
        for name in ("width", "epochs", "batch_size", "patience", "window_stride"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"SupervisedConfig.{name} must be an integer >= 1, got {value!r}")
        if self.window is not None and (
            isinstance(self.window, bool)
            or not isinstance(self.window, int | np.integer)
            or self.window < 1
        ):
            raise ValueError(
                f"SupervisedConfig.window must be an integer >= 1 or None, got {self.window!r}"
            )
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"SupervisedConfig.schedule must be one of {', '.join(SCHEDULES)}; "
                f"got {self.schedule!r}"
            )
        for name in ("learning_rate", "weight_decay"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"SupervisedConfig.{name} must be finite and >= 0, got {value!r}")
        for name in ("noise_adaptive", "fresh_episodes"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"SupervisedConfig.{name} must be True or False, got {getattr(self, name)!r}"
                )


def _interned(value: Any) -> Any:
    """``value`` (JSON-like: dicts, lists, strings, numbers) with every string interned.

    Pickle writes a string seen before as a reference to it, by object identity: a history
    built in this process shares its key objects, one read back from a training state does not,
    and the same checkpoint came out in other bytes after a resume.  Interned, equal strings
    are one object whichever way they came, so the bytes follow the content only."""
    if isinstance(value, str):
        return sys.intern(value)
    if isinstance(value, dict):
        return {_interned(key): _interned(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_interned(item) for item in value)
    return value


@dataclass
class TrainedClassifier:
    """A trained model with what it needs to be used and judged."""

    model: nn.Module
    config: SupervisedConfig
    residual_names: tuple[str, ...]
    class_names: tuple[str, ...]
    history: list[dict]

    @torch.no_grad()
    def probabilities(self, residuals: np.ndarray) -> np.ndarray:
        """Class probabilities ``(E, T, C)`` for residuals ``(E, T, R)``."""
        self.model.eval()
        logits = self.model(torch.as_tensor(residuals, dtype=torch.float32))
        return torch.softmax(logits, dim=-1).numpy()

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the checkpoint atomically."""
        payload = {
            "state_dict": self.model.state_dict(),
            **_interned(
                {
                    "config": asdict(self.config),
                    "residual_names": list(self.residual_names),
                    "class_names": list(self.class_names),
                    "history": self.history,
                }
            ),
        }
        with atomic_path(path) as temporary, open(temporary, "wb") as file:
            torch.save(payload, file)  # a file object: the archive is not named after the path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TrainedClassifier:
        """Read a checkpoint without unpickling arbitrary objects."""
        try:
            payload = torch.load(path, weights_only=True)
            config = SupervisedConfig(**payload["config"])
            names, classes = tuple(payload["residual_names"]), tuple(payload["class_names"])
            model = build_model(config.model, len(names), len(classes), config.width)
            state = dict(payload["state_dict"])
            if NOISE_BUFFERS.isdisjoint(state):  # written before noise adaptation: no ratio
                defaults = model.state_dict()
                state.update({key: defaults[key] for key in NOISE_BUFFERS})
                config = replace(config, noise_adaptive=False)
            model.load_state_dict(state)
        except (KeyError, TypeError, RuntimeError, pickle.UnpicklingError, EOFError) as error:
            raise ValueError(
                f"{path} is not a rover-fdir classifier checkpoint ({reason(error)})"
            ) from None
        return cls(model, config, names, classes, list(payload.get("history", [])))


def _class_weights(labels: np.ndarray, n_classes: int) -> torch.Tensor:
    """Inverse-square-root frequency weights, so rare classes are not drowned by no_fault."""
    counts = np.bincount(labels.ravel(), minlength=n_classes).astype(np.float64)
    weights = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(counts, 1.0)), 0.0)
    return torch.as_tensor(weights / weights[counts > 0].mean(), dtype=torch.float32)


def _training_batches(
    train: EpisodeArrays, config: SupervisedConfig, generator: np.random.Generator
) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """One epoch's ``(inputs, targets)`` batches, shuffled by ``generator``."""
    if config.window is None:
        x_train = torch.as_tensor(train.residuals, dtype=torch.float32)
        y_train = torch.as_tensor(train.labels, dtype=torch.long)
        order = generator.permutation(len(x_train))
        for start in range(0, len(order), config.batch_size):
            batch = torch.as_tensor(order[start : start + config.batch_size])
            yield x_train[batch], y_train[batch]
        return
    yield from torch.utils.data.DataLoader(
        ResidualWindows(train, config.window, config.window_stride),
        batch_size=config.batch_size,
        shuffle=True,
        generator=torch.Generator().manual_seed(int(generator.integers(2**63))),
    )


def _epoch_set(train: EpisodeArrays, epoch: int, progress: bool) -> EpisodeArrays:
    """The set epoch ``epoch`` trains on with ``fresh_episodes``: ``train`` first, then as many
    episodes of its dataset each epoch, past its own and those of the epochs before, simulated
    as the epoch starts; any that are not finite (a diverged run) are left out.

    Simulating them while the epoch before trains was measured slower on 2 cores (302 s an
    epoch of 16,384 against 237 s one after the other): the simulation uses every core, and
    torch's threads wait on the cores it takes.
    """
    if epoch == 0:
        return train
    first = train.source.n_episodes + (epoch - 1) * len(train.residuals)
    episodes = range(first, first + len(train.residuals))
    fresh = simulate_arrays(train.source, episodes, progress, f"epoch {epoch} episodes")
    finite = np.isfinite(fresh.residuals).all(axis=(1, 2))
    return fresh if finite.all() else fresh.subset(np.flatnonzero(finite))


def training_fingerprint(
    train: EpisodeArrays, validation: EpisodeArrays, config: SupervisedConfig
) -> str:
    """What makes two trainings the same: the config, and the names, residuals and labels of
    both sets (a training state is resumed only by the training that wrote it)."""
    digest = hashlib.sha256(json.dumps(asdict(config), sort_keys=True).encode())
    for arrays in (train, validation):
        shape = list(arrays.residuals.shape)
        digest.update(json.dumps([arrays.residual_names, arrays.class_names, shape]).encode())
        digest.update(np.ascontiguousarray(arrays.residuals).data)
        digest.update(np.ascontiguousarray(arrays.labels).data)
    return digest.hexdigest()


STATE_KEYS = (
    "fingerprint",
    "epoch",
    "model",
    "optimiser",
    "scheduler",
    "best_loss",
    "best_state",
    "stale",
    "history",
    "numpy_generator",
    "torch_generator",
)
"""What a training state holds (:func:`train_classifier` writes it after each epoch)."""


def _read_state(path: str | os.PathLike[str] | None, fingerprint: str) -> dict | None:
    """The training state at ``path`` if it is this training's (``fingerprint``), else None:
    training starts afresh, and overwrites it after the first epoch."""
    if path is None or not os.path.exists(path):
        return None
    try:
        state = torch.load(path, weights_only=True)
    except Exception as error:  # noqa: BLE001  (a damaged zip or pickle fails in many ways)
        log.warning(f"{path} not resumed, training starts afresh ({reason(error)})")
        return None
    if not isinstance(state, dict) or state.get("fingerprint") != fingerprint:
        log.info(f"{path} belongs to another training: training starts afresh")
        return None
    missing = [key for key in STATE_KEYS if key not in state]
    if missing:
        log.warning(f"{path} not resumed, training starts afresh (it lacks {', '.join(missing)})")
        return None
    log.info(f"{path}: resumed after epoch {state['epoch'] + 1}")
    return state


def train_classifier(
    train: EpisodeArrays,
    validation: EpisodeArrays,
    config: SupervisedConfig,
    log_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
    state_path: str | os.PathLike[str] | None = None,
) -> TrainedClassifier:
    """Train one classifier; the best validation epoch is returned (early stopping).

    ``state_path``: where the training state is kept after each epoch, and resumed from (see
    the module docstring)."""
    if train.residual_names != validation.residual_names:
        raise ValueError("train and validation sets have different residual names")
    periods = [float(arrays.time[1] - arrays.time[0]) for arrays in (train, validation)]
    if abs(periods[0] - periods[1]) > 1e-9:
        raise ValueError(
            f"the training set is sampled every {periods[0]:g} s and the validation set every "
            f"{periods[1]:g} s; generate both with the same --stride"
        )
    n_samples = train.labels.shape[1]
    if config.window is not None and config.window > n_samples:  # refused before any log
        raise ValueError(
            f"SupervisedConfig.window is {config.window} samples; the episodes hold {n_samples}"
        )
    if config.fresh_episodes and train.source is None:
        raise ValueError(
            "SupervisedConfig.fresh_episodes needs a training set loaded from a dataset "
            "(EpisodeArrays.source), whose further episodes it simulates; got arrays without one"
        )
    for split, arrays in (("training", train), ("validation", validation)):
        finite = np.isfinite(arrays.residuals).all(axis=(1, 2))
        if not finite.all():  # refused before anything is written
            bad = [arrays.episodes[k]["episode"] for k in np.flatnonzero(~finite)][:10]
            raise ValueError(
                f"the {split} data hold non-finite residuals in {int((~finite).sum())} episodes "
                f"(e.g. {bad}); drop or regenerate them"
            )
    torch.manual_seed(config.seed)
    generator = np.random.default_rng(config.seed)
    n_classes = len(train.class_names)
    model = build_model(config.model, train.residuals.shape[-1], n_classes, config.width)
    reference = None
    if config.noise_adaptive and config.window is None:
        period_s = float(train.time[1] - train.time[0])
        reference = tuple(int(round(t / period_s)) for t in NOISE_REFERENCE_S)
    model.scaler.fit(train.residuals, train.labels, reference, tuple(train.residual_names))
    optimiser = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    scheduler = (
        torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=config.epochs)
        if config.schedule == "cosine"
        else None
    )
    loss_function = nn.CrossEntropyLoss(weight=_class_weights(train.labels, n_classes))
    x_val = torch.as_tensor(validation.residuals, dtype=torch.float32)
    y_val = torch.as_tensor(validation.labels, dtype=torch.long)
    best_loss, best_state, stale, history = math.inf, None, 0, []
    fingerprint = training_fingerprint(train, validation, config) if state_path else ""
    first_epoch = 0
    saved = _read_state(state_path, fingerprint)
    if saved is not None:
        model.load_state_dict(saved["model"])
        optimiser.load_state_dict(saved["optimiser"])
        if scheduler is not None:
            scheduler.load_state_dict(saved["scheduler"])
        best_loss, best_state, stale = saved["best_loss"], saved["best_state"], saved["stale"]
        history = saved["history"]
        generator.bit_generator.state = saved["numpy_generator"]
        torch.set_rng_state(saved["torch_generator"])
        first_epoch = saved["epoch"] + 1 if stale < config.patience else config.epochs
    to_run = range(first_epoch, config.epochs)
    writer = SummaryWriter(str(log_dir)) if log_dir is not None and to_run else None
    epochs = tqdm(
        to_run,
        desc=f"train {config.model}",
        unit="epoch",
        initial=first_epoch,
        total=config.epochs,
        disable=not progress,
    )
    lines = ProgressLines(log, enabled=not progress)
    try:
        for epoch in epochs:
            episodes = _epoch_set(train, epoch, progress) if config.fresh_episodes else train
            model.train()
            total = count = 0.0
            for inputs, targets in _training_batches(episodes, config, generator):
                logits = model(inputs)
                if config.window is not None:  # a window is judged at its last step
                    logits = logits[:, -1]
                loss = loss_function(logits.reshape(-1, n_classes), targets.reshape(-1))
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                total += loss.item() * len(inputs)
                count += len(inputs)
            learning_rate = optimiser.param_groups[0]["lr"]
            if scheduler is not None:
                scheduler.step()
            model.eval()
            with torch.no_grad():
                val_logits = model(x_val)
                val_loss = float(
                    loss_function(val_logits.reshape(-1, n_classes), y_val.reshape(-1))
                )
                val_accuracy = float((val_logits.argmax(-1) == y_val).float().mean())
            record = {
                "epoch": epoch,
                "train_loss": total / count,
                "validation_loss": val_loss,
                "validation_step_accuracy": val_accuracy,
                "learning_rate": learning_rate,
                "train_episodes": len(episodes.residuals),
            }
            if not (math.isfinite(record["train_loss"]) and math.isfinite(val_loss)):
                raise ValueError(  # before its state is saved: a rerun must not resume a blow-up
                    f"training diverged in epoch {epoch}: the training loss is "
                    f"{record['train_loss']:g} and the validation loss {val_loss:g}; "
                    f"SupervisedConfig.learning_rate ({config.learning_rate:g}) is too large"
                )
            history.append(record)
            if writer is not None:
                for key, value in record.items():
                    if key != "epoch":
                        writer.add_scalar(key, value, epoch)
            epochs.set_postfix(val_loss=f"{val_loss:.3f}", val_acc=f"{val_accuracy:.3f}")
            lines.line(
                "train %s: epoch %d of %d, validation loss %.4f, step accuracy %.3f",
                config.model,
                epoch + 1,
                config.epochs,
                val_loss,
                val_accuracy,
            )
            if val_loss < best_loss - 1e-6:
                best_loss, stale = val_loss, 0
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            else:
                stale += 1
            if state_path is not None:
                state = {
                    "fingerprint": fingerprint,
                    "epoch": epoch,
                    "model": model.state_dict(),
                    "optimiser": optimiser.state_dict(),
                    "scheduler": {} if scheduler is None else scheduler.state_dict(),
                    "best_loss": best_loss,
                    "best_state": best_state,
                    "stale": stale,
                    "history": history,
                    "numpy_generator": generator.bit_generator.state,
                    "torch_generator": torch.get_rng_state(),
                }
                with atomic_path(state_path) as temporary, open(temporary, "wb") as file:
                    torch.save(state, file)
            if stale >= config.patience:
                break
    finally:
        if writer is not None:
            writer.close()
    model.load_state_dict(best_state)
    return TrainedClassifier(model, config, train.residual_names, train.class_names, history)
