"""The isolator protocol: what any fault isolation method must do to be benchmarked.

An **isolator** is fitted on the training and validation datasets, then reads a set of episodes
and gives, at every sample, a *detection score* (higher: more sure a fault acts), the fault class
it would name, and optionally an estimate of the fault's magnitude (:class:`IsolatorOutput`).
Outputs must be **causal**: sample ``t`` may use residuals up to ``t`` only (the tests check the
built-in methods by truncating episodes).  The benchmark turns every method's output into
decisions the same way, at one matched false-alarm rate (``training.operating_point``), so
methods differ only in what they compute.

A user's method is any class with ``name``, ``fit`` and ``output`` (and an optional
``declares_once``); ``rover-fdir benchmark --method my_module:MyIsolator`` loads it
(:func:`load_isolator`) and scores it beside the built-in ones on the same split.  A method
whose classes cost more than its score may also give ``detection_score(arrays)``, the score of
``output`` alone: the benchmark reads it where it needs no classes (:func:`detection_score`).
"""

from __future__ import annotations

import functools
import importlib
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from rover_fdir_env.fault_classes import FAULT_CLASSES


@runtime_checkable
class Episodes(Protocol):
    """A set of ``E`` episodes of ``T`` samples, as isolators read them
    (``training.datasets.EpisodeArrays`` is one; the classifiers layer does not import it).

    ``residuals`` ``(E, T, R)`` float32, each sample the residuals' mean over the sample period;
    ``labels`` ``(E, T)`` index into ``CLASSES_WITH_NO_FAULT`` (0: no fault acts);
    ``time`` ``(T,)`` s; ``residual_names`` ``(R,)``; ``episodes``: one dict per episode
    (``fault_class``, ``fault_mode``, ``onset`` s, ``magnitude``, ``profile``, ...).
    """

    residuals: np.ndarray
    labels: np.ndarray
    time: np.ndarray
    residual_names: tuple[str, ...]
    episodes: list[dict]


@dataclass(frozen=True)
class IsolatorOutput:
    """What an isolator says about a set of ``E`` episodes of ``T`` samples.

    ``score`` ``(E, T)`` float: detection score, compared with the benchmark's threshold.
    ``fault_class`` ``(E, T)`` int: index into ``FAULT_CLASSES`` of the class it would name.
    ``magnitude`` ``(E, T)`` float or None: estimated fault magnitude in the fault's own unit
    (NaN where it has none).
    """

    score: np.ndarray
    fault_class: np.ndarray
    magnitude: np.ndarray | None = None

    def __post_init__(self) -> None:
        score = np.asarray(self.score, dtype=np.float64)
        classes = np.asarray(self.fault_class)
        if score.ndim != 2 or classes.shape != score.shape:
            raise ValueError(
                f"IsolatorOutput.score and .fault_class must be (episodes, samples) arrays of one "
                f"shape, got {score.shape} and {classes.shape}"
            )
        if not np.issubdtype(classes.dtype, np.integer) or (
            classes.size and not (classes.min() >= 0 and classes.max() < len(FAULT_CLASSES))
        ):
            raise ValueError(
                f"IsolatorOutput.fault_class must hold indices 0..{len(FAULT_CLASSES) - 1} into "
                "FAULT_CLASSES"
            )
        if np.isnan(score).any():
            raise ValueError("IsolatorOutput.score holds NaN; a score must be a number or +-inf")
        object.__setattr__(self, "score", score)
        object.__setattr__(self, "fault_class", classes.astype(np.int64))
        if self.magnitude is not None:
            magnitude = np.asarray(self.magnitude, dtype=np.float64)
            if magnitude.shape != score.shape:
                raise ValueError("IsolatorOutput.magnitude must have the shape of .score")
            object.__setattr__(self, "magnitude", magnitude)


@runtime_checkable
class Isolator(Protocol):
    """A fault isolator the benchmark can score (see the module docstring)."""

    name: str

    def fit(self, train: Episodes, validation: Episodes) -> None:
        """Learn from the training episodes; the validation episodes may stop or tune it."""
        ...

    def output(self, arrays: Episodes) -> IsolatorOutput:
        """Causal per-sample scores, classes and (optionally) magnitudes."""
        ...


@runtime_checkable
class ProbabilisticIsolator(Isolator, Protocol):
    """An isolator whose output is read off class probabilities: what
    :class:`classifiers.ensemble.EnsembleIsolator` averages."""

    @property
    def fitted(self) -> bool:
        """Whether :meth:`fit` has run (an ensemble reuses a member fitted already)."""
        ...

    def class_probabilities(self, arrays: Episodes) -> tuple[np.ndarray, np.ndarray]:
        """``(score, p_class)``: the detection score of :meth:`output` ``(E, T)``, in [0, 1],
        and ``p(class | fault)`` ``(E, T, len(FAULT_CLASSES))``, whose argmax is its class."""
        ...


Reader = TypeVar("Reader", bound=Callable[..., Any])


def remembered(method: Reader) -> Reader:
    """Make a method of one ``arrays`` argument return what it returned before for the same
    episodes object, once :func:`remember_outputs` has been called on the instance.

    The benchmark reads an ensemble member's probabilities twice on every set, for the member
    and for the ensemble; remembering them spares the second pass (a model's forward pass over
    thousands of episodes).  The result is shared: callers must not write into it."""

    @functools.wraps(method)
    def read(self, arrays):
        memo = self.__dict__.get("_remembered")
        if memo is None:
            return method(self, arrays)
        key = (method.__name__, id(arrays))
        if key not in memo or memo[key][0] is not arrays:  # the object itself, not its old id
            memo[key] = (arrays, method(self, arrays))
        return memo[key][1]

    return read  # type: ignore[return-value]


def remember_outputs(isolator: object) -> None:
    """From now on, the isolator's :func:`remembered` methods keep what they read, by episodes
    object, for as long as the isolator lives."""
    isolator.__dict__.setdefault("_remembered", {})


def detection_score(isolator: Isolator, arrays: Episodes) -> np.ndarray:
    """``(E, T)`` float64 the isolator's detection score of some episodes: its
    ``detection_score(arrays)`` where it has one, else ``output(arrays).score``; checked as
    :class:`IsolatorOutput` checks a score."""
    method = getattr(isolator, "detection_score", None)
    if method is None:
        return isolator.output(arrays).score
    score = np.asarray(method(arrays), dtype=np.float64)
    if score.shape != np.shape(arrays.residuals)[:2]:
        raise ValueError(
            f"{type(isolator).__name__}.detection_score must be (episodes, samples), got "
            f"{score.shape}"
        )
    if np.isnan(score).any():
        raise ValueError(
            f"{type(isolator).__name__}.detection_score holds NaN; a score must be a number or "
            "+-inf"
        )
    return score


def load_isolator(spec: str) -> Isolator:
    """An isolator from ``module:Class`` (the class built without arguments); a clear error
    names what is wrong.  As ``uvicorn module:app`` does, the working directory is importable,
    so ``examples.centroid_isolator:Centroid`` works from a checkout."""
    module_name, _, class_name = spec.partition(":")
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    if not module_name or not class_name:
        raise ValueError(f"--method {spec!r}: write it as module:Class, e.g. my_isolators:Mine")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"--method {spec!r}: cannot import {module_name!r} ({error})") from None
    factory = getattr(module, class_name, None)
    if factory is None:
        raise ValueError(f"--method {spec!r}: {module_name} has no {class_name!r}")
    if not callable(factory):
        raise ValueError(f"--method {spec!r}: {module_name}.{class_name} is not a class")
    try:
        isolator = factory()
    except Exception as error:  # the user's constructor: any failure is a bad --method
        raise ValueError(
            f"--method {spec!r}: {class_name}() failed ({type(error).__name__}: {error}); "
            "the class must build without arguments"
        ) from None
    missing = [n for n in ("name", "fit", "output") if not hasattr(isolator, n)]
    if missing:
        raise ValueError(
            f"--method {spec!r}: {class_name} lacks {', '.join(missing)}; an isolator needs "
            "name, fit(train, validation) and output(arrays) (classifiers.protocol.Isolator)"
        )
    return isolator
