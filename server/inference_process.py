"""The inference scheduler with its runner in a child process.

Why: in one process the model work and the event loop's socket work (JSON frames,
WebSocket messages) share one interpreter lock, so on two cores they take turns; in a
child process the passes get a core of their own (``gesturestream bench --scenario
speech`` shows the difference, docs/BENCHMARKS.md).

The child (server/inference_child.py) loads the same model directory and word vectors,
owns every pipeline and runs ``models/speech/batch.BatchRunner`` passes, exactly as the worker
thread does (so a session's frames are the same in both). The two sides talk over one
socket pair, each write a pickled list of the typed messages of server/child_pipe.py
(parent -> child ``OpenSession``, ``ToSession``, ``CloseSession``: the pipe's end stops
the child; child -> parent ``ChildReady``, ``FramesMade``, ``SessionFailed``,
``ChildMetrics``), framed by the same code on both ends. Neither side uses a thread for
it. The parent's end lives on the event loop (``_ChildPipe``, an asyncio protocol):
writes never block the loop (what the kernel does not take waits in the transport's
buffer, bounded by the sessions' audio backlog limits) and reads arrive as loop
callbacks. The child reads everything waiting at the start of each round of passes.
(Threads did this before: the parent's sender and receiver threads took ~14 % of its
CPU at 100 sessions, measured per thread from /proc, the child's receiver ~5 %.)
A child starts in the background
(the server listens at once; messages of sessions that start before it is ready wait
for it). If the child dies, every session it held fails (the sessions end with an
error, as for a pipeline failure) and a new child starts for the sessions that follow.
``ShardedInferenceScheduler`` spreads the sessions over several such children
(``--inference-processes``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any, cast

from gesturestream.models.face.model import FaceModel
from gesturestream.models.speech.batch import (
    PipelineFailure,
    SessionInput,
)
from gesturestream.models.speech.onnx_model import OnnxGestureModel
from gesturestream.server.admission import InferenceLoad
from gesturestream.server.child_pipe import (
    BlockingEnd,
    ChildMetrics,
    ChildReady,
    CloseSession,
    FramesMade,
    FromChild,
    OpenSession,
    RecordReader,
    SessionFailed,
    ToChild,
    ToSession,
    encode,
)
from gesturestream.server.inference import OneWorkerLoad, SpeechWork
from gesturestream.server.inference_child import child_main

log = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0


class _ChildPipe(asyncio.Protocol):
    """The parent's end of one child's pipe, on the event loop (server/child_pipe.py's
    framing)."""

    def __init__(self, on_message: Callable[[list[FromChild]], None], on_lost: Callable[[_ChildPipe], None]) -> None:
        self._on_message = on_message
        self._on_lost = on_lost
        self._reader = RecordReader()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # uvloop's is not a subclass

    def data_received(self, data: bytes) -> None:
        for batch in self._reader.feed(data):
            try:
                self._on_message(batch)
            except Exception:  # a bug in handling one message: log it, keep the pipe
                log.exception("handling a message from the inference process failed")

    def connection_lost(self, exc: Exception | None) -> None:
        self._on_lost(self)

    def send(self, messages: list[ToChild]) -> None:
        """Written at once as far as the kernel takes it; the rest waits in the
        transport (flow control is not needed: what can wait is bounded per session)."""
        assert self.transport is not None
        self.transport.write(encode(messages))


class ProcessInferenceScheduler(OneWorkerLoad):
    """The scheduler interface of ``InferenceScheduler``, the runner in a child process."""

    def __init__(
        self, model: OnnxGestureModel, max_batch: int, metrics: Any, pass_interval_s: float = 0.0, face: FaceModel | None = None
    ) -> None:
        self.model = model
        self.face = face  # the child loads its own copy from face.directory
        self.max_batch = max_batch
        self.pass_interval_s = pass_interval_s
        self.metrics = metrics
        self._work: dict[str, SpeechWork] = {}
        # What the loop sent this loop iteration: written to the child once, at the
        # iteration's end (one write per iteration, not one per audio chunk); kept
        # while no child is up.
        self._pending: list[ToChild] = []
        self._flush_scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._process: Any = None
        self._pipe: _ChildPipe | None = None  # the child's pipe, once it is up
        self._socket: socket.socket | None = None  # the pipe's socket, for stop() from any thread
        self._attaching: set[asyncio.Task[None]] = set()
        self._running = False
        self.child_sessions = 0  # sessions the child holds, as it last said (every 0.5 s)
        self.load = InferenceLoad()  # how busy the child is, as it said
        self.registered_total = 0  # sessions ever given to this scheduler
        self._spawner: threading.Thread | None = None
        # Set once this scheduler's first child is up or has failed; a shard's first child
        # waits for the shard before it (``start_after``): children that import librosa
        # at the same moment on a fresh install can corrupt numba's cache
        # (models/speech/audio_features.warm_librosa_cache).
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
        """Spawner thread: start a child and wait for it to load; the loop takes its pipe."""
        context = multiprocessing.get_context("spawn")  # no fork of a process with threads
        parent_socket, child_socket = socket.socketpair()
        parent_end = BlockingEnd(parent_socket)
        process = context.Process(
            target=child_main,
            args=(
                child_socket,  # the spawn hands the child a duplicate of the descriptor
                str(self.model.directory),
                self.max_batch,
                self.pass_interval_s,
                os.getpid(),
                None if self.face is None else str(self.face.directory),
            ),
            name="gesturestream-inference",
            daemon=True,
        )
        process.start()
        child_socket.close()
        deadline = time.monotonic() + START_TIMEOUT_S
        ready = False
        while self._running and process.is_alive() and time.monotonic() < deadline:
            if parent_end.poll(0.05):
                try:
                    ready = parent_end.recv() == [ChildReady()]
                except (EOFError, OSError):  # it died while loading: as a failed start
                    ready = False
                break
        if ready and self._running and self._loop is not None:
            pipe_socket = parent_socket  # read exactly to ChildReady's end: the loop takes it from here
            pipe_socket.setblocking(False)
            try:
                self._loop.call_soon_threadsafe(self._begin_attach, process, pipe_socket)
                return
            except RuntimeError:  # the loop is closed: as a failed start
                pipe_socket.close()
        else:
            parent_end.close()
        self._discard(process)
        if self._running and self._loop is not None:
            log.error("the inference process did not start; speech sessions fail")
            self._loop.call_soon_threadsafe(self._fail_all, "inference process did not start", True)

    @staticmethod
    def _discard(process: Any) -> None:
        process.kill()
        process.join(5.0)
        process.close()  # its sentinel descriptor too

    def _begin_attach(self, process: Any, pipe_socket: socket.socket) -> None:
        task = asyncio.get_running_loop().create_task(self._attach(process, pipe_socket))
        self._attaching.add(task)  # the loop keeps only a weak reference to a task
        task.add_done_callback(self._attaching.discard)

    async def _attach(self, process: Any, pipe_socket: socket.socket) -> None:
        """Loop thread: the ready child's pipe becomes an asyncio transport; what waited
        for it goes out."""
        assert self._loop is not None
        if self._running:
            try:
                _, pipe = await self._loop.connect_accepted_socket(
                    lambda: _ChildPipe(self._dispatch, self._child_died), pipe_socket
                )
            except OSError:
                log.exception("the inference process's pipe could not join the event loop")
            else:
                if self._running:
                    previous, self._process = self._process, process
                    if previous is not None and not previous.is_alive():  # a child that died
                        previous.close()
                    self._pipe, self._socket = pipe, pipe_socket
                    self._flush()
                    return
                if pipe.transport is not None:
                    pipe.transport.abort()
        pipe_socket.close()
        self._discard(process)
        if self._running:
            log.error("the inference process did not start; speech sessions fail")
            self._fail_all("inference process did not start", True)

    def stop(self) -> None:
        """From the loop thread or any other: the pipe's end stops the child."""
        self._running = False
        if self._spawner is not None:
            self._spawner.join(timeout=5.0)
        if self._socket is not None:
            with contextlib.suppress(OSError):
                self._socket.shutdown(socket.SHUT_RDWR)  # the child reads EOF and returns
        if self._process is not None:
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(timeout=5.0)
            with contextlib.suppress(ValueError):  # still running after all: left to the OS
                self._process.close()  # its sentinel descriptor too
        pipe, self._pipe, self._socket = self._pipe, None, None
        if pipe is not None and pipe.transport is not None and self._loop is not None:
            try:
                on_loop = asyncio.get_running_loop() is self._loop
            except RuntimeError:
                on_loop = False
            if on_loop:
                pipe.transport.abort()
            elif not self._loop.is_closed():
                self._loop.call_soon_threadsafe(pipe.transport.abort)

    def _fail_all(self, reason: str, broken: bool = False, code: str = "internal_error") -> None:
        """Every session held fails (it ends with ``code``); ``broken``: so do later ones."""
        self._broken = self._broken or broken
        held, self._work = self._work, {}
        for work in held.values():
            work.on_failed(PipelineFailure(code, reason))

    # ------------------------------------------------------------ loop side

    def register(self, session_id: str, work: SpeechWork) -> None:
        work.session_id = session_id
        self.registered_total += 1
        if self._broken:
            if self._loop is not None:
                self._loop.call_soon(work.on_failed, PipelineFailure("internal_error", "inference process did not start"))
            return
        self._work[session_id] = work
        self._send(OpenSession(session_id, work.options))
        while work.inbox:  # input that came before the session was registered
            self.submit(work, work.next_input())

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
        return "ready" if self._pipe is not None else "starting"

    @property
    def worker_pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    def submit(self, work: SpeechWork, item: SessionInput) -> None:
        session_id = work.session_id
        if not session_id:  # not registered yet: held until it is
            work.queue(item)
            return
        if session_id not in self._work:
            return  # ended or failed: nothing more goes to the child
        work.sent(item)
        self._send(ToSession(session_id, item))

    def _send(self, message: ToChild) -> None:
        """Loop thread only: written to the child at this iteration's end."""
        self._pending.append(message)
        if not self._flush_scheduled and self._loop is not None:
            self._flush_scheduled = True
            self._loop.call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_scheduled = False
        if self._pending and self._pipe is not None:
            self._pipe.send(self._pending)
            self._pending = []

    def _dispatch(self, batch: list[FromChild]) -> None:
        for message in batch:
            match message:
                case FramesMade(session_id=session_id, frames=frames, drained_samples=drained, late_words=late_words):
                    work = self._work.get(session_id)
                    if work is not None:
                        work.taken_by_child(drained)
                        work.late_words = late_words
                        work.on_frames(frames)
                case SessionFailed(session_id=session_id, code=code, message=text):
                    failed = self._work.pop(session_id, None)
                    if failed is not None:
                        failed.on_failed(PipelineFailure(code, text))
                case ChildMetrics(samples=samples, sessions=sessions, clock_s=clock_s, busy_s=busy_s, audio_s=audio_s):
                    self.child_sessions = sessions
                    self.load.add(clock_s, busy_s, audio_s, sessions)
                    for name, values in samples.items():
                        reservoir = getattr(self.metrics, name)
                        for value in values:
                            reservoir.add(value)

    def _child_died(self, pipe: _ChildPipe) -> None:
        if pipe is not self._pipe or not self._running:
            return
        held = len(self._work)
        log.error("the inference worker process exited; its %d session(s) end (inference_restarted), a new one starts", held)
        self._fail_all("the inference worker died; a new one starts: start a new session", code="inference_restarted")
        self._pending = []
        self._pipe, self._socket = None, None
        self._start_child()


class ShardedInferenceScheduler:
    """Several inference processes, each a ``ProcessInferenceScheduler`` with its own
    sessions: a new session goes to the process holding the fewest. A session's frames
    do not depend on which process runs it or on its company (batched calls are
    row-wise). More processes use more cores; each holds its own copy of the model."""

    def __init__(
        self,
        model: OnnxGestureModel,
        max_batch: int,
        metrics: Any,
        processes: int,
        pass_interval_s: float = 0.0,
        face: FaceModel | None = None,
    ) -> None:
        if processes < 1:
            raise ValueError("processes must be >= 1")
        self.model = model
        self.face = face
        self.shards = [ProcessInferenceScheduler(model, max_batch, metrics, pass_interval_s, face) for _ in range(processes)]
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

    def expected_load(self, sessions: int) -> float | None:
        """Sessions spread evenly (each new one goes to the shard holding the fewest), at
        the dearest cost any shard measured."""
        cost = self.session_share
        return None if cost is None else -(-sessions // len(self.shards)) * cost

    @property
    def load_share(self) -> float | None:
        shares = [share for shard in self.shards if (share := shard.load_share) is not None]
        return max(shares, default=None)

    @property
    def session_share(self) -> float | None:
        costs = [cost for shard in self.shards if (cost := shard.session_share) is not None]
        return max(costs, default=None)

    @property
    def trusted_sessions(self) -> int:
        return sum(shard.trusted_sessions for shard in self.shards)

    @property
    def child_sessions(self) -> int:
        return sum(shard.child_sessions for shard in self.shards)
