"""The Live Link Face app in (the thesis's pass-through, chapter 3.1): ``serve
--livelinkface-port P`` listens for the app's UDP packets (protocol/livelinkface.py) and
keeps each phone subject's latest face; a session whose ``start`` names one
(``face_subject``) carries that face on its frames, taken as each frame leaves, so the
face is at most a frame older than the phone's last packet, while the body comes from
the session's own source (speech, a clip, video).

Bad packets are counted by reason (``gesturestream_livelinkface_packets_dropped_total``)
and dropped; a packet never raises, never waits, and at most ``MAX_SUBJECTS`` phones are
remembered (the least recently heard is forgotten first).
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from gesturestream.protocol.livelinkface import LiveLinkFaceError, decode
from gesturestream.server.metrics import Metrics

MAX_SUBJECTS = 64
STALE_S = 0.5  # a phone silent this long no longer drives a face: it goes back to rest


class FaceInput(asyncio.DatagramProtocol):
    def __init__(self, metrics: Metrics, clock: Callable[[], float]) -> None:
        self.metrics = metrics
        self._clock = clock
        self._latest: OrderedDict[str, tuple[float, NDArray[np.float64]]] = OrderedDict()
        self.transport: asyncio.DatagramTransport | None = None

    @classmethod
    async def listen(cls, host: str, port: int, metrics: Metrics) -> FaceInput:
        loop = asyncio.get_running_loop()
        transport, protocol = await loop.create_datagram_endpoint(lambda: cls(metrics, loop.time), local_addr=(host, port))
        protocol.transport = transport  # connection_made runs a loop step later
        return protocol

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.DatagramTransport)
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[str | object, ...]) -> None:
        try:
            packet = decode(data)
        except LiveLinkFaceError as error:
            self.metrics.livelinkface_packets_dropped_total[error.code] += 1
            return
        self.metrics.livelinkface_packets_received_total += 1
        if not packet.values:
            return  # a subject announcement: no face yet
        self._latest[packet.subject] = (self._clock(), np.asarray(packet.values, np.float64))
        self._latest.move_to_end(packet.subject)
        while len(self._latest) > MAX_SUBJECTS:
            self._latest.popitem(last=False)

    def error_received(self, exc: Exception) -> None:
        pass  # an ICMP error from a sender: nothing to do for a listener

    def latest(self, subject: str) -> NDArray[np.float64] | None:
        """The subject's last face (``ARKIT_CURVES`` order), None if none came within STALE_S."""
        entry = self._latest.get(subject)
        if entry is None or self._clock() - entry[0] > STALE_S:
            return None
        return entry[1]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
