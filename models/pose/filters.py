"""De-jittering of tracked poses, per animation curve, as the thesis's video path does
(its section 3.3): a 1-euro filter for the small jitter, then the weighted mean
``y(n) = (3 x(n) + 2 x(n-1) + x(n-2)) / 6`` (its equation 3.11) for the large.

Rotations are filtered as quaternions done right: each incoming quaternion is first put
in the hemisphere of the last output (q and -q are one rotation; averaging across the
sign flip would pass through zero), every component is filtered, and the result is
renormalised.

Latency: the weighted mean delays by (0 * 3 + 1 * 2 + 2 * 1) / 6 = 2/3 frame (22 ms at
30 fps). The 1-euro filter is a first-order low-pass whose cutoff rises with speed: at
rest its time constant is 1 / (2 pi min_cutoff_hz) (159 ms at the default 1 Hz), in fast
motion it tends to none (cutoff min_cutoff + beta * speed).

Casiez, Roussel, Vogel: "1 Euro Filter: A Simple Speed-based Low-pass Filter for Noisy
Input in Interactive Systems", CHI 2012.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gesturestream.models.motion.rotations import FloatArray

WEIGHTED_MEAN = np.array([3.0, 2.0, 1.0]) / 6.0  # x(n), x(n-1), x(n-2)
WEIGHTED_MEAN_DELAY_FRAMES = float(np.dot(WEIGHTED_MEAN, [0.0, 1.0, 2.0]))


def _smoothing(cutoff_hz: FloatArray | float, dt_s: float) -> FloatArray:
    tau = 1.0 / (2.0 * np.pi * np.asarray(cutoff_hz, dtype=np.float64))
    return 1.0 / (1.0 + tau / dt_s)


class OneEuro:
    """The 1-euro filter over any number of curves at once (one array per sample)."""

    def __init__(self, min_cutoff_hz: float = 1.0, beta: float = 0.05, derivative_cutoff_hz: float = 1.0) -> None:
        if min_cutoff_hz <= 0 or derivative_cutoff_hz <= 0 or beta < 0:
            raise ValueError("cutoffs must be positive and beta non-negative")
        self.min_cutoff_hz, self.beta, self.derivative_cutoff_hz = min_cutoff_hz, beta, derivative_cutoff_hz
        self._value: FloatArray | None = None
        self._derivative: FloatArray | None = None

    def __call__(self, value: FloatArray, dt_s: float) -> FloatArray:
        value = np.asarray(value, dtype=np.float64)
        if self._value is None or self._derivative is None:
            self._value, self._derivative = value.copy(), np.zeros_like(value)
            return value.copy()
        derivative = (value - self._value) / dt_s
        self._derivative += _smoothing(self.derivative_cutoff_hz, dt_s) * (derivative - self._derivative)
        cutoff = self.min_cutoff_hz + self.beta * np.abs(self._derivative)
        self._value = self._value + _smoothing(cutoff, dt_s) * (value - self._value)
        return self._value.copy()


class WeightedMean:
    """Equation 3.11: (3 x(n) + 2 x(n-1) + x(n-2)) / 6; the first samples repeat x(0)."""

    def __init__(self) -> None:
        self._history: list[FloatArray] = []

    def __call__(self, value: FloatArray) -> FloatArray:
        value = np.asarray(value, dtype=np.float64)
        if not self._history:
            self._history = [value, value]
        window = [value, *self._history]
        self._history = [value, self._history[0]]
        return np.asarray(sum(weight * sample for weight, sample in zip(WEIGHTED_MEAN, window, strict=True)))


@dataclass
class PoseFilterSettings:
    min_cutoff_hz: float = 1.0  # lower: smoother at rest, more lag
    beta: float = 0.7  # higher: less lag in fast motion, more jitter there (per unit of quaternion speed)
    weighted_mean: bool = True  # equation 3.11 after the 1-euro filter


class PoseFilter:
    """Per-joint quaternions (J, 4) and a root position (3,), filtered as above."""

    def __init__(self, settings: PoseFilterSettings | None = None) -> None:
        self.settings = settings or PoseFilterSettings()
        s = self.settings
        # Root positions are in the skeleton's units (cm): the speed term is scaled to metres.
        self._rotation_euro = OneEuro(s.min_cutoff_hz, s.beta)
        self._position_euro = OneEuro(s.min_cutoff_hz, s.beta * 0.01)
        self._rotation_mean, self._position_mean = WeightedMean(), WeightedMean()
        self._last: FloatArray | None = None

    def __call__(self, rotations: FloatArray, root_position: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
        rotations = np.asarray(rotations, dtype=np.float64)
        if self._last is not None:  # the hemisphere of the last output
            rotations = np.where((np.sum(rotations * self._last, axis=-1) < 0)[:, None], -rotations, rotations)
        smoothed = self._rotation_euro(rotations, dt_s)
        position = self._position_euro(root_position, dt_s)
        if self.settings.weighted_mean:
            smoothed = self._rotation_mean(smoothed)
            position = self._position_mean(position)
        smoothed = smoothed / np.linalg.norm(smoothed, axis=-1, keepdims=True)
        self._last = smoothed
        return smoothed, position
