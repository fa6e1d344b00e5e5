"""The face as the Live Link Face app sends it (protocol/livelinkface.py): one UDP packet
per frame of every session with the ARKit curves (speech sessions with a face), so
Unreal's Live Link Face source (what MetaHuman faces read) animates with no plugin of
ours. The subject is the session's; the frame time counts the session's time in 60 fps
frames, as the app's does; sessions without the curves send nothing.

``serve --livelinkface-target HOST:PORT`` sends every session's face; ``start``'s
``livelinkface_port`` sends one session's to the client's own host (as VMC's port).
Unreal listens on 11111 by default.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from gesturestream.models.face.model import ARKIT_CURVES
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import Retarget
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.protocol.livelinkface import LiveLinkFacePacket, encode
from gesturestream.protocol.messages import Start
from gesturestream.server.metrics import Metrics
from gesturestream.server.sinks.base import Role, SinkContext, UdpSink, UdpTarget, parse_host_port

DEFAULT_LIVELINKFACE_PORT = 11111  # Unreal's Live Link Face source
DEVICE_ID = "gesturestream"
FRAME_RATE = 60  # the app's frame time unit


@dataclass(frozen=True)
class LiveLinkFaceSettings:
    target: tuple[str, int]


class LiveLinkFaceSink(UdpSink):
    name = "livelinkface"

    def open(
        self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...] = (), humanoid: Retarget | None = None
    ) -> _LiveLinkFaceStream:
        return _LiveLinkFaceStream(self, subject, curve_names)

    def _count(self, metrics: Metrics) -> None:
        metrics.livelinkface_packets_sent_total += 1


class _LiveLinkFaceStream:
    def __init__(self, sink: LiveLinkFaceSink, subject: str, curve_names: tuple[str, ...]) -> None:
        self._sink, self._subject = sink, subject
        position = {name: index for index, name in enumerate(curve_names)}
        # Where each of the packet's values is among the session's curves (all of them, or no face).
        self._order = [position[name] for name in ARKIT_CURVES] if set(ARKIT_CURVES) <= set(position) else None

    def publish(self, frame: MotionFrame) -> None:
        if self._order is None or frame.curves is None:
            return
        values = np.asarray(frame.curves, np.float64)[self._order]
        frames_60, fraction = divmod(frame.time_s * FRAME_RATE, 1.0)
        packet = LiveLinkFacePacket(
            DEVICE_ID, self._subject, int(frames_60), float(fraction), FRAME_RATE, 1, tuple(values.tolist())
        )
        self._sink.send(encode(packet))

    def close(self) -> None:
        pass


class LiveLinkFacePlugin:
    name = LiveLinkFaceSink.name

    def add_arguments(self, parser: argparse.ArgumentParser, role: Role) -> None:
        flag, what = ("--livelinkface-target", "also send every face") if role == "serve" else ("--livelinkface", "send the face")
        parser.add_argument(
            flag, dest="livelinkface_target", type=parse_host_port, metavar="HOST:PORT",
            help=f"{what} as Live Link Face app packets (Unreal's ARKit face source; its default port is "
            f"{DEFAULT_LIVELINKFACE_PORT})",
        )  # fmt: skip

    def settings_from_args(self, args: argparse.Namespace) -> LiveLinkFaceSettings | None:
        return None if args.livelinkface_target is None else LiveLinkFaceSettings(args.livelinkface_target)

    async def build(self, settings: LiveLinkFaceSettings, ctx: SinkContext) -> LiveLinkFaceSink:
        return LiveLinkFaceSink(await UdpTarget.open(settings.target), ctx.metrics)

    async def for_session(self, start: Start, peer_host: str, ctx: SinkContext) -> LiveLinkFaceSink | None:
        """``start.livelinkface_port``: this session's face to the client's own host only."""
        if start.livelinkface_port is None:
            return None
        return await self.build(LiveLinkFaceSettings((peer_host, start.livelinkface_port)), ctx)


PLUGIN = LiveLinkFacePlugin()
