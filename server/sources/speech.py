"""The speech source (``start.source: "speech"``): streamed audio, ASR words and a
speaker through the speech model. It owns everything speech needs beyond a session:
the model and its inference scheduler (a child process by default, server/inference*.py),
admission by the inference's measured load, load shedding when the machine slows after
admission, and the inference's part of /healthz and /metrics. Sessions:
``speech_session.SpeechSession``.
"""

from __future__ import annotations

import asyncio
import logging

from gesturestream.models.face.model import FaceModel, load_face_model
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import Start
from gesturestream.server.admission import sessions_to_shed
from gesturestream.server.config import ServerConfig
from gesturestream.server.inference import InferenceScheduler, Scheduler
from gesturestream.server.inference_process import ProcessInferenceScheduler, ShardedInferenceScheduler
from gesturestream.server.metrics import Metrics
from gesturestream.server.sources.base import SourceContext
from gesturestream.server.sources.speech_session import SpeechSession, speech_sessions_on_worker

log = logging.getLogger(__name__)

SHED_CHECK_EVERY_S = 0.5  # as often as the inference reports its load
SHED_COOLDOWN_S = 2.0  # the load window: after shedding, the cost is measured afresh


def load_speech_model(config: ServerConfig) -> OnnxGestureModel | None:
    """The configured model, else the bundled default; None when speech is off or no
    model is bundled (clip sessions still work)."""
    if not config.speech:
        return None
    directory = config.model_dir or DEFAULT_MODEL_DIR
    if config.model_dir is None and not (directory / "encoder.onnx").exists():
        log.warning("no bundled speech model at %s: speech sessions are refused", directory)
        return None
    return OnnxGestureModel.load(directory)  # a configured but broken model is an error


def make_scheduler(model: OnnxGestureModel, config: ServerConfig, metrics: Metrics, face: FaceModel | None = None) -> Scheduler:
    """Where the model work runs (``config.inference``): child processes or a thread."""
    interval = config.inference_pass_interval_s
    if config.inference == "process" and config.inference_processes > 1:
        return ShardedInferenceScheduler(model, config.max_batch_sessions, metrics, config.inference_processes, interval, face)
    if config.inference == "process":
        # The child loads, warms and runs the model; this process only reads its metadata.
        return ProcessInferenceScheduler(model, config.max_batch_sessions, metrics, interval, face)
    model.warm_up()
    return InferenceScheduler(model, WordVectors.load(), config.max_batch_sessions, metrics, interval, face)


def load_session_face(config: ServerConfig) -> FaceModel | None:
    """The configured face model, else the bundled one; None with ``face`` off."""
    return load_face_model(config.face_model_dir) if config.face else None


class SpeechSource:
    """Streamed audio (and ASR words) through the speech model; ``model`` None: the
    configured or bundled one (none at all: speech sessions are refused)."""

    name = "speech"

    def __init__(self, config: ServerConfig, metrics: Metrics, model: OnnxGestureModel | None = None) -> None:
        self.model = model if model is not None else load_speech_model(config)
        face = None if self.model is None else load_session_face(config)
        self.scheduler: Scheduler | None = None if self.model is None else make_scheduler(self.model, config, metrics, face)
        self._ctx: SourceContext | None = None
        self._shedder: asyncio.Future[None] | None = None  # _shed_when_behind, with a model and a limit

    async def start(self, ctx: SourceContext) -> None:
        self._ctx = ctx
        config = ctx.config
        if self.scheduler is None:
            return
        ctx.metrics.before_render.append(self._refresh_gauges)
        self.scheduler.start()
        if config.max_inference_load is not None and config.shed_late_s is not None:
            self._shedder = asyncio.ensure_future(self._shed_when_behind(config.max_inference_load, config.shed_late_s))

    async def stop(self) -> None:
        if self._shedder is not None:
            self._shedder.cancel()
            await asyncio.gather(self._shedder, return_exceptions=True)
            self._shedder = None
        if self.scheduler is not None:
            self.scheduler.stop()

    def unavailable(self) -> PeerError | None:
        scheduler, ctx = self.scheduler, self._ctx
        if scheduler is None:
            return PeerError("source_unavailable", "this server runs without a speech model; use source 'clip'")
        assert ctx is not None
        limit = ctx.config.max_inference_load
        if limit is None:
            return None
        live = len(speech_sessions_on_worker(ctx.sessions.values()))
        if live == 0:  # a lone session is always taken (it would be as late alone either way)
            return None
        if live + 1 > scheduler.trusted_sessions:
            return PeerError(
                "server_busy",
                f"{live + 1} speech sessions are more than the inference's last load reading can speak for"
                f" ({scheduler.trusted_sessions}): try again in a second",
            )
        expected = scheduler.expected_load(live + 1)
        if expected is not None and expected > limit:
            share = scheduler.load_share
            busy = "" if share is None else f" (busy {share:.0%} of the time now)"
            return PeerError(
                "server_busy",
                f"inference would need {expected:.0%} of its time for {live + 1} speech sessions{busy},"
                f" over this server's limit of {limit:.0%}: try again later or another server",
            )
        return None

    def skeleton(self) -> Skeleton:
        assert self.scheduler is not None
        return self.scheduler.model.layout.skeleton

    def health(self) -> dict[str, object]:
        scheduler = self.scheduler
        if scheduler is None:
            return {"inference": "off"}
        share, cost = scheduler.load_share, scheduler.session_share
        # What admission judges by (server/admission.InferenceLoad).
        return {
            "inference": scheduler.state,
            "inference_busy_share": None if share is None else round(share, 4),
            "speech_session_share": None if cost is None else round(cost, 5),
        }

    def _refresh_gauges(self) -> None:
        assert self.scheduler is not None and self._ctx is not None
        self._ctx.metrics.inference_load_share = self.scheduler.load_share
        self._ctx.metrics.inference_session_share = self.scheduler.session_share

    def open(self, session_id: str, start: Start) -> SpeechSession:
        assert self.scheduler is not None and self._ctx is not None
        return SpeechSession(session_id, start, self.scheduler, self._ctx)

    async def _shed_when_behind(self, limit: float, late_s: float) -> None:
        """Every SHED_CHECK_EVERY_S: if realtime speech frames come from inference more
        than ``late_s`` late, end the newest speech sessions past what fits under the load
        limit at the cost measured now (server/admission.sessions_to_shed); then wait a
        load window before judging again, so the cost is measured on those that stay."""
        scheduler, ctx = self.scheduler, self._ctx
        assert scheduler is not None and ctx is not None
        while True:
            await asyncio.sleep(SHED_CHECK_EVERY_S)
            speech = speech_sessions_on_worker(ctx.sessions.values())
            count = sessions_to_shed([s.ready_lateness_s for s in speech], scheduler.expected_load, limit, late_s)
            if not count:
                continue
            late_ms = 1000 * max(s.ready_lateness_s for s in speech)
            text = (
                f"inference fell {late_ms:.0f} ms behind real time (the machine slowed): {len(speech) - count} speech"
                f" sessions fit under this server's limit of {limit:.0%}; the {count} newest end. Reconnect later or elsewhere"
            )
            log.warning("load shedding: %s", text)
            for session in speech[-count:]:
                session.shed(text)
            ctx.metrics.sessions_shed_total += count
            ctx.metrics.errors_total["server_busy"] += count
            await asyncio.sleep(max(0.0, SHED_COOLDOWN_S - SHED_CHECK_EVERY_S))
