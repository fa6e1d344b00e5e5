"""The inference child process (server/inference_process.py starts it): the model loaded
once, and a loop that takes everything waiting on the pipe (server/child_pipe.py), runs
rounds of batched passes (``models/speech/batch.BatchRunner``) while there is work, and sends
back frames, failures and metrics. The pipe's end (EOF) stops it; so does its parent's
death."""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from pathlib import Path

from gesturestream.models.face.model import FaceModel
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.speech.batch import BatchRunner, BatchSession, CollectedMetrics, PassSpacing
from gesturestream.models.speech.onnx_model import OnnxGestureModel
from gesturestream.server.child_pipe import (
    BlockingEnd,
    ChildMetrics,
    ChildReady,
    CloseSession,
    FramesMade,
    FromChild,
    OpenSession,
    ToChild,
    ToSession,
    failure_message,
)
from gesturestream.server.gc_tuning import settle_after_start

log = logging.getLogger(__name__)

METRICS_EVERY_S = 0.5


def child_main(
    connection: socket.socket,
    model_dir: str,
    max_batch: int,
    pass_interval_s: float = 0.0,
    parent_pid: int | None = None,
    face_dir: str | None = None,
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the group; the parent decides
    die_with_parent(parent_pid)
    _ChildLoop(BlockingEnd(connection), model_dir, max_batch, pass_interval_s, face_dir).serve()


def die_with_parent(parent_pid: int | None, every_s: float = 0.5) -> None:
    """End this child when the server dies, even a SIGKILLed one: the pipe's EOF stops a
    serving child, but one still loading the model reads no pipe (seen: a child alive a
    minute or two after its parent, reparented to pid 1). A daemon thread checks the
    parent every ``every_s``. (Linux's parent-death signal would follow the spawner
    *thread* that started the child, which ends once the child is ready.)"""
    if parent_pid is None:
        return

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(every_s)
        os._exit(0)

    threading.Thread(target=watch, name="gesturestream-parent-watch", daemon=True).start()


class _ChildLoop:
    """The child's side: the model loaded once, and a loop that takes everything waiting
    on the pipe, runs rounds of batched passes while there is work, and sends back
    frames, failures and metrics. The pipe's end (EOF) stops it."""

    def __init__(
        self, connection: BlockingEnd, model_dir: str, max_batch: int, pass_interval_s: float = 0.0, face_dir: str | None = None
    ) -> None:
        from gesturestream.models.speech.word_vectors import WordVectors

        self.connection = connection
        model = OnnxGestureModel.load(Path(model_dir))
        model.warm_up()
        vectors = WordVectors.load()
        face = None if face_dir is None else FaceModel.load(Path(face_dir))
        # What loading made lives for good: full collections while serving skip it (measured
        # at 100 sessions: a full collection in a pass 25-30 ms -> 0.2 ms); server/gc_tuning.py.
        settle_after_start()
        self.metrics = CollectedMetrics()
        self.outgoing: list[FromChild] = []
        self.runner = BatchRunner(model, vectors, max_batch, self.metrics, self._deliver, self._fail, face)
        self.spacing = PassSpacing(pass_interval_s)

    def _deliver(self, session_id: str, work: BatchSession, frames: list[MotionFrame]) -> None:
        assert work.pipeline is not None
        self.outgoing.append(FramesMade(session_id, frames, work.pipeline.input_samples, work.pipeline.late_words))

    def _fail(self, session_id: str, work: BatchSession, error: BaseException) -> None:
        self.outgoing.append(failure_message(session_id, error))

    def _apply(self, message: ToChild) -> None:
        match message:
            case ToSession(session_id=session_id, item=item):
                if (work := self.runner.get(session_id)) is not None:
                    work.queue(item)
            case OpenSession(session_id=session_id, options=options):
                self.runner.add(session_id, BatchSession(options))
            case CloseSession(session_id=session_id):
                self.runner.remove(session_id)

    def serve(self) -> None:
        self.connection.send([ChildReady()])
        last_metrics = time.monotonic()
        busy_s = 0.0  # wall time of rounds, for admission (server/admission.InferenceLoad)
        self.outgoing.append(ChildMetrics({}, 0, last_metrics, busy_s, self.runner.audio_s_total))
        try:
            while True:
                self.connection.poll(METRICS_EVERY_S)  # input, the pipe's end, or time for metrics
                self.spacing.wait_turn()  # what arrives meanwhile joins this round's passes
                round_began = time.monotonic()
                while self.connection.poll():  # everything waiting, without blocking
                    for message in self.connection.recv():
                        self._apply(message)
                more = True
                while more:  # each pass's frames go back at once (a backlog takes several passes)
                    try:
                        more = self.runner.run_pass()
                    except Exception:  # a bug: log it, keep serving the other sessions
                        log.exception("inference pass failed")
                        more = False
                    now = time.monotonic()
                    if now - last_metrics >= METRICS_EVERY_S:
                        runner, busy_now = self.runner, busy_s + now - round_began
                        report = ChildMetrics(self.metrics.take(), runner.sessions, now, busy_now, runner.audio_s_total)
                        self.outgoing.append(report)
                        last_metrics = now
                    if self.outgoing:
                        batch, self.outgoing[:] = list(self.outgoing), []
                        self.connection.send(batch)
                busy_s += time.monotonic() - round_began
        except (EOFError, OSError):  # the parent closed its end (or is gone): stop
            return
