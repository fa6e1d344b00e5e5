"""Many speech sessions' model work, batched: the model-level API that the server's
scheduler (server/inference.py, server/inference_process.py) and offline ``gesturestream
generate`` both drive. No threads, no loop, no sockets.

A ``BatchRunner`` owns one ``SpeechPipeline`` per session (``BatchSession``) and
repeats passes until no session has work: a pass drains every session's inbox of typed
inputs (``PcmChunk``, ``AudioChunk``, ``WordsUpdate``, ``StyleChange``,
``EndOfInput``), then runs the pipeline's phases in order (models/speech/pipeline_phases.py:
features, encoder blocks, one decoder step, keyframes to frames, faces), each phase for
every session that has a row in one call (the model calls at most ``max_batch`` rows
each; the encoder in rounds, one block of each session per call, since a block needs
the state the one before left), and delivers each session's new frames. A pass visits
only the sessions with input or work left. A session whose step raises fails alone
(``fail``); a batched call that raises is retried one session at a time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.model import FaceModel
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.speech.onnx_model import OnnxGestureModel
from gesturestream.models.speech.pipeline import SpeechPipeline
from gesturestream.models.speech.pipeline_phases import PHASES, Phase
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.models.speech.words import TimedWord

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineOptions:
    """What a session's pipeline is built from (sent to a worker process as is)."""

    speaker: int | None
    seed: int
    gain: float
    input_rate_hz: int
    words_wait_s: float
    audio_format: str = "pcm_s16le"  # of PcmChunk input (start.audio_format): the client's bytes as they came
    face: bool = False  # the face's curves on every frame (the runner's face model)


def decode_pcm(data: bytes, audio_format: str) -> NDArray[np.float32]:
    """Client PCM bytes (already checked by the protocol) to float samples in [-1, 1]."""
    if audio_format == "f32le":  # overshoot up to the protocol's bound is clipped
        return np.clip(np.frombuffer(data, dtype="<f4"), -1.0, 1.0).astype(np.float32)
    return np.frombuffer(data, dtype="<i2").astype(np.float32) / 32768.0


# ------------------------------------------------------------------ a session's inputs


@dataclass(frozen=True)
class PcmChunk:
    """Client PCM bytes as they came (decoded in the runner, off the event loop, and
    cheap to pickle); ``samples`` at the session's input rate."""

    data: bytes
    samples: int


@dataclass(frozen=True)
class AudioChunk:
    """Float samples in [-1, 1] at the session's input rate (offline generation)."""

    audio: NDArray[np.float32]

    @property
    def samples(self) -> int:
        return int(self.audio.size)


@dataclass(frozen=True)
class WordsUpdate:
    words: tuple[TimedWord, ...]
    samples: int = 0


@dataclass(frozen=True)
class StyleChange:
    speaker: int | None
    gain: float | None
    samples: int = 0


@dataclass(frozen=True)
class EndOfInput:
    samples: int = 0


SessionInput = PcmChunk | AudioChunk | WordsUpdate | StyleChange | EndOfInput


@dataclass
class BatchSession:
    """One session's side of a ``BatchRunner``."""

    options: PipelineOptions
    inbox: deque[SessionInput] = field(default_factory=deque)
    queued_samples: int = 0  # input samples handed in, not yet in the pipeline (``queue`` / ``next_input``)
    failed: BaseException | None = None  # set by the runner that owns the session (``BatchRunner._fail``)
    late_words: int = 0  # the pipeline's count, as last delivered with frames
    pipeline: SpeechPipeline | None = None  # made by the runner that owns the session
    # Work appears only with new input or after work done: a pass visits a session
    # only then (100 idle visits per pass cost more than the work itself).
    may_have_work: bool = True

    def queue(self, item: SessionInput) -> None:
        """Input for the runner (any thread; the runner pops from the other end)."""
        self.queued_samples += item.samples
        self.inbox.append(item)

    def next_input(self) -> SessionInput:
        """The oldest input queued, out of the queue."""
        item = self.inbox.popleft()
        self.queued_samples -= item.samples
        return item


class PipelineFailure(RuntimeError):
    """A session's pipeline failed: the error code for its client and a description."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class BatchMetrics(Protocol):
    encoder_seconds: Any
    encoder_batch: Any
    decoder_seconds: Any
    decoder_batch: Any
    inference_pass_seconds: Any


class _Samples:
    def __init__(self) -> None:
        self.values: list[float] = []

    def add(self, value: float) -> None:
        self.values.append(value)


class CollectedMetrics:
    """``BatchMetrics`` as plain lists (the inference child ships them to the parent's
    reservoirs; offline generation reads them)."""

    NAMES = ("encoder_seconds", "encoder_batch", "decoder_seconds", "decoder_batch", "inference_pass_seconds")

    def __init__(self) -> None:
        self.encoder_seconds, self.encoder_batch = _Samples(), _Samples()
        self.decoder_seconds, self.decoder_batch = _Samples(), _Samples()
        self.inference_pass_seconds = _Samples()

    def take(self) -> dict[str, list[float]]:
        taken = {}
        for name in self.NAMES:
            samples = getattr(self, name)
            taken[name], samples.values = samples.values, []
        return taken


# A pass takes at most this much of a session's waiting audio. A server that fell behind
# used to take its whole backlog in one pass, and a pass over 2.5 s of 150 sessions' audio
# cost 1.5x per second of audio what passes of 0.5 s did (its windows and features
# outgrow the caches: 0.72 % of a core per session against 0.47, measured in process),
# so it fell further behind; bounded, the passes stay cheap and frames come back sooner.
MAX_AUDIO_PER_PASS_S = 0.25


class PassSpacing:
    """Rounds of passes at most every ``interval_s``: what arrives meanwhile joins the
    next round, so the model calls batch more sessions. A pass per client chunk made
    calls of one or two sessions whose fixed costs dominated (measured in process,
    100 staggered sessions: 121 % of a core with a pass per arrival, 66 % with passes
    5 ms apart, 48 % 20 ms apart; docs/BENCHMARKS.md). Costs up to ``interval_s`` of
    latency, which the realtime compute margin covers."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last = -float("inf")

    def wait_turn(self) -> None:
        """Sleep until ``interval_s`` after the last round began; this round begins now."""
        delay = self._last + self.interval_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._last = time.monotonic()


class BatchRunner:
    """The passes, with no threads and no loop: ``deliver(session_id, work, frames)``
    and ``fail(session_id, work, error)`` say where results go."""

    def __init__(
        self,
        model: OnnxGestureModel,
        word_vectors: WordVectors,
        max_batch: int,
        metrics: BatchMetrics,
        deliver: Callable[[str, BatchSession, list[MotionFrame]], None],
        fail: Callable[[str, BatchSession, BaseException], None],
        face: FaceModel | None = None,
    ) -> None:
        self.model = model
        self.face = face  # shared by the sessions whose options ask for a face
        self.word_vectors = word_vectors
        self.max_batch = max_batch
        self.metrics = metrics
        self._deliver = deliver
        self._on_fail = fail
        # The model phases' timings and batch sizes (the other phases are not timed).
        self._phase_metrics = {
            "encoder": (metrics.encoder_seconds, metrics.encoder_batch),
            "decoder": (metrics.decoder_seconds, metrics.decoder_batch),
        }
        self._work: dict[str, BatchSession] = {}
        self._lock = threading.Lock()  # guards _work between a loop thread and the passes
        # Seconds of session audio the passes have taken in: the unit a real-time session's
        # cost is measured in (it sends one a second; server/admission.InferenceLoad).
        self.audio_s_total = 0.0

    def add(self, session_id: str, work: BatchSession) -> None:
        o = work.options
        if o.face and self.face is None:
            raise ValueError("a session asked for a face from a runner without a face model")
        work.pipeline = SpeechPipeline(
            self.model,
            self.word_vectors,
            speaker=o.speaker,
            seed=o.seed,
            gain=o.gain,
            input_rate_hz=o.input_rate_hz,
            words_wait_s=o.words_wait_s,
            face=self.face if o.face else None,
            batched_features=True,  # features for every session at once, per pass
        )
        with self._lock:
            self._work[session_id] = work

    def get(self, session_id: str) -> BatchSession | None:
        with self._lock:
            return self._work.get(session_id)

    def remove(self, session_id: str) -> None:
        with self._lock:
            self._work.pop(session_id, None)

    @property
    def sessions(self) -> int:
        with self._lock:
            return len(self._work)

    def _fail(self, session_id: str, work: BatchSession, error: BaseException) -> None:
        log.error("session %s: pipeline failed", session_id, exc_info=error)
        work.failed = error
        self.remove(session_id)
        self._on_fail(session_id, work, error)

    def _drain(self, work: BatchSession) -> None:
        """The session's input, in order, up to ``MAX_AUDIO_PER_PASS_S`` of audio; the
        rest waits for the next pass (``_pass`` visits sessions whose inbox is not empty).
        Counts the audio taken in ``audio_s_total``."""
        pipeline = work.pipeline
        assert pipeline is not None
        budget = MAX_AUDIO_PER_PASS_S * work.options.input_rate_hz  # input samples
        while work.inbox and budget > 0:
            item = work.next_input()
            budget -= item.samples
            self.audio_s_total += item.samples / work.options.input_rate_hz
            match item:
                case PcmChunk(data=data):
                    pipeline.push_audio(decode_pcm(data, work.options.audio_format))
                case AudioChunk(audio=audio):
                    pipeline.push_audio(audio)
                case WordsUpdate(words=words):
                    pipeline.push_words(words)
                case StyleChange(speaker=speaker, gain=gain):
                    pipeline.set_style(speaker=speaker, gain=gain)
                case EndOfInput():
                    pipeline.finish()

    def run_pass(self) -> bool:
        """One pass; True if it did model work or left input waiting (another pass may
        find more)."""
        began = time.perf_counter()
        did_work = self._pass()
        if did_work:
            self.metrics.inference_pass_seconds.add(time.perf_counter() - began)
        return did_work

    def _pass(self) -> bool:
        """Every step of one session is guarded: a session whose input or numbers make
        its step raise fails alone (it ends with ``internal_error``); the rest of the
        batch goes on. A batched call that raises is retried one session at a time, so
        only the session at fault fails."""
        with self._lock:
            sessions = [(i, w) for i, w in self._work.items() if w.inbox or w.may_have_work]
        for session_id, work in sessions:
            self._guarded(session_id, work, self._drain, work)
        busy: set[int] = set()  # sessions a model phase had a row of: they may have more
        for phase in PHASES:
            self._run_phase(phase, sessions, busy)
        for _, work in sessions:
            work.may_have_work = id(work) in busy
        with self._lock:
            held = set(self._work)  # a session removed meanwhile gets nothing more
        for session_id, work in self._live(sessions):
            if session_id not in held:
                continue
            assert work.pipeline is not None
            frames = self._guarded(session_id, work, work.pipeline.take_frames)
            if frames:
                self._deliver(session_id, work, frames)
        # Input left waiting (MAX_AUDIO_PER_PASS_S) is work for the next pass.
        return bool(busy) or any(work.inbox and work.failed is None for _, work in sessions)

    def _guarded(self, session_id: str, work: BatchSession, step: Callable[..., Any], *args: Any) -> Any:
        """``step(*args)`` for one session; if it raises, that session fails (None)."""
        try:
            return step(*args)
        except Exception as error:
            self._fail(session_id, work, error)
            return None

    def _live(self, sessions: list[tuple[str, BatchSession]]) -> list[tuple[str, BatchSession]]:
        return [(i, w) for i, w in sessions if w.failed is None and w.pipeline is not None]

    def _run_phase(self, phase: Phase[Any, Any], sessions: list[tuple[str, BatchSession]], busy: set[int]) -> None:
        """``phase`` for every session with a row, in calls of at most ``max_batch`` rows
        for a model phase; its rounds ask again only the sessions that had a row."""
        asking = self._live(sessions)
        for _ in range(phase.rounds):
            rows = []
            for session_id, work in asking:
                if (row := self._guarded(session_id, work, phase.take, work.pipeline)) is not None:
                    rows.append((session_id, work, row))
            if not rows:
                return
            size = self.max_batch if phase.model_call else len(rows)
            for start in range(0, len(rows), size):
                self._run_batch(phase, rows[start : start + size])
            if phase.model_call:
                busy |= {id(w) for _, w, _ in rows}
            asking = [(i, w) for i, w, _ in rows if w.failed is None]

    def _run_batch(self, phase: Phase[Any, Any], batch: list[tuple[str, BatchSession, Any]]) -> None:
        """One call of ``phase.compute``; each result to its session's ``accept``. A call
        that raises is retried one session at a time, so that only the session at fault
        fails."""
        began = time.perf_counter()
        try:
            results = phase.compute(self.model, [row for _, _, row in batch])
        except Exception as error:
            if len(batch) == 1:
                self._fail(batch[0][0], batch[0][1], error)
                return
            log.exception("batched %s failed; running its %d sessions one at a time", phase.name, len(batch))
            for one in batch:
                self._run_batch(phase, [one])
            return
        if (timing := self._phase_metrics.get(phase.name)) is not None:
            timing[0].add(time.perf_counter() - began)
            timing[1].add(len(batch))
        for (session_id, work, _), result in zip(batch, results, strict=True):
            self._guarded(session_id, work, phase.accept, work.pipeline, result)
