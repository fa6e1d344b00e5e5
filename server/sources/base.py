"""What every source is and gets: the ``Source`` and ``SourceSession`` protocols, the
``SourceContext`` a source is started with, and ``StreamCore``, the part of a session
every source shares (identity, frame rate, framing, send queue, sinks, end message).

A ``Source`` is started once with the server's context (``start``: shared models, worker
processes, background checks), says whether it can take one more session now
(``unavailable``), which skeleton its sessions stream (what a LiveLink subject caches),
what ``/healthz`` shows of it (``health``), and opens a ``SourceSession``: the object that
takes the client's inputs (``handle``; the protocol has already routed them by
``protocol.messages.SOURCE_INPUTS``), makes frames by due time into its send queue and to
every sink (``produce``), describes itself in ``ready`` (``model_description``) and ends
with an ``end_message``. The connection code (server/connection.py) knows only these.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from gesturestream.models.face.model import ARKIT_CURVES
from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.models.motion.skeleton_map import SkeletonMap
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import ClientMessage, EndMessage, FrameMessage, Start
from gesturestream.server.config import ServerConfig
from gesturestream.server.face_input import FaceInput
from gesturestream.server.framer import Framer
from gesturestream.server.metrics import Metrics
from gesturestream.server.sendqueue import SendQueue
from gesturestream.server.sinks import SessionOutputs, Sink
from gesturestream.server.target_skeletons import TargetSkeletons


@dataclass(frozen=True)
class SourceContext:
    """What sources draw on, given once at start: shared, read-only (the server owns it)."""

    config: ServerConfig
    metrics: Metrics
    library: ClipLibrary
    sinks: list[Sink]  # every session's outputs besides its connection (server/sinks/)
    sessions: dict[str, SourceSession]  # the live sessions, of every source (one is added as it opens)
    face_input: FaceInput | None = None  # phones' faces (serve --livelinkface-port), for start.face_subject
    targets: TargetSkeletons | None = None  # start.target_skeleton's maps (None: a server that offers none)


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
    name: str  # what start.source names; protocol.messages.SOURCE_INPUTS has its inputs

    async def start(self, ctx: SourceContext) -> None: ...
    async def stop(self) -> None: ...
    def unavailable(self) -> PeerError | None: ...
    def skeleton(self) -> Skeleton: ...
    def health(self) -> dict[str, Any]:
        """This source's part of /healthz."""
        ...

    def open(self, session_id: str, start: Start) -> SourceSession: ...


class LibrarySource:
    """Defaults for a source whose sessions stream the clip library's skeleton and that
    starts nothing of its own: it names itself and writes ``open`` (clip, pose)."""

    name: str

    def __init__(self) -> None:
        self._ctx: SourceContext | None = None

    @property
    def ctx(self) -> SourceContext:
        assert self._ctx is not None, "the server starts its sources before it opens sessions"
        return self._ctx

    async def start(self, ctx: SourceContext) -> None:
        self._ctx = ctx

    async def stop(self) -> None:
        pass

    def unavailable(self) -> PeerError | None:
        return None

    def skeleton(self) -> Skeleton:
        return self.ctx.library.skeleton

    def health(self) -> dict[str, Any]:
        return {}


class StreamCore:
    """The part of a session every source shares; a source's session class extends it.

    ``queue_frames``: the send queue's frame lane (realtime drops the oldest past it);
    ``curve_names``: the session's curves (``ready.curves``), none by default; a start
    with ``face_subject`` has the Live Link Face curves instead, the phone's, put on each
    frame as it leaves (``with_phone_face``); a start with ``target_skeleton`` has its frames
    in that skeleton (``in_target``: what the framer and the sinks are opened with)."""

    idle_timeout_s: float | None = None  # None: waits for input for ever (a clip session for its next play)

    def __init__(
        self,
        session_id: str,
        start: Start,
        fps: float,
        skeleton: Skeleton,
        ctx: SourceContext,
        queue_frames: int | None = None,
        curve_names: tuple[str, ...] = (),
    ) -> None:
        config = ctx.config
        self.session_id = session_id
        self.start = start
        self.fps = fps
        self.metrics = ctx.metrics
        self.phone_face = ctx.face_input if start.face_subject is not None else None
        if start.face_subject is not None:
            curve_names = ARKIT_CURVES
        self.skeleton_map: SkeletonMap | None = None
        if start.target_skeleton is not None:
            assert ctx.targets is not None, "a server that takes target_skeleton gives its sources the maps"
            self.skeleton_map = ctx.targets.mapping(skeleton, start.target_skeleton)  # built at the handshake
            skeleton = self.skeleton_map.skeleton
        self.framer = Framer.for_start(skeleton, start, curve_names)
        self.queue = SendQueue(queue_frames or config.send_queue_frames, config.control_queue_messages)
        assert start.subject is not None  # named at the handshake
        humanoid = None if self.skeleton_map is None else self.skeleton_map.humanoid
        self.outputs = SessionOutputs(ctx.sinks, start.subject, skeleton, self.framer.curve_names, humanoid)
        self.frames_made = 0

    def in_target(self, frames: Sequence[MotionFrame]) -> list[MotionFrame]:
        """``frames`` in the session's target skeleton, in one call (as they are without one)."""
        if self.skeleton_map is None or not frames:
            return list(frames)
        translations = np.stack([frame.translations for frame in frames])
        rotations = np.stack([frame.rotations for frame in frames])
        mapped_translations, mapped_rotations = self.skeleton_map.frames(translations, rotations)
        return [
            MotionFrame(frame.seq, frame.time_s, t, r, frame.curves)
            for frame, t, r in zip(frames, mapped_translations, mapped_rotations, strict=True)
        ]

    def with_phone_face(self, frame: MotionFrame) -> MotionFrame:
        """The frame with the bound phone's latest face (at rest while none is fresh);
        as it is without ``face_subject``."""
        if self.phone_face is None:
            return frame
        assert self.start.face_subject is not None
        values = self.phone_face.latest(self.start.face_subject)
        curves = np.zeros(len(ARKIT_CURVES)) if values is None else values
        return MotionFrame(frame.seq, frame.time_s, frame.translations, frame.rotations, curves)

    def frame_sent(self, message: FrameMessage, now: float) -> None:
        pass  # a source that measures its frames' latency overrides this

    def end_message(self, reason: str) -> EndMessage:
        return EndMessage(frames=self.frames_made, dropped=self.queue.dropped_total, reason=reason)

    def model_description(self) -> dict[str, Any] | None:
        return None  # ready.model is for sources with a model
