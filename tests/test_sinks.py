"""Sinks (server/sinks.py): a sink registered beside the JSONLiveLink UDP one sees
every frame of clip and speech sessions, once, in order, equal to what the session's
own client gets; its streams close when the sessions end; a config that asks for no
sink gets none."""

import asyncio

import numpy as np
import pytest

from gesturestream.models.motion import MotionFrame
from gesturestream.models.skeleton import Skeleton
from gesturestream.protocol import client as messages
from gesturestream.server import sinks
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.framer import Framer
from gesturestream.tools.client import clip_inputs, run_session, speech_inputs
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
        self.closed: list[str] = []
        self.shut = False

    def open(self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...]) -> _Stream:
        self.skeletons[subject] = skeleton
        return _Stream(self, subject)

    def close(self) -> None:
        self.shut = True


@pytest.fixture
def recording_sink():
    made: list[RecordingSink] = []

    async def factory(config, metrics):
        made.append(RecordingSink())
        return made[-1]

    sinks.register_sink(RecordingSink.name, factory)
    yield made
    del sinks.SINK_FACTORIES[RecordingSink.name]


def _as_wire(framer: Framer, frame: MotionFrame) -> dict:
    return framer.frame(frame.seq, frame.time_s, frame.translations, frame.rotations).to_wire()


async def test_a_registered_sink_sees_every_frame_of_every_session(recording_sink):
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, inference="thread"))
    await server.start()
    try:
        (sink,) = [s for s in server.sinks if isinstance(s, RecordingSink)]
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
        framer = Framer(sink.skeletons[subject], "livelink", "xyzw", "authored")
        assert [_as_wire(framer, f) for f in seen] == result.frames  # the client's frames, pose for pose


async def test_sinks_are_built_from_config(recording_sink):
    config = ServerConfig(ws_port=0, tcp_port=None, speech=False, udp_target=("127.0.0.1", 9))
    built = await sinks.build_sinks(config, GestureServer(config).metrics)
    try:
        assert [s.name for s in built] == ["jsonlivelink-udp", RecordingSink.name]
    finally:
        for sink in built:
            sink.close()


async def test_the_toy_sink_in_the_architecture_doc_works(tmp_path, monkeypatch):
    """The example in docs/ARCHITECTURE.md ("Adding an output"), run as written."""
    import re
    from pathlib import Path

    doc = (Path(__file__).parents[1] / "docs" / "ARCHITECTURE.md").read_text()
    (code,) = re.findall(r"```python\n(# server/sinks_hands.py.*?)```", doc, flags=re.S)
    assert len(code.splitlines()) <= 50
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "sinks_hands.py", "exec"), {"__name__": "sinks_hands"})
    try:
        server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
        await server.start()
        try:
            url = f"ws://127.0.0.1:{server.ws_port}/"
            start = messages.start(subject="toy", pacing="realtime", duration_s=2.0)
            result = await asyncio.wait_for(run_session(url, start, clip_inputs(["raise_right_hand"])), scaled(30))
        finally:
            await server.stop()
    finally:
        del sinks.SINK_FACTORIES["hand-height"]
    rows = [line.split("\t") for line in (tmp_path / "hands.tsv").read_text().splitlines()]
    assert [int(seq) for _, seq, _ in rows] == list(range(len(result.frames))) == list(range(60))
    assert {subject for subject, _, _ in rows} == {"toy"}
    heights = [float(h) for _, _, h in rows]
    assert max(heights) - min(heights) > 5  # the right hand rises
