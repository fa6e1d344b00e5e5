"""The per-session outgoing queue: bounded, single consumer (the writer task).

Three lanes, taken in this order: a pending ``dropped`` notice, control messages
(errors), frames; the final ``end`` goes out only once every frame before it has.
Frames are bounded by ``frame_capacity``: ``offer_frame`` (realtime) drops the oldest
frame when full and counts it; ``put_frame`` (asap) waits for room instead. Control
messages are bounded too; ``put_control`` waits for room, which slows the reader of a
client that floods us with bad input instead of growing memory.
"""

from __future__ import annotations

import asyncio
from collections import deque

from gesturestream.protocol.messages import Dropped, EndMessage, ErrorMessage, FrameMessage, ServerMessage


class SendQueue:
    def __init__(self, frame_capacity: int, control_capacity: int) -> None:
        self.frame_capacity = frame_capacity
        self.control_capacity = control_capacity
        self._frames: deque[FrameMessage] = deque()
        self._control: deque[ErrorMessage] = deque()
        self._final: EndMessage | ErrorMessage | None = None
        self._pending_dropped = 0
        self.dropped_total = 0
        self._readable = asyncio.Event()
        self._frame_room = asyncio.Event()
        self._control_room = asyncio.Event()

    @property
    def unreported_dropped(self) -> int:
        """Frames dropped since the last ``dropped`` notice went out."""
        return self._pending_dropped

    def __len__(self) -> int:
        return len(self._frames) + len(self._control)

    def offer_frame(self, frame: FrameMessage) -> None:
        if self._final is not None:
            return
        if len(self._frames) >= self.frame_capacity:
            self._frames.popleft()
            self._pending_dropped += 1
            self.dropped_total += 1
        self._frames.append(frame)
        self._readable.set()

    async def put_frame(self, frame: FrameMessage) -> None:
        while len(self._frames) >= self.frame_capacity:
            self._frame_room.clear()
            await self._frame_room.wait()
        self._frames.append(frame)
        self._readable.set()

    async def put_control(self, message: ErrorMessage) -> None:
        while len(self._control) >= self.control_capacity:
            self._control_room.clear()
            await self._control_room.wait()
        self._control.append(message)
        self._readable.set()

    def offer_control(self, message: ErrorMessage) -> bool:
        """A notice that may be lost: queued if the control lane has room."""
        if len(self._control) >= self.control_capacity or self._final is not None:
            return False
        self._control.append(message)
        self._readable.set()
        return True

    def put_final(self, message: EndMessage | ErrorMessage) -> None:
        """The last message; a fatal error also discards frames not yet sent."""
        if self._final is None:
            self._final = message
            if isinstance(message, ErrorMessage):
                self._frames.clear()
            self._readable.set()

    async def get(self) -> ServerMessage:
        while True:
            if self._pending_dropped:
                notice = Dropped(count=self._pending_dropped, total=self.dropped_total)
                self._pending_dropped = 0
                return notice
            if self._control:
                self._control_room.set()
                return self._control.popleft()
            if self._frames:
                self._frame_room.set()
                return self._frames.popleft()
            if self._final is not None:
                return self._final
            self._readable.clear()
            await self._readable.wait()
