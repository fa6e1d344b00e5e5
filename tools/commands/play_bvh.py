"""``gesturestream play-bvh FILE``: stream a BVH at its frame rate to a UDP JSONLiveLink
endpoint (Epic's plugin), a VMC receiver (VTuber apps) and/or WebSocket watchers — the
thesis's mocap-driven path."""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path
from typing import Any

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.humanoid import HumanoidMapError
from gesturestream.protocol.messages import Ready
from gesturestream.server.framer import Framer
from gesturestream.server.sinks import add_sink_arguments, sink_settings_from_args
from gesturestream.tools.client.frames import read_bvh_for_command
from gesturestream.tools.commands.broadcast import WATCHER_QUEUE_FRAMES, Broadcaster
from gesturestream.tools.errors import CommandError


def bvh_broadcast_material(path: Path, subject: str, coordinates: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The ``ready`` message and livelink frames for a BVH file."""
    motion = read_bvh(path)
    framer = Framer(motion.skeleton, "livelink", "xyzw", coordinates)
    fps = motion.fps
    translations, rotations = motion.local_translations(), motion.local_rotations()
    frames = [framer.frame(n, n / fps, translations[n], rotations[n]).to_wire() for n in range(motion.frame_count)]
    ready = Ready(
        session_id=f"play-bvh:{path.name}",
        fps=fps,
        subject=subject,
        source="clip",
        format="livelink",
        encoding="json",
        pacing="realtime",
        conventions=framer.conventions_description(),
        skeleton=framer.skeleton_description(),
        clips=({"name": path.stem, "frames": motion.frame_count, "duration_s": round(motion.frame_count / fps, 6)},),
        send_queue_frames=WATCHER_QUEUE_FRAMES,
        duration_s=None,
    ).to_wire()
    return ready, frames


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="BVH file")
    add_sink_arguments(parser, "tool")  # --udp, --vmc, ... (server/sinks/)
    parser.add_argument("--humanoid-map", type=Path, metavar="FILE", help="HumanBodyBones map for a skeleton not bundled")
    parser.add_argument("--ws-port", type=int, default=None, help="serve WebSocket watchers on this port")
    parser.add_argument("--host", default="127.0.0.1", help="WebSocket bind address")
    parser.add_argument("--subject", default="gesturestream")
    parser.add_argument("--coordinates", default="unreal", choices=["authored", "unreal", "unity"])
    parser.add_argument("--loop", action="store_true", help="loop until interrupted")


async def _play(args: argparse.Namespace) -> None:
    ready, frames = bvh_broadcast_material(args.file, args.subject, args.coordinates)
    broadcaster = Broadcaster(ready, frames, loop=args.loop)
    await broadcaster.play_to(sink_settings_from_args(args), args.host, args.ws_port, "play-bvh", args.humanoid_map)


def run(args: argparse.Namespace) -> int:
    if not sink_settings_from_args(args) and args.ws_port is None:
        raise CommandError("give --udp HOST:PORT, --vmc HOST:PORT and/or --ws-port PORT")
    read_bvh_for_command(args.file)  # a missing or broken file: one line, before any socket opens
    try:
        asyncio.run(_play(args))
    except HumanoidMapError as error:
        raise CommandError(str(error)) from None
    except KeyboardInterrupt:
        return 130
    return 0
