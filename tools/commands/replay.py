"""``gesturestream replay REC``: re-send a recording's inputs to a server with their
original timing (or as fast as possible) and compare the frames with the recorded
ones; or play the recorded frames to a consumer (UDP JSONLiveLink, WebSocket
watchers) with no server and no model at all."""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.server.sinks import add_sink_arguments, sink_settings_from_args
from gesturestream.tools.client.frames import frame_arrays
from gesturestream.tools.client.recording import Event, read_recording
from gesturestream.tools.client.run import Inputs, SessionRefused, SessionResult, run_session
from gesturestream.tools.client.wire import ClientConnection, check_url
from gesturestream.tools.commands.broadcast import Broadcaster
from gesturestream.tools.errors import CommandError


@dataclass(frozen=True)
class Comparison:
    recorded_frames: int
    replayed_frames: int
    identical_frames: int
    max_location_diff: float
    max_rotation_diff: float

    @property
    def identical(self) -> bool:
        return self.recorded_frames == self.replayed_frames == self.identical_frames


@dataclass(frozen=True)
class RecordedSession:
    start: dict[str, Any]
    inputs: list[Event]  # after start
    ready: dict[str, Any]
    ready_t_s: float  # when ready arrived: the inputs' timing is taken from here
    frames: list[dict[str, Any]]


def recorded_session(events: list[Event]) -> RecordedSession:
    inputs = [e for e in events if e.direction == "in"]
    if not inputs or inputs[0].message is None or inputs[0].message.get("type") != "start":
        raise ValueError("the recording does not begin with a start message")
    outputs = [e for e in events if e.direction == "out" and e.message is not None]
    ready = next((e for e in outputs if e.message and e.message.get("type") == "ready"), None)
    if ready is None or ready.message is None:
        raise ValueError("the recording has no ready message")
    frames = [e.message for e in outputs if e.message and e.message.get("type") == "frame"]
    return RecordedSession(inputs[0].message, inputs[1:], ready.message, ready.t_s, frames)


def replay_inputs(recorded: RecordedSession, asap: bool) -> Inputs:
    """Each input sent at its recorded time after ready (or at once with ``asap``)."""

    async def send(connection: ClientConnection, ready: dict[str, Any]) -> None:
        origin = time.monotonic()
        for event in recorded.inputs:
            if not asap:
                delay = origin + (event.t_s - recorded.ready_t_s) - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            if event.audio is not None:
                await connection.send_audio(event.audio)
            elif event.message is not None:
                await connection.send(event.message)

    return send


def rotation_difference_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle of the rotation between quaternions ``a`` and ``b`` (..., 4), degrees.

    From the chord between the unit quaternions (q and -q are one rotation): angle =
    4 arcsin(|a - b| / 2). Not 2 arccos(a . b): the wire's 6-decimal quaternions are
    not exactly unit, and arccos of a dot product a hair under 1 reads 0.2 degrees for
    identical frames."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    b = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -b, b)
    chord = np.linalg.norm(a - b, axis=-1)
    return np.degrees(4 * np.arcsin(np.clip(chord / 2, 0, 1)))


def compare_frames(recorded: list[dict[str, Any]], recorded_ready: dict[str, Any], replayed: SessionResult) -> Comparison:
    identical = sum(1 for a, b in zip(recorded, replayed.frames, strict=False) if a == b)
    max_location = max_rotation = 0.0
    for a, b in zip(recorded, replayed.frames, strict=False):
        location_a, rotation_a = frame_arrays(a, recorded_ready)
        location_b, rotation_b = frame_arrays(b, replayed.ready)
        max_location = max(max_location, float(np.abs(location_a - location_b).max()))
        max_rotation = max(max_rotation, float(rotation_difference_deg(rotation_a, rotation_b).max()))
    return Comparison(len(recorded), len(replayed.frames), identical, max_location, max_rotation)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="a session recording (gesturestream client --record)")
    parser.add_argument("--url", help="re-send the inputs to this server and compare the frames")
    parser.add_argument("--asap", action="store_true", help="re-send inputs without the original timing")
    add_sink_arguments(parser, "tool")  # --udp, --vmc, ...: play the recorded frames there (server/sinks/)
    parser.add_argument("--ws-port", type=int, default=None, help="play the recorded frames to WebSocket watchers on this port")
    parser.add_argument("--host", default="127.0.0.1", help="WebSocket bind address for --ws-port")


def load_recording(path: Path) -> RecordedSession:
    """A recording for the command line: what is wrong with it is one CommandError line."""
    if not path.is_file():
        raise CommandError(f"no such recording: {path} (make one with gesturestream client --record FILE)")
    try:
        _, events = read_recording(path)
        return recorded_session(events)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as error:  # JSONDecodeError is a ValueError
        detail = str(error) if str(error).startswith(str(path)) else f"{path}: {error}"
        raise CommandError(f"not a session recording ({detail}); make one with gesturestream client --record FILE") from None


def run(args: argparse.Namespace) -> int:
    sinks = sink_settings_from_args(args)
    if not (args.url or sinks or args.ws_port is not None):
        raise CommandError("give --url (re-send to a server), --udp, --vmc or --ws-port (play its frames)")
    if args.url:
        check_url(args.url)
    recorded = load_recording(args.recording)
    ready, frames = recorded.ready, recorded.frames
    if args.url:
        try:
            result = asyncio.run(run_session(args.url, recorded.start, replay_inputs(recorded, args.asap)))
        except SessionRefused as refusal:
            raise CommandError(f"the server refused the session: {refusal}") from None
        comparison = compare_frames(frames, ready, result)
        print(json.dumps({**comparison.__dict__, "identical": comparison.identical}, indent=2))
        return 0 if comparison.identical else 1
    if not frames:
        raise CommandError(f"{args.recording}: the recording has no frames to play")
    asyncio.run(Broadcaster(ready, frames).play_to(sinks, args.host, args.ws_port, "replay"))
    return 0
