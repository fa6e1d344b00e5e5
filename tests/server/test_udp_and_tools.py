"""UDP JSONLiveLink parsed as Epic's plugin would; the client, recordings, replay and
play-bvh tools end to end on real sockets."""

import asyncio
import itertools
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import bvhio
import numpy as np
import pytest

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR
from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.protocol import client as messages
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.sinks.jsonlivelink_udp import JsonLiveLinkUdpSettings
from gesturestream.tools.cli import main
from gesturestream.tools.client.recording import Recorder, read_recording
from gesturestream.tools.client.run import clip_inputs, run_session
from gesturestream.tools.commands.replay import compare_frames, recorded_session, replay_inputs
from tests.conftest import scaled

START = messages.start()
FIELDS = ("Name", "Parent", "Location", "Rotation", "Scale")


class DatagramCollector(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.datagrams: list[bytes] = []

    def datagram_received(self, data: bytes, addr) -> None:
        self.datagrams.append(data)


async def udp_listener():
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # the plugin's 1 MiB
    sock.bind(("127.0.0.1", 0))
    transport, collector = await loop.create_datagram_endpoint(DatagramCollector, sock=sock)
    return transport, collector, sock.getsockname()[1]


def parse_like_jsonlivelink(datagram: bytes) -> tuple[str, list[dict]]:
    """What the plugin does: one JSON object, subject -> bone list, every bone with all
    five fields (else the packet is dropped), names read as ASCII."""
    obj = json.loads(datagram.decode("ascii"))
    assert isinstance(obj, dict) and len(obj) == 1
    ((subject, bones),) = obj.items()
    for index, bone in enumerate(bones):
        assert tuple(bone) == FIELDS
        assert bone["Name"].isascii() and isinstance(bone["Parent"], int)
        assert -1 <= bone["Parent"] < index  # parents before children
        assert len(bone["Location"]) == 3 and len(bone["Rotation"]) == 4 and bone["Scale"] == [1.0, 1.0, 1.0]
    assert bones[0]["Parent"] == -1
    return subject, bones


@pytest.mark.sockets
async def test_udp_frames_are_epics_datagrams_for_every_session():
    transport, collector, port = await udp_listener()
    instance = GestureServer(
        ServerConfig(ws_port=0, tcp_port=None, sinks={"jsonlivelink-udp": JsonLiveLinkUdpSettings(("127.0.0.1", port))})
    )
    await instance.start()
    try:
        url = f"ws://127.0.0.1:{instance.ws_port}/"
        results = await asyncio.gather(
            *(
                run_session(url, {**START, "subject": name, "duration_s": 1.0}, clip_inputs(["bye"], loop_last=True))
                for name in ("Alice", "Bob")
            )
        )
        await asyncio.sleep(0.2)
    finally:
        await instance.stop()
        transport.close()
    by_subject: dict[str, list[list[dict]]] = {}
    for datagram in collector.datagrams:
        subject, bones = parse_like_jsonlivelink(datagram)
        by_subject.setdefault(subject, []).append(bones)
    assert sorted(by_subject) == ["Alice", "Bob"]
    for frames in by_subject.values():
        assert len(frames) == 30
        bone_lists = {tuple((b["Name"], b["Parent"]) for b in bones) for bones in frames}
        assert len(bone_lists) == 1  # stable bone list: the plugin reads it only once
    # UDP goes out in Unreal's convention (cm, Z up): the head is ~150 cm above the floor.
    names = [b["Name"] for b in by_subject["Alice"][0]]
    parents = tuple(b["Parent"] for b in by_subject["Alice"][0])
    locations = np.array([[b["Location"] for b in by_subject["Alice"][-1]]])
    rotations = np.array([[b["Rotation"] for b in by_subject["Alice"][-1]]])
    positions, _ = forward_kinematics(parents, locations, rotations)
    assert 130 < positions[0, names.index("Head"), 2] < 190
    assert all(len(r.frames) == 30 for r in results)


@pytest.mark.sockets
async def test_client_bvh_output_is_read_by_bvhio_and_matches_the_source(tmp_path, ws_url):
    out = tmp_path / "received.bvh"
    code = await asyncio.to_thread(
        main, ["client", "--url", ws_url, "--play", "guide", "--asap", "--bvh", str(out), "--format", "livelink-euler"]
    )
    assert code == 0
    received = read_bvh(out)
    source = read_bvh(BUNDLED_CLIP_DIR / "guide.bvh")
    assert received.skeleton.names == source.skeleton.names and received.fps == pytest.approx(30.0)
    # Global positions by bvhio on our file vs ours on the original clip.
    root = bvhio.readAsHierarchy(str(out))
    ours, _ = forward_kinematics(source.skeleton.parents, source.local_translations(), source.local_rotations())
    # The first 0.3 s blend in from the rest pose; after that the clip plays unchanged.
    assert received.frame_count == source.frame_count + 9
    for frame in (9, 20, 50, 85):
        root.loadPose(frame)
        theirs = np.array([list(j.PositionWorld) for j, _, _ in root.layout()])
        assert np.abs(theirs - ours[frame]).max() < 1e-3


@pytest.mark.sockets
@pytest.mark.slow
async def test_recorded_session_replays_to_identical_frames(tmp_path, server, ws_url, tcp_url):
    path = tmp_path / "session.jsonl"
    start = {**START, "subject": "Rec", "coordinates": "unity", "format": "livelink"}
    original = await run_session(ws_url, start, clip_inputs(["raise_right_hand", "bow"]), recorder=Recorder(path, ws_url))
    header, events = read_recording(path)
    assert header["format"] == "gesturestream-recording" and header["version"] == 1
    assert [e.direction for e in events[:2]] == ["in", "out"] and events[0].message["type"] == "start"
    assert all(b.t_s >= a.t_s for a, b in itertools.pairwise(events))
    recorded = recorded_session(events)
    assert len(recorded.frames) == len(original.frames) > 100
    # With the original timing over WebSocket, as fast as possible over TCP.
    for url, asap in ((ws_url, False), (tcp_url, True)):
        replayed = await run_session(url, recorded.start, replay_inputs(recorded, asap=asap))
        comparison = compare_frames(recorded.frames, recorded.ready, replayed)
        assert comparison.identical, comparison
    # And a replay that changed something is caught.
    altered = await run_session(ws_url, {**recorded.start, "pacing": "asap"}, clip_inputs(["raise_right_hand", "guide"]))
    comparison = compare_frames(recorded.frames, recorded.ready, altered)
    assert not comparison.identical and comparison.max_rotation_diff > 1.0


@pytest.mark.sockets
@pytest.mark.slow
async def test_replay_command_against_a_server_and_to_udp(tmp_path, ws_url):
    path = tmp_path / "session.jsonl"
    assert (
        await asyncio.to_thread(
            main, ["client", "--url", ws_url, "--play", "bye", "--record", str(path), "--coordinates", "unreal"]
        )
        == 0
    )
    assert await asyncio.to_thread(main, ["replay", str(path), "--url", ws_url, "--asap"]) == 0
    transport, collector, port = await udp_listener()
    try:
        assert await asyncio.to_thread(main, ["replay", str(path), "--udp", f"127.0.0.1:{port}"]) == 0
        await asyncio.sleep(0.1)
    finally:
        transport.close()
    recorded = recorded_session(read_recording(path)[1])
    assert len(collector.datagrams) == len(recorded.frames)
    subject, bones = parse_like_jsonlivelink(collector.datagrams[-1])
    assert subject == recorded.ready["subject"] == "gesturestream-1" and bones == recorded.frames[-1]["joints"]


@pytest.mark.sockets
async def test_play_bvh_to_udp_and_websocket_watchers(tmp_path):
    clip = BUNDLED_CLIP_DIR / "raise_right_hand.bvh"
    motion = read_bvh(clip)
    transport, collector, port = await udp_listener()
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        ws_port = probe.getsockname()[1]
    play = asyncio.ensure_future(
        asyncio.to_thread(
            main, ["play-bvh", str(clip), "--udp", f"127.0.0.1:{port}", "--ws-port", str(ws_port), "--subject", "Mocap"]
        )
    )
    import websockets

    watched = []
    for _ in range(50):
        try:
            async with websockets.connect(f"ws://127.0.0.1:{ws_port}/") as ws:
                ready = json.loads(await ws.recv())
                async for message in ws:
                    watched.append(json.loads(message))
            break
        except OSError:
            await asyncio.sleep(0.05)
    assert await asyncio.wait_for(play, scaled(10)) == 0
    transport.close()
    assert ready["type"] == "ready" and ready["subject"] == "Mocap" and ready["conventions"]["coordinates"] == "unreal"
    assert watched[-1]["type"] == "end"
    assert len(collector.datagrams) == motion.frame_count
    # The datagrams are the file's motion: FK on them equals FK on the file, converted to Unreal.
    unreal = CONVENTIONS["unreal"]
    expected, _ = forward_kinematics(motion.skeleton.parents, motion.local_translations(), motion.local_rotations())
    for index in (0, motion.frame_count // 2, motion.frame_count - 1):
        _, bones = parse_like_jsonlivelink(collector.datagrams[index])
        locations = np.array([[b["Location"] for b in bones]])
        rotations = np.array([[b["Rotation"] for b in bones]])
        positions, _ = forward_kinematics(tuple(b["Parent"] for b in bones), locations, rotations)
        np.testing.assert_allclose(positions[0], unreal.convert_locations(expected[index]), atol=1e-3)


@pytest.mark.sockets
def test_client_prints_latency_and_jitter(tmp_path, capsys):
    async def serve_and_run():
        instance = GestureServer(ServerConfig(ws_port=0, tcp_port=None))
        await instance.start()
        try:
            stats = tmp_path / "stats.json"
            code = await asyncio.to_thread(
                main, ["client", "--url", f"ws://127.0.0.1:{instance.ws_port}/", "--duration", "1", "--stats-json", str(stats)]
            )
            return code, json.loads(stats.read_text())
        finally:
            await instance.stop()

    code, stats = asyncio.run(serve_and_run())
    assert code == 0
    assert stats["frames"] == 30 and stats["end"]["reason"] == "complete"
    for key in ("lateness_ms_p50", "lateness_ms_p95", "lateness_ms_p99", "jitter_ms_p50", "jitter_ms_p99", "start_to_ready_ms"):
        assert key in stats
    assert "lateness_ms_p99" in capsys.readouterr().out


@pytest.mark.unit
def test_cli_help_lists_the_subcommands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for command in ("serve", "client", "replay", "play-bvh"):
        assert command in out


@pytest.mark.unit
def test_bundled_clips_have_their_attribution():
    readme = (BUNDLED_CLIP_DIR / "README.md").read_text()
    assert "CC BY-NC 4.0" in readme and "Bandai Namco" in readme
    for clip in BUNDLED_CLIP_DIR.glob("*.bvh"):
        assert f"`{clip.stem}`" in readme
    assert Path(BUNDLED_CLIP_DIR / "LICENSE-CC-BY-NC-4.0.txt").exists()


@pytest.mark.unit
def test_render_draws_a_strip(tmp_path):
    out = tmp_path / "strip.png"
    assert main(["render", str(BUNDLED_CLIP_DIR / "bow.bvh"), "-o", str(out), "--panels", "4"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    pixels = matplotlib.image.imread(out)
    ink = (pixels[..., :3].sum(axis=-1) < 1.5) & (pixels[..., 2] > pixels[..., 0])  # the bones' dark blue
    height, width = ink.shape
    # Every panel, in both rows (front and side views), has a figure drawn in it.
    for row in range(2):
        for panel in range(4):
            cell = ink[row * height // 2 : (row + 1) * height // 2, panel * width // 4 : (panel + 1) * width // 4]
            assert cell.sum() > 200


@pytest.mark.unit
def test_render_draws_a_contact_sheet_beside_real_capture(tmp_path, capsys):
    """A frame every 0.5 s of a bundled clip beside the BEAT fixture (a different skeleton,
    15 fps): four rows (front and side of each), every cell with a figure in it."""
    out = tmp_path / "sheet.png"
    reference = Path(__file__).parents[1] / "fixtures" / "beat_scott_talking_20s.bvh"
    command = ["render", str(BUNDLED_CLIP_DIR / "bow.bvh"), "--sheet", str(out), "--beside", str(reference)]
    assert main([*command, "--seconds", "2", "--every-s", "0.5"]) == 0
    import matplotlib.image

    pixels = matplotlib.image.imread(out)
    ink = (pixels[..., :3].sum(axis=-1) < 1.5) & (pixels[..., 2] > pixels[..., 0])
    height = ink.shape[0]
    for row in range(4):  # each row: four separate figures (the labels are black text, not ink)
        columns = ink[row * height // 4 : (row + 1) * height // 4].any(axis=0)
        starts = np.flatnonzero(columns[1:] & ~columns[:-1])
        figures = [a for a, b in itertools.pairwise([-10, *starts]) if b - a > 5]
        assert len(figures) == 4, (row, starts)
    assert main(["render", str(BUNDLED_CLIP_DIR / "bow.bvh"), "--beside", str(reference), "-o", str(tmp_path / "x.png")]) == 2
    assert "--beside goes on a --sheet" in capsys.readouterr().err


@pytest.mark.sockets
@pytest.mark.slow
def test_bench_command_measures_real_sessions(tmp_path, capsys):
    out, table = tmp_path / "bench.json", tmp_path / "bench.md"
    assert main(["bench", "--sessions", "1,3", "--seconds", "1", "-o", str(out), "--markdown", str(table)]) == 0
    result = json.loads(out.read_text())
    assert [row["sessions"] for row in result["rows"]] == [1, 3]
    for row in result["rows"]:
        assert row["frames"] + row["dropped"] == row["expected_frames"] == row["sessions"] * 30
        late = row["client_arrival_lateness_ms"]
        assert late["p50"] <= late["p99"] <= late["max"]
        server = row["server_send_lateness_ms"]
        assert server["p50"] <= server["p99"] <= server["max"]
        assert row["server_rss_kb_peak"] >= row["server_rss_kb_idle"] > 0
    assert "| 3 |" in table.read_text() and result["machine"]["cpu_count"]


@pytest.mark.sockets
def test_bench_cpu_use_counts_a_busy_server_and_its_child():
    from gesturestream.tools.bench.measure import CpuUse

    # A "server" that idles while its child spins for 0.8 s: the child's CPU is counted
    # as inference, not as the server's own.
    script = (
        "import subprocess, sys, time\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import time\\nend = time.monotonic() + 0.8\\n"
        "while time.monotonic() < end: pass'])\n"
        "time.sleep(0.3); child.wait(); time.sleep(0.3)\n"
    )
    server = subprocess.Popen([sys.executable, "-c", script])
    try:
        time.sleep(0.2)  # the child is up
        cpu = CpuUse(server.pid)
        time.sleep(0.5)
        used = cpu.stop()
    finally:
        server.wait()
    assert used["server_inference_processes"] > 50
    assert used["server_loop_process"] < 30


@pytest.mark.unit
def test_event_loop_choice_is_checked():
    from gesturestream.server import event_loop
    from gesturestream.server.config import ServerConfig

    assert event_loop.resolve("asyncio") == "asyncio"
    assert event_loop.resolve("auto") == ("uvloop" if event_loop.uvloop_available() else "asyncio")
    with pytest.raises(ValueError, match="event loop must be one of"):
        event_loop.resolve("trio")
    with pytest.raises(ValueError, match="event_loop"):
        ServerConfig(event_loop="trio")

    async def which() -> str:
        return type(asyncio.get_running_loop()).__module__

    assert event_loop.run(which(), "asyncio").startswith("asyncio")
    if event_loop.uvloop_available():
        assert event_loop.run(which(), "uvloop").startswith("uvloop")


@pytest.mark.unit
def test_a_tls_server_runs_on_asyncios_loop_unless_told():
    """uvloop's TLS grows a server's memory ~0.3 MB per 1,000 sessions without levelling
    off (asyncio's levels off: BENCHMARKS session 24), so `auto` with TLS is asyncio's;
    an explicit choice stands."""
    from pathlib import Path

    from gesturestream.server.config import ServerConfig

    tls = {"tls_cert": Path("cert.pem"), "tls_key": Path("key.pem")}
    assert ServerConfig(**tls).serving_loop() == "asyncio"
    assert ServerConfig(event_loop="uvloop", **tls).serving_loop() == "uvloop"
    assert ServerConfig().serving_loop() == "auto"  # event_loop.resolve: uvloop where installed
