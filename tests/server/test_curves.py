"""Named curves (face blendshapes and the like) beside the joints: announced in ``ready``,
one value each per frame, in every format and encoding; frames without curves unchanged
(the golden recordings check the bytes). A toy source with curves over a real socket shows
where a new curve set goes."""

import asyncio
import json
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest

from gesturestream.models.motion.frame import MotionFrame
from gesturestream.protocol import client as client_messages
from gesturestream.protocol import messages
from gesturestream.protocol.codec import encode_json
from gesturestream.protocol.formats import CURVE_DECIMALS
from gesturestream.protocol.messages import SOURCE_INPUTS, ClientMessage, SourceInputs, Start
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.framer import Framer
from gesturestream.server.sources import SourceContext, StreamCore
from gesturestream.tools.client.run import run_session
from tests.conftest import scaled

SCHEMA = json.loads((Path(messages.__file__).parent / "schema.json").read_text())
CURVES = ("jawOpen", "mouthSmile_L", "browInnerUp")  # ARKit-style names


def _poses(library, count):
    clip = library.clips["wave_right_hand"]
    return clip.translations[:count], clip.rotations[:count]


def _curve_values(count):
    return np.stack([np.linspace(0, 1, count), np.full(count, 1 / 3), -np.linspace(0, 0.5, count)], axis=1)


FORMATS = [("livelink", "json"), ("livelink-euler", "json"), ("livelink", "msgpack"), ("arrays", "msgpack"), ("arrays", "json")]


@pytest.mark.unit
@pytest.mark.parametrize(("frame_format", "encoding"), FORMATS)
def test_frames_carry_their_curves_in_every_format_and_encoding(library, frame_format, encoding):
    translations, rotations = _poses(library, 4)
    values = _curve_values(4)
    skeleton = library.skeleton
    plain = Framer(skeleton, frame_format, "xyzw", "unity", encoding=encoding)
    curved = Framer(skeleton, frame_format, "xyzw", "unity", encoding=encoding, curve_names=CURVES)
    seqs, times = [0, 1, 2, 3], [0.0, 1 / 30, 2 / 30, 3 / 30]
    without = plain.frames(seqs, times, translations, rotations)
    with_curves = curved.frames(seqs, times, translations, rotations, values)
    frame_schema = {**SCHEMA, "$ref": "#/$defs/frame"}
    for index, (bare, message) in enumerate(zip(without, with_curves, strict=True)):
        wire = message.to_wire()
        # through the session's encoding, as a client parses it
        parsed = json.loads(encode_json(wire)) if encoding == "json" else msgpack.unpackb(msgpack.packb(wire))
        expected = np.round(values[index], CURVE_DECIMALS).tolist()  # curves carry 4 decimals, joints 6
        if frame_format == "arrays":
            assert parsed["curves"] == expected  # a block in the announced order
        else:
            assert parsed["curves"] == dict(zip(CURVES, expected, strict=True))
        assert {k: v for k, v in parsed.items() if k != "curves"} == bare.to_wire()  # the joints untouched
        assert "curves" not in bare.to_wire()
        jsonschema.validate(parsed, frame_schema)
        if message.body_json:  # the fast writers give what the generic encoder gives
            assert json.loads(message.json_text()) == json.loads(encode_json(wire))
        if message.body_msgpack:
            assert message.msgpack_bytes() == msgpack.packb(wire)


@pytest.mark.unit
def test_fifty_two_curves_fit_the_msgpack_writer(library):
    """ARKit's 52: past msgpack's 15-element fixarray."""
    names = tuple(f"curve{index}" for index in range(52))
    translations, rotations = _poses(library, 2)
    values = np.random.default_rng(1).uniform(0, 1, (2, 52))
    framer = Framer(library.skeleton, "arrays", "xyzw", "authored", encoding="msgpack", curve_names=names)
    for message, row in zip(framer.frames([0, 1], [0.0, 0.1], translations, rotations, values), values, strict=True):
        assert message.msgpack_bytes() == msgpack.packb(message.to_wire())
        assert msgpack.unpackb(message.msgpack_bytes())["curves"] == np.round(row, CURVE_DECIMALS).tolist()


@pytest.mark.unit
def test_curves_must_match_what_was_announced(library):
    translations, rotations = _poses(library, 2)
    framer = Framer(library.skeleton, "livelink", "xyzw", "authored", encoding="json", curve_names=CURVES)
    with pytest.raises(ValueError, match="curves"):
        framer.frames([0, 1], [0.0, 0.1], translations, rotations)  # none given
    with pytest.raises(ValueError, match="curves"):
        framer.frames([0, 1], [0.0, 0.1], translations, rotations, np.zeros((2, 2)))
    plain = Framer(library.skeleton, "livelink", "xyzw", "authored", encoding="json")
    with pytest.raises(ValueError, match="curves"):
        plain.frames([0, 1], [0.0, 0.1], translations, rotations, np.zeros((2, 3)))


# ------------------------------------------------------------------ a toy source with curves


class _BlinkSession(StreamCore):
    """Rest pose, ``jawOpen`` rising and a blink curve, ten frames, then the end."""

    def __init__(self, session_id: str, start: Start, ctx: SourceContext) -> None:
        super().__init__(session_id, start, 30.0, ctx.library.skeleton, ctx, curve_names=("jawOpen", "blink"))
        self.skeleton = ctx.library.skeleton

    def handle(self, message: ClientMessage) -> None:
        pass

    async def produce(self) -> None:
        rest_translations = self.skeleton.offsets
        rest_rotations = np.tile([0.0, 0.0, 0.0, 1.0], (self.skeleton.joint_count, 1))
        for seq in range(10):
            frame = MotionFrame(seq, seq / self.fps, rest_translations, rest_rotations, np.array([seq / 10, seq % 2]))
            (message,) = self.framer.motion_frames([frame])
            self.frames_made += 1
            self.outputs.publish(frame)
            await self.queue.put_frame(message)
        self.queue.put_final(self.end_message("complete"))


class _BlinkSource:
    name = "toy-blink"

    async def start(self, ctx: SourceContext) -> None:
        self.ctx = ctx

    async def stop(self) -> None:
        pass

    def unavailable(self):
        return None

    def skeleton(self):
        return self.ctx.library.skeleton

    def health(self):
        return {}

    def open(self, session_id, start):
        return _BlinkSession(session_id, start, self.ctx)


@pytest.fixture
def blink_source(monkeypatch):
    monkeypatch.setitem(SOURCE_INPUTS, _BlinkSource.name, SourceInputs(messages=(), binary=None))
    return _BlinkSource()


@pytest.mark.sockets
@pytest.mark.parametrize(("frame_format", "encoding"), [("livelink", "json"), ("arrays", "msgpack")])
async def test_a_source_with_curves_announces_them_and_streams_them(blink_source, frame_format, encoding):
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False), extra_sources=(blink_source,))
    await server.start()
    try:
        start = client_messages.start(source="toy-blink", format=frame_format, encoding=encoding)

        async def nothing(connection, ready):
            await asyncio.sleep(0)

        result = await asyncio.wait_for(run_session(f"ws://127.0.0.1:{server.ws_port}/", start, nothing), scaled(20))
    finally:
        await server.stop()
    assert result.ready["curves"] == ["jawOpen", "blink"]
    assert result.end is not None and result.end["reason"] == "complete"
    assert len(result.frames) == 10
    jaw = [f["curves"][0] if frame_format == "arrays" else f["curves"]["jawOpen"] for f in result.frames]
    assert jaw == [seq / 10 for seq in range(10)]


@pytest.mark.sockets
async def test_the_toy_source_in_the_architecture_doc_works(monkeypatch):
    """The example in docs/ARCHITECTURE.md ("Adding an input"), run as written: its
    module, its SOURCE_INPUTS entry and its line among the server's sources."""
    import re

    from gesturestream.protocol.messages import Play

    doc = (Path(__file__).parents[2] / "docs" / "ARCHITECTURE.md").read_text()
    (code,) = re.findall(r"```python\n(# server/sources/nod.py.*?)```", doc, flags=re.S)
    assert len(code.splitlines()) <= 70
    module: dict = {"__name__": "nod"}
    exec(compile(code, "nod.py", "exec"), module)
    monkeypatch.setitem(SOURCE_INPUTS, "nod", SourceInputs(messages=(Play,), binary=None))
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False), extra_sources=(module["NodSource"](),))
    await server.start()
    try:

        async def five_plays(connection, ready):
            for _ in range(5):
                await connection.send(client_messages.play("bye"))
            await connection.send(client_messages.end())

        start = client_messages.start(source="nod", subject="nodder")
        result = await asyncio.wait_for(run_session(f"ws://127.0.0.1:{server.ws_port}/", start, five_plays), scaled(20))
    finally:
        await server.stop()
    assert result.ready["source"] == "nod" and result.end["reason"] == "client_end"
    assert [f["seq"] for f in result.frames] == list(range(5))
    heads = [next(r for r in f["joints"] if r["Name"] == "Head")["Rotation"] for f in result.frames]
    assert len({tuple(round(v, 4) for v in head) for head in heads}) == 5  # the head moves every frame
