"""Connections are counted and capped from the moment they are accepted, before their
TLS handshake or HTTP upgrade (server/accept_gate.py; issue 32, items 2-3): one address
that holds its cap of silent connections cannot starve another address, on both
ports, plain and TLS, on asyncio's loop and on uvloop. Real sockets, real TLS."""

from __future__ import annotations

import asyncio
import json
import socket
import ssl
import time
import urllib.request

import pytest
import websockets

from gesturestream.protocol.framing import KIND_JSON, FrameDecoder, encode_frame
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.tools.bench.measure import local_tls
from tests.conftest import scaled, until

pytestmark = pytest.mark.sockets

OTHER_ADDRESS = "127.0.0.2"  # Linux routes all of 127/8 to loopback
START = {"type": "start", "version": 1, "pacing": "asap", "duration_s": 0.1}


def _socket_from(address: str, port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), source_address=(address, 0))
    sock.setblocking(False)
    return sock


async def _tcp_messages(reader: asyncio.StreamReader, timeout_s: float) -> list[dict]:
    """Every JSON message the server sends on a TCP connection until it closes it."""
    decoder, messages = FrameDecoder(1 << 20), []
    async with asyncio.timeout(timeout_s):
        while data := await reader.read(65_536):
            messages += [json.loads(frame.payload) for frame in decoder.receive_data(data)]
    return messages


async def _served_from_another_address(server: GestureServer, client_tls: ssl.SSLContext | None) -> None:
    """A clip session on each port and /healthz, from OTHER_ADDRESS."""
    tls_args = {"ssl": client_tls, "server_hostname": "localhost"} if client_tls else {}
    reader, writer = await asyncio.open_connection(sock=_socket_from(OTHER_ADDRESS, server.tcp_port), **tls_args)
    writer.write(encode_frame(KIND_JSON, json.dumps(START).encode()))
    messages = await _tcp_messages(reader, scaled(10))
    writer.close()
    assert messages[0]["type"] == "ready" and messages[-1]["type"] == "end", messages[:1]
    scheme = "wss" if client_tls else "ws"
    sock = _socket_from(OTHER_ADDRESS, server.ws_port)
    async with websockets.connect(f"{scheme}://localhost:{server.ws_port}/", sock=sock, **tls_args) as ws:
        await ws.send(json.dumps(START))
        assert json.loads(await ws.recv())["type"] == "ready"
    # /healthz over a raw HTTP request from that address (urllib cannot choose its source).
    reader, writer = await asyncio.open_connection(sock=_socket_from(OTHER_ADDRESS, server.ws_port), **tls_args)
    writer.write(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
    async with asyncio.timeout(scaled(10)):
        answer = await reader.read()
    writer.close()
    assert answer.startswith(b"HTTP/1.1 200"), answer[:80]


@pytest.mark.parametrize("loop_name", ["asyncio", "uvloop"])
@pytest.mark.parametrize("tls", [False, True], ids=["plain", "tls"])
def test_silent_connections_count_from_accept_and_one_address_cannot_starve_another(loop_name, tls, tmp_path):
    """Silent connections (no ClientHello, no HTTP request, no start) were counted only
    once their handshakes ended: 300 on the WebSocket port or on the TLS TCP port were
    held with their fds, 1,100 took every port and /healthz down. Now each is in the
    waiting room from accept; past an address's cap the next is refused at once (TLS:
    closed before its handshake; plain TCP: a coded server_full; plain WebSocket: HTTP
    503), and another address is served meanwhile."""
    pytest.importorskip(loop_name)
    from gesturestream.server import event_loop

    tls_config: dict[str, object] = {}
    client_tls = None
    if tls:
        cert_path, key_path, client_tls = local_tls(tmp_path)
        tls_config = {"tls_cert": cert_path, "tls_key": key_path}
    per_address = 3

    async def scenario() -> None:
        config = ServerConfig(
            ws_port=0, tcp_port=0, speech=False, max_pending_per_address=per_address, handshake_timeout_s=30.0, **tls_config
        )
        server = GestureServer(config)
        await server.start()
        silent = []
        try:
            for port in (server.tcp_port, server.ws_port, server.tcp_port):  # the cap is the address's, over both ports
                silent.append(await asyncio.open_connection("127.0.0.1", port))
            await until(lambda: server.waiting_room.by_address.get("127.0.0.1") == per_address, 5)
            for port in (server.tcp_port, server.ws_port):  # one more from that address: refused at once
                began = time.monotonic()
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                async with asyncio.timeout(scaled(5)):  # far below the 30 s handshake timeout
                    answer = await reader.read()
                writer.close()
                assert time.monotonic() - began < scaled(3)
                if tls:
                    assert answer == b""  # no handshake was started for it
                elif port == server.tcp_port:
                    (refusal,) = [json.loads(frame.payload) for frame in FrameDecoder(1 << 20).receive_data(answer)]
                    assert refusal["code"] == "server_full" and "your address" in refusal["message"], refusal
                else:
                    assert answer.startswith(b"HTTP/1.1 503") and b"server_full" in answer, answer[:120]
            assert server.metrics.render().count("gesturestream_connections_refused_at_accept_total 2") == 1
            await _served_from_another_address(server, client_tls)
            assert server.waiting_room.by_address.get("127.0.0.1") == per_address  # still held, still counted
        finally:
            for _, writer in silent:
                writer.close()
            await until(lambda: server.waiting_room.total == 0, 5)
            await server.stop()
        assert not server.waiting_room.by_address  # nothing left counted

    event_loop.run(scenario(), loop_name)


def test_a_failed_tls_handshake_leaves_nothing_counted(tmp_path):
    """A client that sends garbage instead of a ClientHello, and one that hangs up
    mid-handshake: each leaves the waiting room, counted as a failed handshake, and the
    port keeps serving."""
    from gesturestream.server import event_loop

    cert_path, key_path, client_tls = local_tls(tmp_path)

    async def scenario() -> None:
        server = GestureServer(ServerConfig(ws_port=0, tcp_port=0, speech=False, tls_cert=cert_path, tls_key=key_path))
        await server.start()
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", server.tcp_port)
            writer.write(b"GET / HTTP/1.1\r\n\r\n" * 10)  # not TLS
            async with asyncio.timeout(scaled(5)):
                await reader.read()
            writer.close()
            reader, writer = await asyncio.open_connection("127.0.0.1", server.ws_port)
            writer.write(b"\x16\x03\x01\x00")  # the first bytes of a record, then gone
            await writer.drain()
            writer.close()
            await until(lambda: server.waiting_room.total == 0, 5)
            await until(lambda: "gesturestream_tls_handshakes_failed_total 2" in server.metrics.render(), 5)
            url = f"https://localhost:{server.ws_port}/healthz"
            body = await asyncio.to_thread(lambda: urllib.request.urlopen(url, context=client_tls, timeout=scaled(5)).read())
            assert json.loads(body)["status"] == "ok"
        finally:
            await server.stop()

    event_loop.run(scenario(), "asyncio")
