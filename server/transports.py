"""The two transports a connection runs on (TCP with the project's framing, and
WebSocket), behind one ``Transport`` interface that server/connection.py drives: each
feeds its bytes to the Sans-I/O ``ServerProtocol`` and encodes what it sends, knows its
peer (or the client a trusted proxy names) and its message-size limits (small until a
start is taken)."""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Protocol

from websockets.asyncio.server import ServerConnection as WebSocketConnection
from websockets.exceptions import ConnectionClosed

from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.framing import KIND_JSON, Frame, FrameDecoder
from gesturestream.protocol.messages import ClientMessage, ServerMessage
from gesturestream.protocol.session import ServerProtocol
from gesturestream.server.accept_gate import peer_host
from gesturestream.server.proxies import Network, forwarded_client, is_trusted, read_proxy_v1

TCP_READ_BYTES = 65_536
# A closing socket whose peer reads nothing never drains: after this long it is aborted
# (RST) instead of held with its queued bytes and fd until the peer goes.
CLOSE_DRAIN_TIMEOUT_S = 1.0


BeforeParse = Callable[[int, bool], Awaitable[None]]  # (size in bytes, text or binary)


class Transport(Protocol):
    protocol: ServerProtocol
    peer: str
    peer_host: str

    async def receive(self, before_parse: BeforeParse | None = None) -> ClientMessage | None:
        """The next client message, None once the peer has closed; raises PeerError.
        ``before_parse(size_bytes, text)`` is awaited once a message has arrived, before it
        is parsed (JSON text or binary): the connection's message budget."""

    async def send(self, message: ServerMessage) -> None: ...

    def session_started(self) -> None:
        """The start was taken: messages up to the full size limit are admitted now."""

    async def resolve_client(self, timeout_s: float) -> None:
        """From a trusted proxy: take the client it names as ``peer_host`` (server/proxies.py)."""

    async def close(self) -> None: ...


class TcpTransport:
    def __init__(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        max_message_bytes: int,
        max_start_bytes: int,
        trusted_proxies: tuple[Network, ...] = (),
    ) -> None:
        self.protocol = ServerProtocol()
        address = writer.get_extra_info("peername")
        self.peer = str(address)
        self.peer_host = peer_host(address)
        self._trusted_proxies = trusted_proxies
        self._reader = reader
        self._writer = writer
        self._max_message_bytes = max_message_bytes
        self._decoder = FrameDecoder(min(max_start_bytes, max_message_bytes))
        self._frames: deque[Frame] = deque()

    def session_started(self) -> None:
        self._decoder.max_payload_bytes = self._max_message_bytes

    async def resolve_client(self, timeout_s: float) -> None:
        if is_trusted(self.peer_host, self._trusted_proxies):  # its first line names the client (PROXY v1)
            client = await read_proxy_v1(self._reader, timeout_s)
            if client is not None:
                self.peer, self.peer_host = f"{client} (via {self.peer})", client

    async def receive(self, before_parse: BeforeParse | None = None) -> ClientMessage | None:
        while not self._frames:
            # What is left of earlier reads first, judged by the limit as it is now (raised
            # once a start is taken): a bad header behind whole frames raises here, not
            # after more bytes that a waiting client will never send.
            self._frames.extend(self._decoder.buffered_frames())
            if self._frames:
                break
            data = await self._reader.read(TCP_READ_BYTES)
            if not data:
                self._decoder.receive_eof()
                return None
            self._frames.extend(self._decoder.receive_data(data))
        frame = self._frames.popleft()
        if before_parse is not None:
            await before_parse(len(frame.payload), frame.kind == KIND_JSON)
        return self.protocol.receive_frame(frame)

    async def send(self, message: ServerMessage) -> None:
        data = self.protocol.encode_frame(message)
        if self._writer.transport.is_closing():
            raise ConnectionResetError("the connection is closed")
        try:
            self._writer.write(data)
        except RuntimeError as error:  # uvloop: "unable to perform operation on <TCPTransport closed=True>"
            raise ConnectionResetError(str(error)) from None
        await self._writer.drain()

    async def close(self) -> None:
        transport = self._writer.transport
        if not transport.is_closing() and transport.can_write_eof():
            # A lingering close: closing a socket with unread bytes from the peer sends an RST,
            # and the peer's kernel may drop our last message (an error) before its client
            # reads it (the fuzzer's rare "closed without an error"). Say we are done, then
            # read and discard what the peer still sends, until it closes or a moment passes.
            try:
                self._writer.write_eof()
                async with asyncio.timeout(CLOSE_DRAIN_TIMEOUT_S):
                    while await self._reader.read(TCP_READ_BYTES):
                        pass
            except (TimeoutError, ConnectionError, OSError, RuntimeError):
                pass
        self._writer.close()
        try:
            async with asyncio.timeout(CLOSE_DRAIN_TIMEOUT_S):
                await self._writer.wait_closed()
        except TimeoutError:  # the peer reads nothing: its queued bytes would never leave
            self._writer.transport.abort()
        except (ConnectionError, OSError, RuntimeError):
            pass


def _size_bytes(data: str | bytes, limit: int) -> int:
    """The message's size in bytes as sent, exactly where it may be over ``limit``."""
    if isinstance(data, bytes) or len(data) * 4 <= limit:  # (UTF-8: at most 4 bytes a character)
        return len(data)
    return len(data.encode("utf-8", "surrogatepass"))


class WebSocketTransport:
    def __init__(
        self,
        websocket: WebSocketConnection,
        max_message_bytes: int,
        max_start_bytes: int,
        trusted_proxies: tuple[Network, ...] = (),
    ) -> None:
        self.protocol = ServerProtocol()
        self.peer = str(websocket.remote_address)
        self.peer_host = peer_host(websocket.remote_address)
        request = websocket.request
        if request is not None and is_trusted(self.peer_host, trusted_proxies):  # X-Forwarded-For names the client
            client = forwarded_client(request.headers.get_all("X-Forwarded-For"))
            if client is not None:
                self.peer, self.peer_host = f"{client} (via {self.peer})", client
        self._websocket = websocket
        # websockets checks each frame's length against the session's limit (max_size) as
        # it arrives, whether a start was taken or not: it parses what comes in one burst at
        # once, so a large message right behind its start must not be judged by the smaller
        # limit before the start (an outside probe's 282 KB landmarks were closed with 1009).
        # The messages read before a start is taken are checked against that one here.
        self._max_start_bytes = min(max_start_bytes, max_message_bytes)
        self._started = False

    def session_started(self) -> None:
        self._started = True

    async def resolve_client(self, timeout_s: float) -> None:
        pass  # read from the upgrade request's headers already

    async def receive(self, before_parse: BeforeParse | None = None) -> ClientMessage | None:
        try:
            data = await self._websocket.recv()
        except ConnectionClosed:
            return None
        if not self._started and (size := _size_bytes(data, self._max_start_bytes)) > self._max_start_bytes:
            limit = self._max_start_bytes
            raise PeerError("payload_too_large", f"message of {size} bytes before start exceeds the limit of {limit}")
        if before_parse is not None:  # text: its characters (a fair stand-in for its bytes)
            await before_parse(len(data), isinstance(data, str))
        if isinstance(data, str):
            return self.protocol.receive_text(data)
        return self.protocol.receive_binary(data)

    async def send(self, message: ServerMessage) -> None:
        await self._websocket.send(self.protocol.encode(message))

    async def close(self) -> None:
        await self._websocket.close()
