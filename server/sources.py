"""Session sources behind one interface: what a ``start`` with ``source: <name>`` opens.

A ``Source`` says whether it can serve now (``unavailable``), which skeleton its
sessions stream (what a LiveLink subject caches), and opens a ``SourceSession``: the
object that takes the client's inputs (``handle``; the protocol has already routed them
by ``protocol.messages.SOURCE_INPUTS``), makes frames by due time into its send queue
and to every sink (``produce``), describes itself in ``ready`` (``model_description``)
and ends with an ``end_message``. The connection code (server/connection.py) knows
only this interface.

A new source: its client messages in protocol/messages.py and one ``SOURCE_INPUTS``
entry there, a session class, and one ``register_source`` call here.
"""

from __future__ import annotations

from typing import Any, Protocol

from gesturestream.models.clips import ClipLibrary
from gesturestream.models.humanoid import Retarget
from gesturestream.models.skeleton import Skeleton
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import SOURCE_INPUTS, ClientMessage, EndMessage, FrameMessage, Start
from gesturestream.server.config import ServerConfig
from gesturestream.server.framer import Framer
from gesturestream.server.inference import Scheduler
from gesturestream.server.metrics import Metrics
from gesturestream.server.pose_session import PoseSession, pose_retarget
from gesturestream.server.sendqueue import SendQueue
from gesturestream.server.session import Session
from gesturestream.server.sinks import SessionOutputs, Sink
from gesturestream.server.speech_session import SpeechSession, speech_sessions_on_worker


class ServerResources(Protocol):
    """What sources draw on: shared, read-only (the server provides it)."""

    config: ServerConfig
    metrics: Metrics
    library: ClipLibrary
    scheduler: Scheduler | None
    sinks: list[Sink]
    sessions: dict[str, SourceSession]  # the live sessions (one is added as it opens)


class SourceSession(Protocol):
    session_id: str
    start: Start
    fps: float
    framer: Framer
    queue: SendQueue
    outputs: SessionOutputs
    frames_made: int
    idle_timeout_s: float | None  # a streaming session with no input for this long ends

    def handle(self, message: ClientMessage) -> None: ...
    async def produce(self) -> None: ...
    def frame_sent(self, message: FrameMessage, now: float) -> None: ...
    def end_message(self, reason: str) -> EndMessage: ...
    def model_description(self) -> dict[str, Any] | None: ...


class Source(Protocol):
    name: str

    def unavailable(self, resources: ServerResources) -> PeerError | None: ...
    def skeleton(self, resources: ServerResources) -> Skeleton: ...
    def open(self, session_id: str, start: Start, resources: ServerResources) -> SourceSession: ...


class ClipSource:
    """Motion-capture clips from the server's library, played on ``play``."""

    name = "clip"

    def unavailable(self, resources: ServerResources) -> PeerError | None:
        return None

    def skeleton(self, resources: ServerResources) -> Skeleton:
        return resources.library.skeleton

    def open(self, session_id: str, start: Start, resources: ServerResources) -> Session:
        return Session(session_id, start, resources.library, resources.config, resources.metrics, resources.sinks)


class SpeechSource:
    """Streamed audio (and ASR words) through the speech model."""

    name = "speech"

    def unavailable(self, resources: ServerResources) -> PeerError | None:
        scheduler = resources.scheduler
        if scheduler is None:
            return PeerError("source_unavailable", "this server runs without a speech model; use source 'clip'")
        limit = resources.config.max_inference_load
        if limit is None:
            return None
        live = len(speech_sessions_on_worker(resources.sessions.values()))
        if live > 0:  # a lone session is always taken (it would be as late alone either way)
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

    def skeleton(self, resources: ServerResources) -> Skeleton:
        assert resources.scheduler is not None
        return resources.scheduler.model.layout.skeleton

    def open(self, session_id: str, start: Start, resources: ServerResources) -> SpeechSession:
        assert resources.scheduler is not None
        scheduler, config, metrics = resources.scheduler, resources.config, resources.metrics
        return SpeechSession(session_id, start, scheduler, config, metrics, resources.sinks)


class PoseSource:
    """Tracked body landmarks from the client's video, onto the clip library's skeleton."""

    name = "pose"

    def __init__(self) -> None:
        self._retargets: dict[int, Retarget | None] = {}  # per library (one per server)

    def _retarget(self, resources: ServerResources) -> Retarget | None:
        key = id(resources.library)
        if key not in self._retargets:
            self._retargets[key] = pose_retarget(resources.library)
        return self._retargets[key]

    def unavailable(self, resources: ServerResources) -> PeerError | None:
        if self._retarget(resources) is None:
            return PeerError("source_unavailable", "this server's clip skeleton has no humanoid map; pose sessions need one")
        return None

    def skeleton(self, resources: ServerResources) -> Skeleton:
        return resources.library.skeleton

    def open(self, session_id: str, start: Start, resources: ServerResources) -> PoseSession:
        retarget = self._retarget(resources)
        assert retarget is not None
        config, metrics = resources.config, resources.metrics
        return PoseSession(session_id, start, resources.library, retarget, config, metrics, resources.sinks)


SOURCE_REGISTRY: dict[str, Source] = {}


def register_source(source: Source) -> None:
    if source.name not in SOURCE_INPUTS:
        raise ValueError(f"source {source.name!r} has no SOURCE_INPUTS entry in protocol/messages.py")
    SOURCE_REGISTRY[source.name] = source


register_source(ClipSource())
register_source(SpeechSource())
register_source(PoseSource())
