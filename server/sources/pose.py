"""A pose session (``start.source: "pose"``): the client tracks a person in video (``gesturestream
track``, MediaPipe) and sends each frame's 33 world landmarks; the server retargets them
onto the clip library's skeleton (models/pose/retarget.py), filters them
(models/pose/filters.py, the session's ``filter_*`` settings) and sends one frame per
landmarks message to the client and every sink (UDP, VMC, the viewer).

Frames leave as they are made (the client's video paces the session) and carry the
landmarks' ``time_s``. A slow reader loses the oldest frames (counted, told), as in
realtime clip sessions; landmarks that pile up faster than they are solved (more than
``MAX_PENDING`` waiting) lose the oldest too. Solving one frame is about a millisecond of
numpy on the event loop.
"""

from __future__ import annotations

import asyncio
from collections import deque

import numpy as np

from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import Retarget, retarget_for
from gesturestream.models.pose.filters import PoseFilterSettings
from gesturestream.models.pose.retarget import PoseSolver
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import ClientMessage, End, EndMessage, Landmarks, Start
from gesturestream.server.sources.base import LibrarySource, SourceContext, StreamCore

MAX_PENDING = 8  # landmarks messages waiting to be solved


class PoseSource(LibrarySource):
    """Tracked body landmarks from the client's video, onto the clip library's skeleton."""

    name = "pose"

    def __init__(self) -> None:
        super().__init__()
        self._retarget: Retarget | None = None  # the library's skeleton as a humanoid; None: no map

    async def start(self, ctx: SourceContext) -> None:
        await super().start(ctx)
        self._retarget = retarget_for(ctx.library.skeleton, ctx.library)

    def unavailable(self) -> PeerError | None:
        if self._retarget is None:
            return PeerError("source_unavailable", "this server's clip skeleton has no humanoid map; pose sessions need one")
        return None

    def open(self, session_id: str, start: Start) -> PoseSession:
        assert self._retarget is not None  # unavailable() said so first
        return PoseSession(session_id, start, self._retarget, self.ctx)


class PoseSession(StreamCore):
    def __init__(self, session_id: str, start: Start, retarget: Retarget, ctx: SourceContext) -> None:
        # fps is nominal: frames follow the client's video and carry its time_s
        super().__init__(session_id, start, ctx.library.fps, ctx.library.skeleton, ctx)
        self.idle_timeout_s: float | None = ctx.config.speech_idle_timeout_s
        self._solver = PoseSolver(
            retarget, 1.0 / self.fps, PoseFilterSettings(start.pose.filter_min_cutoff_hz, start.pose.filter_beta)
        )
        self._pending: deque[Landmarks] = deque()
        self._dropped_inputs = 0
        self._ended = False
        self._wake = asyncio.Event()

    def handle(self, message: ClientMessage) -> None:
        if isinstance(message, Landmarks):
            latest = self._pending[-1].time_s if self._pending else self._solver.last_time_s
            if latest is not None and message.time_s < latest:
                raise PeerError("invalid_message", f"landmarks.time_s {message.time_s} is before the last one ({latest})")
            if len(self._pending) >= MAX_PENDING:
                self._pending.popleft()
                self._dropped_inputs += 1
            self._pending.append(message)
        elif isinstance(message, End):
            self._ended = True
        self._wake.set()

    async def produce(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            while self._pending:
                self._send(self._solve(self._pending.popleft()))
            if self._ended:
                break
        self.queue.put_final(self.end_message("client_end"))

    def _solve(self, landmarks: Landmarks) -> MotionFrame:
        root = None if landmarks.root_m is None else np.asarray(landmarks.root_m)
        points, visibility = np.asarray(landmarks.points), np.asarray(landmarks.visibility)
        translations, rotations = self._solver.solve(points, visibility, landmarks.time_s, root)
        seq = self.frames_made
        self.frames_made += 1
        return MotionFrame(seq, landmarks.time_s, translations, rotations)

    def _send(self, frame: MotionFrame) -> None:
        (frame,) = self.in_target([self.with_phone_face(frame)])
        (message,) = self.framer.motion_frames([frame])
        self.outputs.publish(frame)
        self.queue.offer_frame(message)

    def end_message(self, reason: str) -> EndMessage:
        return EndMessage(frames=self.frames_made, dropped=self.queue.dropped_total + self._dropped_inputs, reason=reason)
