"""The inference scheduler: every speech session's model work, batched, off the loop.

The event loop never runs the model. Sessions hand their typed inputs
(``models/speech/batch.SessionInput``) to their ``SpeechWork`` inbox (a deque: appends from the
loop, pops on the worker); a ``models/speech/batch.BatchRunner`` owns the pipelines and runs the
passes. Two schedulers drive the runner. ``InferenceScheduler``: one worker thread in
the server's process (simple; shares the interpreter lock with the event loop).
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
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from gesturestream.models.face.model import FaceModel
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.speech.batch import BatchMetrics, BatchRunner, BatchSession, PassSpacing, SessionInput
from gesturestream.models.speech.onnx_model import OnnxGestureModel
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.models.speech.words import TimedWord
from gesturestream.server.admission import InferenceLoad

log = logging.getLogger(__name__)

LOAD_READING_EVERY_S = 0.5  # how often a worker notes its busy time (admission.InferenceLoad)


def _no_frames(frames: list[MotionFrame]) -> None:
    pass


def _no_failure(error: BaseException) -> None:
    pass


@dataclass(kw_only=True)
class SpeechWork(BatchSession):
    """One session's side of the scheduler: the runner's session plus where its frames
    go on the loop thread."""

    on_frames: Callable[[list[MotionFrame]], None] = _no_frames  # called on the loop thread
    on_failed: Callable[[BaseException], None] = _no_failure  # called on the loop thread, once
    session_id: str = ""  # set at registration
    submitted_samples: int = 0  # input samples sent to an inference process since the start

    def sent(self, item: SessionInput) -> None:
        """``item`` went to the inference process: waiting there until it says it took it."""
        self.queued_samples += item.samples
        self.submitted_samples += item.samples

    def taken_by_child(self, drained_samples: int) -> None:
        """The inference process took ``drained_samples`` of the input since the start."""
        self.queued_samples = self.submitted_samples - drained_samples


class Scheduler(Protocol):
    """What the server and its speech sessions need of a scheduler (the thread one, the
    process one and the sharded processes all provide it)."""

    model: OnnxGestureModel
    face: FaceModel | None  # sessions whose options ask for it get a face

    def start(self) -> None: ...
    def stop(self) -> None: ...

    @property
    def state(self) -> str: ...

    def register(self, session_id: str, work: SpeechWork) -> None: ...
    def unregister(self, session_id: str) -> None: ...
    def submit(self, work: SpeechWork, item: SessionInput) -> None: ...

    @property
    def sessions(self) -> int: ...

    def expected_load(self, sessions: int) -> float | None:
        """The share of a worker's time ``sessions`` speech sessions would take, by what
        sessions cost now; None before anything was measured."""
        ...

    @property
    def load_share(self) -> float | None:
        """The busiest worker's share of its time in passes, over the last seconds."""
        ...

    @property
    def session_share(self) -> float | None:
        """What one speech session costs a worker now (the dearest worker's figure)."""
        ...

    @property
    def trusted_sessions(self) -> int:
        """How many sessions that cost may speak for (admission.InferenceLoad)."""
        ...


class OneWorkerLoad:
    """The scheduler's load members for a scheduler with one worker, from that
    worker's readings in ``self.load``."""

    load: InferenceLoad

    def expected_load(self, sessions: int) -> float | None:
        return self.load.expected_share(sessions)

    @property
    def load_share(self) -> float | None:
        return self.load.share

    @property
    def session_share(self) -> float | None:
        return self.load.per_session

    @property
    def trusted_sessions(self) -> int:
        return self.load.trusted_sessions


class InferenceScheduler(OneWorkerLoad):
    """The runner on one worker thread of the server's process."""

    def __init__(
        self,
        model: OnnxGestureModel,
        word_vectors: WordVectors,
        max_batch: int,
        metrics: BatchMetrics,
        pass_interval_s: float = 0.0,
        face: FaceModel | None = None,
    ) -> None:
        self.model = model
        self.face = face
        self.runner = BatchRunner(model, word_vectors, max_batch, metrics, self._deliver, self._failed, face)
        self._spacing = PassSpacing(pass_interval_s)
        self._wake = threading.Event()
        self._running = False
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.load = InferenceLoad()  # how busy the worker thread is (read by admission)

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

    def submit(self, work: SpeechWork, item: SessionInput) -> None:
        work.queue(item)
        self._wake.set()

    # ------------------------------------------------------------ worker side

    def _worker(self) -> None:
        busy_s = 0.0  # wall time of rounds, for admission (server/admission.InferenceLoad)
        last_reading = time.monotonic()
        self.load.add(last_reading, busy_s, self.runner.audio_s_total, 0)
        while self._running:
            # Woken by input, or every LOAD_READING_EVERY_S for a load reading.
            self._wake.wait(LOAD_READING_EVERY_S)
            self._spacing.wait_turn()
            self._wake.clear()
            round_began = time.monotonic()
            try:
                while self._running and self.runner.run_pass():
                    pass
            except Exception:  # a bug: log it, keep serving the other sessions
                log.exception("inference pass failed")
            now = time.monotonic()
            busy_s += now - round_began
            if now - last_reading >= LOAD_READING_EVERY_S:
                self.load.add(now, busy_s, self.runner.audio_s_total, self.runner.sessions)
                last_reading = now

    def _deliver(self, session_id: str, work: BatchSession, frames: list[MotionFrame]) -> None:
        assert isinstance(work, SpeechWork) and work.pipeline is not None
        work.late_words = work.pipeline.late_words  # an int, read on the loop thread
        if self._loop is not None:
            self._loop.call_soon_threadsafe(work.on_frames, frames)

    def _failed(self, session_id: str, work: BatchSession, error: BaseException) -> None:
        assert isinstance(work, SpeechWork)
        if self._loop is not None:
            self._loop.call_soon_threadsafe(work.on_failed, error)


def words_from_message(words: Any) -> list[TimedWord]:
    return [TimedWord(w.start_s, w.end_s, w.word) for w in words]
