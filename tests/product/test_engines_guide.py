"""docs/ENGINES.md's checkable parts: the C# WebSocket client's message classes mirror
protocol/schema.json's frame and LiveLink record (names and types), and the messages it
sends and the way it spots a frame work against a real server (its start and play as
written, its substring test on the raw text of the frames that come back)."""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path

import pytest
import websockets

from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig

ROOT = Path(__file__).resolve().parents[2]
GUIDE = (ROOT / "docs" / "ENGINES.md").read_text()
SCHEMA = json.loads((ROOT / "protocol" / "schema.json").read_text())["$defs"]
CSHARP = re.search(r"```csharp\n(.*?)```", GUIDE, flags=re.DOTALL).group(1)  # type: ignore[union-attr]
CSHARP_TYPES = {"string": "string", "int": "integer", "float": "number", "float[]": "array"}


def _csharp_class(name: str) -> dict[str, str]:
    body = re.search(rf"public class {name} \{{(.*?)\}}", CSHARP).group(1)  # type: ignore[union-attr]
    return {field: kind for kind, field in re.findall(r"public ([\w\[\]]+) (\w+);", body)}


def _schema_kind(prop: dict) -> str:
    if "$ref" in prop:
        return SCHEMA[prop["$ref"].rsplit("/", 1)[1]].get("type", "array")
    if "oneOf" in prop:  # a record's Rotation: a quaternion or Euler angles, both arrays
        return next(iter({_schema_kind(option) for option in prop["oneOf"]}))
    return prop.get("type", "string")  # a const is the message's type string


@pytest.mark.unit
def test_the_csharp_classes_mirror_the_schema():
    record, frame = _csharp_class("LiveLinkRecord"), _csharp_class("FrameMessage")
    properties = SCHEMA["livelink_record"]["properties"]
    assert set(record) == set(properties) == set(SCHEMA["livelink_record"]["required"])
    for field, kind in record.items():
        assert CSHARP_TYPES[kind] == _schema_kind(properties[field]), field
    frame_properties = SCHEMA["frame"]["properties"]
    for field, kind in frame.items():
        assert field in frame_properties, field
        if kind == "LiveLinkRecord[]":
            assert frame_properties[field]["items"] == {"$ref": "#/$defs/livelink_record"}
        else:
            assert CSHARP_TYPES[kind] == _schema_kind(frame_properties[field]), field
    assert {"type", "seq", "time_s", "joints"} <= set(frame)


def _csharp_strings(variable: str) -> str:
    literal = re.search(rf'var {variable} = "(.*?)";\n', CSHARP).group(1)  # type: ignore[union-attr]
    return literal.replace('\\"', '"')


@pytest.mark.sockets
async def test_the_csharp_clients_messages_work_against_a_real_server():
    marker = re.search(r'json\.StartsWith\("(.*?)"\)', CSHARP).group(1).replace('\\"', '"')  # type: ignore[union-attr]
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as socket:
            await socket.send(_csharp_strings("start"))
            ready = json.loads(await socket.recv())
            assert ready["type"] == "ready" and ready["conventions"]["coordinates"] == "unity"
            await socket.send(_csharp_strings("play"))
            frames = 0
            while frames < 5:
                text = await asyncio.wait_for(socket.recv(), 10)
                message = json.loads(text)
                assert text.startswith(marker) == (message["type"] == "frame"), text[:80]
                if message["type"] == "frame":
                    frames += 1
                    joints = message["joints"]
                    assert len(joints) == len(ready["skeleton"]["names"])
                    assert all(len(j["Location"]) == 3 and len(j["Rotation"]) == 4 for j in joints)
    finally:
        await server.stop()
