"""The inference scheduler: every speech session's model work, batched, off the loop.

The event loop never runs the model. Sessions hand their input to their ``SpeechWork``
inbox (a deque: appends from the loop, pops on the worker). A ``BatchRunner`` owns the
pipelines and repeats passes until no session has work: a pass drains the inboxes
(feature extraction included), steps the encoder through the blocks ready in every
session (one block of each session per onnxruntime call, the state carried from block
to block; rounds until none is left), then one decoder step from each session that can
step into one call (at most ``max_batch`` sessions per call; the rest wait for the next
pass), and turns
the new keyframes of all of them into frames in one vectorised call
(``materialise_frames``). A pass visits only the sessions with input or work left.

Two schedulers drive the runner. ``InferenceScheduler``: one worker thread in the
server's process (simple; shares the interpreter lock with the event loop).
``server/inference_process.py``: the runner in a child process, so the model work and
the loop's socket work run on two cores. Both give a session exactly the same frames.

A session that ends is unregistered; a pass already holding it finishes that call and
drops the results, and nothing keeps a reference to it afterwards.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from models.onnx_model import OnnxGestureModel
from models.pipeline import MAX_ENCODER_BLOCKS, PipelineFrame, SpeechPipeline, materialise_frames
from models.word_vectors import WordVectors
from models.words import TimedWord

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineOptions:
    """What a session's pipeline is built from (sent to a worker process as is)."""

    speaker: int | None
    seed: int
    gain: float
    input_rate_hz: int
    words_wait_s: float
    audio_format: str = "pcm_s16le"  # of "pcm" input (start.audio_format): the client's bytes as they came


def decode_pcm(data: bytes, audio_format: str) -> np.ndarray:
    """Client PCM bytes (already checked by the protocol) to float samples in [-1, 1]."""
    if audio_format == "f32le":  # overshoot up to the protocol's bound is clipped
        return np.clip(np.frombuffer(data, dtype="<f4"), -1.0, 1.0).astype(np.float32)
    return np.frombuffer(data, dtype="<i2").astype(np.float32) / 32768.0


@dataclass
class SpeechWork:
    """One session's side of the scheduler."""

    options: PipelineOptions
    on_frames: Callable[[list[PipelineFrame]], None]  # called on the loop thread
    session_id: str = ""  # set at registration
    inbox: deque[tuple[str, Any, int]] = field(default_factory=deque)  # (kind, payload, samples)
    queued_samples: int = 0  # input samples handed in, not yet in the pipeline
    submitted_samples: int = 0  # input samples handed in since the start (process mode)
    failed: BaseException | None = None
    late_words: int = 0  # the pipeline's count, as last delivered with frames
    pipeline: SpeechPipeline | None = None  # made by the runner that owns the session
    # Work appears only with new input or after work done: a pass visits a session
    # only then (100 idle visits per pass cost more than the work itself).
    may_have_work: bool = True


class Scheduler(Protocol):
    """What the server and its speech sessions need of a scheduler (the thread one, the
    process one and the sharded processes all provide it)."""

    model: OnnxGestureModel

    def start(self) -> None: ...
    def stop(self) -> None: ...

    @property
    def state(self) -> str: ...

    def register(self, session_id: str, work: SpeechWork) -> None: ...
    def unregister(self, session_id: str) -> None: ...
    def submit(self, work: SpeechWork, kind: str, payload: Any = None, samples: int = 0) -> None: ...

    @property
    def sessions(self) -> int: ...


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


class BatchRunner:
    """The passes, with no threads and no loop: ``deliver(session_id, work, frames)``
    and ``fail(session_id, work, error)`` say where results go."""

    def __init__(
        self,
        model: OnnxGestureModel,
        word_vectors: WordVectors,
        max_batch: int,
        metrics: BatchMetrics,
        deliver: Callable[[str, SpeechWork, list[PipelineFrame]], None],
        fail: Callable[[str, SpeechWork, BaseException], None],
    ) -> None:
        self.model = model
        self.word_vectors = word_vectors
        self.max_batch = max_batch
        self.metrics = metrics
        self._deliver = deliver
        self._on_fail = fail
        self._work: dict[str, SpeechWork] = {}
        self._lock = threading.Lock()  # guards _work between a loop thread and the passes

    def add(self, session_id: str, work: SpeechWork) -> None:
        o = work.options
        work.pipeline = SpeechPipeline(
            self.model,
            self.word_vectors,
            speaker=o.speaker,
            seed=o.seed,
            gain=o.gain,
            input_rate_hz=o.input_rate_hz,
            words_wait_s=o.words_wait_s,
        )
        with self._lock:
            self._work[session_id] = work

    def get(self, session_id: str) -> SpeechWork | None:
        with self._lock:
            return self._work.get(session_id)

    def remove(self, session_id: str) -> None:
        with self._lock:
            self._work.pop(session_id, None)

    @property
    def sessions(self) -> int:
        with self._lock:
            return len(self._work)

    def _fail(self, session_id: str, work: SpeechWork, error: BaseException) -> None:
        log.error("session %s: pipeline failed", session_id, exc_info=error)
        work.failed = error
        self.remove(session_id)
        self._on_fail(session_id, work, error)

    @staticmethod
    def _drain(work: SpeechWork) -> None:
        pipeline = work.pipeline
        assert pipeline is not None
        while work.inbox:
            kind, payload, samples = work.inbox.popleft()
            if kind == "pcm":  # bytes: decoded here, off the loop (and cheap to pickle)
                pipeline.push_audio(decode_pcm(payload, work.options.audio_format))
                work.queued_samples -= samples
            elif kind == "audio":
                pipeline.push_audio(payload)
                work.queued_samples -= samples
            elif kind == "words":
                pipeline.push_words(payload)
            elif kind == "style":
                speaker, gain = payload
                pipeline.set_style(speaker=speaker, gain=gain)
            elif kind == "finish":
                pipeline.finish()

    def run_pass(self) -> bool:
        """One pass; True if it did model work (another pass may find more)."""
        began = time.perf_counter()
        did_work = self._pass()
        if did_work:
            self.metrics.inference_pass_seconds.add(time.perf_counter() - began)
        return did_work

    def _pass(self) -> bool:
        """Every step of one session is guarded: a session whose input or numbers make
        its step raise fails alone (it ends with ``internal_error``); the rest of the
        batch goes on. A batched model call that raises is retried one session at a
        time, so only the session at fault fails."""
        with self._lock:
            sessions = [(i, w) for i, w in self._work.items() if w.inbox or w.may_have_work]
        for session_id, work in sessions:
            self._guarded(session_id, work, self._drain, work)
        busy: set[int] = set()
        did_work = self._encode(sessions, busy)
        did_work = self._decode(sessions, busy) or did_work
        with self._lock:
            live = set(self._work)
        delivering = [(i, w) for i, w in sessions if i in live and w.failed is None and w.pipeline]
        try:  # every session's new keyframes framed in one vectorised call
            materialise_frames([w.pipeline for _, w in delivering if w.pipeline])
        except Exception:  # nothing was changed: take_frames below finds the session at fault
            log.exception("batched framing failed; framing one session at a time")
        for _, work in sessions:
            work.may_have_work = id(work) in busy
        for session_id, work in delivering:
            assert work.pipeline is not None
            frames = self._guarded(session_id, work, work.pipeline.take_frames)
            if frames:
                self._deliver(session_id, work, frames)
        return did_work

    def _guarded(self, session_id: str, work: SpeechWork, step: Callable[..., Any], *args: Any) -> Any:
        """``step(*args)`` for one session; if it raises, that session fails (None)."""
        try:
            return step(*args)
        except Exception as error:
            self._fail(session_id, work, error)
            return None

    def _live(self, sessions: list[tuple[str, SpeechWork]]) -> list[tuple[str, SpeechWork]]:
        return [(i, w) for i, w in sessions if w.failed is None and w.pipeline is not None]

    def _encode(self, sessions: list[tuple[str, SpeechWork]], busy: set[int]) -> bool:
        """Encoder: one block per session per call (each block needs the state the one
        before left), rounds until no session has a block ready."""
        encoding = self._live(sessions)
        did_work = False
        for _ in range(MAX_ENCODER_BLOCKS):
            blocks = []
            for session_id, work in encoding:
                assert work.pipeline is not None
                if (ready := self._guarded(session_id, work, work.pipeline.encoder_input)) is not None:
                    blocks.append((session_id, work, ready))
            if not blocks:
                break
            for start in range(0, len(blocks), self.max_batch):
                self._encode_batch(blocks[start : start + self.max_batch])
            busy |= {id(w) for _, w, _ in blocks}
            encoding = self._live([(i, w) for i, w, _ in blocks])
            did_work = True
        return did_work

    def _encode_batch(self, batch: list[tuple[str, SpeechWork, Any]]) -> None:
        def call(rows: list[tuple[str, SpeechWork, Any]]) -> tuple[Any, ...]:
            return self.model.encode(np.stack([b[0] for _, _, b in rows]), np.stack([b[1] for _, _, b in rows]))

        metrics = self.metrics
        self._run_batch(batch, call, "accept_encoded", metrics.encoder_seconds, metrics.encoder_batch, "encoder call")

    def _run_batch(
        self,
        batch: list[tuple[str, SpeechWork, Any]],
        call: Callable[[list[tuple[str, SpeechWork, Any]]], tuple[Any, ...]],
        accept: str,
        seconds: Any,
        sizes: Any,
        what: str,
    ) -> None:
        """One batched model call; its outputs row by row to each pipeline's ``accept``
        method. A call that raises is retried one session at a time, so that only the
        session at fault fails."""
        began = time.perf_counter()
        try:
            outputs = call(batch)
        except Exception as error:
            if len(batch) == 1:
                self._fail(batch[0][0], batch[0][1], error)
                return
            log.exception("batched %s failed; stepping its %d sessions one at a time", what, len(batch))
            for one in batch:
                self._run_batch([one], call, accept, seconds, sizes, what)
            return
        seconds.add(time.perf_counter() - began)
        sizes.add(len(batch))
        for (session_id, work, _), *row in zip(batch, *outputs, strict=True):
            assert work.pipeline is not None
            self._guarded(session_id, work, getattr(work.pipeline, accept), *row)

    def _decode(self, sessions: list[tuple[str, SpeechWork]], busy: set[int]) -> bool:
        """Decoder: one step of every session that can step, ``max_batch`` per call."""
        steps = []
        for session_id, work in self._live(sessions):
            assert work.pipeline is not None
            if (step := self._guarded(session_id, work, work.pipeline.decoder_input)) is not None:
                steps.append((session_id, work, step))
        for start in range(0, len(steps), self.max_batch):
            self._decode_batch(steps[start : start + self.max_batch])
        busy |= {id(w) for _, w, _ in steps}
        return bool(steps)

    def _decode_batch(self, batch: list[tuple[str, SpeechWork, Any]]) -> None:
        def call(rows: list[tuple[str, SpeechWork, Any]]) -> tuple[Any, ...]:
            return self.model.decode_steps(
                np.stack([s.previous_pose for _, _, s in rows]),
                np.stack([s.style for _, _, s in rows]),
                np.stack([s.memory for _, _, s in rows]),
                [s.state for _, _, s in rows],
            )

        metrics = self.metrics
        self._run_batch(batch, call, "accept_decoded", metrics.decoder_seconds, metrics.decoder_batch, "decoder step")


class InferenceScheduler:
    """The runner on one worker thread of the server's process."""

    def __init__(self, model: OnnxGestureModel, word_vectors: WordVectors, max_batch: int, metrics: BatchMetrics) -> None:
        self.model = model
        self.runner = BatchRunner(model, word_vectors, max_batch, metrics, self._deliver, self._failed)
        self._wake = threading.Event()
        self._running = False
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------ loop side

    @property
    def state(self) -> str:
        return "ready"  # the model loads before the server listens

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._running = True
        self._thread = threading.Thread(target=self._worker, name="gesturestream-inference", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running = False
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def register(self, session_id: str, work: SpeechWork) -> None:
        work.session_id = session_id
        self.runner.add(session_id, work)

    def unregister(self, session_id: str) -> None:
        self.runner.remove(session_id)

    @property
    def sessions(self) -> int:
        return self.runner.sessions

    def submit(self, work: SpeechWork, kind: str, payload: Any = None, samples: int = 0) -> None:
        work.queued_samples += samples
        work.inbox.append((kind, payload, samples))
        self._wake.set()

    # ------------------------------------------------------------ worker side

    def _worker(self) -> None:
        while self._running:
            self._wake.wait()
            self._wake.clear()
            try:
                while self._running and self.runner.run_pass():
                    pass
            except Exception:  # a bug: log it, keep serving the other sessions
                log.exception("inference pass failed")

    def _deliver(self, session_id: str, work: SpeechWork, frames: list[PipelineFrame]) -> None:
        assert work.pipeline is not None
        work.late_words = work.pipeline.late_words  # an int, read on the loop thread
        if self._loop is not None:
            self._loop.call_soon_threadsafe(work.on_frames, frames)

    def _failed(self, session_id: str, work: SpeechWork, error: BaseException) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(work.on_frames, [])


def words_from_message(words: Any) -> list[TimedWord]:
    return [TimedWord(w.start_s, w.end_s, w.word) for w in words]
