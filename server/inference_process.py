"""The inference scheduler with its runner in a child process.

Why: in one process the model work and the event loop's socket work (JSON frames,
WebSocket messages) share one interpreter lock, so on two cores they take turns; in a
child process the passes get a core of their own (``gesturestream bench --scenario
speech`` shows the difference, docs/BENCHMARKS.md).

The child loads the same model directory and word vectors, owns every pipeline and runs
``models/batch.BatchRunner`` passes, exactly as the worker thread does (so a session's
frames are the same in both). The two sides talk over one duplex pipe, each write a
pickled list of the typed messages below (frozen dataclasses, read with ``match``):

- parent -> child: ``OpenSession``, ``ToSession`` (one ``SessionInput``),
  ``CloseSession``, ``StopChild``;
- child -> parent: ``ChildReady``, ``FramesMade`` (frames, samples the pipeline has
  taken in, late words), ``SessionFailed`` (an error code and a description),
  ``ChildMetrics`` (every 0.5 s).

Neither side blocks its work on the pipe: the parent's sends go through a sender
thread, and each side reads on a thread of its own. A child starts in the background
(the server listens at once; messages of sessions that start before it is ready wait
for it). If the child dies, every session it held fails (the sessions end with an
error, as for a pipeline failure) and a new child starts for the sessions that follow.
``ShardedInferenceScheduler`` spreads the sessions over several such children
(``--inference-processes``).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import multiprocessing
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from gesturestream.models.batch import (
    BatchRunner,
    BatchSession,
    CollectedMetrics,
    PassSpacing,
    PipelineFailure,
    PipelineOptions,
    SessionInput,
)
from gesturestream.models.motion import MotionFrame
from gesturestream.models.onnx_model import OnnxGestureModel
from gesturestream.server.inference import SpeechWork

log = logging.getLogger(__name__)

METRICS_EVERY_S = 0.5
START_TIMEOUT_S = 120.0


# ------------------------------------------------------------------ parent -> child


@dataclass(frozen=True)
class OpenSession:
    session_id: str
    options: PipelineOptions


@dataclass(frozen=True)
class ToSession:
    session_id: str
    item: SessionInput


@dataclass(frozen=True)
class CloseSession:
    session_id: str


@dataclass(frozen=True)
class StopChild:
    pass


ToChild = OpenSession | ToSession | CloseSession | StopChild


# ------------------------------------------------------------------ child -> parent


@dataclass(frozen=True)
class ChildReady:
    pass


@dataclass(frozen=True)
class FramesMade:
    session_id: str
    frames: list[MotionFrame]
    drained_samples: int  # input samples the pipeline has taken in, since the start
    late_words: int


@dataclass(frozen=True)
class SessionFailed:
    session_id: str
    code: str  # a protocol error code (protocol/errors.py)
    message: str


@dataclass(frozen=True)
class ChildMetrics:
    samples: dict[str, list[float]]  # BatchMetrics name -> values since the last report
    sessions: int  # sessions the child holds


FromChild = ChildReady | FramesMade | SessionFailed | ChildMetrics


def failure_message(session_id: str, error: BaseException) -> SessionFailed:
    """An error as it crosses the pipe: its code (``internal_error`` unless it is a
    ``PipelineFailure`` with one) and a one-line description."""
    if isinstance(error, PipelineFailure):
        return SessionFailed(session_id, error.code, error.message)
    return SessionFailed(session_id, "internal_error", f"{type(error).__name__}: {error}")


def _child_main(connection: Connection, model_dir: str, max_batch: int, pass_interval_s: float = 0.0) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the group; the parent decides
    _ChildLoop(connection, model_dir, max_batch, pass_interval_s).serve()


class _ChildLoop:
    """The child's side: the model loaded once, a thread that only receives (so the pipe
    never fills while a pass runs), and a loop that applies what came, runs batched
    passes while there is work, and sends back frames, failures and metrics."""

    def __init__(self, connection: Connection, model_dir: str, max_batch: int, pass_interval_s: float = 0.0) -> None:
        from gesturestream.models.word_vectors import WordVectors

        self.connection = connection
        model = OnnxGestureModel.load(Path(model_dir))
        model.warm_up()
        vectors = WordVectors.load()
        # What loading made lives for good: full collections while serving skip it (measured
        # at 100 sessions: a full collection in a pass 25-30 ms -> 0.2 ms).
        gc.freeze()
        self.metrics = CollectedMetrics()
        self.outgoing: list[FromChild] = []
        self.runner = BatchRunner(model, vectors, max_batch, self.metrics, self._deliver, self._fail)
        self.inbox: deque[list[ToChild]] = deque()
        self.wake = threading.Event()
        self.spacing = PassSpacing(pass_interval_s)
        self.alive = True

    def _deliver(self, session_id: str, work: BatchSession, frames: list[MotionFrame]) -> None:
        assert work.pipeline is not None
        self.outgoing.append(FramesMade(session_id, frames, work.pipeline.input_samples, work.pipeline.late_words))

    def _fail(self, session_id: str, work: BatchSession, error: BaseException) -> None:
        self.outgoing.append(failure_message(session_id, error))

    def _receive(self) -> None:
        try:
            while True:
                self.inbox.append(self.connection.recv())
                self.wake.set()
        except (EOFError, OSError):
            self.alive = False
            self.wake.set()

    def _apply(self, message: ToChild) -> bool:
        """One message from the parent; False: stop."""
        match message:
            case ToSession(session_id=session_id, item=item):
                if (work := self.runner.get(session_id)) is not None:
                    work.queued_samples += item.samples
                    work.inbox.append(item)
            case OpenSession(session_id=session_id, options=options):
                self.runner.add(session_id, BatchSession(options))
            case CloseSession(session_id=session_id):
                self.runner.remove(session_id)
            case StopChild():
                return False
        return True

    def serve(self) -> None:
        threading.Thread(target=self._receive, name="gesturestream-inference-receive", daemon=True).start()
        self.connection.send([ChildReady()])
        last_metrics = time.monotonic()
        while self.alive:
            self.wake.wait(METRICS_EVERY_S)
            self.spacing.wait_turn()  # what arrives meanwhile joins this round's passes
            self.wake.clear()
            while self.inbox:
                for message in self.inbox.popleft():
                    if not self._apply(message):
                        return
            try:
                while self.runner.run_pass():
                    pass
            except Exception:  # a bug: log it, keep serving the other sessions
                log.exception("inference pass failed")
            if time.monotonic() - last_metrics >= METRICS_EVERY_S:
                self.outgoing.append(ChildMetrics(self.metrics.take(), self.runner.sessions))
                last_metrics = time.monotonic()
            if self.outgoing:
                batch, self.outgoing[:] = list(self.outgoing), []
                try:
                    self.connection.send(batch)
                except (BrokenPipeError, OSError):
                    return


class ProcessInferenceScheduler:
    """The scheduler interface of ``InferenceScheduler``, the runner in a child process."""

    def __init__(self, model: OnnxGestureModel, max_batch: int, metrics: Any, pass_interval_s: float = 0.0) -> None:
        self.model = model
        self.max_batch = max_batch
        self.pass_interval_s = pass_interval_s
        self.metrics = metrics
        self._work: dict[str, SpeechWork] = {}
        self._outgoing: list[ToChild] = []  # for the sender thread, under the lock
        self._outgoing_lock = threading.Condition()
        # What the loop sent this loop iteration: handed to the sender thread once, at
        # the iteration's end (one wake-up per iteration, not one per audio chunk).
        self._pending: list[ToChild] = []
        self._flush_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._process: Any = None
        self._connection: Connection | None = None
        self._running = False
        self._threads: list[threading.Thread] = []
        self.child_sessions = 0  # sessions the child holds, as it last said (every 0.5 s)
        self.registered_total = 0  # sessions ever given to this scheduler
        self._spawner: threading.Thread | None = None
        # Set once this scheduler's first child is up or has failed; a shard's first child
        # waits for the shard before it (``start_after``): children that import librosa
        # at the same moment on a fresh install can corrupt numba's cache
        # (models/audio_features.warm_librosa_cache).
        self.first_start_done = threading.Event()
        self.start_after: threading.Event | None = None
        self._broken = False  # a child could not start: speech sessions fail at once

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._running = True
        self._start_child()

    def _start_child(self) -> None:
        """A child starts in the background (its imports and model load take a second or
        two): the server listens at once, and sessions that start meanwhile queue their
        messages for it; only their first frames wait."""
        self._spawner = threading.Thread(target=self._spawn, name="gesturestream-inference-start", daemon=True)
        self._spawner.start()

    def _spawn(self) -> None:
        try:
            if self.start_after is not None:
                self.start_after.wait(START_TIMEOUT_S)
            self._spawn_child()
        finally:
            self.first_start_done.set()

    def _spawn_child(self) -> None:
        context = multiprocessing.get_context("spawn")  # no fork of a process with threads
        parent_end, child_end = context.Pipe(duplex=True)
        process = context.Process(
            target=_child_main,
            args=(child_end, str(self.model.directory), self.max_batch, self.pass_interval_s),
            name="gesturestream-inference",
            daemon=True,
        )
        process.start()
        child_end.close()
        deadline = time.monotonic() + START_TIMEOUT_S
        ready = False
        while self._running and process.is_alive() and time.monotonic() < deadline:
            if parent_end.poll(0.05):
                ready = parent_end.recv() == [ChildReady()]
                break
        with self._outgoing_lock:
            if ready and self._running:
                previous, self._process, self._connection = self._process, process, parent_end
                if previous is not None and not previous.is_alive():  # a child that died
                    previous.close()
        if self._connection is not parent_end:
            process.kill()
            process.join(5.0)
            process.close()  # its sentinel descriptor too
            parent_end.close()
            if self._running and self._loop is not None:
                log.error("the inference process did not start; speech sessions fail")
                self._loop.call_soon_threadsafe(self._fail_all, "inference process did not start", True)
            return
        for target, name in ((self._receive, "receive"), (self._send_loop, "send")):
            thread = threading.Thread(target=target, args=(parent_end,), name=f"gesturestream-inference-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        self._running = False
        self._send(StopChild())
        self._flush()
        with self._outgoing_lock:
            self._outgoing_lock.notify_all()
        if self._spawner is not None:
            self._spawner.join(timeout=5.0)
        if self._process is not None:
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(timeout=5.0)
            with contextlib.suppress(ValueError):  # still running after all: left to the OS
                self._process.close()  # its sentinel descriptor too
        if self._connection is not None:
            self._connection.close()
        for thread in self._threads:
            thread.join(timeout=5.0)
        self._threads = []

    def _fail_all(self, reason: str, broken: bool = False) -> None:
        """Every session held fails (it ends with an error); ``broken``: so do later ones."""
        self._broken = self._broken or broken
        held, self._work = self._work, {}
        for work in held.values():
            work.failed = PipelineFailure("internal_error", reason)
            work.on_frames([])

    # ------------------------------------------------------------ loop side

    def register(self, session_id: str, work: SpeechWork) -> None:
        work.session_id = session_id
        self.registered_total += 1
        if self._broken:
            work.failed = PipelineFailure("internal_error", "inference process did not start")
            if self._loop is not None:
                self._loop.call_soon(work.on_frames, [])
            return
        self._work[session_id] = work
        self._send(OpenSession(session_id, work.options))
        while work.inbox:  # input that came before the session was registered
            item = work.inbox.popleft()
            work.queued_samples -= item.samples
            self.submit(work, item)

    def unregister(self, session_id: str) -> None:
        if self._work.pop(session_id, None) is not None:
            self._send(CloseSession(session_id))

    @property
    def sessions(self) -> int:
        return len(self._work)

    @property
    def state(self) -> str:
        """``starting`` until the child has loaded the model, then ``ready``; ``broken``
        if it could not start (speech sessions then fail at once)."""
        if self._broken:
            return "broken"
        return "ready" if self._connection is not None else "starting"

    @property
    def worker_pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    def submit(self, work: SpeechWork, item: SessionInput) -> None:
        session_id = work.session_id
        if not session_id:  # not registered yet: held until it is
            work.queued_samples += item.samples
            work.inbox.append(item)
            return
        if session_id not in self._work:
            return  # ended or failed: nothing more goes to the child
        work.queued_samples += item.samples
        work.submitted_samples += item.samples
        self._send(ToSession(session_id, item))

    def _send(self, message: ToChild) -> None:
        """Loop thread only: queued for the sender thread at this iteration's end."""
        self._pending.append(message)
        if not self._flush_scheduled and self._loop is not None:
            self._flush_scheduled = True
            self._loop.call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_scheduled = False
        if not self._pending:
            return
        with self._outgoing_lock:
            self._outgoing.extend(self._pending)
            self._outgoing_lock.notify()
        self._pending = []

    # ------------------------------------------------------------ threads

    def _send_loop(self, connection: Connection) -> None:
        while True:
            with self._outgoing_lock:
                while not self._outgoing and self._running and connection is self._connection:
                    self._outgoing_lock.wait()
                if connection is not self._connection:
                    return  # that child is gone: what waits is for the next one
                batch, self._outgoing = self._outgoing, []
            if batch:
                try:
                    connection.send(batch)
                except (BrokenPipeError, OSError):
                    return
            if not self._running or connection is not self._connection:
                return

    def _receive(self, connection: Connection) -> None:
        try:
            while True:
                batch = connection.recv()
                if self._loop is not None:
                    self._loop.call_soon_threadsafe(self._dispatch, batch)
        except (EOFError, OSError):
            pass
        if self._running and self._loop is not None:
            self._loop.call_soon_threadsafe(self._child_died, connection)

    def _dispatch(self, batch: list[FromChild]) -> None:
        for message in batch:
            match message:
                case FramesMade(session_id=session_id, frames=frames, drained_samples=drained, late_words=late_words):
                    work = self._work.get(session_id)
                    if work is not None:
                        work.queued_samples = work.submitted_samples - drained
                        work.late_words = late_words
                        work.on_frames(frames)
                case SessionFailed(session_id=session_id, code=code, message=text):
                    failed = self._work.pop(session_id, None)
                    if failed is not None:
                        failed.failed = PipelineFailure(code, text)
                        failed.on_frames([])
                case ChildMetrics(samples=samples, sessions=sessions):
                    self.child_sessions = sessions
                    for name, values in samples.items():
                        reservoir = getattr(self.metrics, name)
                        for value in values:
                            reservoir.add(value)

    def _child_died(self, connection: Connection) -> None:
        if connection is not self._connection or not self._running:
            return
        log.error("the inference worker process exited; its sessions fail, a new one starts")
        self._fail_all("inference worker process exited")
        self._pending = []
        with self._outgoing_lock:
            self._connection = None
            self._outgoing = []
            self._outgoing_lock.notify_all()
        self._start_child()


class ShardedInferenceScheduler:
    """Several inference processes, each a ``ProcessInferenceScheduler`` with its own
    sessions: a new session goes to the process holding the fewest. A session's frames
    do not depend on which process runs it or on its company (batched calls are
    row-wise). More processes use more cores; each holds its own copy of the model."""

    def __init__(
        self, model: OnnxGestureModel, max_batch: int, metrics: Any, processes: int, pass_interval_s: float = 0.0
    ) -> None:
        if processes < 1:
            raise ValueError("processes must be >= 1")
        self.model = model
        self.shards = [ProcessInferenceScheduler(model, max_batch, metrics, pass_interval_s) for _ in range(processes)]
        self._shard_of: dict[str, ProcessInferenceScheduler] = {}

    def start(self) -> None:
        for before, shard in zip([None, *self.shards], self.shards, strict=False):
            shard.start_after = before.first_start_done if before is not None else None
            shard.start()

    def stop(self) -> None:
        for shard in self.shards:
            shard.stop()

    @property
    def state(self) -> str:
        states = {shard.state for shard in self.shards}
        for state in ("broken", "starting"):
            if state in states:
                return state
        return "ready"

    def register(self, session_id: str, work: SpeechWork) -> None:
        shard = min(self.shards, key=lambda s: s.sessions)
        self._shard_of[session_id] = shard
        shard.register(session_id, work)

    def unregister(self, session_id: str) -> None:
        shard = self._shard_of.pop(session_id, None)
        if shard is not None:
            shard.unregister(session_id)

    def submit(self, work: SpeechWork, item: SessionInput) -> None:
        # Not registered yet: any shard holds it in the session's own inbox until it is.
        shard = self._shard_of.get(work.session_id) if work.session_id else self.shards[0]
        if shard is not None:
            shard.submit(work, item)

    @property
    def sessions(self) -> int:
        return sum(shard.sessions for shard in self.shards)

    @property
    def child_sessions(self) -> int:
        return sum(shard.child_sessions for shard in self.shards)
