"""Where frames go besides a session's own connection: sinks.

A sink is built once from the server's config (``build_sinks``: every registered
factory gets the config and returns a sink or None) and serves every session: at a
session's start it opens a ``SinkStream`` for that session's subject, skeleton and curve
names (``ready.curves``; empty for sources without curves);
the session publishes each frame (``models/motion.MotionFrame``) once, when it leaves
(paced as the stream), and each stream encodes it in its own format and coordinates. Streams never block and never
queue without bound (UDP has no backpressure: a datagram that cannot go now is lost).

The session's own connection is not a sink: it is the one output with backpressure
(asap sessions wait for their client) and batched framing (server/framer.py).

A new output is one module with a sink class and one ``register_sink`` call (see
docs/ARCHITECTURE.md for a toy sink); ``JsonLiveLinkUdpSink`` below is the first.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from typing import Protocol

from gesturestream.models.motion import MotionFrame
from gesturestream.models.skeleton import Skeleton
from gesturestream.protocol.codec import encode_json
from gesturestream.protocol.formats import livelink_datagram
from gesturestream.protocol.messages import Start
from gesturestream.server.config import ServerConfig
from gesturestream.server.framer import Framer
from gesturestream.server.metrics import Metrics

log = logging.getLogger(__name__)

MAX_DATAGRAM_BYTES = 65_507


class SinkStream(Protocol):
    def publish(self, frame: MotionFrame) -> None: ...
    def close(self) -> None: ...


class Sink(Protocol):
    name: str

    def open(self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...]) -> SinkStream: ...
    def close(self) -> None: ...


SinkFactory = Callable[[ServerConfig, Metrics], Awaitable["Sink | None"]]
SINK_FACTORIES: dict[str, SinkFactory] = {}
# A session's own sinks, asked for in its start (e.g. ``vmc_port``): built at the
# session's start from the start message and the client's host, closed at its end.
SessionSinkFactory = Callable[[Start, str, Metrics], Awaitable["Sink | None"]]
SESSION_SINK_FACTORIES: dict[str, SessionSinkFactory] = {}


def register_sink(name: str, factory: SinkFactory) -> None:
    SINK_FACTORIES[name] = factory


def register_session_sink(name: str, factory: SessionSinkFactory) -> None:
    SESSION_SINK_FACTORIES[name] = factory


async def build_session_sinks(start: Start, client_host: str, metrics: Metrics) -> list[Sink]:
    """The sinks this session's start asks for."""
    sinks: list[Sink] = []
    for factory in SESSION_SINK_FACTORIES.values():
        sink = await factory(start, client_host, metrics)
        if sink is not None:
            sinks.append(sink)
    return sinks


async def build_sinks(config: ServerConfig, metrics: Metrics) -> list[Sink]:
    """The sinks this config asks for, in registration order."""
    sinks: list[Sink] = []
    for factory in SINK_FACTORIES.values():
        sink = await factory(config, metrics)
        if sink is not None:
            sinks.append(sink)
    return sinks


class SessionOutputs:
    """One session's streams, one per sink: publish a pose to all of them."""

    def __init__(self, sinks: list[Sink], subject: str, skeleton: Skeleton, curve_names: tuple[str, ...] = ()) -> None:
        self._describe = (subject, skeleton, curve_names)
        self.streams = [sink.open(subject, skeleton, curve_names) for sink in sinks]
        self._own_sinks: list[Sink] = []

    def add_own(self, sinks: list[Sink]) -> None:
        """Sinks of this session alone (``build_session_sinks``): closed with it."""
        self._own_sinks += sinks
        self.streams += [sink.open(*self._describe) for sink in sinks]

    def publish(self, frame: MotionFrame) -> None:
        for stream in self.streams:
            stream.publish(frame)

    def close(self) -> None:
        for stream in self.streams:
            stream.close()
        for sink in self._own_sinks:
            sink.close()


# ------------------------------------------------------------------ JSONLiveLink over UDP


class _DatagramProtocol(asyncio.DatagramProtocol):
    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable and the like: the listener is not up yet; keep sending.
        log.debug("udp send error: %s", exc)


class UdpTarget:
    """One UDP destination for a sink: never blocks, drops a payload too big for a datagram."""

    def __init__(self, transport: asyncio.DatagramTransport) -> None:
        self._transport = transport
        self.dropped_oversize = 0

    @classmethod
    async def open(cls, target: tuple[str, int]) -> UdpTarget:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(_DatagramProtocol, remote_addr=target)
        return cls(transport)

    def send(self, payload: bytes) -> bool:
        """False: too big, not sent (counted)."""
        if len(payload) > MAX_DATAGRAM_BYTES:
            self.dropped_oversize += 1
            return False
        self._transport.sendto(payload)
        return True

    def close(self) -> None:
        self._transport.close()


class JsonLiveLinkUdpSink:
    """Each frame as exactly Epic's JSONLiveLink datagram ``{"<Subject>": [records]}``,
    in ``udp_coordinates`` (Unreal's by default), quaternions xyzw. Epic's plugin reads
    bone records only, so curves are not sent."""

    name = "jsonlivelink-udp"

    def __init__(self, udp: UdpTarget, coordinates: str, metrics: Metrics) -> None:
        self._udp = udp
        self._coordinates = coordinates
        self._metrics = metrics

    @classmethod
    async def from_config(cls, config: ServerConfig, metrics: Metrics) -> JsonLiveLinkUdpSink | None:
        if config.udp_target is None:
            return None
        return await cls.to_target(config.udp_target, config.udp_coordinates, metrics)

    @classmethod
    async def to_target(cls, target: tuple[str, int], coordinates: str, metrics: Metrics) -> JsonLiveLinkUdpSink:
        return cls(await UdpTarget.open(target), coordinates, metrics)

    def open(self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...] = ()) -> _JsonLiveLinkStream:
        return _JsonLiveLinkStream(self, subject, Framer(skeleton, "livelink", "xyzw", self._coordinates))

    def send(self, payload: bytes) -> None:
        if self._udp.send(payload):
            self._metrics.udp_datagrams_sent_total += 1

    def close(self) -> None:
        self._udp.close()


class _JsonLiveLinkStream:
    def __init__(self, sink: JsonLiveLinkUdpSink, subject: str, framer: Framer) -> None:
        self._sink, self._subject, self._framer = sink, subject, framer

    def publish(self, frame: MotionFrame) -> None:
        records = self._framer.livelink_records(frame.translations, frame.rotations)
        self._sink.send(encode_json(livelink_datagram(self._subject, records)).encode("ascii"))

    def close(self) -> None:
        pass


register_sink(JsonLiveLinkUdpSink.name, JsonLiveLinkUdpSink.from_config)
