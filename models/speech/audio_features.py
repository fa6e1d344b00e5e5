"""Streaming audio features: log-mel + prosody (energy, pitch, voicing), identical
whether the audio arrives whole or in chunks of any size.

Frames are defined in time, not by an integer hop: frame ``k`` is centred on sample
``round((k + 0.5) * sample_rate_hz / frame_rate_hz)``, and its analysis windows reach
``window // 2`` samples either side (zeros before the first sample and, at ``finish``,
after the last). A clip of D seconds has ``floor(D * frame_rate_hz)`` frames. The
feature store (training) and the server (inference) run this same class, so the model
sees the same numbers in both.

Per frame, ``(n_mels + 3,)`` float32:
``[log mel (n_mels), log RMS energy, log F0 in Hz (0 when unvoiced), voicing in [0, 1]]``.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Float32Array = NDArray[np.float32]
LOG_FLOOR = 1e-6


@dataclass(frozen=True)
class AudioFeatureConfig:
    sample_rate_hz: int = 16_000
    frame_rate_hz: float = 60.0  # two audio frames per 30 fps motion frame
    mel_window: int = 512  # 32 ms at 16 kHz
    n_mels: int = 64
    fmin_hz: float = 40.0
    fmax_hz: float = 8_000.0
    pitch_window: int = 1024  # holds two periods of the lowest pitch
    pitch_min_hz: float = 60.0
    pitch_max_hz: float = 500.0
    yin_threshold: float = 0.15

    @property
    def feature_dim(self) -> int:
        return self.n_mels + 3

    @property
    def reach(self) -> int:
        """Samples needed either side of a frame centre."""
        return max(self.mel_window, self.pitch_window) // 2

    def frame_count(self, sample_count: int) -> int:
        return math.floor(sample_count * self.frame_rate_hz / self.sample_rate_hz + 1e-9)

    def centre_of(self, frame: int) -> int:
        """The sample at the centre of frame ``frame``'s windows. Python's round (half to
        even, as numpy's: the same float64 operations, equal answers, tested): 0.15 us
        against 3.8 for numpy on a one-element array (measured)."""
        return round((frame + 0.5) * self.sample_rate_hz / self.frame_rate_hz)

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


class AudioFeatureExtractor:
    """Per-stream state: the samples still needed and the next frame index.

    ``push(samples)`` returns the frames that became computable; ``finish()`` the rest
    (right-padded with zeros). Only the sample buffer is state; it never grows beyond
    one chunk plus two windows.
    """

    def __init__(self, config: AudioFeatureConfig, mel_basis_t64: NDArray[np.float64] | None = None) -> None:
        self.config = config
        # (bins, mels) float64: shared by every stream of a model (made once, 131 KB).
        self.mel_basis_t64 = mel_basis_for_features(config) if mel_basis_t64 is None else mel_basis_t64
        self._buffer = np.zeros(config.reach, dtype=np.float32)  # left zero padding
        self._buffer_start = -config.reach  # absolute index of _buffer[0]
        self._samples_seen = 0
        self._next_frame = 0
        self._finished = False

    @property
    def frames_done(self) -> int:
        return self._next_frame

    def push(self, samples: NDArray[np.floating]) -> Float32Array:
        """Frames whose windows lie within the samples so far."""
        return self._features(self.push_windows(samples))

    def finish(self) -> Float32Array:
        """The remaining frames, their windows padded with zeros past the end."""
        return self._features(self.finish_windows())

    def _features(self, windows: FeatureWindows) -> Float32Array:
        return frame_features(windows, self.config, self.mel_basis_t64)

    def push_windows(self, samples: NDArray[np.floating]) -> FeatureWindows:
        """The analysis windows of the frames that became computable."""
        if self._finished:
            raise RuntimeError("push after finish")
        samples = np.asarray(samples, dtype=np.float32).ravel()
        self._buffer = np.concatenate([self._buffer, samples])
        self._samples_seen += samples.size
        return self._windows(available_end=self._samples_seen)

    def finish_windows(self) -> FeatureWindows:
        self._finished = True
        self._buffer = np.concatenate([self._buffer, np.zeros(2 * self.config.reach, dtype=np.float32)])
        return self._windows(available_end=None)

    def _windows(self, available_end: int | None) -> FeatureWindows:
        config = self.config
        # A frame below the count for the samples seen so far exists whatever comes next.
        first, reach = self._next_frame, config.reach
        centres = [config.centre_of(frame) for frame in range(first, config.frame_count(self._samples_seen))]
        if available_end is not None:  # centres rise: the ready ones are a prefix
            centres = [centre for centre in centres if centre + reach <= available_end]
        if not centres:
            return FeatureWindows.empty(config)
        # Row by row with slices: a chunk makes one or two frames, and slices beat
        # building index arrays for them (push_windows of a 20 ms chunk 20 -> 7.6 us, measured).
        buffer, start = self._buffer, self._buffer_start
        half_mel, half_pitch = config.mel_window // 2, config.pitch_window // 2
        mel = np.empty((len(centres), config.mel_window), np.float32)
        pitch = np.empty((len(centres), config.pitch_window), np.float32)
        for row, centre in enumerate(centres):
            local = centre - start
            mel[row] = buffer[local - half_mel : local + half_mel]
            pitch[row] = buffer[local - half_pitch : local + half_pitch]
        self._next_frame = first + len(centres)
        # Drop the samples no later frame needs.
        drop = max(0, config.centre_of(self._next_frame) - reach - start)
        self._buffer = buffer[drop:]
        self._buffer_start += drop
        return FeatureWindows(mel, pitch)


@dataclass(frozen=True)
class FeatureWindows:
    """The analysis windows of consecutive frames: ``mel (n, mel_window)`` and
    ``pitch (n, pitch_window)`` float32 samples."""

    mel: Float32Array
    pitch: Float32Array

    @property
    def count(self) -> int:
        return int(self.mel.shape[0])

    @staticmethod
    def empty(config: AudioFeatureConfig) -> FeatureWindows:
        return FeatureWindows(np.zeros((0, config.mel_window), np.float32), np.zeros((0, config.pitch_window), np.float32))

    @staticmethod
    def joined(parts: list[FeatureWindows]) -> FeatureWindows:
        return FeatureWindows(np.concatenate([p.mel for p in parts]), np.concatenate([p.pitch for p in parts]))


def frame_features(windows: FeatureWindows, config: AudioFeatureConfig, mel_basis_t64: NDArray[np.float64]) -> Float32Array:
    """``(n, feature_dim)`` features of ``n`` frames' windows. Row by row: a frame's
    numbers never depend on which other frames share the call -- what makes features
    identical under any chunking (tested)."""
    if not windows.count:
        return np.zeros((0, config.feature_dim), dtype=np.float32)
    spectrum = np.abs(np.fft.rfft(windows.mel * _hann(config.mel_window), axis=1)) ** 2
    # One BLAS call per frame (a stacked matmul loops over the stack), not one for the
    # batch: a batched GEMM's blocking depends on the batch size, so its sums would too.
    mel = np.matmul(spectrum.astype(np.float64)[:, None, :], mel_basis_t64)[:, 0, :]
    log_mel = np.log(np.maximum(mel, LOG_FLOOR))
    log_energy = np.log(np.maximum(np.sqrt(np.mean(windows.mel.astype(np.float64) ** 2, axis=1)), LOG_FLOOR))
    log_f0, voicing = yin(windows.pitch, config)
    return np.concatenate([log_mel, log_energy[:, None], log_f0[:, None], voicing[:, None]], axis=1).astype(np.float32)


def extract_features(samples: NDArray[np.floating], config: AudioFeatureConfig) -> Float32Array:
    """The whole clip at once (the same code path as streaming)."""
    extractor = AudioFeatureExtractor(config)
    return np.concatenate([extractor.push(samples), extractor.finish()], axis=0)


def mel_filterbank(config: AudioFeatureConfig) -> Float32Array:
    librosa = import_librosa("filters")
    return librosa.filters.mel(
        sr=config.sample_rate_hz, n_fft=config.mel_window, n_mels=config.n_mels, fmin=config.fmin_hz, fmax=config.fmax_hz
    ).astype(np.float32)


# What this project calls: the feature filterbank, loading/resampling audio, and the
# evaluation's beat tracker.
LIBROSA_SUBMODULES_USED = ("filters", "core.audio", "onset", "beat")
_COMPILE_LOCK: Any = None


def librosa_compile_lock() -> Any:
    """An inter-process lock around librosa's first import and numba compiles."""
    global _COMPILE_LOCK
    if _COMPILE_LOCK is None:  # one object per process: re-entrant, so nesting is safe
        from filelock import FileLock

        user = getattr(os, "getuid", lambda: "")()  # one lock per user: each may have its own cache
        _COMPILE_LOCK = FileLock(str(Path(tempfile.gettempdir()) / f"gesturestream-numba-cache-{user}.lock"))
    return _COMPILE_LOCK


def import_librosa(*submodules: str) -> Any:
    """librosa, with ``submodules`` (``"filters"``, ``"core.audio"``, ...) loaded, and
    its numba cache made by one process first.

    Why: numba caches compiled functions on disk, and the cache of a ``guvectorize``
    function is two files whose ABI tags depend on the order in which the writing
    process compiled things; when two processes compile at once (a fresh install's
    ``build-corpus`` workers, inference children, torchrun ranks) each may write one
    of the pair, and a later call crashes with SIGSEGV (numba issue 10128). Reproduced
    here: four processes resampling with librosa on an empty cache, then a fifth
    calling ``onset_detect``: SIGSEGV in 2 of 2 trials, and still 1 of 2 when each
    process merely held a lock around its own imports. So the first process to get
    here on a fresh cache compiles every librosa function this project calls, in one
    order, under an inter-process lock (``warm_librosa_cache``), and leaves a marker;
    the others wait for it, then only load. Every module of ours gets librosa here.
    """
    import importlib

    missing = [name for name in ("", *submodules) if f"librosa{'.' if name else ''}{name}" not in sys.modules]
    if missing:
        marker = _warm_marker()
        if not marker.exists():
            with librosa_compile_lock():
                if not marker.exists():
                    _warm_all()
                    marker.touch()
        for name in missing:
            importlib.import_module(f"librosa.{name}" if name else "librosa")
    import librosa

    return librosa


def _warm_marker() -> Path:
    """A file that says: this librosa install's numba cache was made by one process.
    Keyed by the install (path and inode, so a recreated venv warms again), the numba
    version and NUMBA_CACHE_DIR."""
    import hashlib
    import importlib.metadata
    import importlib.util

    spec = importlib.util.find_spec("librosa")
    package = Path(spec.origin).parent if spec is not None and spec.origin else Path("none")
    stat = package.stat() if package.exists() else None
    key = "|".join(
        [
            str(package),
            str(stat.st_ino if stat else 0),
            str(stat.st_mtime_ns if stat else 0),
            importlib.metadata.version("numba"),
            os.environ.get("NUMBA_CACHE_DIR", ""),
        ]
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"gesturestream-numba-warm-{digest}"


def _warm_all() -> None:
    """Import and call every librosa function this project uses, in one fixed order."""
    import importlib

    for name in LIBROSA_SUBMODULES_USED:
        importlib.import_module(f"librosa.{name}")
    import librosa

    librosa.filters.mel(sr=16_000, n_fft=512, n_mels=8)
    noise = np.sin(np.arange(16_000) * 0.37).astype(np.float32)
    librosa.resample(noise, orig_sr=22_050, target_sr=16_000, res_type="soxr_hq")
    spectrum = np.abs(np.sin(np.arange(64 * 200) / 7.0)).reshape(64, 200)
    for dtype in (np.float32, np.float64):  # the evaluation's log-mel is float32
        envelope = librosa.onset.onset_strength(S=spectrum.astype(dtype), sr=30_720, hop_length=512)
        librosa.beat.beat_track(onset_envelope=envelope, sr=30_720, hop_length=512, units="time")


def warm_librosa_cache() -> None:
    """Make librosa's numba cache now, in this process (``scripts/setup``, the
    Dockerfile at build time, the test session start)."""
    with librosa_compile_lock():
        _warm_all()
        _warm_marker().touch()


def mel_basis_for_features(config: AudioFeatureConfig) -> NDArray[np.float64]:
    """The filterbank as ``frame_features`` takes it: transposed, float64, contiguous."""
    return np.ascontiguousarray(mel_filterbank(config).T, dtype=np.float64)


_HANN_CACHE: dict[int, Float32Array] = {}


def _hann(size: int) -> Float32Array:
    if size not in _HANN_CACHE:
        _HANN_CACHE[size] = np.hanning(size + 1)[:-1].astype(np.float32)
    return _HANN_CACHE[size]


def yin(frames: Float32Array, config: AudioFeatureConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """YIN (de Cheveigné and Kawahara, 2002), vectorised over frames ``(B, W)``.

    Returns log F0 in Hz (0 where unvoiced) and voicing = 1 - the cumulative-mean-
    normalised difference at the chosen lag, clipped to [0, 1].
    """
    x = frames.astype(np.float64)
    batch, window = x.shape
    tau_min = int(config.sample_rate_hz // config.pitch_max_hz)
    tau_max = min(int(np.ceil(config.sample_rate_hz / config.pitch_min_hz)), window // 2)
    span = window - tau_max  # integration length
    if batch == 0:
        return np.zeros(0), np.zeros(0)
    # Circular correlation of size >= window is exact for lags 0..tau_max: the head is
    # zero past ``span`` and ``span - 1 + tau_max < window``, so no product wraps around.
    size = 1 << int(np.ceil(np.log2(window)))
    spectrum = np.fft.rfft(x, size, axis=1)
    head = np.fft.rfft(x[:, :span], size, axis=1)
    correlation = np.fft.irfft(spectrum * np.conj(head), size, axis=1)[:, : tau_max + 1]
    # energy_lagged[t] = sum of x^2 over [t, t + span): prefix sums are needed only at
    # 0..tau_max and span..window (the middle is one sum).
    power = x * x
    head_prefix = np.concatenate([np.zeros((batch, 1)), np.cumsum(power[:, :tau_max], axis=1)], axis=1)
    middle = head_prefix[:, -1:] + power[:, tau_max:span].sum(axis=1, keepdims=True)
    tail_prefix = middle + np.concatenate([np.zeros((batch, 1)), np.cumsum(power[:, span:], axis=1)], axis=1)
    lags = np.arange(tau_max + 1)
    energy_lagged = tail_prefix - head_prefix
    difference = np.maximum(energy_lagged[:, :1] + energy_lagged - 2.0 * correlation, 0.0)
    cumulative = np.cumsum(difference[:, 1:], axis=1)
    cmnd = np.ones_like(difference)
    cmnd[:, 1:] = difference[:, 1:] * lags[1:] / np.maximum(cumulative, 1e-12)
    search = cmnd[:, tau_min : tau_max + 1]
    below = search < config.yin_threshold
    # First dip under the threshold, walked down to its local minimum; else the global minimum.
    first = np.where(below.any(axis=1), below.argmax(axis=1), search.argmin(axis=1))
    # Walk down to the local minimum: the first lag at or after ``first`` whose next
    # value does not fall (vectorised; the same answer as stepping one lag at a time).
    stops = np.concatenate([search[:, 1:] >= search[:, :-1], np.ones((batch, 1), dtype=bool)], axis=1)
    stops &= np.arange(search.shape[1])[None, :] >= first[:, None]
    index = stops.argmax(axis=1)
    best = search[np.arange(batch), index]
    tau = (index + tau_min).astype(np.float64)
    # Parabolic interpolation between neighbours for sub-sample lag.
    left = cmnd[np.arange(batch), np.maximum(index + tau_min - 1, 1)]
    right = cmnd[np.arange(batch), np.minimum(index + tau_min + 1, tau_max)]
    denominator = left - 2 * best + right
    shift = np.where(
        np.abs(denominator) > 1e-12, 0.5 * (left - right) / np.where(np.abs(denominator) > 1e-12, denominator, 1.0), 0.0
    )
    tau = tau + np.clip(shift, -0.5, 0.5)
    voicing = np.clip(1.0 - best, 0.0, 1.0)
    silent = energy_lagged[:, 0] < 1e-8 * span
    voiced = (best < config.yin_threshold) & ~silent
    log_f0 = np.where(voiced, np.log(config.sample_rate_hz / tau), 0.0)
    return log_f0, np.where(silent, 0.0, voicing)


class StreamingResampler:
    """Client audio at any rate to the model's rate, chunk by chunk. soxr's stream
    resampler gives the same samples whatever the chunking (tested), so a session fed
    in pieces and the offline command fed whole see identical audio."""

    def __init__(self, in_rate_hz: int, out_rate_hz: int) -> None:
        import soxr

        self.in_rate_hz, self.out_rate_hz = in_rate_hz, out_rate_hz
        self._stream = None
        if in_rate_hz != out_rate_hz:
            self._stream = soxr.ResampleStream(in_rate_hz, out_rate_hz, 1, dtype="float32", quality="HQ")

    def push(self, samples: NDArray[np.floating], last: bool = False) -> Float32Array:
        samples = np.asarray(samples, dtype=np.float32)
        if self._stream is None:
            return samples.copy()
        return np.asarray(self._stream.resample_chunk(samples, last=last), dtype=np.float32)

    def finish(self) -> Float32Array:
        return self.push(np.zeros(0, dtype=np.float32), last=True)
