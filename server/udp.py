"""UDP out: each frame as exactly Epic's JSONLiveLink datagram ``{"<Subject>": [records]}``.

UDP has no backpressure; a datagram that cannot be sent now is dropped by the kernel
or by us, never queued without bound.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from protocol.codec import encode_json
from protocol.formats import livelink_datagram
from server.metrics import Metrics

log = logging.getLogger(__name__)

MAX_DATAGRAM_BYTES = 65_507


class _Protocol(asyncio.DatagramProtocol):
    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable and the like: the listener is not up yet; keep sending.
        log.debug("udp send error: %s", exc)


class UdpSender:
    def __init__(self, transport: asyncio.DatagramTransport, metrics: Metrics) -> None:
        self._transport = transport
        self._metrics = metrics
        self.dropped_oversize = 0

    @classmethod
    async def connect(cls, host: str, port: int, metrics: Metrics) -> UdpSender:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(_Protocol, remote_addr=(host, port))
        return cls(transport, metrics)

    def send(self, subject: str, records: list[dict[str, Any]]) -> None:
        payload = encode_json(livelink_datagram(subject, records)).encode("ascii")
        if len(payload) > MAX_DATAGRAM_BYTES:
            self.dropped_oversize += 1
            return
        self._transport.sendto(payload)
        self._metrics.udp_datagrams_sent_total += 1

    def close(self) -> None:
        self._transport.close()
