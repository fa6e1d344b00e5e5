"""Speech sessions on a real server (real sockets, real onnxruntime, the tiny trained model)."""

import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import websockets

pytest.importorskip("torch")  # the tiny model is trained in the suite

from gesturestream.models.face.model import ARKIT_CURVES, load_face_model
from gesturestream.models.speech.words import TimedWord
from gesturestream.protocol import client as messages
from gesturestream.server.framer import Framer
from gesturestream.tools.client.recording import Recorder, read_recording
from gesturestream.tools.client.run import run_session, speech_inputs
from gesturestream.tools.commands.generate import generate_frames
from gesturestream.tools.commands.replay import compare_frames, recorded_session, replay_inputs
from tests.conftest import http_get, inference_ready, scaled
from tests.corpus_helpers import speechlike

WORDS = [{"word": "hello", "start_s": 0.3, "end_s": 0.7}, {"word": "thanks", "start_s": 1.6, "end_s": 2.1}]


def _pcm(seconds, seed, rate=16000):
    return (speechlike(seconds, rate, seed) * 32767).astype("<i2").tobytes()


def _expected_wire_frames(model, vectors, pcm, rate, speaker, seed, frame_format="livelink", face=True):
    """What ``generate`` makes of the same input, framed as the server frames it: with the
    bundled face, as a server with default settings gives every speech session."""
    samples = np.frombuffer(pcm, "<i2").astype(np.float32) / 32768.0
    words = [TimedWord(w["start_s"], w["end_s"], w["word"]) for w in WORDS]
    face_model = load_face_model() if face else None
    frames = generate_frames(model, vectors, samples, rate, words, speaker=speaker, seed=seed, face=face_model)
    framer = Framer(model.layout.skeleton, frame_format, "xyzw", "authored", curve_names=ARKIT_CURVES if face else ())
    # through JSON, as a client sees it
    return [
        json.loads(json.dumps(framer.frame(f.seq, f.time_s, f.translations, f.rotations, f.curves).to_wire())) for f in frames
    ]


def _start(**fields):
    # Words follow their audio, as from a streaming recogniser: a 1 s wait lets them count
    # however the server's worker interleaves them with the audio.
    return messages.start(**_raw_start(**fields))


def _raw_start(**fields):
    """A start as a dict, unchecked: for the starts the server must refuse."""
    return {"type": "start", "version": 1, "source": "speech", "pacing": "asap", "words_wait_s": 1.0, **fields}


@pytest.mark.sockets
@pytest.mark.parametrize("transport", ["ws", "tcp"])
@pytest.mark.slow
async def test_streamed_session_equals_offline_generate(speech_server, onnx_model, word_vectors, transport):
    pcm = _pcm(3.0, 1, 22050)
    url = f"ws://127.0.0.1:{speech_server.ws_port}/" if transport == "ws" else f"tcp://127.0.0.1:{speech_server.tcp_port}"
    start = _start(speaker=1, seed=9, sample_rate_hz=22050, encoding="msgpack" if transport == "tcp" else "json")
    result = await asyncio.wait_for(run_session(url, start, speech_inputs(pcm, 22050, WORDS, 40, realtime=False)), scaled(60))
    assert result.ready["model"]["speaker_known"] is True
    assert result.end["reason"] == "client_end"
    expected = _expected_wire_frames(onnx_model, word_vectors, pcm, 22050, 1, 9)
    assert len(result.frames) == len(expected) == int(3.0 * 30)
    assert result.frames == expected


@pytest.mark.sockets
@pytest.mark.slow
async def test_float32_audio_gives_the_frames_of_the_same_samples_in_16_bit(speech_server, onnx_model, word_vectors):
    """f32le audio is decoded in the inference process: the same samples sent as float32
    give exactly the frames of offline generation on them."""
    pcm = _pcm(2.0, 6)
    floats = (np.frombuffer(pcm, "<i2").astype(np.float32) / 32768.0).astype("<f4").tobytes()
    url = f"ws://127.0.0.1:{speech_server.ws_port}/"
    start = _start(speaker=3, seed=2, sample_rate_hz=16000, audio_format="f32le")
    # speech_inputs counts 2 bytes a sample: with 4 it sends words early, which is allowed.
    result = await asyncio.wait_for(run_session(url, start, speech_inputs(floats, 16000, WORDS, 20, realtime=False)), scaled(60))
    assert result.end["reason"] == "client_end"
    assert result.frames == _expected_wire_frames(onnx_model, word_vectors, pcm, 16000, 3, 2)


@pytest.mark.sockets
@pytest.mark.slow
async def test_concurrent_sessions_are_batched_and_each_matches_its_own_generation(speech_server, onnx_model, word_vectors):
    url = f"ws://127.0.0.1:{speech_server.ws_port}/"
    pcm = _pcm(4.0, 2)
    seeds = [0, 1, 2, 3, 4, 5]
    results = await asyncio.wait_for(
        asyncio.gather(
            *(
                run_session(url, _start(speaker=s % 2, seed=s), speech_inputs(pcm, 16000, WORDS, 100, realtime=True))
                for s in seeds
            )
        ),
        scaled(60),
    )
    for seed, result in zip(seeds, results, strict=True):
        assert result.frames == _expected_wire_frames(onnx_model, word_vectors, pcm, 16000, seed % 2, seed)
    assert max(speech_server.metrics.decoder_batch.quantiles().values()) > 1  # steps were batched across sessions
    assert speech_server.scheduler.sessions == 0
    assert speech_server.metrics.speech_latency.count > 0


@pytest.mark.sockets
async def test_spaced_passes_batch_sessions_that_started_apart(onnx_model, word_vectors):
    """Sessions 40 ms apart never share a keyframe instant; with passes 0.2 s apart
    (``inference_pass_interval_s``) their steps still share calls, and each session's
    frames are still its own generation's."""
    from gesturestream.models.speech.batch import PassSpacing
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    spacing = PassSpacing(0.05)
    spacing.wait_turn()
    began = time.monotonic()
    spacing.wait_turn()
    assert time.monotonic() - began >= 0.05
    config = ServerConfig(ws_port=0, tcp_port=None, inference="thread", inference_pass_interval_s=0.2)
    server = GestureServer(config, model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        pcm = _pcm(2.0, 3)

        async def session(index: int):
            await asyncio.sleep(0.04 * index)
            return await run_session(url, _start(seed=index), speech_inputs(pcm, 16000, WORDS, 20, realtime=True))

        results = await asyncio.wait_for(asyncio.gather(*(session(i) for i in range(4))), scaled(60))
        for index, result in enumerate(results):
            assert result.frames == _expected_wire_frames(onnx_model, word_vectors, pcm, 16000, None, index)
        # Steps shared calls: a tenth of the decoder calls or more held several sessions
        # (without pass spacing every call holds one). Not the median: the calls of the
        # start and the end, one session each, were half of all in some runs on a slow
        # hour (29 calls: median 1, p90 4).
        batches = server.metrics.decoder_batch
        assert batches.quantiles()[0.9] > 1, (batches.quantiles(), batches.count)
    finally:
        await server.stop()


@pytest.mark.sockets
async def test_client_vanishing_mid_stream_releases_everything(speech_server):
    url = f"ws://127.0.0.1:{speech_server.ws_port}/"
    for _ in range(5):
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps(_start()))
            assert json.loads(await ws.recv())["type"] == "ready"
            for _ in range(10):
                await ws.send(np.zeros(1600, "<i2").tobytes())
            await asyncio.sleep(0.05)
        # closed without end, with inference in flight
    for _ in range(100):
        if not speech_server.sessions and speech_server.scheduler.sessions == 0:
            break
        await asyncio.sleep(0.05)
    assert speech_server.sessions == {}
    assert speech_server.scheduler.sessions == 0
    assert speech_server.metrics.sessions_active == 0
    for _ in range(100):  # the inference process lets go of them too (it reports every 0.5 s)
        if speech_server.scheduler.child_sessions == 0:
            break
        await asyncio.sleep(0.05)
    assert speech_server.scheduler.child_sessions == 0


async def _health(port):
    return json.loads((await http_get(port, "/healthz")).split("\r\n\r\n", 1)[1])


@pytest.mark.sockets
@pytest.mark.slow
async def test_inference_process_dying_fails_its_sessions_and_a_new_one_serves(onnx_model, word_vectors, caplog):
    """Its sessions end with a retryable code, logged once for the event (it was
    internal_error, "our bug", and one traceback per session)."""
    import logging

    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    caplog.set_level(logging.INFO)
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=0), model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps(_start()))
            assert json.loads(await ws.recv())["type"] == "ready"
            await ws.send(np.zeros(48000, "<i2").tobytes())
            first = await asyncio.wait_for(ws.recv(), scaled(30))  # the child is up and holds the session
            assert first.startswith('{"type":"frame"')
            assert (await _health(server.ws_port))["inference"] == "ready"
            os.kill(server.scheduler.worker_pid, signal.SIGKILL)
            codes = []
            async for message in ws:
                if isinstance(message, str) and not message.startswith('{"type":"frame"'):
                    codes.append(json.loads(message).get("code"))
            assert codes == ["inference_restarted"]
        errors = [record for record in caplog.records if record.levelno >= logging.ERROR]
        assert len(errors) == 1 and "inference_restarted" in errors[0].getMessage() and errors[0].exc_info is None
        pcm = _pcm(2.0, 3)
        inputs = speech_inputs(pcm, 16000, WORDS, 40, realtime=False)
        result = await asyncio.wait_for(run_session(url, _start(speaker=2, seed=4), inputs), scaled(60))
        assert result.end["reason"] == "client_end"
        expected = _expected_wire_frames(onnx_model, word_vectors, pcm, 16000, 2, 4)
        assert [f["joints"] for f in result.frames] == [f["joints"] for f in expected]
        assert (await _health(server.ws_port))["inference"] == "ready"  # the new child
    finally:
        await server.stop()


@pytest.mark.sockets
@pytest.mark.slow
async def test_bad_speech_input_gets_stable_errors_and_the_session_goes_on(onnx_model):
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, max_audio_backlog_s=0.5), model=onnx_model)
    await server.start()
    try:
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
            await ws.send(json.dumps(_raw_start(gain=7)))
            error = json.loads(await ws.recv())
            assert (error["code"], error["fatal"]) == ("invalid_message", False)
            await ws.send(json.dumps(_raw_start(sample_rate_hz=12345)))
            assert json.loads(await ws.recv())["code"] == "unsupported_sample_rate"
            await ws.send(json.dumps(_start()))
            assert json.loads(await ws.recv())["type"] == "ready"
            await ws.send(json.dumps({"type": "play", "clip": "bye"}))
            assert json.loads(await ws.recv())["code"] == "unexpected_input"
            await ws.send(json.dumps({"type": "style"}))
            assert json.loads(await ws.recv())["code"] == "invalid_message"
            await ws.send(np.zeros(16000, "<i2").tobytes())  # 1 s at once: over the 0.5 s backlog
            backlog = json.loads(await ws.recv())
            assert (backlog["code"], backlog["fatal"]) == ("audio_backlog", False)
            await ws.send(np.zeros(4000, "<i2").tobytes())
            await ws.send(json.dumps(messages.style(speaker=1, gain=0.5)))
            await ws.send(json.dumps(messages.end()))
            frames = []
            while (message := json.loads(await ws.recv()))["type"] == "frame":
                frames.append(message)
            assert message["type"] == "end" and len(frames) == (4000 * 30 // 16000)
    finally:
        await server.stop()


@pytest.mark.sockets
@pytest.mark.slow
async def test_recorded_speech_session_replays_identically(speech_server, tmp_path):
    url = f"ws://127.0.0.1:{speech_server.ws_port}/"
    path = tmp_path / "session.jsonl"
    recorder = Recorder(path, url)
    try:
        await run_session(
            url, _start(speaker=0, seed=4, pacing="realtime"), speech_inputs(_pcm(2.5, 3), 16000, WORDS, 20, True), recorder
        )
    finally:
        recorder.close()
    recorded = recorded_session(read_recording(path)[1])
    assert len(recorded.frames) == 75
    replayed = await run_session(url, recorded.start, replay_inputs(recorded, asap=False))
    comparison = compare_frames(recorded.frames, recorded.ready, replayed)
    assert comparison.identical, comparison


@pytest.mark.sockets
async def test_server_without_a_model_refuses_speech_clearly():
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
            await ws.send(json.dumps(_start()))
            error = json.loads(await ws.recv())
            assert error["code"] == "source_unavailable"
    finally:
        await server.stop()


@pytest.mark.sockets
@pytest.mark.slow
async def test_realtime_pacing_spaces_frames_evenly_and_asap_sends_keyframe_bursts(speech_server):
    url = f"ws://127.0.0.1:{speech_server.ws_port}/"
    pcm = _pcm(3.0, 5)
    # Frames made while the child still loads leave late, together: pacing is measured after.
    await inference_ready(speech_server)
    paced = await run_session(url, _start(pacing="realtime"), speech_inputs(pcm, 16000, WORDS, 20, realtime=True))
    burst = await run_session(url, _start(pacing="asap"), speech_inputs(pcm, 16000, WORDS, 20, realtime=True))
    assert len(paced.frames) == len(burst.frames) == 90
    assert paced.frames == burst.frames  # pacing changes when frames leave, not what they hold
    together = lambda result: float(np.mean(np.diff(result.arrivals_s) < 0.005))  # noqa: E731
    assert together(burst) > 0.5  # 4 of every 5 frames come right after another
    assert together(paced) < 0.2
    model = paced.ready["model"]
    assert model["realtime_delay_ms"] > model["algorithmic_latency_ms_max"]
    parts = model["latency_parts_ms"]  # what the delay is made of, part by part
    assert set(parts) == {"keyframe_wait", "lookahead", "frame", "audio_window", "words_wait", "face_window", "compute_margin"}
    assert sum(parts.values()) == pytest.approx(model["realtime_delay_ms"], abs=0.3)
    assert parts["lookahead"] == pytest.approx(model["lookahead_ms"], abs=0.1)
    assert parts["words_wait"] == pytest.approx(1000 * model["words_wait_s"], abs=0.1)  # WORDS: the wait binds
    assert speech_server.metrics.speech_pacing_lateness.count == 90


@pytest.mark.sockets
@pytest.mark.slow
async def test_serve_speech_margin_ms_sets_the_compute_margin_of_the_realtime_delay(onnx_model):
    """``serve --speech-margin-ms 15``: the margin in ready.model, the delay 45 ms less."""
    import argparse

    from gesturestream.server import cli
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    config = cli.config_from_args(parser.parse_args(["--ws-port", "0", "--tcp-port", "off", "--speech-margin-ms", "15"]))
    assert config.speech_pacing_margin_s == pytest.approx(0.015)
    with pytest.raises(ValueError, match="speech_pacing_margin_s"):
        ServerConfig(speech_pacing_margin_s=-0.01)
    delays = []
    for margin_s in (config.speech_pacing_margin_s, ServerConfig().speech_pacing_margin_s):
        server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech_pacing_margin_s=margin_s), model=onnx_model)
        await server.start()
        try:
            pcm = _pcm(0.5, 5)
            url = f"ws://127.0.0.1:{server.ws_port}/"
            result = await run_session(url, _start(words_wait_s=0.0), speech_inputs(pcm, 16000, [], 20, realtime=False))
        finally:
            await server.stop()
        model = result.ready["model"]
        assert model["latency_parts_ms"]["compute_margin"] == pytest.approx(1000 * margin_s)
        delays.append(model["realtime_delay_ms"])
    assert delays[1] - delays[0] == pytest.approx(45.0, abs=0.2)


@pytest.mark.sockets
async def test_inference_thread_mode_serves_the_same_frames(onnx_model, word_vectors):
    """--inference thread (the runner on a worker thread of the server's own process)."""
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=0, inference="thread"), model=onnx_model)
    await server.start()
    try:
        pcm = _pcm(2.5, 5, 22050)
        url = f"ws://127.0.0.1:{server.ws_port}/"
        inputs = speech_inputs(pcm, 22050, WORDS, 40, realtime=False)
        result = await asyncio.wait_for(run_session(url, _start(speaker=3, seed=1, sample_rate_hz=22050), inputs), scaled(60))
        expected = _expected_wire_frames(onnx_model, word_vectors, pcm, 22050, 3, 1)
        assert [f["joints"] for f in result.frames] == [f["joints"] for f in expected]
    finally:
        await server.stop()


@pytest.mark.sockets
@pytest.mark.slow
async def test_sessions_shared_among_inference_processes_each_match_their_generation(onnx_model, word_vectors):
    """--inference-processes 2: sessions spread over two children, each one's frames as
    if alone; both children let go of their sessions at the end."""
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=0, inference_processes=2), model=onnx_model)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        pcm = _pcm(2.0, 6)
        seeds = [0, 1, 2, 3]
        results = await asyncio.wait_for(
            asyncio.gather(
                *(
                    run_session(url, _start(speaker=s, seed=s), speech_inputs(pcm, 16000, WORDS, 100, realtime=True))
                    for s in seeds
                )
            ),
            scaled(60),
        )
        for seed, result in zip(seeds, results, strict=True):
            assert result.frames == _expected_wire_frames(onnx_model, word_vectors, pcm, 16000, seed, seed)
        pids = {shard.worker_pid for shard in server.scheduler.shards}
        assert len(pids) == 2 and None not in pids
        assert [shard.registered_total for shard in server.scheduler.shards] == [2, 2]
        assert (await _health(server.ws_port))["inference"] == "ready"
        for _ in range(100):
            if server.scheduler.sessions == 0 and server.scheduler.child_sessions == 0:
                break
            await asyncio.sleep(0.1)
        assert server.scheduler.sessions == 0 and server.scheduler.child_sessions == 0
    finally:
        await server.stop()


@pytest.mark.sockets
@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
@pytest.mark.slow
async def test_serve_command_on_each_event_loop_streams_what_generate_makes(tiny_model, onnx_model, word_vectors, loop):
    """The real ``gesturestream serve`` process (inference child, threads, sockets) on
    the standard loop and on uvloop gives the frames offline generation gives."""
    if loop == "uvloop":
        pytest.importorskip("uvloop")
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "gesturestream.tools.cli", "serve", "--ws-port", "0", "--tcp-port", "off",
        "--model", str(tiny_model["model"]), "--event-loop", loop,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        line = (await asyncio.wait_for(process.stdout.readline(), scaled(30))).decode()
        port = int(line.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1])
        pcm = _pcm(2.0, 4)
        start = _start(speaker=2, seed=5, sample_rate_hz=16000)
        url = f"ws://127.0.0.1:{port}/"
        result = await asyncio.wait_for(run_session(url, start, speech_inputs(pcm, 16000, WORDS, 20, realtime=False)), scaled(90))
        assert result.end["reason"] == "client_end"
        assert result.frames == _expected_wire_frames(onnx_model, word_vectors, pcm, 16000, 2, 5)
        process.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(process.wait(), scaled(15)) == 0
    finally:
        if process.returncode is None:
            process.kill()
            await process.wait()


@pytest.mark.unit
@pytest.mark.slow
async def test_an_inference_child_waits_for_the_one_before_it_to_start(onnx_model):
    """Sharded children start one after another (on a fresh install, children importing
    librosa together can corrupt numba's cache): one given ``start_after`` spawns only
    once that event is set."""
    import multiprocessing
    import threading

    from gesturestream.server.inference_process import ProcessInferenceScheduler

    before = threading.Event()
    scheduler = ProcessInferenceScheduler(onnx_model, 8, None)
    scheduler.start_after = before
    children_before = set(multiprocessing.active_children())
    scheduler.start()
    try:
        await asyncio.sleep(1.0)
        assert set(multiprocessing.active_children()) == children_before  # no child process yet
        assert scheduler.state == "starting"
        before.set()
        deadline = asyncio.get_running_loop().time() + scaled(60)
        while scheduler.state != "ready" and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.05)
        assert scheduler.state == "ready" and scheduler.worker_pid is not None
        assert scheduler.first_start_done.is_set()
    finally:
        await asyncio.to_thread(scheduler.stop)


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            found += [int(child) for child in (task / "children").read_text().split()]
    return found


def _running(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in status  # a zombie has exited


@pytest.mark.sockets
@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads the process tree from Linux's /proc")
async def test_the_inference_child_exits_when_the_server_is_killed_while_it_loads():
    """SIGKILL of the server while its child loads the model: the child read no pipe then
    and lived on (reparented) until its load ended; it watches its parent now."""
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "gesturestream.tools.cli", "serve", "--ws-port", "0", "--tcp-port", "off",
        stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    child = None
    try:
        for _ in range(int(scaled(600))):  # the server starts its child at once
            spawned = [pid for pid in _children(process.pid) if "inference" in _cmdline(pid) or "spawn_main" in _cmdline(pid)]
            if spawned:
                child = spawned[0]
                break
            await asyncio.sleep(0.01)
        assert child is not None, "no inference child appeared"
        process.kill()
        await process.wait()
        for _ in range(int(scaled(300))):
            if not _running(child):
                break
            await asyncio.sleep(0.01)
        assert not _running(child), "the inference child outlived the server by 3 s"
    finally:
        if process.returncode is None:
            process.kill()
            await process.wait()
        if child is not None and _running(child):
            os.kill(child, signal.SIGKILL)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


@pytest.mark.sockets
async def test_words_denser_than_speech_are_refused_and_the_session_goes_on(speech_server):
    """A flood of 2,000-word messages stalled every speech session 8-9 s (an outside
    probe; 7.3 s measured here beside one): words past 20 a second of audio heard (plus the
    60 s look-ahead) are refused with rate_limited, not sent to the inference."""
    async with websockets.connect(f"ws://127.0.0.1:{speech_server.ws_port}/") as ws:
        await ws.send(json.dumps(_start()))
        assert json.loads(await ws.recv())["type"] == "ready"
        await ws.send(np.zeros(16000, "<i2").tobytes())  # 1 s heard: 20 x 61 = 1220 words allowed
        word = {"word": "hi", "start_s": 0.5, "end_s": 0.6}
        for _ in range(3):  # at most 500 words a message
            await ws.send(json.dumps({"type": "words", "words": [word] * 400}))
        await ws.send(json.dumps({"type": "words", "words": [word] * 21}))  # 1221: one too many
        await ws.send(json.dumps({"type": "words", "words": [word] * 20}))  # 1220: fits
        await ws.send(json.dumps(messages.end()))
        errors, frames = [], 0
        while (message := json.loads(await asyncio.wait_for(ws.recv(), scaled(30))))["type"] != "end":
            if message["type"] == "error":
                errors.append((message["code"], message["fatal"]))
            frames += message["type"] == "frame"
    assert errors == [("rate_limited", False)]
    assert frames == 30
