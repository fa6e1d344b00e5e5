"""A client connection to a gesturestream server over WebSocket or TCP.

URLs: ``ws://host:port/``, ``wss://...`` (TLS), ``tcp://host:port``, ``tcps://...``.
Messages are dicts; the encoding follows the server: a text / ``J`` message is JSON,
a binary / ``M`` message is msgpack. Every message in and out can be recorded.
"""

from __future__ import annotations

import asyncio
import contextlib
import ssl
from collections import deque
from typing import Any
from urllib.parse import urlsplit

from websockets.asyncio.client import ClientConnection as WebSocketClient
from websockets.asyncio.client import connect as websocket_connect
from websockets.exceptions import ConnectionClosed

from protocol.codec import decode_json, decode_msgpack, encode_json, encode_msgpack
from protocol.framing import KIND_AUDIO, KIND_JSON, KIND_MSGPACK, Frame, FrameDecoder, encode_frame
from tools.recording import Recorder

MAX_MESSAGE_BYTES = 64 << 20


class ClientConnection:
    def __init__(self, url: str, recorder: Recorder | None = None) -> None:
        self.url = url
        self.recorder = recorder
        self.encoding = "json"  # what we write in; msgpack once a msgpack session is ready
        self._websocket: WebSocketClient | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._decoder = FrameDecoder(MAX_MESSAGE_BYTES)
        self._frames: deque[Frame] = deque()

    @classmethod
    async def open(
        cls, url: str, recorder: Recorder | None = None, ssl_context: ssl.SSLContext | None = None
    ) -> ClientConnection:
        connection = cls(url, recorder)
        parts = urlsplit(url)
        if parts.scheme in ("ws", "wss"):
            connection._websocket = await websocket_connect(
                url, ssl=ssl_context if parts.scheme == "wss" else None, max_size=MAX_MESSAGE_BYTES, compression=None
            )
        elif parts.scheme in ("tcp", "tcps"):
            context = ssl_context or (ssl.create_default_context() if parts.scheme == "tcps" else None)
            connection._reader, connection._writer = await asyncio.open_connection(
                parts.hostname, parts.port, ssl=context, server_hostname=parts.hostname if context else None
            )
        else:
            raise ValueError(f"unsupported URL scheme {parts.scheme!r}; use ws, wss, tcp or tcps")
        return connection

    async def send(self, message: dict[str, Any]) -> None:
        if self.recorder:
            self.recorder.message_in(message)
        if self._websocket is not None:
            await self._websocket.send(encode_msgpack(message) if self.encoding == "msgpack" else encode_json(message))
        else:
            if self.encoding == "msgpack":
                await self._send_frame(KIND_MSGPACK, encode_msgpack(message))
            else:
                await self._send_frame(KIND_JSON, encode_json(message).encode())

    async def send_audio(self, data: bytes) -> None:
        if self.recorder:
            self.recorder.audio_in(data)
        if self._websocket is not None:
            if self.encoding == "msgpack":
                await self._websocket.send(encode_msgpack({"type": "audio", "data": data}))
            else:
                await self._websocket.send(data)
        else:
            await self._send_frame(KIND_AUDIO, data)

    async def send_raw(self, data: bytes | str) -> None:
        """Bytes exactly as given (a test's malformed input); not recorded."""
        if self._websocket is not None:
            await self._websocket.send(data)
        else:
            assert self._writer is not None
            self._writer.write(data.encode() if isinstance(data, str) else data)
            await self._writer.drain()

    async def _send_frame(self, kind: int, payload: bytes) -> None:
        assert self._writer is not None
        self._writer.write(encode_frame(kind, payload))
        await self._writer.drain()

    async def receive(self) -> dict[str, Any] | None:
        """The next server message, None when the server has closed."""
        message: Any
        if self._websocket is not None:
            try:
                data = await self._websocket.recv()
            except ConnectionClosed:
                return None
            message = decode_json(data) if isinstance(data, str) else decode_msgpack(data)
        else:
            assert self._reader is not None
            while not self._frames:
                chunk = await self._reader.read(65_536)
                if not chunk:
                    return None
                self._frames.extend(self._decoder.receive_data(chunk))
            frame = self._frames.popleft()
            message = decode_msgpack(frame.payload) if frame.kind == KIND_MSGPACK else decode_json(frame.payload)
        if not isinstance(message, dict):
            raise ValueError(f"server sent a non-object message: {message!r}")
        if message.get("type") == "ready" and message.get("encoding") == "msgpack":
            self.encoding = "msgpack"
        if self.recorder:
            self.recorder.message_out(message)
        return message

    async def close(self) -> None:
        if self._websocket is not None:
            await self._websocket.close()
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await self._writer.wait_closed()
