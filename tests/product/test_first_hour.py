"""A new user's first hour (issue 17): live words count with every default, the README's
example is right (it is run here), replay and play to Epic's plugin convert whatever
they play, each session its own LiveLink subject, one-line errors instead of tracebacks."""

import asyncio
import json
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import websockets

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.protocol import client as messages
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.sinks.jsonlivelink_udp import JsonLiveLinkUdpSettings
from gesturestream.tools.cli import main
from gesturestream.tools.client.recording import read_recording
from gesturestream.tools.client.run import run_session, write_wav_pcm16
from gesturestream.tools.commands.replay import recorded_session, rotation_difference_deg
from tests.conftest import FIXTURES, scaled
from tests.corpus_helpers import speechlike
from tests.server.test_udp_and_tools import parse_like_jsonlivelink, udp_listener

ROOT = Path(__file__).resolve().parents[2]
WORDS = [{"word": "hello", "start_s": 0.3, "end_s": 0.7}, {"word": "thanks", "start_s": 1.6, "end_s": 2.1}]


# ------------------------------------------------------------------ 1. live words, every default


@pytest.mark.sockets
@pytest.mark.slow
async def test_a_live_client_with_every_default_equals_offline_generation(tiny_model, onnx_model, tmp_path):
    """`gesturestream client --wav --words` sends each word at its end, in real time;
    with the server's defaults its BVH equals `gesturestream generate` on the same files
    (it did not with the old default wait of 0: up to 119 degrees apart)."""
    pytest.importorskip("torch")
    rate = 16000
    wav, tsv = tmp_path / "speech.wav", tmp_path / "speech.tsv"
    write_wav_pcm16(wav, speechlike(3.0, rate, 4), rate)
    tsv.write_text("".join(f"{w['start_s']}\t{w['end_s']}\t{w['word']}\n" for w in WORDS))
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None), model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        args = ["client", "--url", url, "--wav", str(wav), "--words", str(tsv), "--speaker", "1", "--bvh"]
        assert await asyncio.to_thread(main, [*args, str(tmp_path / "live.bvh")]) == 0
        assert server.metrics.words_late_total == 0
    finally:
        await server.stop()
    offline = ["generate", str(wav), "--words", str(tsv), "--speaker", "1", "--model", str(tiny_model["model"]), "-o"]
    assert await asyncio.to_thread(main, [*offline, str(tmp_path / "offline.bvh")]) == 0
    live, generated = read_bvh(tmp_path / "live.bvh"), read_bvh(tmp_path / "offline.bvh")
    assert live.frame_count == generated.frame_count == 90
    difference = rotation_difference_deg(live.local_rotations(), generated.local_rotations())
    assert difference.max() < 1e-3, f"{difference.max():.4f} degrees apart"


@pytest.mark.sockets
@pytest.mark.slow
async def test_words_too_late_to_count_are_told_and_counted(onnx_model):
    from tests.conftest import inference_ready

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None), model=onnx_model)
    await server.start()
    try:
        await inference_ready(server)  # else all input waits for the child and is drained at once
        pcm = (speechlike(4.0, 16000, 2) * 32767).astype("<i2").tobytes()
        late_words = [{"word": "hello", "start_s": 0.2, "end_s": 0.5}]

        async def inputs(connection, ready):
            await connection.send_audio(pcm[: 16000 * 2 * 3])  # 3 s at once: frames up to ~2.4 s settle
            await asyncio.sleep(1.0)
            await connection.send(messages.words(late_words))
            await connection.send_audio(pcm[16000 * 2 * 3 :])
            await asyncio.sleep(0.5)
            await connection.send(messages.end())

        start = messages.start(source="speech", pacing="asap")
        result = await asyncio.wait_for(run_session(f"ws://127.0.0.1:{server.ws_port}/", start, inputs), scaled(30))
        assert result.ready["model"]["words_wait_s"] == 0.5
        notices = [e for e in result.errors if e["code"] == "words_late"]
        assert len(notices) == 1 and notices[0]["fatal"] is False and "1 word(s)" in notices[0]["message"]
        assert len(result.frames) == 120 and server.metrics.words_late_total == 1
    finally:
        await server.stop()


@pytest.mark.unit
def test_ready_says_what_the_words_wait_costs(onnx_model):
    from gesturestream.models.motion.clips import ClipLibrary
    from gesturestream.server.metrics import Metrics
    from gesturestream.server.sources import SourceContext
    from gesturestream.server.sources.speech_session import SpeechSession

    costs = {}
    for wait in (0.0, 0.5):
        from gesturestream.protocol.messages import SpeechOptions, Start

        start = Start(source="speech", subject="x", options=SpeechOptions(words_wait_s=wait))
        context = SourceContext(ServerConfig(), Metrics(), ClipLibrary.load(), [], {})
        session = SpeechSession("x", start, _FakeScheduler(onnx_model), context)
        costs[wait] = session.model_description()["realtime_delay_ms"]
    assert costs[0.5] - costs[0.0] == pytest.approx(500.0, abs=1000 / 30 + 1)


class _FakeScheduler:
    """Only the model, for ``model_description``: no passes run."""

    def __init__(self, model):
        self.model = model
        self.face = None


# ------------------------------------------------------------------ 2. the README's example, run


def _readme_python_example() -> str:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)
    assert blocks, "the README has no Python example"
    return blocks[0]


@pytest.mark.sockets
@pytest.mark.slow
async def test_the_readme_python_example_runs_right_on_a_22_khz_wav(speech_server, tmp_path, capsys, monkeypatch):
    """The old example hard-coded 16 kHz: 529 frames (17.6 s of motion) for this 12.8 s
    fixture at 22.05 kHz. Run as written (only the server's port differs)."""
    shutil.copy(FIXTURES / "speech_hello.wav", tmp_path / "speech.wav")
    monkeypatch.chdir(tmp_path)
    code = _readme_python_example().replace("ws://127.0.0.1:8765/", f"ws://127.0.0.1:{speech_server.ws_port}/")
    code = code.replace("asyncio.run(speech())", "")
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    await asyncio.wait_for(namespace["speech"](), scaled(60))
    await asyncio.wait_for(namespace["clips"](), scaled(30))
    out = capsys.readouterr().out
    assert "384 frames for 12.82 s of audio" in out, out  # floor(282,640 samples * 30 / 22,050)


# ------------------------------------------------------------------ 3. replay and play-bvh convert for Epic's plugin


@pytest.mark.sockets
@pytest.mark.parametrize(
    "options",
    [
        [],  # the client's default: authored coordinates
        ["--format", "livelink-euler"],
        ["--rotation-order", "wxyz", "--coordinates", "unity"],
        ["--format", "arrays", "--encoding", "msgpack"],
    ],
    ids=["authored", "euler", "wxyz-unity", "arrays-msgpack"],
)
@pytest.mark.slow
async def test_replay_to_udp_converts_any_recording_to_what_the_plugin_reads(options, tmp_path, ws_url):
    reference, recording = tmp_path / "unreal.jsonl", tmp_path / "other.jsonl"
    common = ["client", "--url", ws_url, "--play", "wave_right_hand", "--asap", "--record"]
    assert await asyncio.to_thread(main, [*common, str(reference), "--coordinates", "unreal"]) == 0
    assert await asyncio.to_thread(main, [*common, str(recording), *options]) == 0
    expected = recorded_session(read_recording(reference)[1]).frames
    transport, collector, port = await udp_listener()
    try:
        assert await asyncio.to_thread(main, ["replay", str(recording), "--udp", f"127.0.0.1:{port}"]) == 0
        await asyncio.sleep(0.1)
    finally:
        transport.close()
    assert len(collector.datagrams) == len(expected) > 30
    for datagram, frame in zip(collector.datagrams, expected, strict=True):
        _, bones = parse_like_jsonlivelink(datagram)  # 4 rotation values: the plugin keeps it
        got = np.array([b["Location"] for b in bones]), np.array([b["Rotation"] for b in bones])
        want = np.array([j["Location"] for j in frame["joints"]]), np.array([j["Rotation"] for j in frame["joints"]])
        np.testing.assert_allclose(got[0], want[0], atol=2e-5 * max(1.0, np.abs(want[0]).max()))
        assert rotation_difference_deg(got[1], want[1]).max() < 0.01


@pytest.mark.unit
def test_rotation_difference_of_identical_rounded_quaternions_is_zero():
    from scipy.spatial.transform import Rotation

    quats = np.round(Rotation.random(500, random_state=3).as_quat(), 6)  # as on the wire: not exactly unit
    assert rotation_difference_deg(quats, quats).max() == 0.0
    assert rotation_difference_deg(quats, -quats).max() == 0.0  # q and -q: one rotation
    turned = (Rotation.from_quat(quats) * Rotation.from_euler("x", 10, degrees=True)).as_quat()
    np.testing.assert_allclose(rotation_difference_deg(quats, turned), 10.0, atol=1e-3)


# ------------------------------------------------------------------ 4. one subject per session


@pytest.mark.sockets
@pytest.mark.slow
async def test_each_session_gets_its_own_subject_and_explicit_ones_do_not_collide():
    transport, collector, port = await udp_listener()
    server = GestureServer(
        ServerConfig(ws_port=0, tcp_port=None, sinks={"jsonlivelink-udp": JsonLiveLinkUdpSettings(("127.0.0.1", port))})
    )
    await server.start()
    url = f"ws://127.0.0.1:{server.ws_port}/"
    try:

        async def session(subject=None, seconds=1.0):
            start = messages.start(duration_s=seconds, subject=subject)
            async with websockets.connect(url) as ws:
                await ws.send(json.dumps(start))
                first = json.loads(await ws.recv())
                if first["type"] != "ready":
                    return first
                await ws.send(json.dumps(messages.play("wave_right_hand", loop=True)))
                while json.loads(await ws.recv())["type"] != "end":
                    pass
                return first

        readies = await asyncio.gather(session(), session(), session("Avatar"))
        assert sorted(r["subject"] for r in readies) == ["Avatar", "gesturestream-1", "gesturestream-2"]
        subjects = {parse_like_jsonlivelink(d)[0] for d in collector.datagrams}
        assert subjects == {"Avatar", "gesturestream-1", "gesturestream-2"}
        assert (await session())["subject"] == "gesturestream-1"  # a reconnect keeps its name
        first = asyncio.ensure_future(session("Avatar", 1.5))
        await asyncio.sleep(0.5)
        refused = await session("Avatar")
        assert (refused["type"], refused["code"], refused["fatal"]) == ("error", "subject_in_use", False)
        assert (await first)["subject"] == "Avatar"
    finally:
        await server.stop()
        transport.close()


@pytest.mark.unit
def test_a_subject_keeps_the_skeleton_it_was_first_streamed_with():
    from gesturestream.protocol.errors import PeerError
    from gesturestream.server.admission import SubjectRegistry

    registry = SubjectRegistry()
    bandai, genea = tuple(f"b{i}" for i in range(22)), tuple(f"g{i}" for i in range(83))
    assert registry.claim(None, "s1", bandai, exclusive=True) == "gesturestream-1"
    registry.release("gesturestream-1", "s1")
    assert registry.claim(None, "s2", genea, exclusive=True) == "gesturestream-2"  # not -1: another skeleton
    registry.claim("Avatar", "s3", bandai, exclusive=True)
    registry.release("Avatar", "s3")
    with pytest.raises(PeerError) as refused:
        registry.claim("Avatar", "s4", genea, exclusive=True)
    assert refused.value.code == "subject_in_use" and "22 bones" in refused.value.message


# ------------------------------------------------------------------ 5. one line, not a traceback


def _command(*args: str, prelude: str = "") -> subprocess.CompletedProcess[str]:
    code = f"import sys\n{prelude}\nfrom gesturestream.tools.cli import main\nsys.exit(main({list(args)!r}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)


def _one_clear_line(result: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    log_line = re.compile(r"^\d{4}-\d\d-\d\d [\d:,]+ (INFO|DEBUG) ")  # the server's own log, before the failure
    lines = [line for line in result.stderr.splitlines() if line.strip() and "Warning" not in line and not log_line.match(line)]
    assert len(lines) == 1, result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.sockets
def test_generate_with_a_pattern_that_matches_nothing(tmp_path):
    _one_clear_line(_command("generate", str(tmp_path / "takes" / "*.wav"), "-o", str(tmp_path)), "no file matches")


@pytest.mark.sockets
def test_render_without_the_render_extra(tmp_path):
    clip = str(ROOT / "models" / "clips" / "bye.bvh")
    result = _command("render", clip, "-o", str(tmp_path / "s.png"), prelude="sys.modules['matplotlib'] = None")
    _one_clear_line(result, "pip install 'gesturestream[render]'")


@pytest.mark.sockets
def test_train_without_torch(tmp_path):
    result = _command("train", str(tmp_path), "-o", str(tmp_path / "run"), prelude="sys.modules['torch'] = None")
    _one_clear_line(result, "pip install 'gesturestream[train]'")


@pytest.mark.sockets
def test_serve_on_a_busy_port():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = _command("serve", "--ws-port", str(port), "--tcp-port", "off", "--no-speech")
    _one_clear_line(result, "--ws-port")
