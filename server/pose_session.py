"""A pose session (``start.source: "pose"``): the client tracks a person in video (``gesturestream
track``, MediaPipe) and sends each frame's 33 world landmarks; the server retargets them
onto the clip library's skeleton (models/pose_retarget.py), filters them
(models/pose_filters.py, the session's ``filter_*`` settings) and sends one frame per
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
from typing import Any

import numpy as np

from gesturestream.models.clips import ClipLibrary
from gesturestream.models.humanoid import Retarget, retarget_for
from gesturestream.models.motion import MotionFrame
from gesturestream.models.pose_filters import PoseFilterSettings
from gesturestream.models.pose_retarget import PoseSolver
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import ClientMessage, End, EndMessage, FrameMessage, Landmarks, Start
from gesturestream.server.config import ServerConfig
from gesturestream.server.framer import Framer
from gesturestream.server.metrics import Metrics
from gesturestream.server.sendqueue import SendQueue
from gesturestream.server.sinks import SessionOutputs, Sink

MAX_PENDING = 8  # landmarks messages waiting to be solved


def pose_retarget(library: ClipLibrary) -> Retarget | None:
    """The clip library's skeleton as a humanoid (what pose sessions drive), or None."""
    return retarget_for(library.skeleton, library)


class PoseSession:
    def __init__(
        self,
        session_id: str,
        start: Start,
        library: ClipLibrary,
        retarget: Retarget,
        config: ServerConfig,
        metrics: Metrics,
        sinks: list[Sink],
    ) -> None:
        self.session_id = session_id
        self.start = start
        self.fps = library.fps  # nominal: frames follow the client's video and carry its time_s
        skeleton = library.skeleton
        self.framer = Framer.for_start(skeleton, start)
        self.queue = SendQueue(config.send_queue_frames, config.control_queue_messages)
        self.metrics = metrics
        assert start.subject is not None
        self.outputs = SessionOutputs(sinks, start.subject, skeleton, self.framer.curve_names)
        self.idle_timeout_s: float | None = config.speech_idle_timeout_s
        self.frames_made = 0
        self._solver = PoseSolver(retarget, 1.0 / self.fps, PoseFilterSettings(start.filter_min_cutoff_hz, start.filter_beta))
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
        (message,) = self.framer.motion_frames([frame])
        self.outputs.publish(frame)
        self.queue.offer_frame(message)

    def frame_sent(self, message: FrameMessage, now: float) -> None:
        pass

    def end_message(self, reason: str) -> EndMessage:
        return EndMessage(frames=self.frames_made, dropped=self.queue.dropped_total + self._dropped_inputs, reason=reason)

    def model_description(self) -> dict[str, Any] | None:
        return None
