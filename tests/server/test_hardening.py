"""The outside probe's defects, each reproduced on real sockets (or the real runner) and
shown fixed: sessions that cannot hurt each other, slots that are always released,
coded errors for hostile numbers, stalled TCP readers cut loose, no secrets in logs."""

import asyncio
import contextlib
import dataclasses
import json
import logging
import os
import socket
import struct
import time
from collections import defaultdict

import msgpack
import numpy as np
import pytest
import websockets

from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import parse_client_message
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.tools.client.run import SessionRefused, run_session, speech_inputs
from tests.conftest import http_get, inference_ready, scaled, until
from tests.corpus_helpers import speechlike

SPEECH_START = {"type": "start", "version": 1, "source": "speech"}
HUGE_INTEGER = int("9" * 400)


async def no_inputs(connection, ready) -> None:
    """A clip session with a duration needs no input."""


def _pcm(seconds: float, seed: int, rate: int = 16000) -> bytes:
    return (speechlike(seconds, rate, seed) * 32767).astype("<i2").tobytes()


# ------------------------------------------------------------------ hostile numbers and keys

HOSTILE_MESSAGES = [
    {"type": "start", "version": 1, "duration_s": 1e308},
    {"type": "start", "version": 1, "duration_s": HUGE_INTEGER},
    {"type": "start", "version": 1, "source": "speech", "gain": HUGE_INTEGER},
    {"type": "start", "version": 1, "source": "speech", "words_wait_s": HUGE_INTEGER},
    {"type": "play", "clip": "bye", "at_s": 1e308},
    {"type": "play", "clip": "bye", "blend_s": HUGE_INTEGER},
    {"type": "words", "words": [{"word": "hello", "start_s": 0, "end_s": 1e308}]},
    {"type": "words", "words": [{"word": "hello", "start_s": HUGE_INTEGER, "end_s": HUGE_INTEGER}]},
    {"type": "style", "gain": HUGE_INTEGER},
]


@pytest.mark.unit
@pytest.mark.parametrize("message", HOSTILE_MESSAGES, ids=[json.dumps(m)[:60] for m in HOSTILE_MESSAGES])
def test_numbers_too_large_for_a_session_are_invalid_messages(message):
    with pytest.raises(PeerError) as caught:
        parse_client_message(message)
    assert caught.value.code == "invalid_message" and "must be finite" in caught.value.message


@pytest.mark.unit
def test_msgpack_maps_with_binary_keys_are_invalid_messages():
    decoded = msgpack.unpackb(msgpack.packb({"type": "start", "version": 1, b"k": 1, "x": 2}), raw=False)
    with pytest.raises(PeerError) as caught:
        parse_client_message(decoded)
    assert caught.value.code == "invalid_message"
    nested = {"type": "words", "words": [{"word": "hi", "start_s": 0, "end_s": 1, b"k": 1}]}
    with pytest.raises(PeerError) as caught:
        parse_client_message(msgpack.unpackb(msgpack.packb(nested), raw=False))
    assert caught.value.code == "invalid_message"


@pytest.mark.sockets
async def test_hostile_numbers_inside_a_clip_session_leave_it_intact(server, tcp_url):
    """The probe killed sessions with internal_error here; now each is a non-fatal
    invalid_message and the session plays on to its end."""
    from gesturestream.tools.client.wire import ClientConnection

    connection = await ClientConnection.open(tcp_url)
    try:
        await connection.send({"type": "start", "version": 1, "duration_s": 1.0})
        assert (await connection.receive())["type"] == "ready"
        for message in HOSTILE_MESSAGES[4:6]:
            await connection.send(message)
        await connection.send({"type": "play", "clip": "bye"})
        errors, frames = [], 0
        while (message := await asyncio.wait_for(connection.receive(), scaled(10)))["type"] != "end":
            if message["type"] == "error":
                errors.append(message)
            frames += message["type"] == "frame"
        assert [(e["code"], e["fatal"]) for e in errors] == [("invalid_message", False)] * 2
        assert message["reason"] == "complete" and frames == 30
    finally:
        await connection.close()


@pytest.mark.sockets
async def test_mixed_key_msgpack_start_gets_a_coded_error_not_a_closed_connection(server):
    async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
        await ws.send(msgpack.packb({"type": "start", "version": 1, b"k": 1, "x": 2}))
        error = msgpack.unpackb(await asyncio.wait_for(ws.recv(), scaled(5)))
        assert (error["code"], error["fatal"]) == ("invalid_message", False)
        await ws.send(msgpack.packb({"type": "start", "version": 1, "duration_s": 0.1}))
        assert json.loads(await asyncio.wait_for(ws.recv(), scaled(5)))["type"] == "ready"  # encoding: json


# ------------------------------------------------------------------ one session's failure stays its own


@pytest.mark.unit
def test_a_session_that_raises_inside_a_batch_fails_alone(onnx_model, word_vectors):
    """Four sessions in one runner: s1's decoder step raises on purpose after a few
    keyframes, s2 hands in a wrong-shaped decoder input (so the *batched* call raises).
    Exactly those two fail; s0 and s3 make every frame, equal to their solo generation."""
    from gesturestream.models.speech.batch import (
        BatchRunner,
        BatchSession,
        CollectedMetrics,
        EndOfInput,
        PcmChunk,
        PipelineOptions,
    )
    from gesturestream.tools.commands.generate import generate_frames

    delivered = defaultdict(list)
    failed: dict[str, BaseException] = {}
    runner = BatchRunner(
        onnx_model,
        word_vectors,
        8,
        CollectedMetrics(),
        deliver=lambda session_id, work, frames: delivered[session_id].extend(frames),
        fail=lambda session_id, work, error: failed.setdefault(session_id, error),
    )
    pcm = {f"s{i}": _pcm(2.0, seed=i) for i in range(4)}
    works = {}
    for i, session_id in enumerate(pcm):
        works[session_id] = work = BatchSession(PipelineOptions(i % 2, i, 1.0, 16000, 0.0))
        runner.add(session_id, work)
    steps = {"n": 0}
    faulty_accept = works["s1"].pipeline.accept_decoded

    def raise_on_the_fourth(pose, state):
        steps["n"] += 1
        if steps["n"] == 4:
            raise RuntimeError("raised on purpose")
        faulty_accept(pose, state)

    works["s1"].pipeline.accept_decoded = raise_on_the_fourth
    real_input = works["s2"].pipeline.decoder_input

    def wrong_shape():
        step = real_input()
        return None if step is None else dataclasses.replace(step, memory=step.memory[:-1])

    works["s2"].pipeline.decoder_input = wrong_shape
    for session_id, work in works.items():
        data = pcm[session_id]
        for offset in range(0, len(data), 3200):
            chunk = data[offset : offset + 3200]
            work.queue(PcmChunk(chunk, len(chunk) // 2))
        work.queue(EndOfInput())
    for _ in range(10_000):
        if not runner.run_pass():
            break
    assert set(failed) == {"s1", "s2"}
    assert "raised on purpose" in str(failed["s1"])
    assert runner.sessions == 2
    for session_id in ("s0", "s3"):
        i = int(session_id[1])
        samples = np.frombuffer(pcm[session_id], "<i2").astype(np.float32) / 32768.0
        expected = generate_frames(onnx_model, word_vectors, samples, 16000, speaker=i % 2, seed=i)
        got = delivered[session_id]
        assert len(got) == len(expected) == 60
        for a, b in zip(got, expected, strict=True):
            np.testing.assert_array_equal(a.rotations, b.rotations)
            np.testing.assert_array_equal(a.translations, b.translations)


@pytest.mark.sockets
@pytest.mark.slow
async def test_the_probes_word_times_do_not_stall_other_speech_sessions(speech_server, caplog):
    """The probe: start, 1 s of audio, a word ending at 1e308 s, then 32-byte chunks every
    millisecond. Then a healthy real-time session got no frame for 5-6 s; now the bad
    client gets invalid_message and the healthy one's frames arrive evenly."""
    url = f"ws://127.0.0.1:{speech_server.ws_port}/"
    healthy_pcm = _pcm(3.0, seed=5)

    async def hostile() -> list[dict]:
        errors = []
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps({**SPEECH_START, "pacing": "asap"}))
            assert json.loads(await ws.recv())["type"] == "ready"
            await ws.send(b"\x00\x01" * 16000)
            await ws.send(json.dumps({"type": "words", "words": [{"word": "hello", "start_s": 0, "end_s": 1e308}]}))
            await ws.send(json.dumps({"type": "words", "words": [{"word": "hello", "start_s": 900.0, "end_s": 901.0}]}))
            began = time.monotonic()
            while time.monotonic() - began < 2.0:
                await ws.send(b"\x01\x00" * 16)
                await asyncio.sleep(0.001)
            await ws.send(json.dumps({"type": "end"}))
            async for text in ws:
                message = json.loads(text)
                if message["type"] == "error":
                    errors.append(message)
                if message["type"] == "end":
                    break
        return errors

    caplog.set_level(logging.INFO)
    await inference_ready(speech_server)
    healthy_task = asyncio.ensure_future(
        run_session(url, {**SPEECH_START, "speaker": 1}, speech_inputs(healthy_pcm, 16000, [], 20, realtime=True))
    )
    errors = await asyncio.wait_for(hostile(), scaled(30))
    healthy = await asyncio.wait_for(healthy_task, scaled(30))
    assert [(e["code"], e["fatal"]) for e in errors] == [("invalid_message", False)] * 2
    assert "more than 60 s after" in errors[1]["message"]
    assert len(healthy.frames) == 90 and not healthy.errors and not healthy.dropped_notices
    gaps = np.diff(healthy.arrivals_s)
    assert gaps.max() < scaled(0.2), f"a healthy frame waited {gaps.max():.3f} s"
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


# ------------------------------------------------------------------ slots always come back


@pytest.mark.sockets
async def test_speech_sessions_that_end_without_accepted_audio_release_their_slots(onnx_model):
    """The probe locked a --max-sessions 4 server with four such clients."""
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, max_sessions=4), model=onnx_model)
    await server.start()
    url = f"ws://127.0.0.1:{server.ws_port}/"
    try:

        async def end_at_once(bad_chunks: int) -> dict:
            async with websockets.connect(url) as ws:
                await ws.send(json.dumps(SPEECH_START))
                assert json.loads(await ws.recv())["type"] == "ready"
                for _ in range(bad_chunks):
                    await ws.send(b"\x00\x00\x00")  # not whole 16-bit samples: refused
                await asyncio.sleep(0.2)
                await ws.send(json.dumps({"type": "end"}))
                while (message := json.loads(await asyncio.wait_for(ws.recv(), scaled(5))))["type"] != "end":
                    assert message["code"] == "bad_audio"
                return message

        for round_ in range(3):  # more clients than slots, a few at a time
            ends = await asyncio.gather(*(end_at_once(45 if i % 2 else 0) for i in range(4)))
            assert [e["frames"] for e in ends] == [0] * 4, round_
        for _ in range(50):
            health = json.loads((await http_get(server.ws_port, "/healthz")).split("\r\n\r\n", 1)[1])
            if health["sessions"] == 0:
                break
            await asyncio.sleep(0.05)
        assert health["sessions"] == 0
        result = await asyncio.wait_for(run_session(url, SPEECH_START, speech_inputs(_pcm(0.5, 1), 16000, [], 20, False)), 30)
        assert len(result.frames) == 15 and result.end["reason"] == "client_end"
    finally:
        await server.stop()


@pytest.mark.sockets
async def test_a_speech_session_that_goes_quiet_ends_with_idle_timeout(onnx_model):
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech_idle_timeout_s=0.5), model=onnx_model)
    await server.start()
    try:
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
            await ws.send(json.dumps(SPEECH_START))
            assert json.loads(await ws.recv())["type"] == "ready"
            began = time.monotonic()
            for _ in range(5):  # audio keeps it open
                await ws.send(b"\x00\x00" * 3200)
                await asyncio.sleep(0.3)
            while (message := json.loads(await asyncio.wait_for(ws.recv(), scaled(5))))["type"] != "error":
                pass
            assert (message["code"], message["fatal"]) == ("idle_timeout", True)
            assert time.monotonic() - began > 1.2 + 0.5 - 0.05  # the last audio came at 1.2 s
        assert server.metrics.sessions_active == 0
    finally:
        await server.stop()


# ------------------------------------------------------------------ stalled readers, pending connections


def _open_fds() -> dict[str, str]:
    """This process's open file descriptors and what they point at."""
    fds = {}
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(FileNotFoundError):  # the listing's own descriptor, gone
            fds[fd] = os.readlink(f"/proc/self/fd/{fd}")
    return fds


def _established_at(local_port: int) -> int:
    """ESTABLISHED TCP sockets whose local port is ``local_port`` (the server's side)."""
    count = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        with open(table) as lines:
            next(lines)
            for line in lines:
                fields = line.split()
                count += int(fields[1].rsplit(":", 1)[1], 16) == local_port and fields[3] == "01"
    return count


@pytest.mark.sockets
async def test_tcp_clients_that_never_read_are_cut_loose_after_the_write_timeout():
    """The probe: after the write timeout, sockets stayed ESTABLISHED with megabytes
    queued and their fds held until the clients closed. Now the server aborts them."""
    server = GestureServer(ServerConfig(ws_port=None, tcp_port=0, write_timeout_s=0.5))
    await server.start()
    clients = []
    try:
        for _ in range(20):
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.setblocking(False)
            await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", server.tcp_port))
            start = json.dumps({"type": "start", "version": 1, "pacing": "asap", "duration_s": 600}).encode()
            from gesturestream.protocol.framing import KIND_JSON, encode_frame

            sock.send(encode_frame(KIND_JSON, start))
            clients.append(sock)
        deadline = time.monotonic() + scaled(10)
        while time.monotonic() < deadline and (server.metrics.connections_active or server.connection_count):
            await asyncio.sleep(0.1)
        assert server.metrics.connections_active == 0 and server.connection_count == 0
        assert _established_at(server.tcp_port) == 0  # the probe found 64 sockets left here
        for sock in clients:  # each sees its connection end (EOF or reset), not a stuck socket
            sock.setblocking(True)
            sock.settimeout(scaled(5))
            with contextlib.suppress(ConnectionResetError):
                while sock.recv(1 << 20):
                    pass
    finally:
        for sock in clients:
            sock.close()
        await server.stop()


@pytest.mark.sockets
@pytest.mark.slow
async def test_websocket_clients_that_never_read_are_cut_loose_too():
    """The same on WebSocket: clients whose sockets stop reading (paused transports,
    4 KiB receive buffers) leave no session, connection or server socket behind once
    the write timeout and websockets' close timeout have passed."""
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, write_timeout_s=0.5))
    await server.start()
    await inference_ready(server)  # the child's pipe is not a connection's
    fds_before = _open_fds()
    clients = []
    try:
        for _ in range(10):
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.connect(("127.0.0.1", server.ws_port))
            ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", sock=sock, close_timeout=1)
            await ws.send(json.dumps({"type": "start", "version": 1, "pacing": "asap", "duration_s": 600}))
            ws.transport.pause_reading()
            clients.append(ws)
        deadline = time.monotonic() + scaled(25)
        while time.monotonic() < deadline and (server.metrics.connections_active or server.connection_count):
            await asyncio.sleep(0.1)
        assert server.metrics.connections_active == 0 and server.connection_count == 0
        assert _established_at(server.ws_port) == 0
        assert server.metrics.sessions_active == 0 and server.waiting_room.total == 0
    finally:
        for ws in clients:
            ws.transport.abort()
        await asyncio.sleep(0.1)
        await server.stop()
    assert len(_open_fds()) <= len(fds_before)


@pytest.mark.sockets
async def test_connections_waiting_to_start_are_capped_and_bounded_in_size():
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=0, max_pending_connections=5, max_start_message_bytes=4096))
    await server.start()
    idle = []
    try:
        for _ in range(5):
            idle.append(await asyncio.open_connection("127.0.0.1", server.tcp_port))
        await asyncio.sleep(0.2)
        # Refused at accept, before its HTTP upgrade is read: an HTTP 503 naming the code.
        with pytest.raises(websockets.InvalidStatus) as refused:
            await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/")
        response = refused.value.response
        assert response.status_code == 503 and b"server_full" in response.body and b"waiting to start" in response.body
        for _, writer in idle:
            writer.close()
        await asyncio.sleep(0.2)
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
            await ws.send(json.dumps({"type": "start", "version": 1, "subject": "x" * 5000}))  # over 4096 before start
            error = json.loads(await asyncio.wait_for(ws.recv(), scaled(5)))
            assert (error["code"], error["fatal"]) == ("payload_too_large", True) and "before start" in error["message"]
        from gesturestream.tools.client.wire import ClientConnection

        connection = await ClientConnection.open(f"tcp://127.0.0.1:{server.tcp_port}")
        await connection.send({"type": "start", "version": 1, "subject": "x" * 5000})
        error = await asyncio.wait_for(connection.receive(), scaled(5))
        assert error["code"] == "payload_too_large"
        await connection.close()
        # after start, the full limit: a 200 KB message is taken (and refused for its content)
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
            await ws.send(json.dumps({"type": "start", "version": 1, "duration_s": 5}))
            assert json.loads(await ws.recv())["type"] == "ready"
            await ws.send(json.dumps({"type": "play", "clip": "y" * 200_000}))
            while (message := json.loads(await asyncio.wait_for(ws.recv(), scaled(5))))["type"] != "error":
                pass
            assert message["code"] == "invalid_message"
    finally:
        for _, writer in idle:
            writer.close()
        await server.stop()


@pytest.mark.sockets
async def test_a_large_message_in_the_same_burst_as_its_start_gets_the_sessions_limit():
    """websockets parses every frame of a burst as it arrives: a 282 KB landmarks message
    written right behind its start was closed with 1009 (the 64 KiB limit before start)
    in 1 of 2 runs of an outside probe. Here, once the connection is open, the start and
    a 300 KB message leave in one write, so the server has both before it reads the start."""
    from websockets.client import ClientProtocol
    from websockets.frames import Frame, Opcode
    from websockets.http11 import Response
    from websockets.uri import parse_uri

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        client = ClientProtocol(parse_uri(f"ws://127.0.0.1:{server.ws_port}/"), max_size=None)
        client.send_request(client.connect())
        start = json.dumps({"type": "start", "version": 1, "duration_s": 2})
        large = json.dumps({"type": "play", "clip": "y" * 300_000})  # over 64 KiB, within 1 MiB
        reader, writer = await asyncio.open_connection("127.0.0.1", server.ws_port)
        writer.write(b"".join(client.data_to_send()))  # the upgrade
        async with asyncio.timeout(scaled(10)):
            while not (events := client.events_received()):
                client.receive_data(await reader.read(65_536))
        assert isinstance(events[0], Response) and events[0].status_code == 101
        await until(lambda: server.waiting_room.total == 1 and server.connection_count == 1, 5)  # its handler runs
        await asyncio.sleep(0.1)
        writer.write(b"".join(Frame(Opcode.TEXT, text.encode()).serialize(mask=True) for text in (start, large)))
        messages: list[dict] = []
        async with asyncio.timeout(scaled(10)):
            while not any(m["type"] == "error" for m in messages) and (data := await reader.read(65_536)):
                client.receive_data(data)
                for event in client.events_received():
                    if isinstance(event, Response):
                        assert event.status_code == 101
                    elif event.opcode is Opcode.TEXT:
                        messages.append(json.loads(event.data))
                    elif event.opcode is Opcode.CLOSE:
                        pytest.fail(f"closed: {event.data!r}")  # 1009 before
        writer.close()
        assert messages[0]["type"] == "ready"
        (error,) = [m for m in messages if m["type"] == "error"]
        assert (error["code"], error["fatal"]) == ("invalid_message", False), error  # judged for its content
    finally:
        await server.stop()


# ------------------------------------------------------------------ tokens


@pytest.mark.sockets
async def test_the_token_is_in_no_log_line_and_wrong_tokens_back_off(caplog):
    secret = "s3cr3t-token-value-0123456789"
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, token=secret, auth_backoff_s=0.1, auth_backoff_max_s=0.4))
    await server.start()
    caplog.set_level(logging.DEBUG)
    url = f"ws://127.0.0.1:{server.ws_port}/"
    try:
        result = await run_session(url, {"type": "start", "version": 1, "token": secret, "duration_s": 0.2}, no_inputs)
        assert result.end["reason"] == "complete"
        waits = []
        for _ in range(4):
            async with websockets.connect(url) as ws:
                began = time.monotonic()
                await ws.send(json.dumps({"type": "start", "version": 1, "token": "wrong"}))
                assert json.loads(await ws.recv())["code"] == "unauthorized"
                waits.append(time.monotonic() - began)
        assert waits[0] >= 0.1 and waits[1] >= 0.2 and waits[2] >= 0.4 and waits[3] < 0.4 + scaled(0.3), waits
        began = time.monotonic()
        result = await run_session(url, {"type": "start", "version": 1, "token": secret, "duration_s": 0.1}, no_inputs)
        assert result.start_to_ready_s < 0.1 + scaled(0.2)  # a right token is never delayed
        async with websockets.connect(url) as ws:  # ... and it reset the back-off
            began = time.monotonic()
            await ws.send(json.dumps({"type": "start", "version": 1, "token": "wrong"}))
            assert json.loads(await ws.recv())["code"] == "unauthorized"
            assert time.monotonic() - began < 0.1 + scaled(0.15)
    finally:
        await server.stop()
    text = "\n".join(f"{r.getMessage()} {r.exc_text or ''}" for r in caplog.records)
    assert "session" in text and "started" in text  # the start line is there ...
    assert secret not in text  # ... without the token
    assert secret not in server.metrics.render()


@pytest.mark.sockets
async def test_a_spray_of_wrong_tokens_from_many_addresses_learns_no_more_than_one_address():
    """The back-off was per address only: guesses from many addresses (120 parallel ones
    sustained 25/s) were each compared. Now the server compares at most a burst of wrong
    tokens plus one per max back-off; meanwhile a new address is refused uncompared (even
    with the right token: it is told to retry) and an address known by a right token is
    still served."""
    secret = "s3cr3t-spray"
    max_s = 2.0  # the bucket refills one guess per 2 s: empty from ~0.1 s into the spray to ~2 s
    server = GestureServer(
        ServerConfig(ws_port=0, tcp_port=None, token=secret, auth_backoff_s=0.05, auth_backoff_max_s=max_s, speech=False)
    )
    await server.start()
    url = f"ws://127.0.0.1:{server.ws_port}/"

    async def start_from(address: str, token: str) -> dict:
        sock = socket.create_connection(("127.0.0.1", server.ws_port), source_address=(address, 0))
        async with websockets.connect(url, sock=sock) as ws:
            await ws.send(json.dumps({"type": "start", "version": 1, "token": token, "duration_s": 0.1}))
            return json.loads(await asyncio.wait_for(ws.recv(), scaled(10)))

    async def guess(address: str, until: float) -> int:
        tries = 0
        while time.monotonic() < until:
            assert (await start_from(address, "wrong"))["code"] == "unauthorized"
            tries += 1
        return tries

    async def during_the_spray() -> tuple[dict, dict]:
        await asyncio.sleep(1.0)
        return await start_from("127.0.2.1", secret), await start_from("127.0.0.1", secret)

    try:
        assert (await start_from("127.0.0.1", secret))["type"] == "ready"  # a client in use before the spray
        began = time.monotonic()
        spray_s = 2.0
        (during_new, during_known), *tries = await asyncio.gather(
            during_the_spray(), *(guess(f"127.0.1.{n}", began + spray_s) for n in range(1, 21))
        )
        elapsed = time.monotonic() - began
        compared = server.auth_backoff.compared_wrong_total
        # 20 addresses alone would each get ~5 compared in 2 s (0.05 s doubling): 100+.
        assert compared <= 16 + elapsed / max_s + 1, (compared, sum(tries))
        assert sum(tries) > 3 * compared  # the rest were refused uncompared
        assert during_new["code"] == "unauthorized" and "on this server" in during_new["message"], during_new
        assert during_known["type"] == "ready", during_known
        await asyncio.sleep(max_s * 1.2)  # the bucket refills: a new address is compared again
        assert (await start_from("127.0.2.2", secret))["type"] == "ready"
    finally:
        await server.stop()


@pytest.mark.sockets
async def test_the_token_is_in_no_log_line_at_debug_on_either_transport(caplog):
    """websockets logs each frame's first bytes at DEBUG: a start that begins with its
    token put it in the log (seen in an outside probe at --log-level DEBUG)."""
    secret = "s3cr3t-9f8e7d6c5b4a"
    caplog.set_level(logging.DEBUG)
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=0, token=secret, auth_backoff_s=0.01, auth_backoff_max_s=0.01))
    await server.start()
    try:
        for url in (f"ws://127.0.0.1:{server.ws_port}/", f"tcp://127.0.0.1:{server.tcp_port}"):
            for token in (secret, secret + "-wrong"):
                start = {"token": token, "type": "start", "version": 1, "duration_s": 0.1}  # the token first
                try:
                    await run_session(url, start, no_inputs)
                except SessionRefused as refused:
                    assert refused.error["code"] == "unauthorized"
    finally:
        await server.stop()
    assert logging.getLogger("websockets").isEnabledFor(logging.DEBUG)  # its default loggers would log the frames
    text = "\n".join(f"{r.name} {r.getMessage()} {r.exc_text or ''}" for r in caplog.records)
    assert "s3cr3t" not in text


# ------------------------------------------------------------------ abrupt disconnects


@pytest.mark.sockets
@pytest.mark.parametrize("loop_name", ["asyncio", "uvloop"])
def test_abrupt_disconnects_are_counted_not_tracebacks(loop_name, caplog):
    """Clients that reset their connections (RST) at every stage of a session, on both
    transports: no ERROR log line, nothing left behind, each loss counted."""
    pytest.importorskip(loop_name)
    from gesturestream.server import event_loop

    caplog.set_level(logging.INFO)

    async def churn() -> GestureServer:
        server = GestureServer(ServerConfig(ws_port=0, tcp_port=0, speech=False))  # clips: the transports are the subject
        await server.start()
        try:
            for cycle in range(120):
                stage = cycle % 4
                if cycle % 2:
                    reader, writer = await asyncio.open_connection("127.0.0.1", server.tcp_port)
                    transport = writer.transport
                    if stage >= 1:
                        from gesturestream.protocol.framing import KIND_JSON, encode_frame

                        start = {"type": "start", "version": 1, "pacing": "asap", "duration_s": 30}
                        writer.write(encode_frame(KIND_JSON, json.dumps(start).encode()))
                        await writer.drain()
                    if stage >= 2:
                        await reader.read(1000 * stage)
                else:
                    ws = await websockets.connect(f"ws://127.0.0.1:{server.ws_port}/")
                    transport = ws.transport
                    if stage >= 1:
                        await ws.send(json.dumps({"type": "start", "version": 1, "pacing": "asap", "duration_s": 30}))
                    if stage >= 2:
                        await ws.recv()
                linger_off = struct.pack("ii", 1, 0)  # close with linger 0: an RST, mid-stream
                transport.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, linger_off)
                transport.abort()
                if stage == 3:
                    await asyncio.sleep(0.005)
            deadline = time.monotonic() + scaled(10)
            while time.monotonic() < deadline and (server.connection_count or server.metrics.connections_active):
                await asyncio.sleep(0.05)
            return server
        finally:
            await server.stop()

    async def nothing() -> None:
        await asyncio.sleep(0)

    event_loop.run(nothing(), loop_name)  # a loop's one-time process state (uvloop: libuv's pipes) first
    fds_before = _open_fds()
    server = event_loop.run(churn(), loop_name)
    fds_after = _open_fds()
    assert len(fds_after) <= len(fds_before), {k: v for k, v in fds_after.items() if fds_before.get(k) != v}
    assert server.metrics.connections_active == 0 and server.metrics.sessions_active == 0
    assert server._sessions_held == 0  # every slot came back
    assert server.waiting_room.total == 0
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR or "Traceback" in (r.exc_text or "")]
    assert not errors, errors[0].getMessage()


@pytest.mark.sockets
async def test_a_bad_tcp_header_behind_whole_frames_is_answered_at_once(server):
    """Found by tools/bench/fuzz.py: a start and a broken header in one write got the start's
    answer, then nothing (the broken header's error waited for more bytes)."""
    from gesturestream.protocol.framing import HEADER, KIND_JSON, encode_frame

    reader, writer = await asyncio.open_connection("127.0.0.1", server.tcp_port)
    start = json.dumps({"type": "start", "version": 1, "duration_s": 5}).encode()
    writer.write(encode_frame(KIND_JSON, start) + HEADER.pack(2**40, KIND_JSON))
    from gesturestream.tools.client.wire import ClientConnection

    connection = ClientConnection(f"tcp://127.0.0.1:{server.tcp_port}")
    connection._reader, connection._writer = reader, writer
    codes = []
    while (message := await asyncio.wait_for(connection.receive(), scaled(5))) is not None:
        if message["type"] == "error":
            codes.append((message["code"], message["fatal"]))
            break
    assert codes == [("payload_too_large", True)]
    writer.close()


@pytest.mark.sockets
async def test_a_large_tcp_message_in_the_same_write_as_start_is_judged_by_the_session_limit(server):
    """The 64 KiB limit before a start judged the message behind it in the same read (an
    outside probe's 282 KB landmarks after its start); the start is taken first now, and
    the message behind it has the session's 1 MiB limit."""
    from gesturestream.protocol.framing import KIND_JSON, encode_frame
    from gesturestream.tools.client.wire import ClientConnection

    reader, writer = await asyncio.open_connection("127.0.0.1", server.tcp_port)
    start = json.dumps({"type": "start", "version": 1, "pacing": "asap", "duration_s": 0.5}).encode()
    large = json.dumps({"type": "play", "clip": "bye", "padding": "x" * 300_000}).encode()  # 300 KB
    writer.write(encode_frame(KIND_JSON, start) + encode_frame(KIND_JSON, large))
    connection = ClientConnection(f"tcp://127.0.0.1:{server.tcp_port}")
    connection._reader, connection._writer = reader, writer
    kinds, codes = [], []
    while (message := await asyncio.wait_for(connection.receive(), scaled(5))) is not None:
        kinds.append(message["type"])
        if message["type"] == "error":
            codes.append(message["code"])
        if message["type"] == "end":
            break
    assert "payload_too_large" not in codes and kinds[0] == "ready" and kinds[-1] == "end", (kinds[:3], codes)
    assert kinds.count("frame") == 15  # 0.5 s: the session went on
    writer.close()


# ------------------------------------------------------------------ browsers and HTTP


async def _upgrade_status(port: int, origin: str | None, host: str) -> int:
    """The status a WebSocket handshake with this Origin and Host gets (101: switched),
    written by hand so both headers are exactly what a browser would send."""
    headers = f"Host: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
    headers += "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n" + (f"Origin: {origin}\r\n" if origin else "")
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET / HTTP/1.1\r\n{headers}\r\n".encode())
    await writer.drain()
    status_line = await asyncio.wait_for(reader.readline(), scaled(5))
    writer.close()
    return int(status_line.split()[1])


@pytest.mark.sockets
async def test_browser_pages_from_other_sites_cannot_open_sessions():
    """Cross-site WebSocket hijacking: any page open in the user's browser could start
    sessions (an outside probe's `Origin: http://evil.example` got `ready`)."""
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    port = server.ws_port
    own = f"127.0.0.1:{port}"
    try:
        assert await _upgrade_status(port, None, own) == 101  # engines and tools send no Origin
        assert await _upgrade_status(port, f"http://{own}", own) == 101  # the server's own page
        assert await _upgrade_status(port, f"http://localhost:{port}", f"localhost:{port}") == 101
        assert await _upgrade_status(port, "http://evil.example", own) == 403
        assert await _upgrade_status(port, f"http://evil.example:{port}", f"evil.example:{port}") == 403  # DNS rebinding
        assert await _upgrade_status(port, "null", own) == 403  # a sandboxed frame or a file:// page
        assert (await http_get(port, "/healthz")).startswith("HTTP/1.1 200")  # plain HTTP is unaffected
    finally:
        await server.stop()
    listed = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False, allowed_origins=("http://app.example:3000",)))
    await listed.start()
    try:
        own = f"127.0.0.1:{listed.ws_port}"
        assert await _upgrade_status(listed.ws_port, "http://app.example:3000", own) == 101
        assert await _upgrade_status(listed.ws_port, "http://app.example:3001", own) == 403
    finally:
        await listed.stop()


async def _raw_http(port: int, request: str) -> bytes:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(request.encode())
    await writer.drain()
    answer = b""
    with contextlib.suppress(asyncio.TimeoutError, ConnectionError):
        while chunk := await asyncio.wait_for(reader.read(65536), scaled(2)):
            answer += chunk
    writer.close()
    return answer


@pytest.mark.sockets
async def test_head_has_no_body_and_other_methods_are_405():
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        get = await _raw_http(server.ws_port, "GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        head = await _raw_http(server.ws_port, "HEAD / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        _, get_body = get.split(b"\r\n\r\n", 1)
        head_headers, head_body = head.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 200") and head_body == b"" and len(get_body) > 1000
        assert f"Content-Length: {len(get_body)}".encode() in head_headers  # what a GET would send
        for method in ("POST", "OPTIONS", "PUT", "FOO"):
            answer = await _raw_http(server.ws_port, f"{method} / HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n")
            assert answer.startswith(b"HTTP/1.1 405"), (method, answer[:80])
            assert b"Allow: GET, HEAD" in answer and b"<html" not in answer.lower()
    finally:
        await server.stop()


@pytest.mark.sockets
async def test_parallel_wrong_tokens_learn_no_more_than_sequential_ones():
    """120 wrong tokens at once over TLS TCP sustained 25 guesses/s when each waited only
    its own delay. Now, while one wrong token from an address waits for its refusal, the
    others are refused at once without being compared, and hold no slot."""
    secret = "right-token-4242"
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=0, token=secret, auth_backoff_s=0.4, auth_backoff_max_s=0.8))
    await server.start()
    urls = [f"ws://127.0.0.1:{server.ws_port}/", f"tcp://127.0.0.1:{server.tcp_port}"]

    async def guess(index: int, token: str) -> str:
        try:
            await run_session(urls[index % 2], {"type": "start", "version": 1, "token": token, "duration_s": 0.1}, no_inputs)
        except SessionRefused as refused:
            assert refused.error["code"] == "unauthorized" and refused.error["fatal"] is True
            return "compared" if "wrong access token" in refused.error["message"] else "not compared"
        return "started"

    try:
        first = asyncio.ensure_future(guess(0, "wrong-0"))
        await asyncio.sleep(0.1)  # it is being made to wait (0.4 s)
        burst = await asyncio.gather(*(guess(i, f"wrong-{i}") for i in range(1, 41)))
        assert burst == ["not compared"] * 40  # refused while the first waits: not queued behind it
        assert await first == "compared"
        assert await guess(1, secret) == "started"  # after the refusal, a right token is served
    finally:
        await server.stop()


@pytest.mark.sockets
async def test_a_client_over_its_message_budget_is_read_slower_and_told_once():
    """A flood of small valid messages took the loop from every other session (an outside
    probe: style messages at 50,000/s, the healthy speech session's worst gap 5.5-6.6 s).
    Past its burst a connection is read at most max_messages_per_s: 600 messages at
    200/s after a burst of 100 take at least (600 - 100) / 200 = 2.5 s to be read."""
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False, max_messages_per_s=200, message_burst=100))
    await server.start()
    try:
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/") as ws:
            await ws.send(json.dumps({"type": "start", "version": 1, "duration_s": 30}))  # real time: it lasts
            assert json.loads(await ws.recv())["type"] == "ready"
            began = time.monotonic()
            for _ in range(600):
                await ws.send(json.dumps({"type": "play", "clip": "bye", "blend_s": 0.1}))
            await ws.send(json.dumps({"type": "end"}))
            notices, end = [], None
            async for message in ws:
                decoded = json.loads(message)
                if decoded["type"] == "error":
                    notices.append((decoded["code"], decoded["fatal"]))
                elif decoded["type"] == "end":
                    end = decoded
                    break
            took = time.monotonic() - began
    finally:
        await server.stop()
    assert notices == [("rate_limited", False)]
    assert end is not None and end["reason"] == "client_end"  # the session went on to its end
    assert took >= 2.5 - 0.1, took


@pytest.mark.sockets
@pytest.mark.parametrize("transport", ["ws", "tcp"])
async def test_messages_before_start_are_on_the_same_budget_charged_before_they_are_parsed(transport):
    """Before start the budget did not apply: a client could send messages that are no
    start (each answered, not fatal) as fast as it liked until its start timeout. Now
    the same budget holds from the first message, charged once a message has arrived
    and before it is parsed: 300 of them at 200/s after a burst of 40 take at least
    (300 - 40) / 200 = 1.3 s, with one rate_limited notice among their answers."""
    from gesturestream.tools.client.wire import ClientConnection

    config = ServerConfig(ws_port=0, tcp_port=0, speech=False, max_messages_per_s=200, message_burst=40)
    server = GestureServer(config)
    await server.start()
    try:
        port = server.ws_port if transport == "ws" else server.tcp_port
        connection = await ClientConnection.open(f"{transport}://127.0.0.1:{port}" + ("/" if transport == "ws" else ""))
        began = time.monotonic()
        for _ in range(300):
            await connection.send({"type": "play", "clip": "bye"})  # before start: not_started, not fatal
        codes = [(await asyncio.wait_for(connection.receive(), scaled(10)))["code"] for _ in range(301)]
        took = time.monotonic() - began
        await connection.close()
    finally:
        await server.stop()
    assert codes.count("rate_limited") == 1 and codes.count("not_started") == 300, set(codes)
    assert took >= 1.3 - 0.1, took


@pytest.mark.sockets
@pytest.mark.parametrize("level", ["WARNING", "DEBUG"])
def test_serve_logs_websockets_lines_as_its_log_level_says_and_never_a_token(level, tmp_path):
    """websockets' logger was pinned at INFO, so `serve --log-level WARNING` still logged
    two lines per connection; at DEBUG it must stay at INFO (its frame log holds tokens)."""
    import subprocess

    from gesturestream.tools.bench.measure import start_server_logged

    secret = "s3cr3t-log-level-4711"
    token_file = tmp_path / "token"
    token_file.write_text(secret)
    log_path = tmp_path / "serve.log"
    process, ws_port, _ = start_server_logged(log_path, ["--no-speech", "--log-level", level, "--token-file", str(token_file)])
    try:
        for token in (secret, "wrong"):
            start = {"type": "start", "version": 1, "token": token, "pacing": "asap", "duration_s": 0.1}
            try:
                asyncio.run(run_session(f"ws://127.0.0.1:{ws_port}/", start, no_inputs))
            except SessionRefused as refused:
                assert refused.error["code"] == "unauthorized"
    finally:
        process.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(10)
    text = log_path.read_text()
    assert secret not in text
    assert ("connection open" in text) == (level == "DEBUG"), text[-2000:]


@pytest.mark.sockets
async def test_large_binary_messages_cost_the_budget_by_their_bytes():
    """Binary messages cost one each: 1 MiB audio messages at 1,000 a second would be a
    gigabyte a second taken in. Each whole 64 KiB now costs one more: 60 messages of
    192 KiB (4 each) at 100/s after a burst of 10 take at least (240 - 10) / 100 = 2.3 s
    (0.5 s at one a message)."""
    config = ServerConfig(ws_port=0, tcp_port=None, speech=False, max_messages_per_s=100, message_burst=10)
    server = GestureServer(config)
    await server.start()
    try:
        async with websockets.connect(f"ws://127.0.0.1:{server.ws_port}/", max_size=None) as ws:
            await ws.send(json.dumps({"type": "start", "version": 1, "duration_s": 30}))
            assert json.loads(await ws.recv())["type"] == "ready"
            began = time.monotonic()
            for _ in range(60):
                await ws.send(bytes(192 * 1024))  # a clip session takes no binary: each answered
            codes = []
            while len(codes) < 61:
                message = json.loads(await asyncio.wait_for(ws.recv(), scaled(10)))
                if message["type"] == "error":
                    codes.append(message["code"])
            took = time.monotonic() - began
    finally:
        await server.stop()
    assert codes.count("rate_limited") == 1 and codes.count("unexpected_input") == 60, set(codes)
    assert took >= 2.3 - 0.1, took
