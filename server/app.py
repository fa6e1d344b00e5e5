"""The server: listeners, admission, its sources and sinks, readiness, draining, shutdown."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import ipaddress
import json
import logging
import signal
import socket
import ssl
from collections import Counter
from collections.abc import Callable
from http import HTTPStatus
from typing import cast
from urllib.parse import urlsplit

from websockets.asyncio.server import Server as WebSocketServer
from websockets.asyncio.server import ServerConnection as WebSocketConnection
from websockets.asyncio.server import serve as websocket_serve
from websockets.http11 import Request, Response

from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR, ClipLibrary
from gesturestream.models.motion.humanoid import HumanoidMap, bundled_maps
from gesturestream.models.motion.skeleton_map import TargetSkeleton, preset_names
from gesturestream.models.speech.onnx_model import OnnxGestureModel
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import Start
from gesturestream.protocol.session import ServerProtocol, error_message
from gesturestream.server.accept_gate import (
    AcceptGate,
    GatedStreamProtocol,
    GatedWebSocketConnection,
    WaitingRoom,
    WaitingTicket,
)
from gesturestream.server.admission import AuthBackoff, SubjectRegistry
from gesturestream.server.config import ServerConfig
from gesturestream.server.connection import serve_connection
from gesturestream.server.face_input import FaceInput
from gesturestream.server.fd_budget import ensure_descriptors
from gesturestream.server.gc_tuning import settle_after_start
from gesturestream.server.inference import Scheduler
from gesturestream.server.metrics import Metrics
from gesturestream.server.proxies import parse_networks
from gesturestream.server.sinks import SINKS, Sink, SinkContext, SinkPlugin, build_session_sinks, build_sinks
from gesturestream.server.sources import Source, SourceContext, SourceSession, default_sources, source_registry
from gesturestream.server.sources.speech import SpeechSource
from gesturestream.server.target_skeletons import TargetSkeletons
from gesturestream.server.transports import TcpTransport, WebSocketTransport
from gesturestream.server.viewer import viewer_response

log = logging.getLogger(__name__)
# websockets logs every frame's bytes at DEBUG, a start's token among them: its connections
# log here, a logger that never takes DEBUG, whatever --log-level says (the handshake and
# errors still log at INFO and above).
WEBSOCKETS_LOG = logging.getLogger("gesturestream.server.websockets")
WEBSOCKETS_LOG.setLevel(logging.INFO)


class GestureServer:
    def __init__(
        self,
        config: ServerConfig,
        library: ClipLibrary | None = None,
        model: OnnxGestureModel | None = None,
        sink_plugins: tuple[SinkPlugin, ...] = SINKS,
        extra_sources: tuple[Source, ...] = (),
    ) -> None:
        self.config = config
        self.library = library or ClipLibrary.load(config.clip_dir or BUNDLED_CLIP_DIR, config.rest_clip)
        self.metrics = Metrics()
        self.sink_plugins = sink_plugins
        humanoid_map = HumanoidMap.load(config.humanoid_map) if config.humanoid_map is not None else None
        self.sink_context = SinkContext(self.metrics, self.library, humanoid_map)
        self.targets = TargetSkeletons(self.library, humanoid_map)  # start.target_skeleton's maps, shared
        # By name: what a start's ``source`` opens (server/sources/); started in start().
        self.sources = source_registry((*default_sources(config, self.metrics, model), *extra_sources))
        self.stopping = asyncio.Event()
        # SIGTERM: no new session, the running ones finish (up to drain_grace_s), then stop.
        self.draining = asyncio.Event()
        self._no_sessions = asyncio.Event()  # set while no slot is held (drain waits on it)
        self._no_sessions.set()
        self.metrics.before_render.append(self._refresh_gauges)
        self.sinks: list[Sink] = []  # outputs every session also goes to (server/sinks/)
        self.face_input: FaceInput | None = None  # phones' faces (--livelinkface-port), once started
        self._sessions_held = 0
        # Connections whose session has not started, from accept on (capped per address
        # and in all: server/accept_gate.py).
        self.waiting_room = WaitingRoom(config.max_pending_connections, config.max_pending_per_address)
        self._gates: list[AcceptGate] = []
        self.auth_backoff = AuthBackoff(config.auth_backoff_s, config.auth_backoff_max_s)
        self.trusted_proxies = parse_networks(config.trusted_proxies)  # server/proxies.py
        self.subjects = SubjectRegistry()
        self.sessions: dict[str, SourceSession] = {}  # live sessions by id, for inspection
        self._connections: set[asyncio.Task[None]] = set()
        self._tcp_server: asyncio.Server | None = None
        self._ws_server: WebSocketServer | None = None

    async def session_sinks(self, start: Start, peer_host: str) -> list[Sink]:
        """The sinks a session's ``start`` asks for (e.g. ``vmc_port``), built with the server's context."""
        return await build_session_sinks(start, peer_host, self.sink_context, self.sink_plugins)

    @property
    def scheduler(self) -> Scheduler | None:
        """The speech source's inference scheduler (None: no speech model), for inspection."""
        speech = self.sources.get("speech")
        return speech.scheduler if isinstance(speech, SpeechSource) else None

    # ------------------------------------------------------------ admission

    def take_slot(self) -> bool:
        if self._sessions_held >= self.config.max_sessions or self.stopping.is_set():
            return False
        self._sessions_held += 1
        self._no_sessions.clear()
        return True

    def release_slot(self) -> None:
        self._sessions_held -= 1
        if self._sessions_held == 0:
            self._no_sessions.set()

    def unready_reasons(self) -> list[str]:
        """Why a new session would be refused now (empty: ready): what /readyz answers, so
        that a load balancer sends the next session elsewhere. A source that is not loaded
        (no speech model) is not a reason: it refuses every time, on every replica alike."""
        reasons = []
        if self.stopping.is_set():
            reasons.append("stopping")
        elif self.draining.is_set():
            reasons.append("draining")
        if self._sessions_held >= self.config.max_sessions:
            reasons.append("server_full")
        if self.waiting_room.full:
            reasons.append("waiting_room_full")
        for name, source in self.sources.items():
            refusal = source.unavailable()
            if refusal is not None and refusal.code == "server_busy":
                reasons.append(f"{name}_busy")
        return reasons

    def _refresh_gauges(self) -> None:
        metrics = self.metrics
        metrics.sessions_by_source = Counter({name: 0 for name in self.sources})
        metrics.sessions_by_source.update(session.start.source for session in self.sessions.values())
        metrics.sessions_held = self._sessions_held
        metrics.max_sessions = self.config.max_sessions
        metrics.draining = self.draining.is_set() or self.stopping.is_set()
        metrics.ready = not self.unready_reasons()
        metrics.connections_waiting = self.waiting_room.total
        metrics.connections_refused_at_accept_total = self.waiting_room.refused_at_accept
        metrics.tls_handshakes_failed_total = sum(gate.failed_handshakes for gate in self._gates)

    # ------------------------------------------------------------ listeners

    def _ssl_context(self) -> ssl.SSLContext | None:
        if self.config.tls_cert is None or self.config.tls_key is None:
            return None
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        context.load_cert_chain(self.config.tls_cert, self.config.tls_key)
        return context

    async def start(self) -> None:
        config = self.config
        ensure_descriptors(config)
        context = self._ssl_context()
        self.sinks = await build_sinks(config.sinks, self.sink_context, self.sink_plugins)
        if config.livelinkface_port is not None:
            self.face_input = await FaceInput.listen(config.host, config.livelinkface_port, self.metrics)
        sources_context = SourceContext(
            config, self.metrics, self.library, self.sinks, self.sessions, self.face_input, self.targets
        )
        for source in self.sources.values():
            await source.start(sources_context)
        # Both listeners are plain: each connection is judged at accept, then its TLS
        # handshake (if any) is done by its gate (server/accept_gate.py).
        if config.tcp_port is not None:
            tcp_gate = self._gate(context, _tcp_refusal)
            self._tcp_server = await asyncio.get_running_loop().create_server(
                lambda: GatedStreamProtocol(tcp_gate, self._on_tcp), config.host, config.tcp_port
            )
        if config.ws_port is not None:
            ws_gate = self._gate(context, _http_refusal)
            self._ws_server = await websocket_serve(
                self._on_websocket,
                config.host,
                config.ws_port,
                create_connection=functools.partial(GatedWebSocketConnection, gate=ws_gate),  # type: ignore[arg-type]
                process_request=self._process_http,
                max_size=config.max_message_bytes,
                # Frames read ahead of the session's reader, at most (then reading pauses): a
                # connection holds at most ~5 of its largest messages, waiting to start or not.
                max_queue=4,
                compression=None,
                logger=WEBSOCKETS_LOG,
                open_timeout=config.handshake_timeout_s,  # the HTTP upgrade
            )
        log.info(
            "listening: websocket %s, tcp %s, sinks %s",
            self.ws_port,
            self.tcp_port,
            config.sinks or "none",
        )

    def _gate(self, context: ssl.SSLContext | None, refusal_bytes: Callable[[str], bytes]) -> AcceptGate:
        gate = AcceptGate(self.waiting_room, context, self.config.handshake_timeout_s, self.trusted_proxies, refusal_bytes)
        self._gates.append(gate)
        return gate

    @property
    def tcp_port(self) -> int | None:
        return self._tcp_server.sockets[0].getsockname()[1] if self._tcp_server else None

    @property
    def ws_port(self) -> int | None:
        return next(iter(self._ws_server.sockets)).getsockname()[1] if self._ws_server else None

    def _track(self) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._connections.add(task)
        task.add_done_callback(self._connections.discard)

    def _limit_send_buffer(self, transport: asyncio.BaseTransport) -> None:
        size = self.config.socket_send_buffer_bytes
        sock = transport.get_extra_info("socket")
        # A client gone before we got here: its connection task finds that out itself.
        with contextlib.suppress(OSError, RuntimeError):
            if size is not None and sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, size)
            # (uvloop's transports are not asyncio.WriteTransport subclasses: no isinstance)
            cast(asyncio.WriteTransport, transport).set_write_buffer_limits(high=16_384)

    async def _on_tcp(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, ticket: WaitingTicket) -> None:
        self._track()
        self._limit_send_buffer(writer.transport)
        config = self.config
        transport = TcpTransport(reader, writer, config.max_message_bytes, config.max_start_message_bytes, self.trusted_proxies)
        await serve_connection(transport, self, ticket)

    async def _on_websocket(self, websocket: WebSocketConnection) -> None:
        self._track()
        self._limit_send_buffer(websocket.transport)
        config = self.config
        transport = WebSocketTransport(websocket, config.max_message_bytes, config.max_start_message_bytes, self.trusted_proxies)
        assert isinstance(websocket, GatedWebSocketConnection) and websocket.ticket is not None
        await serve_connection(transport, self, websocket.ticket)

    def _process_http(self, connection: WebSocketConnection, request: Request) -> Response | None:
        """Plain HTTP (GET and HEAD: health, clips, metrics, the viewer) or, for a WebSocket
        upgrade from an allowed origin, None: the handshake goes on."""
        upgrade = "upgrade" in request.headers.get("Connection", "").lower()
        if request.method == "GET" and upgrade:
            origins, hosts = request.headers.get_all("Origin"), request.headers.get_all("Host")
            origin = origins[0] if len(origins) == 1 else None if not origins else "(several)"
            host = hosts[0] if len(hosts) == 1 else None
            if origin is not None and not origin_allowed(origin, host, self.config.allowed_origins):
                # A web page from another site would reach this server through the user's
                # browser (cross-site WebSocket hijacking): only engines, tools and the
                # server's own page connect unless told.
                log.info("refused a WebSocket from origin %r (not in --allowed-origins)", origin[:200])
                text = f"origin {origin[:200]} is not allowed; the server's operator can add it with --allowed-origins\n"
                return _respond(connection, HTTPStatus.FORBIDDEN, text, "text/plain")
            return None
        if request.method not in ("GET", "HEAD"):
            refused = _respond(connection, HTTPStatus.METHOD_NOT_ALLOWED, "only GET and HEAD\n", "text/plain")
            refused.headers["Allow"] = "GET, HEAD"
            return refused
        response = self._http_answer(connection, request)
        # HEAD: the same status and headers (Content-Length included), no body.
        return dataclasses.replace(response, body=b"") if request.method == "HEAD" else response

    def _http_answer(self, connection: WebSocketConnection, request: Request) -> Response:
        path = request.path.split("?", 1)[0]
        if path == "/healthz":  # liveness: 200 while draining too (a drain is no reason to restart)
            status_text = "stopping" if self.stopping.is_set() else "draining" if self.draining.is_set() else "ok"
            health: dict[str, object] = {"status": status_text, "sessions": self._sessions_held}
            for source in self.sources.values():
                health.update(source.health())
            body = json.dumps(health)
            status = HTTPStatus.SERVICE_UNAVAILABLE if self.stopping.is_set() else HTTPStatus.OK
            return _respond(connection, status, body + "\n", "application/json")
        if path == "/readyz":  # readiness: would a new session be taken now?
            reasons = self.unready_reasons()
            body = json.dumps({"ready": not reasons, "reasons": reasons, "sessions": self._sessions_held})
            status = HTTPStatus.SERVICE_UNAVAILABLE if reasons else HTTPStatus.OK
            return _respond(connection, status, body + "\n", "application/json")
        if path == "/clips":  # the viewer's clip list before any session (what ready.clips holds)
            body = json.dumps({"clips": list(self.library.describe_clips())})
            return _respond(connection, HTTPStatus.OK, body + "\n", "application/json")
        if path == "/humanoid":  # the viewer's avatar: humanoid bone -> joint, per skeleton it may serve
            maps = [self.sink_context.humanoid_map] if self.sink_context.humanoid_map is not None else []
            # maps: the served skeletons'; rigs: the target presets' (a glTF avatar with their names)
            served = [{"name": m.name, "bones": m.bones} for m in [*maps, *bundled_maps()]]
            rigs = [{"name": name, "bones": TargetSkeleton.preset(name).humanoid.bones} for name in preset_names()]
            body = json.dumps({"maps": served, "rigs": rigs})
            return _respond(connection, HTTPStatus.OK, body + "\n", "application/json")
        if path == "/metrics":
            return _respond(connection, HTTPStatus.OK, self.metrics.render(), "text/plain; version=0.0.4; charset=utf-8")
        page = viewer_response(connection, path)
        if page is not None:
            return page
        return _respond(connection, HTTPStatus.NOT_FOUND, "not found; WebSocket clients may connect at any path\n", "text/plain")

    # ------------------------------------------------------------ lifetime

    @property
    def connection_count(self) -> int:
        return len(self._connections)

    async def stop(self) -> None:
        """End every session with ``end`` (reason shutdown), then close the listeners."""
        self.stopping.set()
        for gate in self._gates:
            gate.cancel_handshakes()
        if self._tcp_server is not None:
            self._tcp_server.close()
        if self._connections:
            _, pending = await asyncio.wait(set(self._connections), timeout=self.config.shutdown_grace_s)
            for task in pending:
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
        if self._ws_server is not None:
            self._ws_server.close()
            await self._ws_server.wait_closed()
        if self._tcp_server is not None:
            await self._tcp_server.wait_closed()
        for sink in self.sinks:
            sink.close()
        self.sinks = []
        if self.face_input is not None:
            self.face_input.close()
            self.face_input = None
        for source in self.sources.values():
            await source.stop()

    async def drain(self, stop_now: asyncio.Event | None = None) -> None:
        """Refuse new sessions (``draining``; /readyz 503, /healthz still 200), let the
        running ones finish for up to ``drain_grace_s`` (or until ``stop_now`` is set),
        then stop: what is left gets ``end`` (shutdown)."""
        self.draining.set()
        grace_s = self.config.drain_grace_s
        log.info("draining: %d sessions may run for up to %.1f s, new ones are refused", self._sessions_held, grace_s)
        await _first_set([self._no_sessions] + ([stop_now] if stop_now is not None else []), grace_s)
        log.info("drained: ending %d sessions, %d connections", self._sessions_held, self.connection_count)
        await self.stop()

    async def serve_until_signalled(self) -> None:
        """Serve until SIGINT (stop now) or SIGTERM (drain, then stop; a second SIGTERM:
        stop now), the signal a container runtime or Kubernetes sends."""
        await self.start()
        settle_after_start()  # server/gc_tuning.py: what starting made is frozen
        loop = asyncio.get_running_loop()
        drain_requested, stop_requested = asyncio.Event(), asyncio.Event()

        def on_sigterm() -> None:
            (stop_requested if drain_requested.is_set() else drain_requested).set()

        loop.add_signal_handler(signal.SIGTERM, on_sigterm)
        loop.add_signal_handler(signal.SIGINT, stop_requested.set)
        print(
            f"gesturestream: websocket on {self.config.host}:{self.ws_port}, tcp on "
            + (f"{self.config.host}:{self.tcp_port}" if self.tcp_port is not None else "off"),
            flush=True,
        )
        await _first_set([drain_requested, stop_requested])
        if stop_requested.is_set():
            log.info("signal received, ending %d connections", self.connection_count)
            await self.stop()
        else:
            await self.drain(stop_requested)


async def _first_set(events: list[asyncio.Event], timeout_s: float | None = None) -> None:
    """Until one of ``events`` is set, or ``timeout_s`` has passed; nothing left waiting."""
    waits = [asyncio.ensure_future(event.wait()) for event in events]
    try:
        await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for waiting in waits:
            waiting.cancel()


def _tcp_refusal(reason: str) -> bytes:
    """A coded ``server_full`` in the TCP framing, for a plain connection over a cap at accept."""
    return ServerProtocol().encode_frame(error_message(PeerError("server_full", reason)))


def _http_refusal(reason: str) -> bytes:
    """An HTTP 503 for a plain WebSocket-port connection over a cap at accept."""
    body = f"server_full: {reason}\n".encode()
    head = f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: {len(body)}\r\n"
    return (head + "Connection: close\r\nRetry-After: 1\r\n\r\n").encode() + body


def origin_allowed(origin: str, host_header: str | None, allowed: tuple[str, ...]) -> bool:
    """A browser's WebSocket ``Origin``: one listed (``*``: any), or the server's own page
    reached by an IP address or ``localhost`` (same origin as the ``Host`` it asked for).
    A same-origin page under a domain name is not enough on its own: DNS rebinding can give
    an attacker's domain this server's address; such names go in the list."""
    if "*" in allowed or origin in allowed:
        return True
    parts = urlsplit(origin)
    if parts.scheme not in ("http", "https") or host_header is None or parts.netloc != host_header:
        return False
    hostname = parts.hostname or ""
    if hostname == "localhost":
        return True
    try:
        ipaddress.ip_address(hostname)
    except ValueError:
        return False
    return True


def _respond(connection: WebSocketConnection, status: HTTPStatus, body: str, content_type: str) -> Response:
    response = connection.respond(status, body)
    del response.headers["Content-Type"]
    response.headers["Content-Type"] = content_type
    return response
