"""Epic's JSONLiveLink over UDP: each frame as exactly the plugin's datagram
``{"<Subject>": [records]}``, in ``--udp-coordinates`` (Unreal's by default), quaternions
xyzw. Epic's plugin reads bone records only, so curves are not sent.

``serve --udp-target HOST:PORT`` sends every session's frames; the tools that send frames
themselves take ``--udp HOST:PORT``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import Retarget
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.protocol.codec import encode_json
from gesturestream.protocol.formats import livelink_datagram
from gesturestream.protocol.messages import COORDINATES, Start
from gesturestream.server.framer import Framer
from gesturestream.server.metrics import Metrics
from gesturestream.server.sinks.base import Role, SinkContext, UdpSink, UdpTarget, parse_host_port


@dataclass(frozen=True)
class JsonLiveLinkUdpSettings:
    target: tuple[str, int]
    coordinates: str = "unreal"  # what Epic's plugin expects

    def __post_init__(self) -> None:
        if self.coordinates not in COORDINATES:
            raise ValueError(f"udp coordinates must be one of {', '.join(COORDINATES)}")


class JsonLiveLinkUdpSink(UdpSink):
    name = "jsonlivelink-udp"

    def __init__(self, udp: UdpTarget, coordinates: str, metrics: Metrics | None) -> None:
        super().__init__(udp, metrics)
        self._coordinates = coordinates

    def open(
        self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...] = (), humanoid: Retarget | None = None
    ) -> _JsonLiveLinkStream:
        return _JsonLiveLinkStream(self, subject, Framer(skeleton, "livelink", "xyzw", self._coordinates))

    def _count(self, metrics: Metrics) -> None:
        metrics.udp_datagrams_sent_total += 1


class _JsonLiveLinkStream:
    def __init__(self, sink: JsonLiveLinkUdpSink, subject: str, framer: Framer) -> None:
        self._sink, self._subject, self._framer = sink, subject, framer

    def publish(self, frame: MotionFrame) -> None:
        records = self._framer.livelink_records(frame.translations, frame.rotations)
        self._sink.send(encode_json(livelink_datagram(self._subject, records)).encode("ascii"))

    def close(self) -> None:
        pass


class JsonLiveLinkUdpPlugin:
    name = JsonLiveLinkUdpSink.name

    def add_arguments(self, parser: argparse.ArgumentParser, role: Role) -> None:
        flag, what = ("--udp-target", "also send every frame") if role == "serve" else ("--udp", "send the frames")
        parser.add_argument(
            flag, dest="udp_target", type=parse_host_port, metavar="HOST:PORT",
            help=f"{what} as JSONLiveLink datagrams (Epic's plugin) to HOST:PORT",
        )  # fmt: skip
        parser.add_argument(
            "--udp-coordinates", default="unreal", choices=COORDINATES, help="the datagrams' coordinates (default: Unreal's)"
        )

    def settings_from_args(self, args: argparse.Namespace) -> JsonLiveLinkUdpSettings | None:
        if args.udp_target is None:
            return None
        return JsonLiveLinkUdpSettings(args.udp_target, args.udp_coordinates)

    async def build(self, settings: JsonLiveLinkUdpSettings, ctx: SinkContext) -> JsonLiveLinkUdpSink:
        return JsonLiveLinkUdpSink(await UdpTarget.open(settings.target), settings.coordinates, ctx.metrics)

    async def for_session(self, start: Start, peer_host: str, ctx: SinkContext) -> None:
        return None  # a session's own datagrams go by its connection; the server's target is the operator's


PLUGIN = JsonLiveLinkUdpPlugin()
