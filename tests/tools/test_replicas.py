"""What a load balancer reads of one replica: /readyz, /metrics, and a drain on SIGTERM
(issue 35; the balancer itself in tests/product/test_haproxy.py)."""

import asyncio
import json
import os
import signal
import sys
import time

import pytest
import websockets

from gesturestream.protocol import client as messages
from gesturestream.protocol.errors import PeerError
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.tools.bench.measure import listening_ports
from gesturestream.tools.bench.replicas import gauge
from gesturestream.tools.client.run import SessionRefused, clip_inputs, run_session
from tests.conftest import http_get, scaled, until

pytestmark = pytest.mark.sockets

START = messages.start()
PLAYS = ["call", "bye"]  # 5.7 s + 3.7 s of real time, then the client's end
PLAYS_FRAMES = 171 + 111  # the clips' own frames; the session adds its blends


def _whole(result) -> bool:
    """The session got its own end (the client's) and every frame it made."""
    end = result.end
    return end is not None and end["reason"] == "client_end" and end["frames"] == len(result.frames) >= PLAYS_FRAMES


def _status_and_body(response: str) -> tuple[int, str]:
    status = int(response.split(" ", 2)[1])
    return status, response.split("\r\n\r\n", 1)[1]


async def test_readiness_says_whether_the_next_session_would_be_taken():
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0, speech=False, max_sessions=1))
    await instance.start()
    try:
        port = instance.ws_port
        status, body = _status_and_body(await http_get(port, "/readyz"))
        assert status == 200 and json.loads(body) == {"ready": True, "reasons": [], "sessions": 0}
        session = asyncio.ensure_future(run_session(f"ws://127.0.0.1:{port}/", START, clip_inputs(["call"], loop_last=True)))
        await until(lambda: instance.sessions, 10)
        status, body = _status_and_body(await http_get(port, "/readyz"))
        assert status == 503 and json.loads(body)["reasons"] == ["server_full"]
        # Liveness is another question: a full replica is alive.
        assert _status_and_body(await http_get(port, "/healthz"))[0] == 200
        metrics = _status_and_body(await http_get(port, "/metrics"))[1]
        assert 'gesturestream_sessions{source="clip"} 1' in metrics
        assert 'gesturestream_sessions{source="pose"} 0' in metrics
        assert gauge(metrics, "gesturestream_ready") == 0 and gauge(metrics, "gesturestream_sessions_held") == 1
        assert gauge(metrics, "gesturestream_max_sessions") == 1 and gauge(metrics, "gesturestream_draining") == 0
        session.cancel()
        await asyncio.gather(session, return_exceptions=True)
        await until(lambda: not instance.sessions, 10)
        assert _status_and_body(await http_get(port, "/readyz"))[0] == 200
    finally:
        await instance.stop()


async def test_readiness_fails_while_a_source_would_refuse_for_load():
    """A replica whose inference is too busy for one more speech session says so
    (server/sources/speech.py's admission answers server_busy then), so a balancer sends
    the next one elsewhere. Here the clip source is told to answer as a busy one would;
    a source that is not loaded at all (no speech model: source_unavailable) is no reason."""
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await instance.start()
    try:
        assert instance.sources["speech"].unavailable().code == "source_unavailable"
        assert _status_and_body(await http_get(instance.ws_port, "/readyz"))[0] == 200
        busy = PeerError("server_busy", "no room")
        instance.sources["clip"].unavailable = lambda: busy
        status, body = _status_and_body(await http_get(instance.ws_port, "/readyz"))
        assert status == 503 and json.loads(body)["reasons"] == ["clip_busy"]
        instance.sources["clip"].unavailable = lambda: None
        assert _status_and_body(await http_get(instance.ws_port, "/readyz"))[0] == 200
    finally:
        await instance.stop()


async def test_a_drain_refuses_new_sessions_and_lets_running_ones_finish():
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0, speech=False, drain_grace_s=scaled(60)))
    await instance.start()
    port = instance.ws_port
    url, tcp_url = f"ws://127.0.0.1:{port}/", f"tcp://127.0.0.1:{instance.tcp_port}"
    running = [asyncio.ensure_future(run_session(u, START, clip_inputs(PLAYS))) for u in (url, url, tcp_url)]
    await until(lambda: len(instance.sessions) == 3, 10)
    drain = asyncio.ensure_future(instance.drain())
    await until(instance.draining.is_set, 1)
    status, body = _status_and_body(await http_get(port, "/readyz"))
    assert status == 503 and json.loads(body)["reasons"] == ["draining"]
    status, body = _status_and_body(await http_get(port, "/healthz"))
    assert status == 200 and json.loads(body)["status"] == "draining"
    assert gauge(_status_and_body(await http_get(port, "/metrics"))[1], "gesturestream_draining") == 1
    for new_url in (url, tcp_url):
        with pytest.raises(SessionRefused) as refused:
            await run_session(new_url, START, clip_inputs(["bye"]))
        assert refused.value.error["code"] == "draining"
    assert not drain.done()
    for result in await asyncio.wait_for(asyncio.gather(*running), scaled(30)):
        assert _whole(result)  # every frame of both clips, none cut
    # The last session's end lets the drain finish at once, long before its grace.
    await asyncio.wait_for(drain, scaled(5))
    assert instance.stopping.is_set()


async def test_what_is_running_when_the_drain_grace_ends_gets_end_shutdown():
    instance = GestureServer(ServerConfig(ws_port=0, tcp_port=0, speech=False, drain_grace_s=1.0))
    await instance.start()
    url = f"ws://127.0.0.1:{instance.ws_port}/"
    looping = asyncio.ensure_future(run_session(url, START, clip_inputs(["call"], loop_last=True)))
    await until(lambda: instance.sessions, 10)
    started = time.monotonic()
    await asyncio.wait_for(instance.drain(), scaled(10))
    result = await asyncio.wait_for(looping, scaled(5))
    assert result.end is not None and result.end["reason"] == "shutdown"
    assert 1.0 <= time.monotonic() - started < scaled(1.0 + instance.config.shutdown_grace_s)
    # It went on through the grace: about a second of frames after the drain began.
    assert len(result.frames) > 30


@pytest.mark.slow
async def test_sigterm_drains_ten_sessions_then_the_process_exits():
    """``gesturestream serve`` in its own process, as a container runs it: SIGTERM while
    ten sessions stream; each gets every frame and its own end, a new start is refused
    with ``draining`` meanwhile, and the process exits 0 within the grace."""
    grace_s = scaled(30)
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "gesturestream.tools.cli", "serve", "--ws-port", "0", "--tcp-port", "off",
        "--no-speech", "--drain-grace-s", str(grace_s),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        line = (await asyncio.wait_for(process.stdout.readline(), scaled(30))).decode()
        port, _ = listening_ports(line)
        url = f"ws://127.0.0.1:{port}/"
        running = [asyncio.ensure_future(run_session(url, START, clip_inputs(PLAYS))) for _ in range(10)]
        await asyncio.sleep(1.0)
        signalled_at = time.monotonic()
        process.send_signal(signal.SIGTERM)
        await asyncio.sleep(0.3)
        async with websockets.connect(url) as late:
            await late.send(json.dumps(START))
            refusal = json.loads(await late.recv())
        assert refusal["type"] == "error" and refusal["code"] == "draining"
        assert _status_and_body(await http_get(port, "/readyz"))[0] == 503
        for result in await asyncio.wait_for(asyncio.gather(*running), scaled(30)):
            assert _whole(result)
        assert await asyncio.wait_for(process.wait(), scaled(10)) == 0
        assert time.monotonic() - signalled_at < grace_s
    finally:
        if process.returncode is None:
            process.kill()
            await process.wait()


async def _tcp_messages(reader, client, count: int) -> list[dict]:
    received: list[dict] = []
    while len(received) < count:
        chunk = await asyncio.wait_for(reader.read(65536), scaled(5))
        if not chunk:
            break
        received += client.receive_tcp(chunk)
    return received


@pytest.mark.parametrize("trusted", [True, False], ids=["trusted-proxy", "untrusted"])
async def test_behind_a_trusted_proxy_one_clients_wrong_token_holds_no_other_client_back(trusted):
    """Behind a balancer every connection comes from its address: the wrong-token
    back-off would make one guessing client hold every other client's start back. With
    `--trusted-proxies` the client is the one X-Forwarded-For names; without it the
    header is ignored (anyone could send it)."""
    proxies = ("127.0.0.0/8",) if trusted else ()
    config = ServerConfig(ws_port=0, tcp_port=None, speech=False, token="s3cret", auth_backoff_s=1.0, trusted_proxies=proxies)
    instance = GestureServer(config)
    await instance.start()
    url = f"ws://127.0.0.1:{instance.ws_port}/"
    try:
        async with (
            websockets.connect(url, additional_headers={"X-Forwarded-For": "203.0.113.9"}) as guesser,
            websockets.connect(url, additional_headers={"X-Forwarded-For": "198.51.100.4, 192.0.2.1"}) as user,
        ):
            await guesser.send(json.dumps({**START, "token": "wrong"}))
            await asyncio.sleep(0.2)  # the guesser's refusal is held for its back-off (1 s)
            await user.send(json.dumps({**START, "token": "s3cret"}))
            answer = json.loads(await asyncio.wait_for(user.recv(), scaled(5)))
            assert json.loads(await asyncio.wait_for(guesser.recv(), scaled(5)))["code"] == "unauthorized"
        if trusted:  # 192.0.2.1: the last entry, the one the trusted proxy added
            assert answer["type"] == "ready"
        else:
            assert answer["type"] == "error" and answer["code"] == "unauthorized"
    finally:
        await instance.stop()


async def test_a_trusted_proxys_tcp_connection_names_its_client_in_a_proxy_line():
    from gesturestream.protocol.client import ClientProtocol

    instance = GestureServer(ServerConfig(ws_port=None, tcp_port=0, speech=False, trusted_proxies=("127.0.0.1",)))
    await instance.start()
    try:
        client = ClientProtocol("tcp")
        reader, writer = await asyncio.open_connection("127.0.0.1", instance.tcp_port)
        writer.write(b"PROXY TCP4 203.0.113.7 127.0.0.1 40000 8766\r\n")
        await writer.drain()
        await until(lambda: "203.0.113.7" in instance.waiting_room.by_address, 5)  # counted as the client's
        writer.write(client.encode(START))
        (ready,) = await _tcp_messages(reader, client, 1)
        assert ready["type"] == "ready"
        writer.close()
        # From a trusted proxy the PROXY line is required: a frame first is refused, coded.
        reader, writer = await asyncio.open_connection("127.0.0.1", instance.tcp_port)
        writer.write(client.encode(START))
        (refusal,) = await _tcp_messages(reader, client, 1)
        assert refusal["type"] == "error" and refusal["code"] == "malformed_frame"
        writer.close()
    finally:
        await instance.stop()
