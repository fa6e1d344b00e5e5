"""Real sockets on port 0: sessions over WebSocket (the websockets client) and TCP."""

import asyncio
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import websockets

from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR
from gesturestream.models.motion.rotations import quat_to_matrix
from gesturestream.protocol import client as client_messages
from gesturestream.protocol import messages
from gesturestream.tools.client.frames import frame_arrays
from gesturestream.tools.client.run import clip_inputs, run_session
from tests.conftest import http_get, scaled

pytestmark = pytest.mark.sockets

SCHEMA = json.loads((Path(messages.__file__).parent / "schema.json").read_text())
SERVER_MESSAGE = jsonschema.Draft202012Validator({"$ref": "#/$defs/server_message", "$defs": SCHEMA["$defs"]})
START = client_messages.start()


async def no_inputs(connection, ready):
    return None


async def test_websocket_realtime_session_with_the_websockets_client(ws_url):
    async with websockets.connect(ws_url) as ws:
        await ws.send(json.dumps({**START, "subject": "Avatar", "duration_s": 1.0, "coordinates": "unreal"}))
        ready = json.loads(await asyncio.wait_for(ws.recv(), scaled(5)))
        SERVER_MESSAGE.validate(ready)
        assert ready["type"] == "ready" and ready["fps"] == 30.0
        assert ready["skeleton"]["names"][:2] == ["joint_Root", "Hips"] and len(ready["skeleton"]["parents"]) == 22
        assert ready["conventions"] == {
            "coordinates": "unreal",
            "units": "cm",
            "up_axis": "Z",
            "handedness": "left",
            "rotation_order": "xyzw",
            "euler": "n/a",
        }
        await ws.send(json.dumps(client_messages.play("bye")))
        frames = []
        while True:
            message = json.loads(await asyncio.wait_for(ws.recv(), scaled(5)))
            if message["type"] == "end":
                break
            SERVER_MESSAGE.validate(message)
            frames.append(message)
    assert message == {"type": "end", "frames": 30, "dropped": 0, "reason": "complete"}
    assert [f["seq"] for f in frames] == list(range(30))
    assert [f["time_s"] for f in frames] == [round(n / 30, 6) for n in range(30)]
    for record in frames[-1]["joints"]:
        assert list(record) == ["Name", "Parent", "Location", "Rotation", "Scale"]
        assert record["Scale"] == [1.0, 1.0, 1.0]
        assert abs(np.linalg.norm(record["Rotation"]) - 1) < 1e-5


async def test_tcp_msgpack_arrays_session(tcp_url):
    start = {**START, "encoding": "msgpack", "format": "arrays", "pacing": "asap", "rotation_order": "wxyz", "duration_s": 2.0}
    result = await run_session(tcp_url, start, no_inputs)
    assert result.ready["encoding"] == "msgpack" and result.ready["format"] == "arrays"
    assert len(result.frames) == 60 and result.end == {"type": "end", "frames": 60, "dropped": 0, "reason": "complete"}
    frame = result.frames[0]
    assert np.shape(frame["locations"]) == (22, 3) and np.shape(frame["rotations"]) == (22, 4)
    SERVER_MESSAGE.validate(frame)


async def test_every_format_and_convention_carries_the_same_pose(ws_url):
    """livelink, livelink-euler and arrays, xyzw and wxyz: one pose, read back."""
    poses = {}
    for fmt, order in (("livelink", "xyzw"), ("livelink", "wxyz"), ("livelink-euler", "xyzw"), ("arrays", "xyzw")):
        start = {**START, "format": fmt, "rotation_order": order, "pacing": "asap", "duration_s": 1.0}
        result = await run_session(ws_url, start, clip_inputs(["wave_right_hand"]))
        poses[(fmt, order)] = [frame_arrays(f, result.ready) for f in result.frames]
    reference = poses[("livelink", "xyzw")]
    for key, frames in poses.items():
        assert len(frames) == len(reference) == 30, key
        for (loc, rot), (ref_loc, ref_rot) in zip(frames, reference, strict=True):
            np.testing.assert_allclose(loc, ref_loc, atol=1e-6)
            np.testing.assert_allclose(quat_to_matrix(rot), quat_to_matrix(ref_rot), atol=1e-5)


async def test_asap_clip_sequence_is_deterministic_and_ends_after_the_blend_to_rest(tcp_url):
    start = {**START, "pacing": "asap"}
    first = await run_session(tcp_url, start, clip_inputs(["bow", "guide"]))
    second = await run_session(tcp_url, start, clip_inputs(["bow", "guide"]))
    assert first.frames == second.frames
    lengths = {c["name"]: c["frames"] for c in first.ready["clips"]}
    blend_frames = round(0.3 * 30)
    # bow, then guide at its at_s, then guide's blend back to the rest pose.
    assert len(first.frames) == lengths["bow"] + lengths["guide"] + blend_frames
    assert first.end == {"type": "end", "frames": len(first.frames), "dropped": 0, "reason": "client_end"}


@pytest.mark.slow
async def test_a_realtime_clip_session_waits_for_the_first_play_so_at_s_never_races_the_clock(ws_url):
    """A client slow to send its first play (here 0.15 s after ready, past frame 4) still
    gets the clip from frame 0: the session holds frame 0 for the first message. A
    client that sends nothing gets the rest pose after a short wait, not never."""

    async def slow_play(connection, ready):
        await asyncio.sleep(0.15)
        await connection.send(client_messages.play("bye", at_s=0.0))
        await connection.send(client_messages.end())

    realtime = await run_session(ws_url, START, slow_play)
    asap = await run_session(ws_url, {**START, "pacing": "asap"}, clip_inputs(["bye"]))
    assert realtime.frames == asap.frames and realtime.end == asap.end
    idle = await run_session(ws_url, {**START, "duration_s": 0.2}, no_inputs)
    assert len(idle.frames) == 6 and idle.end is not None and idle.end["reason"] == "complete"


async def test_healthz_and_metrics(server, ws_url):
    await run_session(ws_url, {**START, "pacing": "asap", "duration_s": 0.5}, no_inputs)
    for path, expected in (("/healthz", '"status": "ok"'), ("/metrics", "gesturestream_frames_sent_total 15")):
        response = await http_get(server.ws_port, path)
        assert response.startswith("HTTP/1.1 200"), response
        assert expected in response
    assert "gesturestream_sessions_started_total 1" in server.metrics.render()


async def test_clip_directory_option(tmp_path):
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    (tmp_path / "only.bvh").write_bytes((BUNDLED_CLIP_DIR / "guide.bvh").read_bytes())
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=None, clip_dir=tmp_path))
    await instance.start()
    try:
        result = await run_session(f"ws://127.0.0.1:{instance.ws_port}/", {**START, "pacing": "asap"}, clip_inputs(["only"]))
        assert [c["name"] for c in result.ready["clips"]] == ["only"]
        assert result.end is not None and result.end["reason"] == "client_end"
    finally:
        await instance.stop()


@pytest.mark.parametrize("transport", ["ws", "tcp"])
async def test_many_sessions_at_once(transport, ws_url, tcp_url):
    url = ws_url if transport == "ws" else tcp_url
    starts = [{**START, "subject": f"Character{i}", "duration_s": 1.0} for i in range(12)]
    results = await asyncio.gather(*(run_session(url, start, clip_inputs(["bye"], loop_last=True)) for start in starts))
    for result in results:
        assert len(result.frames) == 30 and result.end is not None and result.end["reason"] == "complete"
    assert len({r.ready["session_id"] for r in results}) == 12


async def test_metrics_summarise_how_late_frames_leave(server, ws_url):
    await run_session(ws_url, {**START, "duration_s": 1.0}, no_inputs)
    text = server.metrics.render()
    assert "gesturestream_frame_send_lateness_seconds_count 30" in text
    quantiles = {
        line.split('quantile="')[1].split('"')[0]: float(line.split()[-1])
        for line in text.splitlines()
        if line.startswith("gesturestream_frame_send_lateness_seconds{")
    }
    assert set(quantiles) == {"0.5", "0.9", "0.95", "0.99", "1"}
    assert quantiles["0.5"] <= quantiles["0.99"] <= quantiles["1"] < 1.0  # seconds; an idle loopback server is far under
