"""A client connection to a gesturestream server over WebSocket or TCP.

URLs: ``ws://host:port/``, ``wss://...`` (TLS), ``tcp://host:port``, ``tcps://...``.
Messages are dicts (``protocol.client`` builds and checks them); the encoding follows
the server (``protocol.client.ClientProtocol``, the Sans-I/O side of this connection: a
text / ``J`` message is JSON, a binary / ``M`` message is msgpack). Every message in and
out can be recorded.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl
from collections import deque
from typing import Any
from urllib.parse import urlsplit

from websockets.asyncio.client import ClientConnection as WebSocketClient
from websockets.asyncio.client import connect as websocket_connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from gesturestream.protocol.client import MAX_SERVER_MESSAGE_BYTES, ClientProtocol
from gesturestream.tools.client.recording import Recorder
from gesturestream.tools.errors import CommandError

MAX_MESSAGE_BYTES = MAX_SERVER_MESSAGE_BYTES
# websockets logs each frame's bytes at DEBUG (a start's token among them): never here.
WEBSOCKETS_LOG = logging.getLogger("gesturestream.tools.websockets")
WEBSOCKETS_LOG.setLevel(logging.INFO)
URL_SCHEMES = ("ws", "wss", "tcp", "tcps")
URL_HELP = "ws://HOST:8765/ or wss:// (WebSocket), tcp://HOST:8766 or tcps:// (TCP)"


class ServerUnreachable(CommandError, ConnectionError):
    """No session could be opened at the address: a one-line answer for the user."""


def check_url(url: str) -> None:
    """Refuse, before any connection, an address no gesturestream server can have."""
    parts = urlsplit(url)
    if parts.scheme not in URL_SCHEMES:
        raise CommandError(f"{url!r} is not a server address: use {URL_HELP}")
    try:
        port = parts.port
    except ValueError:
        raise CommandError(f"{url!r}: the port is not a number") from None
    if not parts.hostname or (parts.scheme in ("tcp", "tcps") and port is None):
        raise CommandError(f"{url!r} names no host and port: use {URL_HELP}")


class ClientConnection:
    def __init__(self, url: str, recorder: Recorder | None = None) -> None:
        self.url = url
        self.recorder = recorder
        scheme = urlsplit(url).scheme
        self.protocol = ClientProtocol("websocket" if scheme in ("ws", "wss") else "tcp")
        self._websocket: WebSocketClient | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._received: deque[dict[str, Any]] = deque()

    @property
    def encoding(self) -> str:
        return self.protocol.encoding

    @classmethod
    async def open(
        cls, url: str, recorder: Recorder | None = None, ssl_context: ssl.SSLContext | None = None
    ) -> ClientConnection:
        check_url(url)
        connection = cls(url, recorder)
        parts = urlsplit(url)
        try:
            if parts.scheme in ("ws", "wss"):
                connection._websocket = await websocket_connect(
                    url, ssl=ssl_context if parts.scheme == "wss" else None, max_size=MAX_MESSAGE_BYTES, compression=None,
                    logger=WEBSOCKETS_LOG,
                )  # fmt: skip
            else:
                context = ssl_context or (ssl.create_default_context() if parts.scheme == "tcps" else None)
                connection._reader, connection._writer = await asyncio.open_connection(
                    parts.hostname, parts.port, ssl=context, server_hostname=parts.hostname if context else None
                )
        except ssl.SSLError as error:
            raise ServerUnreachable(f"TLS with {url} failed: {error.reason or error}") from None
        except (ConnectionRefusedError, TimeoutError) as error:
            reason = "nothing listens there" if isinstance(error, ConnectionRefusedError) else "it did not answer"
            raise ServerUnreachable(
                f"cannot connect to {url}: {reason}; start a server (gesturestream serve) or fix --url"
            ) from None
        except OSError as error:
            raise ServerUnreachable(f"cannot connect to {url}: {error.strerror or error}") from None
        except (InvalidHandshake, InvalidURI) as error:
            raise ServerUnreachable(
                f"{url} did not answer as a gesturestream WebSocket port ({error}); the TCP port takes tcp://"
            ) from None
        return connection

    async def send(self, message: dict[str, Any]) -> None:
        if self.recorder:
            self.recorder.message_in(message)
        await self._write(self.protocol.encode(message))

    async def send_audio(self, data: bytes) -> None:
        if self.recorder:
            self.recorder.audio_in(data)
        await self._write(self.protocol.encode_audio(data))

    async def _write(self, data: bytes | str) -> None:
        if self._websocket is not None:
            await self._websocket.send(data)
        else:
            assert self._writer is not None and isinstance(data, bytes)
            self._writer.write(data)
            await self._writer.drain()

    async def send_raw(self, data: bytes | str) -> None:
        """Bytes exactly as given (a test's malformed input); not recorded."""
        if self._websocket is not None:
            await self._websocket.send(data)
        else:
            assert self._writer is not None
            self._writer.write(data.encode() if isinstance(data, str) else data)
            await self._writer.drain()

    async def receive(self) -> dict[str, Any] | None:
        """The next server message, None when the server has closed."""
        if self._websocket is not None:
            try:
                data = await self._websocket.recv()
            except ConnectionClosed:
                return None
            message = self.protocol.receive_websocket(data)
        else:
            assert self._reader is not None
            while not self._received:
                chunk = await self._reader.read(65_536)
                if not chunk:
                    return None
                self._received.extend(self.protocol.receive_tcp(chunk))
            message = self._received.popleft()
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
