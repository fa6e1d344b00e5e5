"""The clip source (``start.source: "clip"``, the default): motion-capture clips from
the server's library, played on ``play``, paced by the session's own loop.

All per-session state lives in ``ClipSession``; the clip library is shared and read-only.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import logging

from gesturestream.models.motion.clips import ClipPlayer, UnknownClip
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import ClientMessage, End, FrameMessage, Play, Start
from gesturestream.server.sources.base import LibrarySource, SourceContext, StreamCore

log = logging.getLogger(__name__)

MAX_SCHEDULED_PLAYS = 64
# A realtime clip session holds frame 0 until the client's first message after ready
# (or this long): a play scheduled with at_s then always arrives before its frame, so
# the frames depend on at_s only, never on how fast the network or the client was.
FIRST_INPUT_WAIT_S = 0.25


class ClipSource(LibrarySource):
    """Motion-capture clips from the server's library, played on ``play``."""

    name = "clip"

    def open(self, session_id: str, start: Start) -> ClipSession:
        return ClipSession(session_id, start, self.ctx)


class ClipSession(StreamCore):
    """A clip session: clips the client plays (``at_s`` schedules them), blended, paced."""

    def __init__(self, session_id: str, start: Start, ctx: SourceContext) -> None:
        super().__init__(session_id, start, ctx.library.fps, ctx.library.skeleton, ctx)
        self.player = ClipPlayer(ctx.library, ctx.config.default_blend_s)
        self.frame_limit = None if start.duration_s is None else round(start.duration_s * self.fps)
        self.start_time: float | None = None  # loop time of frame 0's due time (realtime)
        self._end_requested = False
        self._input_arrived = asyncio.Event()
        self._scheduled: list[tuple[int, int, Play]] = []  # (frame, arrival order, play), sorted
        self._plays_scheduled = 0

    # ------------------------------------------------------------ input

    def handle(self, message: ClientMessage) -> None:
        """Apply one validated client message; raises PeerError for a refused one."""
        if isinstance(message, Play):
            if message.clip not in self.player.library.clips:
                known = sorted(self.player.library.clips)
                raise PeerError("unknown_clip", f"no clip named {message.clip!r}; the library has {known}")
            if message.at_s is None:
                self._play(message)
            elif len(self._scheduled) >= MAX_SCHEDULED_PLAYS:
                raise PeerError("invalid_message", f"at most {MAX_SCHEDULED_PLAYS} plays may wait for their at_s")
            else:
                order = self._plays_scheduled = self._plays_scheduled + 1
                bisect.insort(self._scheduled, (round(message.at_s * self.fps), order, message))
        elif isinstance(message, End):
            self._end_requested = True
        self._input_arrived.set()

    def _play(self, message: Play) -> None:
        try:
            self.player.play(message.clip, loop=message.loop, blend_s=message.blend_s)
        except UnknownClip:  # checked in handle(); the library never changes
            raise AssertionError(message.clip) from None

    # ------------------------------------------------------------ output

    def _finished_reason(self) -> str | None:
        if self.frame_limit is not None and self.frames_made >= self.frame_limit:
            return "complete"
        # After the client's end: let a one-shot clip and its blend to rest finish.
        if self._end_requested and not self._scheduled and (self.player.settled or self.player.looping):
            return "client_end"
        return None

    def _make_frame(self) -> FrameMessage:
        while self._scheduled and self._scheduled[0][0] <= self.frames_made:
            self._play(self._scheduled.pop(0)[2])
        translations, rotations = self.player.next_pose()
        seq = self.frames_made
        self.frames_made += 1
        motion = self.with_phone_face(MotionFrame(seq, seq / self.fps, translations, rotations))  # a phone's face, if bound
        (motion,) = self.in_target([motion])
        if self.outputs.streams:
            self.outputs.publish(motion)
        return self.framer.frame(seq, motion.time_s, motion.translations, motion.rotations, motion.curves)

    def frame_sent(self, message: FrameMessage, now: float) -> None:
        if self.start_time is not None:  # realtime: how late it left against its due time
            self.metrics.frame_lateness.add(now - (self.start_time + message.seq / self.fps))

    async def produce(self) -> None:
        """Make frames until the session is over, then queue ``end``. Shutdown cancels
        this task and queues ``end`` itself (see server.connection)."""
        if self.start.pacing == "realtime":
            reason = await self._produce_realtime()
        else:
            reason = await self._produce_asap()
        self.queue.put_final(self.end_message(reason))

    async def _produce_realtime(self) -> str:
        loop = asyncio.get_running_loop()
        with contextlib.suppress(TimeoutError):  # a watcher that sends nothing gets the rest pose
            await asyncio.wait_for(self._input_arrived.wait(), FIRST_INPUT_WAIT_S)
        self.start_time = start_time = loop.time()
        while (reason := self._finished_reason()) is None:
            # Absolute due times: lateness never accumulates into drift.
            delay = start_time + self.frames_made / self.fps - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            self.queue.offer_frame(self._make_frame())
        return reason

    async def _produce_asap(self) -> str:
        while (reason := self._finished_reason()) is None:
            if self.frame_limit is None and self.player.settled and not self._scheduled and not self._end_requested:
                # Nothing to play and no fixed length: wait for play or end.
                self._input_arrived.clear()
                await self._input_arrived.wait()
                continue
            await self.queue.put_frame(self._make_frame())
        return reason
