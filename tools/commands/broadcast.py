"""Plays a prepared sequence of frames, at its frame rate, to consumers that need no
model at all: the server's own sinks (server/sinks/: JSONLiveLink UDP for Epic's plugin,
VMC for VTuber apps, ...) and WebSocket watchers.

A watcher connects and receives the ``ready`` message, then the frames as they are
played (it sends nothing). Each watcher has a bounded queue that drops its oldest
frame when the watcher reads too slowly.
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from websockets.asyncio.server import Server as WebSocketServer
from websockets.asyncio.server import ServerConnection as WebSocketConnection
from websockets.asyncio.server import serve as websocket_serve
from websockets.exceptions import ConnectionClosed

from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import HumanoidMap
from gesturestream.protocol.codec import encode_json
from gesturestream.server.sinks import Sink, SinkContext, SinkStream, build_sinks
from gesturestream.tools.client.frames import frame_arrays, skeleton_from_ready

log = logging.getLogger(__name__)

WATCHER_QUEUE_FRAMES = 16


class _Watcher:
    def __init__(self) -> None:
        self.queue: deque[dict[str, Any]] = deque(maxlen=WATCHER_QUEUE_FRAMES)
        self.readable = asyncio.Event()
        self.dropped = 0

    def offer(self, message: dict[str, Any]) -> None:
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1
        self.queue.append(message)
        self.readable.set()


class Broadcaster:
    def __init__(self, ready: dict[str, Any], frames: list[dict[str, Any]], loop: bool = False) -> None:
        if not frames:
            raise ValueError("nothing to play")
        self.ready = ready
        self.frames = frames
        self.loop = loop
        self.fps = float(ready["fps"])
        self.subject = str(ready["subject"])
        self._watchers: set[_Watcher] = set()
        # Sinks are the server's own (server/sinks/),
        # which read poses in the skeleton's authored units: each frame is converted back
        # from its own format and conventions (a recording in Unity coordinates, Euler
        # angles, wxyz or arrays), then each sink writes what its receiver reads (Epic's
        # plugin: Unreal coordinates, xyzw, 3/4/3 arrays).
        self._session_convention = CONVENTIONS[ready["conventions"]["coordinates"]]
        skeleton = skeleton_from_ready(ready)
        self._skeleton = replace(skeleton, offsets=self._session_convention.to_authored_locations(skeleton.offsets))
        self._sinks: list[Sink] = []
        self._streams: list[SinkStream] = []  # one per sink; each gets every frame played
        self._ws_server: WebSocketServer | None = None
        self.frames_played = 0

    async def open_sinks(self, settings: Mapping[str, Any], humanoid_map: Path | None = None) -> None:
        """The sinks these settings ask for (``sink_settings_from_args``), as the server builds them."""
        extra = HumanoidMap.load(humanoid_map) if humanoid_map is not None else None
        self._sinks += await build_sinks(settings, SinkContext(humanoid_map=extra))
        curves = tuple(self.ready.get("curves", ()))
        self._streams = [sink.open(self.subject, self._skeleton, curves, None) for sink in self._sinks]

    async def open_websocket(self, host: str, port: int) -> int:
        self._ws_server = await websocket_serve(self._on_watcher, host, port, compression=None)
        return int(next(iter(self._ws_server.sockets)).getsockname()[1])

    async def _on_watcher(self, websocket: WebSocketConnection) -> None:
        watcher = _Watcher()
        self._watchers.add(watcher)
        try:
            await websocket.send(encode_json(self.ready))
            while True:
                while not watcher.queue:
                    watcher.readable.clear()
                    await watcher.readable.wait()
                message = watcher.queue.popleft()
                await websocket.send(encode_json(message))
                if message.get("type") == "end":
                    return
        except ConnectionClosed:
            pass
        finally:
            self._watchers.discard(watcher)

    def _emit(self, frame: dict[str, Any], seq: int) -> None:
        message = {**frame, "seq": seq, "time_s": round(seq / self.fps, 6)}
        for watcher in self._watchers:
            watcher.offer(message)
        if not self._streams:
            return
        pose = self.motion_frame(frame, seq)
        for stream in self._streams:
            stream.publish(pose)

    def motion_frame(self, frame: dict[str, Any], seq: int) -> MotionFrame:
        """A wire frame back in the skeleton's authored units, curves in ``ready.curves`` order."""
        locations, rotations = frame_arrays(frame, self.ready)
        convention = self._session_convention
        curves = frame.get("curves")
        if isinstance(curves, dict):
            curves = [curves[name] for name in self.ready.get("curves", ())]
        values = None if curves is None else np.asarray(curves, dtype=np.float64)
        authored = convention.to_authored_locations(locations), convention.to_authored_rotations(rotations)
        return MotionFrame(seq, seq / self.fps, *authored, values)

    async def play(self, max_frames: int | None = None) -> None:
        """Emit frame n at start + n/fps until the sequence (or ``max_frames``) is done."""
        loop = asyncio.get_running_loop()
        origin = loop.time()
        seq = 0
        while max_frames is None or seq < max_frames:
            index = seq % len(self.frames) if self.loop else seq
            if index >= len(self.frames):
                break
            delay = origin + seq / self.fps - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            self._emit(self.frames[index], seq)
            seq += 1
        self.frames_played = seq
        end = {"type": "end", "frames": seq, "dropped": 0, "reason": "complete"}
        for watcher in self._watchers:
            watcher.offer(end)

    async def play_to(
        self,
        sinks: Mapping[str, Any],
        ws_host: str,
        ws_port: int | None,
        label: str,
        humanoid_map: Path | None = None,
    ) -> None:
        """Open the requested sinks, play everything, let watchers flush, close."""
        await self.open_sinks(sinks, humanoid_map)
        if ws_port is not None:
            port = await self.open_websocket(ws_host, ws_port)
            print(f"{label}: websocket watchers on ws://{ws_host}:{port}/", flush=True)
        try:
            await self.play()
            await asyncio.sleep(0.2)  # let watchers flush the end message
        finally:
            await self.close()
        sent = f" to {', '.join(sink.name for sink in self._sinks)}" if self._sinks else ""
        print(f"{label}: {self.frames_played} frames{sent}", flush=True)

    async def close(self) -> None:
        if self._ws_server is not None:
            self._ws_server.close()
            await self._ws_server.wait_closed()
        for sink in self._sinks:
            sink.close()
