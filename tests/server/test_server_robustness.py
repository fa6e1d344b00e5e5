"""Bad input, slow readers, vanishing clients, admission, tokens, TLS — on real sockets.
Every bad client gets its error while a parallel healthy session loses nothing."""

import asyncio
import gc
import json
import os
import socket
import ssl
import struct
import subprocess
import sys
import time
import tracemalloc

import pytest
import trustme
import websockets

from gesturestream.protocol import client as messages
from gesturestream.protocol.framing import HEADER, KIND_AUDIO, KIND_JSON, FrameDecoder, encode_frame
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.tools.client.run import SessionRefused, clip_inputs, run_session
from gesturestream.tools.client.wire import ClientConnection
from tests.conftest import scaled

pytestmark = pytest.mark.sockets

START = messages.start()


async def receive_until_error(connection: ClientConnection) -> dict:
    while True:
        message = await asyncio.wait_for(connection.receive(), scaled(5))
        assert message is not None, "closed without an error message"
        if message["type"] == "error":
            return message


async def healthy_session(url: str, seconds: float):
    result = await run_session(url, {**START, "duration_s": seconds}, clip_inputs(["wave_both_hands"], loop_last=True))
    assert [f["seq"] for f in result.frames] == list(range(round(seconds * 30)))
    assert result.end == {"type": "end", "frames": round(seconds * 30), "dropped": 0, "reason": "complete"}
    assert not result.errors
    return result


def tcp_frame_json(obj) -> bytes:
    return encode_frame(KIND_JSON, json.dumps(obj).encode())


# (name, bytes to send on a fresh TCP connection, expected code, fatal, half-close after)
TCP_CASES = [
    ("truncated frame", tcp_frame_json(START)[:-4], "malformed_frame", True, True),
    ("truncated header", HEADER.pack(10, KIND_JSON)[:5], "malformed_frame", True, True),
    ("oversized length", HEADER.pack(2**62, KIND_AUDIO), "payload_too_large", True, False),
    ("unknown frame kind", struct.pack("!QB", 2, ord("Z")) + b"{}", "malformed_frame", True, False),
    ("not JSON", encode_frame(KIND_JSON, b"{start"), "malformed_message", False, False),
    ("not UTF-8", encode_frame(KIND_JSON, b'{"type":"\xff"}'), "malformed_message", False, False),
    ("wrong JSON types", tcp_frame_json({**START, "duration_s": "long"}), "invalid_message", False, False),
    ("array, not object", tcp_frame_json([START]), "malformed_message", False, False),
    ("audio before start", encode_frame(KIND_AUDIO, b"\x00\x00" * 800), "not_started", False, False),
    ("unknown format", tcp_frame_json({**START, "format": "fbx"}), "unsupported_option", False, False),
    ("wrong sample format", tcp_frame_json({**START, "audio_format": "mp3"}), "unsupported_audio_format", False, False),
    ("wrong sample rate", tcp_frame_json({**START, "sample_rate_hz": 11111}), "unsupported_sample_rate", False, False),
    ("unknown message", tcp_frame_json({"type": "dance"}), "unknown_message_type", False, False),
    ("speech gain out of range", tcp_frame_json({**START, "source": "speech", "gain": 9}), "invalid_message", False, False),
]


@pytest.mark.parametrize("name, data, code, fatal, half_close", TCP_CASES, ids=[c[0] for c in TCP_CASES])
async def test_tcp_bad_input_gets_its_error_while_a_parallel_session_is_untouched(
    name, data, code, fatal, half_close, server, tcp_url
):
    healthy = asyncio.ensure_future(healthy_session(tcp_url, 1.5))
    await asyncio.sleep(0.2)
    reader, writer = await asyncio.open_connection("127.0.0.1", server.tcp_port)
    writer.write(data)
    await writer.drain()
    if half_close:
        writer.write_eof()
    connection = ClientConnection(tcp_url)
    connection._reader, connection._writer = reader, writer
    error = await receive_until_error(connection)
    assert error["code"] == code and error["fatal"] is fatal and error["message"]
    if not fatal:
        # The connection still works: a proper start now gets ready.
        writer.write(tcp_frame_json({**START, "pacing": "asap", "duration_s": 0.1}))
        await writer.drain()
        ready = await asyncio.wait_for(connection.receive(), scaled(5))
        assert ready is not None and ready["type"] == "ready"
    else:
        assert await asyncio.wait_for(reader.read(), scaled(5)) == b""  # closed by the server
    writer.close()
    await healthy
    assert server.metrics.errors_total[code] >= 1


async def test_websocket_bad_input(server, ws_url):
    healthy = asyncio.ensure_future(healthy_session(ws_url, 1.5))
    async with websockets.connect(ws_url) as ws:
        await ws.send(b"\x01\x02\x03\x04")  # audio before start
        assert json.loads(await ws.recv())["code"] == "not_started"
        await ws.send("[]")
        assert json.loads(await ws.recv())["code"] == "malformed_message"
        await ws.send(json.dumps({**START, "speaker": "alice"}))
        assert json.loads(await ws.recv())["code"] == "invalid_message"
        await ws.send(json.dumps({**START, "duration_s": 5}))
        assert json.loads(await ws.recv())["type"] == "ready"
        await ws.send(json.dumps({"type": "play", "clip": "moonwalk"}))
        await ws.send(json.dumps({"type": "words", "words": []}))
        await ws.send(b"\x00\x00")
        codes = []
        while len(codes) < 3:
            message = json.loads(await ws.recv())
            if message["type"] == "error":
                codes.append(message["code"])
        assert codes == ["unknown_clip", "unexpected_input", "unexpected_input"]
    # An oversized WebSocket message: refused by the standard close code 1009 before buffering.
    async with websockets.connect(ws_url, max_size=None) as ws:
        await ws.send(b"\x00" * (server.config.max_message_bytes + 1))
        with pytest.raises(websockets.ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), scaled(5))
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    await healthy


@pytest.mark.slow
async def test_slow_reader_in_realtime_loses_frames_by_the_counted_policy(server):
    """A client that stops reading: the server drops the oldest frames, says so, and
    its memory stays bounded; the frames it does get are in order."""
    loop = asyncio.get_running_loop()
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    await loop.sock_connect(sock, ("127.0.0.1", server.tcp_port))
    decoder = FrameDecoder(1 << 24)
    pending: list = []

    async def receive() -> dict:
        while not pending:
            data = await asyncio.wait_for(loop.sock_recv(sock, 65536), scaled(10))
            assert data, "server closed"
            pending.extend(decoder.receive_data(data))
        frame = pending.pop(0)
        return json.loads(frame.payload)

    await loop.sock_sendall(sock, tcp_frame_json({**START, "duration_s": 6.0}))
    assert (await receive())["type"] == "ready"
    await loop.sock_sendall(sock, tcp_frame_json(messages.play("wave_both_hands", loop=True)))
    # Not reading for 5 s. The session's send queue never holds more than its capacity.
    peak = 0
    for _ in range(50):
        await asyncio.sleep(0.1)
        peak = max(peak, *(len(session.queue) for session in server.sessions.values()))
    assert peak <= server.config.send_queue_frames
    frames, notices, end = [], [], None
    while end is None:
        message = await receive()
        if message["type"] == "frame":
            frames.append(message["seq"])
        elif message["type"] == "dropped":
            notices.append(message)
        elif message["type"] == "end":
            end = message
    sock.close()
    dropped = sum(n["count"] for n in notices)
    assert dropped > 0 and notices[-1]["total"] == dropped and notices[0]["policy"] == "drop-oldest"
    assert end["frames"] == 180 and end["dropped"] == dropped
    assert len(frames) + dropped == 180
    assert frames == sorted(frames) and frames[-1] == 179  # the newest frames win
    assert server.metrics.frames_dropped_total == dropped


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.slow
async def test_200_vanishing_clients_leave_nothing_behind(server, ws_url, tcp_url):
    async def vanish(index: int) -> None:
        url = tcp_url if index % 2 else ws_url
        connection = await ClientConnection.open(url)
        pacing = "asap" if index % 4 < 2 else "realtime"
        await connection.send({**START, "pacing": pacing})
        assert (await connection.receive())["type"] == "ready"
        await connection.send(messages.play("call", loop=True))
        for _ in range(2):
            assert (await connection.receive())["type"] == "frame"
        # Gone without a goodbye: abort the socket under the client.
        if connection._websocket is not None:
            connection._websocket.transport.abort()
        else:
            connection._writer.transport.abort()

    await vanish(0)  # warm-up: first-use allocations are not leaks
    await asyncio.sleep(0.2)
    tasks_before, fds_before = len(asyncio.all_tasks()), _open_fds()
    tracemalloc.start()
    memory_before = tracemalloc.get_traced_memory()[0]
    for batch in range(20):
        await asyncio.gather(*(vanish(batch * 10 + i) for i in range(10)))
    for _ in range(50):
        if server.connection_count == 0 and server.metrics.sessions_active == 0:
            break
        await asyncio.sleep(0.1)
    gc.collect()  # sessions hold reference cycles (tasks <-> frames); count only what survives
    memory_growth = tracemalloc.get_traced_memory()[0] - memory_before
    tracemalloc.stop()
    assert server.connection_count == 0
    assert server.metrics.sessions_active == 0 and server.metrics.connections_active == 0
    assert server._sessions_held == 0
    assert len(asyncio.all_tasks()) <= tasks_before
    assert _open_fds() <= fds_before
    assert memory_growth < 1_000_000, f"{memory_growth} bytes still held after 200 sessions"
    await healthy_session(ws_url, 0.5)


async def test_admission_limit_refuses_clearly_and_frees_the_slot():
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=None, max_sessions=2))
    await instance.start()
    url = f"ws://127.0.0.1:{instance.ws_port}/"
    try:
        held = [await ClientConnection.open(url) for _ in range(2)]
        for connection in held:
            await connection.send({**START, "pacing": "asap"})
            assert (await connection.receive())["type"] == "ready"
        with pytest.raises(SessionRefused) as refused:
            await run_session(url, START, clip_inputs([]))
        assert refused.value.error["code"] == "server_full" and refused.value.error["fatal"]
        assert instance.metrics.sessions_refused_total == 1
        await held[0].close()
        for _ in range(50):
            if instance._sessions_held < 2:
                break
            await asyncio.sleep(0.05)
        result = await run_session(url, {**START, "pacing": "asap", "duration_s": 0.2}, clip_inputs([]))
        assert len(result.frames) == 6
        await held[1].close()
    finally:
        await instance.stop()


async def test_access_token():
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0, token="s3cret"))
    await instance.start()
    try:
        for url in (f"ws://127.0.0.1:{instance.ws_port}/", f"tcp://127.0.0.1:{instance.tcp_port}"):
            for token in (None, "wrong"):
                start = {**START, **({"token": token} if token else {})}
                with pytest.raises(SessionRefused) as refused:
                    await run_session(url, start, clip_inputs([]))
                assert refused.value.error["code"] == "unauthorized"
            result = await run_session(url, {**START, "token": "s3cret", "pacing": "asap", "duration_s": 0.1}, clip_inputs([]))
            assert len(result.frames) == 3
    finally:
        await instance.stop()


def _tls_files(tmp_path) -> tuple[trustme.CA, object, object]:
    """A test authority and a certificate for localhost / 127.0.0.1, as PEM files."""
    authority = trustme.CA()
    certificate = authority.issue_cert("localhost", "127.0.0.1")
    cert_path, key_path = tmp_path / "cert.pem", tmp_path / "key.pem"
    certificate.cert_chain_pems[0].write_to_path(cert_path)
    certificate.private_key_pem.write_to_path(key_path)
    return authority, cert_path, key_path


async def test_tls_on_websocket_and_tcp(tmp_path):
    authority, cert_path, key_path = _tls_files(tmp_path)
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0, tls_cert=cert_path, tls_key=key_path))
    await instance.start()
    client_context = ssl.create_default_context()
    authority.configure_trust(client_context)
    try:
        for url in (f"wss://localhost:{instance.ws_port}/", f"tcps://localhost:{instance.tcp_port}"):
            connection = await ClientConnection.open(url, ssl_context=client_context)
            await connection.send({**START, "pacing": "asap", "duration_s": 0.1})
            messages = [await connection.receive() for _ in range(5)]
            assert [m["type"] for m in messages] == ["ready", "frame", "frame", "frame", "end"]
            await connection.close()
        # A plain-text client gets nowhere.
        with pytest.raises((OSError, websockets.InvalidMessage, websockets.InvalidHandshake, asyncio.TimeoutError)):
            async with websockets.connect(f"ws://localhost:{instance.ws_port}/", open_timeout=scaled(2)) as ws:
                await ws.recv()
    finally:
        await instance.stop()


async def test_start_timeout_closes_idle_connections():
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=None, start_timeout_s=0.3))
    await instance.start()
    try:
        async with websockets.connect(f"ws://127.0.0.1:{instance.ws_port}/") as ws:
            message = json.loads(await asyncio.wait_for(ws.recv(), scaled(5)))
            assert message["code"] == "start_timeout" and message["fatal"]
    finally:
        await instance.stop()


async def test_stop_ends_every_session_with_end(server, ws_url, tcp_url):
    results = [
        asyncio.ensure_future(run_session(url, {**START, "pacing": pacing}, clip_inputs(["bye"], loop_last=True)))
        for url in (ws_url, tcp_url)
        for pacing in ("realtime", "asap")
    ]
    await asyncio.sleep(0.5)
    await server.stop()
    for future in results:
        result = await asyncio.wait_for(future, scaled(5))
        assert result.end is not None and result.end["reason"] == "shutdown"
        assert result.end["frames"] >= len(result.frames) > 0


async def test_one_address_cannot_fill_the_waiting_room_for_everyone():
    """128 idle TCP connections from one address gave every new start from anyone
    server_full for 10 s; now an address holds at most max_pending_per_address of them."""
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0, speech=False, max_pending_per_address=4))
    await instance.start()
    idle = []
    try:
        for _ in range(4):
            idle.append(await asyncio.open_connection("127.0.0.1", instance.tcp_port))
        for _ in range(50):  # until the server has taken all four
            if instance.waiting_room.total == 4:
                break
            await asyncio.sleep(0.02)
        with pytest.raises(SessionRefused) as refused:
            await run_session(f"tcp://127.0.0.1:{instance.tcp_port}", {**START, "duration_s": 0.1}, clip_inputs([]))
        assert refused.value.error["code"] == "server_full" and "your address" in refused.value.error["message"]
        # Another address (Linux routes all of 127/8 to loopback) is served meanwhile.
        other = socket.create_connection(("127.0.0.1", instance.ws_port), source_address=("127.0.0.2", 0))
        async with websockets.connect(f"ws://127.0.0.1:{instance.ws_port}/", sock=other) as ws:
            await ws.send(json.dumps({**START, "duration_s": 0.1}))
            assert json.loads(await ws.recv())["type"] == "ready"
    finally:
        for _, writer in idle:
            writer.close()
        await instance.stop()
    assert not instance.waiting_room.by_address and instance.waiting_room.total == 0  # nothing left counted


async def test_a_silent_tls_connection_is_closed_after_the_handshake_timeout(tmp_path):
    """Silent connections on the TLS TCP port were held 60 s each (300 of them took 335 fds)."""
    _, cert_path, key_path = _tls_files(tmp_path)
    config = ServerConfig(ws_port=0, tcp_port=0, speech=False, tls_cert=cert_path, tls_key=key_path, handshake_timeout_s=0.5)
    instance = GestureServer(config)
    await instance.start()
    try:
        for port in (instance.tcp_port, instance.ws_port):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)  # plain TCP: no ClientHello ever
            began = time.monotonic()
            assert await asyncio.wait_for(reader.read(1024), scaled(10)) == b""  # closed by the server
            assert time.monotonic() - began < 0.5 + scaled(2.0)
            writer.close()
    finally:
        await instance.stop()


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX resource limits")
def test_a_short_open_files_limit_is_raised_or_told_at_start():
    """Under `ulimit -n 1024` the default configuration fits; a smaller soft limit is raised
    toward the hard one, and one that cannot be raised enough is one warning line."""
    script = (
        "import logging, resource, sys\n"
        "logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format='%(levelname)s %(message)s')\n"
        "from gesturestream.server.config import ServerConfig\n"
        "from gesturestream.server.fd_budget import ensure_descriptors\n"
        "soft, hard = int(sys.argv[1]), int(sys.argv[2])\n"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))\n"
        "print(ensure_descriptors(ServerConfig(max_sessions=500)))\n"
    )
    raised = subprocess.run([sys.executable, "-c", script, "100", "4096"], capture_output=True, text=True, check=True)
    assert raised.stdout.strip() == "(692, 692)", raised.stdout  # 500 + 128 + 64, raised from 100
    short = subprocess.run([sys.executable, "-c", script, "100", "200"], capture_output=True, text=True, check=True)
    lines = short.stdout.strip().splitlines()
    assert lines[-1] == "(692, 200)" and len(lines) == 2 and lines[0].startswith("WARNING open files limit 200"), lines
