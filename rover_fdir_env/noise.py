"""Sensor noise, biases and quantisation (all off by default).

``SensorNoise.realistic()`` gives figures for the sensors of the Glasgow lab rover:

* motion capture (OptiTrack): 0.2 mm position and 0.05 deg attitude white noise, OptiTrack's
  typical sub-millimetre marker accuracy;
* accelerometer (MEMS, MPU-6050 class): noise density 400 ug/sqrt(Hz) over a 50 Hz bandwidth,
  about 0.028 m/s^2, and a residual bias of 0.02 m/s^2 (1 sigma) after calibration;
* gyroscope (same class): 0.005 deg/s/sqrt(Hz) over 50 Hz, about 6e-4 rad/s, bias 1e-3 rad/s;
* encoders: quadrature encoders of 100 counts per revolution (x4 decoding) on a 30:1 gearbox,
  counted over 10 ms, quantise speed to 2 pi / 12000 / 0.01 = 0.052 rad/s.

Biases are drawn once per run from N(0, bias_std); white noise at every sample.  The measured
value is ``quantise(true + bias + noise)``, and faults act on that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from .model import N_OUTPUTS

# Channel groups of the 16 outputs: position, attitude, accel, gyro (3 each) and the 4 encoders.
_GROUPS = {
    "position": slice(0, 3),
    "attitude": slice(3, 6),
    "accel": slice(6, 9),
    "gyro": slice(9, 12),
    "encoder": slice(12, 16),
}


@dataclass(frozen=True)
class SensorNoise:
    """White-noise and bias standard deviations per sensor group, and the encoder quantum."""

    position_std: float = 0.0  # m
    attitude_std: float = 0.0  # rad
    accel_std: float = 0.0  # m/s^2
    gyro_std: float = 0.0  # rad/s
    encoder_std: float = 0.0  # rad/s
    position_bias_std: float = 0.0  # m
    attitude_bias_std: float = 0.0  # rad
    accel_bias_std: float = 0.0  # m/s^2
    gyro_bias_std: float = 0.0  # rad/s
    encoder_bias_std: float = 0.0  # rad/s
    encoder_resolution: float = 0.0  # rad/s, 0 = no quantisation

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"SensorNoise.{field.name} must be finite and >= 0, got {value!r}")

    @classmethod
    def realistic(cls) -> SensorNoise:
        """The figures in the module docstring."""
        return cls(
            position_std=2e-4,
            attitude_std=math.radians(0.05),
            accel_std=0.028,
            gyro_std=6e-4,
            encoder_std=0.0,
            accel_bias_std=0.02,
            gyro_bias_std=1e-3,
            encoder_resolution=2.0 * math.pi / 12000.0 / 0.01,
        )

    def scaled(self, factor: float) -> SensorNoise:
        """Every figure multiplied by ``factor`` (2: the benchmark's twice-the-noise set)."""
        if not math.isfinite(factor) or factor < 0.0:
            raise ValueError(f"noise scale factor must be finite and >= 0, got {factor!r}")
        return replace(self, **{f.name: getattr(self, f.name) * factor for f in fields(self)})

    @property
    def is_silent(self) -> bool:
        """True when measurements are exact."""
        return all(getattr(self, f.name) == 0.0 for f in fields(self))

    def std_vector(self) -> np.ndarray:
        """White-noise standard deviation of each of the 16 outputs."""
        return self._per_channel("_std")

    def bias_std_vector(self) -> np.ndarray:
        """Bias standard deviation of each of the 16 outputs."""
        return self._per_channel("_bias_std")

    def window_mean_std(self, window_steps: int, reference_steps: int) -> np.ndarray:
        """Standard deviation of each output's sensor error averaged over ``window_steps``
        samples, less its average over ``reference_steps`` other samples: how much a residual
        that compared the measurement with the exact true value would vary in the
        robust-residuals measurement (a 2-s window mean less the run's early level, where the
        bias cancels).  Quantisation counts as white noise of variance ``quantum^2 / 12``; the
        error of a slowly changing reading is correlated from sample to sample, so for the
        encoders the figure is a lower bound (measured 1.2-1.3x under the sampler's paths)."""
        for name, steps in (("window_steps", window_steps), ("reference_steps", reference_steps)):
            if int(steps) != steps or steps < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {steps!r}")
        per_sample = np.sqrt(self.std_vector() ** 2 + self.quantum_vector() ** 2 / 12.0)
        return per_sample * math.sqrt(1.0 / window_steps + 1.0 / reference_steps)

    def quantum_vector(self) -> np.ndarray:
        """Quantisation step of each output (0 where not quantised)."""
        quantum = np.zeros(N_OUTPUTS)
        quantum[_GROUPS["encoder"]] = self.encoder_resolution
        return quantum

    def _per_channel(self, suffix: str) -> np.ndarray:
        vector = np.zeros(N_OUTPUTS)
        for group, channels in _GROUPS.items():
            vector[channels] = getattr(self, group + suffix)
        return vector


class NormalStreams:
    """Standard normals from one ``numpy.random.Generator`` per env, drawn a block at a time.

    :meth:`draw` gives exactly what drawing each call's rows from each env's generator would
    (numpy's generators give the same sequence whatever the size of each draw), but only the
    envs whose block has run out cost a Python-level draw: drawing ``(10, 16)`` from each of
    1024 generators took 5.7 ms, about half the kernel time of a 0.1 s step of those envs.
    The blocks of all envs together take at most ``max_bytes`` (more only while one call asks
    for more steps than a block holds), and each holds at most ``max_rows`` rows: a few envs
    would otherwise each draw a block of 32 MB, and a restart drops what was drawn ahead (with
    no cap, a single noisy 30 s ``simulate()`` spent 55 of its 66 ms drawing 262,144 rows for
    the 3,000 it read).
    """

    def __init__(
        self, n_envs: int, width: int, max_bytes: int = 32 * 2**20, max_rows: int = 1024
    ) -> None:
        self.width = width
        block = max(1, min(max_rows, max_bytes // (n_envs * width * 8)))
        self._generators: list[np.random.Generator | None] = [None] * n_envs
        self._blocks = np.empty((n_envs, block, width))
        self._next = np.zeros(n_envs, dtype=np.int64)  # first unread row of each env's block
        self._end = np.zeros(n_envs, dtype=np.int64)  # rows drawn into it

    @property
    def nbytes(self) -> int:
        """Bytes the blocks take."""
        return self._blocks.nbytes

    def restart(self, env: int, generator: np.random.Generator) -> None:
        """Env ``env`` reads ``generator`` from now on (what it had drawn ahead is dropped)."""
        self._generators[env] = generator
        self._next[env] = self._end[env] = 0

    def draw(self, n_steps: int, envs: np.ndarray) -> np.ndarray:
        """The next ``n_steps`` rows of each env in ``envs``: ``(len(envs), n_steps, width)``."""
        first = self._make_room(n_steps, envs)
        self._next[envs] += n_steps
        return self._blocks[envs[:, None], first[:, None] + np.arange(n_steps)]

    def reserve(self, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The next ``n_steps`` rows of every env, without copying them: ``(blocks, first)``,
        env ``e``'s rows being ``blocks[e, first[e] : first[e] + n_steps]``.  The same numbers
        as :meth:`draw`; the arrays are valid until the next call.  A vector env's 0.1 s step
        of 100,000 envs would otherwise copy 0.13 GiB of them."""
        envs = np.arange(len(self._generators))
        first = self._make_room(n_steps, envs)
        self._next += n_steps
        return self._blocks, first

    def _make_room(self, n_steps: int, envs: np.ndarray) -> np.ndarray:
        """Top up the blocks of ``envs`` that hold fewer than ``n_steps`` unread rows; returns
        the first unread row of each."""
        if n_steps > self._blocks.shape[1]:
            self._grow(n_steps)
        for env in envs[self._next[envs] + n_steps > self._end[envs]]:
            self._top_up(env)
        return self._next[envs]  # fancy indexing: a copy

    def _top_up(self, env: int) -> None:
        """Move env ``env``'s unread rows to the front and fill the rest of its block."""
        unread = self._end[env] - self._next[env]
        block = self._blocks[env]
        block[:unread] = block[self._next[env] : self._end[env]].copy()
        block[unread:] = self._generators[env].standard_normal((len(block) - unread, self.width))
        self._next[env], self._end[env] = 0, len(block)

    def __getstate__(self) -> dict:
        """What a pickle keeps (an RL training state, a subprocess env): each env's unread rows,
        not every block drawn ahead (52 of the 82 MB of a 256-env training state before)."""
        state = self.__dict__.copy()
        unread = [
            self._blocks[env, self._next[env] : self._end[env]]
            for env in range(len(self._generators))
        ]
        state["_blocks"] = (self._blocks.shape, np.concatenate(unread), self._end - self._next)
        del state["_next"], state["_end"]
        return state

    def __setstate__(self, state: dict) -> None:
        """Blocks of the pickled shape with each env's unread rows first: the same numbers to
        come (the generators' sequences do not depend on how they are drawn)."""
        shape, rows, counts = state.pop("_blocks")
        self.__dict__.update(state)
        self._blocks = np.empty(shape)
        self._next = np.zeros(shape[0], dtype=np.int64)
        self._end = np.asarray(counts, dtype=np.int64).copy()
        starts = np.concatenate([[0], np.cumsum(self._end)])
        for env in range(shape[0]):
            self._blocks[env, : self._end[env]] = rows[starts[env] : starts[env + 1]]

    def _grow(self, n_steps: int) -> None:
        """Blocks of ``n_steps`` rows, keeping every env's unread rows."""
        grown = np.empty((len(self._generators), n_steps, self.width))
        for env in range(len(self._generators)):
            unread = self._end[env] - self._next[env]
            grown[env, :unread] = self._blocks[env, self._next[env] : self._end[env]]
            self._next[env], self._end[env] = 0, unread
        self._blocks = grown
