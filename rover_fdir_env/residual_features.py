"""Causal window features of the residuals, computed step by step: a memory for memoryless policies.

One decision step's residuals (:mod:`rover_fdir_env.observations`) show a fault only while it is
larger than the sensor noise and the run's own offsets (parameter mismatch, sensor biases);
an intermittent fault that has paused, or a ramp still small, is invisible in it.  A policy with
no memory of its own (an MLP under DQN or PPO) therefore observes, with the env's
``observation="features"``, these statistics of each residual ``x`` (in the residual's unit,
``mean_w(t)`` its mean over the last ``w`` s up to and including step ``t``, over the steps
there are near the start):

``level``
    ``x(t)``, the latest decision step's residual (the observation of ``"residuals"``).
``mean_long``
    ``mean_3s(t)``: the level with the noise averaged down.
``shift``
    ``mean_1s(t)`` minus the run's own start level, the mean over ``[1 s, 3 s)`` (the mean so
    far while that window fills, 0 before 1 s): cancels the run's offsets.
``change_max``, ``change_min``
    The largest and smallest ``change = mean_1s(t) - mean_1s(t - 1 s)`` over the last 3 s
    (``change`` is 0 before 2 s): a recent onset.
``jump_max``, ``jump_min``
    The largest and smallest ``change`` since the start of the run: the memory of an onset
    whose residual has settled since.
``spread``
    The standard deviation of ``x`` over the last 1 s: a stuck sensor loses its noise.

These are the definitions (and the default windows) of the same-named features of the
``features`` isolator's :func:`classifiers.features.window_features` (which has a few more, e.g.
``cusum``), which computes them offline over whole episodes; the tests check the two against
each other.  Here they are kept as a running state per episode (:class:`ResidualFeatures`), so
the env and the offline replay of a policy (:func:`episode_features`) compute them the same way,
one step at a time, in the order the steps arrive.
"""

from __future__ import annotations

import numpy as np

FEATURES: tuple[str, ...] = (
    "level",
    "mean_long",
    "shift",
    "change_max",
    "change_min",
    "jump_max",
    "jump_min",
    "spread",
)
"""The features of each residual, in the order the observation holds them (feature-major: every
residual's ``level``, then every residual's ``mean_long``, ...)."""
WARMUP_S = 1.0  # the start level is measured from here on ...
REFERENCE_S = 2.0  # ... over this long
SHORT_S = 1.0  # the window of mean_1s, change and spread
LONG_S = 3.0  # the window of mean_long and of change_max / change_min


def window_steps(seconds: float, period_s: float) -> int:
    """A window in decision steps (at least one)."""
    return max(1, int(round(seconds / period_s)))


def feature_names(residual_names: tuple[str, ...]) -> tuple[str, ...]:
    """Observation entry names: ``<residual>#<feature>``, feature-major."""
    return tuple(f"{name}#{feature}" for feature in FEATURES for name in residual_names)


class ResidualFeatures:
    """The running feature state of ``n_envs`` episodes of ``n_residuals`` residuals sampled
    every ``period_s`` (module docstring); rows restart one by one (:meth:`reset`).

    Each row keeps rings of its last steps and of its last ``change`` values, running sums over
    the windows (a new step adds itself and subtracts the one leaving each window) and the
    extremes of the ring of changes (rescanned only where the value leaving it was one), so a
    step costs a few operations per residual whatever the windows' lengths.
    """

    def __init__(self, n_envs: int, n_residuals: int, period_s: float) -> None:
        self.warmup = window_steps(WARMUP_S, period_s)
        self.reference_end = self.warmup + window_steps(REFERENCE_S, period_s)
        self.short = window_steps(SHORT_S, period_s)
        self.long = window_steps(LONG_S, period_s)
        shape = (n_envs, n_residuals)
        # Step t of a row sits at t % len; zeros before its first step (a sum then adds 0).
        self.recent = np.zeros((n_envs, max(self.long, 2 * self.short), n_residuals))
        self.recent_changes = np.zeros((n_envs, self.long, n_residuals))  # change is 0 at first
        self.sum_short = np.zeros(shape)  # over the last `short` steps
        self.sum_short_before = np.zeros(shape)  # over the `short` steps before those
        self.sum_long = np.zeros(shape)
        self.sum_squares_short = np.zeros(shape)
        self.reference_sum = np.zeros(shape)
        self.change_max = np.zeros(shape)  # extremes of recent_changes
        self.change_min = np.zeros(shape)
        self.jump_max = np.zeros(shape)
        self.jump_min = np.zeros(shape)
        self.steps = np.zeros(n_envs, dtype=np.int64)  # steps seen since the row's reset

    @property
    def size(self) -> int:
        """Entries per episode: ``len(FEATURES)`` per residual."""
        return len(FEATURES) * self.recent.shape[-1]

    def reset(self, rows: np.ndarray | slice = slice(None)) -> None:
        """Forget the past of episodes ``rows`` (a new episode starts there)."""
        for state in (
            self.recent,
            self.recent_changes,
            self.sum_short,
            self.sum_short_before,
            self.sum_long,
            self.sum_squares_short,
            self.reference_sum,
            self.change_max,
            self.change_min,
            self.jump_max,
            self.jump_min,
        ):
            state[rows] = 0.0
        self.steps[rows] = 0

    def _push_change(self, rows: np.ndarray, at: tuple, change: np.ndarray) -> None:
        """Write ``change`` of ``rows`` into their ring of changes at ``at`` and keep its
        extremes (``rows`` index the ring too when ``at`` is a single slot of every row)."""
        index = at[0]
        leaving = self.recent_changes[at].copy()
        self.recent_changes[at] = change
        for extreme, pick in ((self.change_max, np.maximum), (self.change_min, np.minimum)):
            current = extreme[index]
            # The extreme may have left and the new value does not replace it: rescan the ring.
            rescan = (leaving == current) & (pick(change, current) != change)
            current = pick(current, change)
            row, residual = np.nonzero(rescan)
            current[row, residual] = pick.reduce(
                self.recent_changes[rows[row], :, residual], axis=1
            )
            extreme[index] = current

    def update(self, values: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Take the next step's residuals ``values`` ``(n_envs, R)`` on ``rows`` (bool mask;
        all by default; the other rows keep their state) and return every row's features
        ``(n_envs, len(FEATURES) R)`` float64 (those of the other rows are not meaningful)."""
        every = rows is None
        rows = np.arange(len(self.steps)) if every else np.flatnonzero(rows)
        index = slice(None) if every else rows  # the rows in the (n_envs, R) states
        step = self.steps[index].copy()  # the new step's index in its episode (not a view)
        # Every row at the same step (the usual case): one slot of each ring, by basic slicing.
        aligned = every and step.min() == step.max()

        def at(lag: int, length: int) -> tuple:
            """Where step ``step - lag`` of the rows sits in a ring of ``length``."""
            if aligned:
                return slice(None), int(step[0] - lag) % length
            return rows, (step - lag) % length

        values = np.asarray(values, dtype=np.float64)
        x = values[index]
        short, long, size = self.short, self.long, self.recent.shape[1]
        leaving_short = self.recent[at(short, size)]
        self.sum_short[index] += x - leaving_short
        self.sum_short_before[index] += leaving_short - self.recent[at(2 * short, size)]
        self.sum_squares_short[index] += x * x - leaving_short * leaving_short
        self.sum_long[index] += x - self.recent[at(long, size)]
        self.recent[at(0, size)] = x
        self.steps[index] += 1
        referencing = rows[(step >= self.warmup) & (step < self.reference_end)]
        self.reference_sum[referencing] += values[referencing]

        t = self.steps - 1  # every row's latest step
        n_short = np.clip(self.steps, 1, short)[:, None]
        mean_short = self.sum_short / n_short
        mean_before = self.sum_short_before / np.clip(self.steps - short, 1, short)[:, None]
        reference_count = np.clip(t, self.warmup - 1, self.reference_end - 1) - self.warmup + 1
        reference = self.reference_sum / np.maximum(reference_count, 1)[:, None]
        shift = np.where((t >= self.warmup)[:, None], mean_short - reference, 0.0)
        change = np.where((t >= self.warmup + short)[:, None], mean_short - mean_before, 0.0)
        self._push_change(rows, at(0, long), change[index])
        self.jump_max[index] = np.maximum(self.jump_max[index], change[index])
        self.jump_min[index] = np.minimum(self.jump_min[index], change[index])
        variance = self.sum_squares_short / n_short - mean_short**2
        return np.concatenate(
            [
                self.recent[np.arange(len(self.steps)), (self.steps - 1) % size],
                self.sum_long / np.clip(self.steps, 1, long)[:, None],
                shift,
                self.change_max,
                self.change_min,
                self.jump_max,
                self.jump_min,
                np.sqrt(np.maximum(variance, 0.0)),
            ],
            axis=1,
        )


def episode_features(residuals: np.ndarray, period_s: float) -> np.ndarray:
    """Features ``(E, T, len(FEATURES) R)`` of whole episodes of residuals ``(E, T, R)`` (one
    row per decision step), computed step by step as the env computes them."""
    n_episodes, n_steps, n_residuals = residuals.shape
    state = ResidualFeatures(n_episodes, n_residuals, period_s)
    out = np.empty((n_episodes, n_steps, state.size))
    for step in range(n_steps):
        out[:, step] = state.update(residuals[:, step])
    return out
