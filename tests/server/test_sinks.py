"""Sinks (server/sinks/): a plug-in listed beside the JSONLiveLink UDP one sees
every frame of clip and speech sessions, once, in order, equal to what the session's
own client gets; its streams close when the sessions end; a config that asks for no
sink gets none."""

import asyncio

import numpy as np
import pytest

from gesturestream.models.face.model import ARKIT_CURVES
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import Retarget
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.protocol import client as messages
from gesturestream.server import sinks
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.framer import Framer
from gesturestream.server.sinks.jsonlivelink_udp import JsonLiveLinkUdpSettings
from gesturestream.tools.client.run import clip_inputs, run_session, speech_inputs
from tests.conftest import scaled


class _Stream:
    def __init__(self, record: "RecordingSink", subject: str) -> None:
        self.record, self.subject = record, subject
        record.frames[subject] = []

    def publish(self, frame: MotionFrame) -> None:
        self.record.frames[self.subject].append(frame)

    def close(self) -> None:
        self.record.closed.append(self.subject)


class RecordingSink:
    name = "recording-test"

    def __init__(self) -> None:
        self.frames: dict[str, list[MotionFrame]] = {}
        self.skeletons: dict[str, Skeleton] = {}
        self.curve_names: dict[str, tuple[str, ...]] = {}
        self.closed: list[str] = []
        self.shut = False

    def open(self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...], humanoid: Retarget | None) -> _Stream:
        self.skeletons[subject] = skeleton
        self.curve_names[subject] = curve_names
        return _Stream(self, subject)

    def close(self) -> None:
        self.shut = True


class RecordingPlugin:
    """A sink plug-in for tests: on when its settings block is in ServerConfig.sinks."""

    name = RecordingSink.name

    def __init__(self) -> None:
        self.made: list[RecordingSink] = []

    def add_arguments(self, parser, role) -> None:
        parser.add_argument("--record-frames", action="store_true")

    def settings_from_args(self, args):
        return True if args.record_frames else None

    async def build(self, settings, ctx) -> RecordingSink:
        self.made.append(RecordingSink())
        return self.made[-1]

    async def for_session(self, start, peer_host, ctx) -> None:
        return None


@pytest.fixture
def recording_plugin():
    return RecordingPlugin()


def _as_wire(framer: Framer, frame: MotionFrame) -> dict:
    return framer.frame(frame.seq, frame.time_s, frame.translations, frame.rotations, frame.curves).to_wire()


@pytest.mark.sockets
async def test_a_registered_sink_sees_every_frame_of_every_session(recording_plugin):
    config = ServerConfig(ws_port=0, tcp_port=None, inference="thread", sinks={RecordingSink.name: True})
    server = GestureServer(config, sink_plugins=(*sinks.SINKS, recording_plugin))
    await server.start()
    try:
        (sink,) = recording_plugin.made
        assert [s.name for s in server.sinks] == [RecordingSink.name]  # no UDP target: no UDP sink
        url = f"ws://127.0.0.1:{server.ws_port}/"
        clip = run_session(
            url,
            messages.start(subject="clip-one", pacing="asap", duration_s=2.0),
            clip_inputs(["bye"]),
        )
        pcm = (np.sin(np.linspace(0, 600, 32000)) * 8000).astype("<i2").tobytes()
        speech = run_session(
            url,
            messages.start(subject="speech-one", source="speech", pacing="asap", words_wait_s=0),
            speech_inputs(pcm, 16000, [], 40, realtime=False),
        )
        clip_result, speech_result = await asyncio.wait_for(asyncio.gather(clip, speech), scaled(60))
    finally:
        await server.stop()
    assert sink.shut and sorted(sink.closed) == ["clip-one", "speech-one"]
    for subject, result in (("clip-one", clip_result), ("speech-one", speech_result)):
        seen = sink.frames[subject]
        assert [f.seq for f in seen] == list(range(len(result.frames))) and len(seen) >= 60
        framer = Framer(sink.skeletons[subject], "livelink", "xyzw", "authored", curve_names=sink.curve_names[subject])
        assert [_as_wire(framer, f) for f in seen] == result.frames  # the client's frames, pose (and face) for pose
    assert sink.curve_names == {"clip-one": (), "speech-one": ARKIT_CURVES}  # speech has a face, clips have none


@pytest.mark.sockets
async def test_sinks_are_built_from_settings_in_plugin_order_and_a_typo_is_refused(recording_plugin):
    plugins = (*sinks.SINKS, recording_plugin)
    settings = {RecordingSink.name: True, "jsonlivelink-udp": JsonLiveLinkUdpSettings(("127.0.0.1", 9))}
    built = await sinks.build_sinks(settings, sinks.SinkContext(), plugins)
    try:
        assert [s.name for s in built] == ["jsonlivelink-udp", RecordingSink.name]
    finally:
        for sink in built:
            sink.close()
    with pytest.raises(ValueError, match="no such sink: jsonlivelink"):
        await sinks.build_sinks({"jsonlivelink": JsonLiveLinkUdpSettings(("127.0.0.1", 9))}, sinks.SinkContext(), plugins)
    assert await sinks.build_sinks({}, sinks.SinkContext(), plugins) == []


@pytest.mark.unit
def test_serve_and_the_tools_parse_a_sinks_options_into_the_same_settings(recording_plugin):
    """Each plug-in's options: ``serve --udp-target`` and a tool's ``--udp`` give one
    settings block; a plug-in's own option reaches its settings through the real parsers."""
    import argparse

    from gesturestream.server.cli import add_arguments as serve_arguments
    from gesturestream.server.cli import config_from_args
    from gesturestream.server.sinks.vmc import VmcSettings
    from gesturestream.tools.commands.replay import add_arguments as replay_arguments

    serve, replay = argparse.ArgumentParser(), argparse.ArgumentParser()
    serve_arguments(serve)
    replay_arguments(replay)
    served = config_from_args(
        serve.parse_args(["--udp-target", "10.0.0.2:54321", "--udp-coordinates", "unity", "--vmc-target", "h:39539"])
    )
    replayed = sinks.sink_settings_from_args(
        replay.parse_args(["x.jsonl", "--udp", "10.0.0.2:54321", "--udp-coordinates", "unity", "--vmc", "h:39539"])
    )
    expected = {"jsonlivelink-udp": JsonLiveLinkUdpSettings(("10.0.0.2", 54321), "unity"), "vmc": VmcSettings(("h", 39539))}
    assert served.sinks == replayed == expected
    assert config_from_args(serve.parse_args([])).sinks == {}
    own = argparse.ArgumentParser()
    sinks.add_sink_arguments(own, "tool", (*sinks.SINKS, recording_plugin))
    parsed = own.parse_args(["--record-frames"])
    assert sinks.sink_settings_from_args(parsed, (*sinks.SINKS, recording_plugin)) == {RecordingSink.name: True}


@pytest.mark.sockets
async def test_the_toy_sink_in_the_architecture_doc_works(tmp_path, monkeypatch):
    """The example in docs/ARCHITECTURE.md ("Adding an output"), run as written: its
    module, plus its one line in SINKS, switched on by its own ``serve`` option."""
    import argparse
    import re
    from pathlib import Path

    from gesturestream.server.cli import add_arguments as serve_arguments
    from gesturestream.server.cli import config_from_args

    doc = (Path(__file__).parents[2] / "docs" / "ARCHITECTURE.md").read_text()
    (code,) = re.findall(r"```python\n(# server/sinks/hand_height.py.*?)```", doc, flags=re.S)
    assert len(code.splitlines()) <= 60
    module: dict = {"__name__": "hand_height"}
    exec(compile(code, "hand_height.py", "exec"), module)
    plugins = (*sinks.SINKS, module["PLUGIN"])
    parser = argparse.ArgumentParser()
    serve_arguments(parser, plugins)
    options = ["--ws-port", "0", "--tcp-port", "off", "--no-speech", "--hand-height-file", str(tmp_path / "hands.tsv")]
    config = config_from_args(parser.parse_args(options), plugins)
    server = GestureServer(config, sink_plugins=plugins)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        start = messages.start(subject="toy", pacing="realtime", duration_s=2.0)
        result = await asyncio.wait_for(run_session(url, start, clip_inputs(["raise_right_hand"])), scaled(30))
    finally:
        await server.stop()
    rows = [line.split("\t") for line in (tmp_path / "hands.tsv").read_text().splitlines()]
    assert [int(seq) for _, seq, _ in rows] == list(range(len(result.frames))) == list(range(60))
    assert {subject for subject, _, _ in rows} == {"toy"}
    heights = [float(h) for _, _, h in rows]
    assert max(heights) - min(heights) > 5  # the right hand rises
