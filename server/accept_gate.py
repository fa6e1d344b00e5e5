"""Connections counted from the moment they are accepted (issue 32, items 2-3).

A connection holds no session while it does its TLS handshake, its HTTP upgrade or
waits to send its start; every such connection is in the ``WaitingRoom``, per client
address and in all, from ``accept`` until its session starts or it closes. Over a cap
it is refused at once, before any handshake work: plain TCP gets a coded
``server_full`` frame, plain WebSocket an HTTP 503, TLS a close. So one address cannot
hold more than its share of file descriptors, and everyone else (``/healthz``
included) is served meanwhile.

The listeners are plain; TLS is done here (``loop.start_tls``) once the address has
been judged, because asyncio and uvloop tell a protocol nothing of a connection whose
TLS handshake has not finished, not even its address.
"""

from __future__ import annotations

import asyncio
import ssl
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol, cast

from websockets.asyncio.server import ServerConnection

from gesturestream.server.proxies import Network, is_trusted


def peer_host(address: object) -> str:
    """The client's address without its port (what caps and back-offs are counted by)."""
    if isinstance(address, tuple) and address:
        return str(address[0])
    return str(address)


class WaitingTicket:
    """One connection's place in the waiting room; ``leave`` is idempotent."""

    def __init__(self, room: WaitingRoom, host: str) -> None:
        self.room = room
        self.host = host
        self.left = False

    def move(self, host: str) -> None:
        """Counted as ``host`` from now on (a trusted proxy named the real client)."""
        if not self.left and host != self.host:
            self.room.remove(self.host)
            self.host = host
            self.room.by_address[host] += 1

    def leave(self) -> None:
        if not self.left:
            self.left = True
            self.room.remove(self.host)
            self.room.total -= 1


class WaitingRoom:
    """Connections without a session, per client address (only the addresses waiting
    now are kept) and in all."""

    def __init__(self, max_total: int, max_per_address: int) -> None:
        self.max_total = max_total
        self.max_per_address = max_per_address
        self.total = 0
        self.by_address: Counter[str] = Counter()
        self.refused_at_accept = 0

    @property
    def full(self) -> bool:
        return self.total >= self.max_total

    def refusal(self, host: str, per_address: bool = True) -> str | None:
        """Why one more connection from ``host`` would be too many (None: it is not)."""
        if self.full:
            return f"{self.max_total} connections are already waiting to start"
        if per_address and self.by_address[host] >= self.max_per_address:
            return self._address_refusal()
        return None

    def over_address_cap(self, host: str) -> str | None:
        """Why ``host``'s connections, this one counted among them, are too many (a
        connection moved to the client a trusted proxy names; None: they are not)."""
        return self._address_refusal() if self.by_address[host] > self.max_per_address else None

    def _address_refusal(self) -> str:
        return (
            f"{self.max_per_address} connections from your address are already waiting to start;"
            " start sessions on them or close them"
        )

    def enter(self, host: str) -> WaitingTicket:
        self.total += 1
        self.by_address[host] += 1
        return WaitingTicket(self, host)

    def remove(self, host: str) -> None:
        self.by_address[host] -= 1
        if self.by_address[host] <= 0:
            del self.by_address[host]


class _Handover(asyncio.Protocol):
    """What a TLS transport delivers between the end of its handshake and the moment the
    connection's own protocol takes over (asyncio reads app data at once)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, Any]] = []

    def data_received(self, data: bytes) -> None:
        self.events.append(("data", data))

    def eof_received(self) -> bool:
        self.events.append(("eof", None))
        return True  # the protocol that takes over decides

    def connection_lost(self, exc: Exception | None) -> None:
        self.events.append(("lost", exc))


def _feed(receiver: asyncio.BaseProtocol, data: bytes) -> None:
    """``data`` to a protocol as if read from its transport (buffered or not)."""
    if hasattr(receiver, "buffer_updated"):  # (uvloop's TLS protocol is no asyncio.BufferedProtocol subclass)
        buffered = cast(asyncio.BufferedProtocol, receiver)
        view = memoryview(data)
        while view:
            buffer = memoryview(buffered.get_buffer(len(view)))
            size = min(len(buffer), len(view))
            buffer[:size] = view[:size]
            buffered.buffer_updated(size)
            view = view[size:]
    else:
        cast(asyncio.Protocol, receiver).data_received(data)


class GatedProtocol(Protocol):
    """What a gated connection's protocol offers its gate (the two classes below)."""

    def data_received(self, data: bytes) -> None: ...
    def eof_received(self) -> bool | None: ...
    def connection_lost(self, exc: Exception | None) -> None: ...
    def take_early_bytes(self) -> bytes:
        """What it received before it was connected through (then the TLS protocol's)."""


class AcceptGate:
    """One listener's admission at accept: the waiting room's caps, then TLS if it has a
    context, then the connection's own protocol (``connect``: its ``connection_made``)."""

    def __init__(
        self,
        room: WaitingRoom,
        tls: ssl.SSLContext | None,
        handshake_timeout_s: float,
        trusted_proxies: tuple[Network, ...],
        refusal_bytes: Callable[[str], bytes],
    ) -> None:
        self.room = room
        self.tls = tls
        self.handshake_timeout_s = handshake_timeout_s
        self.trusted_proxies = trusted_proxies
        self.refusal_bytes = refusal_bytes  # what a plain connection over a cap is told
        self.handshakes: set[asyncio.Task[None]] = set()  # TLS handshakes under way
        self.failed_handshakes = 0

    def admit(self, transport: asyncio.BaseTransport) -> WaitingTicket | None:
        """Judge a connection just accepted: its ticket, or None (refused and closed)."""
        host = peer_host(transport.get_extra_info("peername"))
        # A trusted proxy's connections are counted per client once it names them.
        refusal = self.room.refusal(host, per_address=not is_trusted(host, self.trusted_proxies))
        if refusal is not None:
            self.room.refused_at_accept += 1
            if self.tls is None:  # (uvloop's transports are not asyncio.Transport subclasses)
                cast(asyncio.Transport, transport).write(self.refusal_bytes(refusal))
            transport.close()
            return None
        return self.room.enter(host)

    def connect(
        self,
        protocol: GatedProtocol,
        transport: asyncio.BaseTransport,
        ticket: WaitingTicket,
        connect: Callable[[asyncio.BaseTransport], None],
    ) -> None:
        """An admitted connection on to its protocol (``connect``: its ``connection_made``),
        through a TLS handshake first if this listener has a context."""
        if self.tls is None:
            connect(transport)
            return
        stream = cast(asyncio.Transport, transport)  # (uvloop's are not asyncio.Transport subclasses)
        stream.pause_reading()  # the ClientHello waits for start_tls, not the protocol
        task = asyncio.get_running_loop().create_task(self._tls(protocol, stream, ticket, connect))
        self.handshakes.add(task)
        task.add_done_callback(self.handshakes.discard)

    async def _tls(
        self,
        protocol: GatedProtocol,
        transport: asyncio.Transport,
        ticket: WaitingTicket,
        connect: Callable[[asyncio.BaseTransport], None],
    ) -> None:
        assert self.tls is not None
        handover = _Handover()
        loop = asyncio.get_running_loop()
        starting = loop.create_task(
            loop.start_tls(transport, handover, self.tls, server_side=True, ssl_handshake_timeout=self.handshake_timeout_s)
        )
        try:
            await asyncio.sleep(0)  # start_tls's first step: its TLS protocol is the transport's now
            early = protocol.take_early_bytes()
            if early:
                # uvloop reads a connection's first bytes (the ClientHello) before its protocol
                # can pause it: they are the TLS protocol's, right after its connection_made
                # (scheduled by start_tls just before this).
                loop.call_soon(_feed, transport.get_protocol(), early)
            secure = await starting
        except asyncio.CancelledError:  # shutdown
            starting.cancel()
            ticket.leave()
            transport.abort()
            raise
        except (OSError, TimeoutError, RuntimeError):  # a failed or timed-out handshake, a peer gone
            self.failed_handshakes += 1
            ticket.leave()
            transport.abort()
            return
        if secure is None:  # the transport closed as the handshake ended
            ticket.leave()
            return
        secure.set_protocol(cast(asyncio.BaseProtocol, protocol))
        connect(secure)
        for kind, value in handover.events:
            if kind == "data":
                protocol.data_received(value)
            elif kind == "eof" and not protocol.eof_received():
                secure.close()
            elif kind == "lost":
                protocol.connection_lost(value)

    def cancel_handshakes(self) -> None:
        for task in self.handshakes:
            task.cancel()


class _Gated:
    """What both listeners' protocols add to their own: judged by an ``AcceptGate`` at
    ``connection_made``, they begin (their base's ``connection_made``) once it lets them
    through; what arrives before that is kept for the TLS protocol. A mixin, first in
    the bases, so ``super()`` is the protocol's own class."""

    def _gate_init(self, gate: AcceptGate) -> None:
        self._gate = gate
        self.ticket: WaitingTicket | None = None
        self._connected_through = False
        self._early_bytes = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.ticket = self._gate.admit(transport)
        if self.ticket is not None:
            self._gate.connect(cast(GatedProtocol, self), transport, self.ticket, self._through)

    def _through(self, transport: asyncio.BaseTransport) -> None:
        self._connected_through = True
        super().connection_made(transport)  # type: ignore[misc]

    def data_received(self, data: bytes) -> None:
        if self._connected_through:
            super().data_received(data)  # type: ignore[misc]
        else:
            self._early_bytes += data

    def take_early_bytes(self) -> bytes:
        early, self._early_bytes = bytes(self._early_bytes), bytearray()
        return early

    def connection_lost(self, exc: Exception | None) -> None:
        if self.ticket is not None:
            self.ticket.leave()
        if self._connected_through:
            super().connection_lost(exc)  # type: ignore[misc]


class GatedStreamProtocol(_Gated, asyncio.StreamReaderProtocol):
    """The TCP port's protocol: asyncio's streams, admitted by an ``AcceptGate`` first."""

    def __init__(
        self,
        gate: AcceptGate,
        on_connection: Callable[[asyncio.StreamReader, asyncio.StreamWriter, WaitingTicket], Any],
        limit: int = 2**16,
    ) -> None:
        super().__init__(asyncio.StreamReader(limit=limit), self._connected)
        self._gate_init(gate)
        self._on_connection = on_connection

    def _connected(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> Any:
        assert self.ticket is not None
        return self._on_connection(reader, writer, self.ticket)


class GatedWebSocketConnection(_Gated, ServerConnection):
    """The WebSocket port's connection (websockets' ``create_connection``), admitted by an
    ``AcceptGate`` before its HTTP upgrade is read."""

    def __init__(self, *args: Any, gate: AcceptGate, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._gate_init(gate)
