"""What every sink is and gets: the ``SinkPlugin`` / ``Sink`` / ``SinkStream`` protocols,
the ``SinkContext`` a sink is built with, a session's ``SessionOutputs``, ``UdpTarget``
(a datagram destination that never blocks) and ``UdpSink`` (what the UDP sinks share).

A plug-in (one module under server/sinks/, one line in ``SINKS``) owns its settings
block, its command-line options (the same for ``serve`` and the tools that send frames
themselves: ``track``, ``replay``, ``play-bvh``) and how it is built: once for the server
(``build``, from its settings in ``ServerConfig.sinks``) and, if a ``start`` may ask for
one, per session (``for_session``). A built ``Sink`` opens one ``SinkStream`` per session
(its subject, skeleton, curve names and, for a session in a target skeleton, that
skeleton as a humanoid: what VMC needs of it); the session publishes each frame
(``models/motion/frame.MotionFrame``) once, when it leaves, paced as the stream. Streams never
block and never queue without bound (UDP has no backpressure: a datagram that cannot go
now is lost).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import HumanoidMap, Retarget
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.protocol.messages import Start
from gesturestream.server.metrics import Metrics

log = logging.getLogger(__name__)

MAX_DATAGRAM_BYTES = 65_507
# Who parses a plug-in's options: ``serve`` (e.g. --udp-target) or a tool that sends
# frames itself (track / replay / play-bvh: e.g. --udp). Both land in the same settings.
Role = Literal["serve", "tool"]


@dataclass(frozen=True)
class SinkContext:
    """What a sink may draw on besides its own settings, given when it is built."""

    metrics: Metrics | None = None  # the server's counters; None in the tools
    library: ClipLibrary | None = None  # rest poses for retargeting; None: the bundled clips
    humanoid_map: HumanoidMap | None = None  # a --clips skeleton's HumanBodyBones map


class SinkStream(Protocol):
    def publish(self, frame: MotionFrame) -> None: ...
    def close(self) -> None: ...


class Sink(Protocol):
    name: str

    def open(self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...], humanoid: Retarget | None) -> SinkStream: ...
    def close(self) -> None: ...


class SinkPlugin(Protocol):
    """One output kind: its options, its settings block, how it is built."""

    name: str

    def add_arguments(self, parser: argparse.ArgumentParser, role: Role) -> None: ...
    def settings_from_args(self, args: argparse.Namespace) -> Any:
        """This sink's settings block from parsed options; None: not asked for."""
        ...

    async def build(self, settings: Any, ctx: SinkContext) -> Sink: ...
    async def for_session(self, start: Start, peer_host: str, ctx: SinkContext) -> Sink | None:
        """The sink a ``start`` asks for (to the client's own host only), else None."""
        ...


class SessionOutputs:
    """One session's streams, one per sink: publish a pose to all of them."""

    def __init__(
        self,
        sinks: list[Sink],
        subject: str,
        skeleton: Skeleton,
        curve_names: tuple[str, ...] = (),
        humanoid: Retarget | None = None,
    ) -> None:
        """``humanoid``: ``skeleton`` as a humanoid when it is a session's target skeleton
        (None: a sink finds the served skeleton's own)."""
        self._describe = (subject, skeleton, curve_names, humanoid)
        self.streams = [sink.open(*self._describe) for sink in sinks]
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


class UdpSink:
    """A sink whose payloads all go to one ``UdpTarget``: ``send`` counts each payload
    sent in the server's metrics (``_count``, the subclass's own counter), ``close``
    closes the target."""

    name: str

    def __init__(self, udp: UdpTarget, metrics: Metrics | None) -> None:
        self._udp = udp
        self._metrics = metrics

    def _count(self, metrics: Metrics) -> None:
        raise NotImplementedError

    def send(self, payload: bytes) -> None:
        if self._udp.send(payload) and self._metrics is not None:
            self._count(self._metrics)

    def close(self) -> None:
        self._udp.close()


def parse_host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)
