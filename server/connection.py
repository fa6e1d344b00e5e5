"""Per-connection glue: transports feed the Sans-I/O protocol; one session per connection.

Structured concurrency: after the handshake a reader, a producer and a writer task
run; the connection ends when the writer has sent the last message, when the client
vanishes, or on shutdown, and every task is cancelled and awaited in ``finally``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import hmac
import logging
import uuid
from collections.abc import Awaitable, Callable
from typing import Any, Protocol

from websockets.exceptions import ConnectionClosed

from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import (
    Dropped,
    EndMessage,
    ErrorMessage,
    FrameMessage,
    Ready,
    ServerMessage,
    Start,
)
from gesturestream.protocol.session import State, error_message
from gesturestream.server.accept_gate import WaitingRoom, WaitingTicket
from gesturestream.server.admission import AuthBackoff, MessageBudget, SubjectRegistry
from gesturestream.server.config import ServerConfig
from gesturestream.server.deadline import RepeatingDeadline
from gesturestream.server.face_input import FaceInput
from gesturestream.server.metrics import Metrics
from gesturestream.server.sinks import Sink
from gesturestream.server.sources import Source, SourceSession
from gesturestream.server.target_skeletons import TargetSkeletons
from gesturestream.server.transports import Transport

log = logging.getLogger(__name__)


class ConnectionHost(Protocol):
    """What a connection needs of the server (server/app.GestureServer provides it):
    its config, sources and sinks plus admission and shutdown state. A protocol, so this
    module does not import the server that imports it."""

    config: ServerConfig
    metrics: Metrics
    library: ClipLibrary  # ready.clips
    sources: dict[str, Source]  # by name (server/sources/)
    sinks: list[Sink]
    stopping: asyncio.Event
    draining: asyncio.Event  # SIGTERM: new starts are refused (draining)
    waiting_room: WaitingRoom  # connections without a session, from accept (server/accept_gate.py)
    auth_backoff: AuthBackoff
    subjects: SubjectRegistry
    sessions: dict[str, SourceSession]
    face_input: FaceInput | None  # phones' faces, with --livelinkface-port
    targets: TargetSkeletons  # start.target_skeleton's maps

    def take_slot(self) -> bool: ...
    def release_slot(self) -> None: ...
    async def session_sinks(self, start: Start, peer_host: str) -> list[Sink]: ...


class ReadPacing:
    """A connection's message budget (``MessageBudget``), charged for each message once it
    has arrived and before it is parsed, before ``start`` and after: a client over it is
    read slower and told once (``rate_limited``, not fatal) through ``tell``."""

    def __init__(self, server: ConnectionHost, tell: Callable[[ErrorMessage], Awaitable[None]]) -> None:
        self._server = server
        self._budget = MessageBudget(server.config.max_messages_per_s, server.config.message_burst)
        self.tell = tell  # before start: an error sent at once; in a session: its control queue
        self._told = False

    async def __call__(self, size_bytes: int, text: bool) -> None:
        if (wait_s := self._budget.take(MessageBudget.cost(size_bytes, text))) <= 0:
            return
        if not self._told:
            self._told = True
            self._server.metrics.errors_total["rate_limited"] += 1
            per_s = self._server.config.max_messages_per_s
            notice = (
                f"more than {per_s:g} messages a second (a KiB of text counts four more, 64 KiB of binary one):"
                " read slower from now on"
            )
            await self.tell(error_message(PeerError("rate_limited", notice)))
        await asyncio.sleep(wait_s)


async def serve_connection(transport: Transport, server: ConnectionHost, waiting: WaitingTicket) -> None:
    """One connection, from its gate's admission (``waiting``: its place in the waiting
    room since accept, left once its session starts) to its close."""
    metrics = server.metrics
    metrics.connections_active += 1
    slot_taken = False
    start: Start | None = None
    session_id = uuid.uuid4().hex[:16]
    try:
        try:
            await transport.resolve_client(server.config.handshake_timeout_s)
        except PeerError as error:  # a trusted proxy's connection without its PROXY line
            await _send_error(transport, server, error)
            return
        waiting.move(transport.peer_host)  # the client's, behind a trusted proxy too
        if (refusal := waiting.room.over_address_cap(waiting.host)) is not None:  # judged at accept unless proxied
            await _send_error(transport, server, PeerError("server_full", refusal))
            return
        pacing = ReadPacing(server, functools.partial(_send, transport, server))
        start = await _handshake(transport, server, session_id, pacing)
        waiting.leave()
        if start is None:
            return
        slot_taken = True
        await _run_session(transport, server, start, session_id, pacing)
    except (TimeoutError, ConnectionError, ConnectionClosed) as error:
        metrics.connections_lost_total += 1
        log.info("connection %s lost: %s", transport.peer, error or type(error).__name__)
    finally:
        waiting.leave()
        if slot_taken:
            server.release_slot()
            assert start is not None and start.subject is not None  # named at the handshake
            server.subjects.release(start.subject, session_id)
        metrics.connections_active -= 1
        await transport.close()


async def _send(transport: Transport, server: ConnectionHost, message: ServerMessage) -> None:
    # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancellation that
    # races with the send finishing, and the connection task would never end.
    async with asyncio.timeout(server.config.write_timeout_s):
        await transport.send(message)


async def _send_error(transport: Transport, server: ConnectionHost, error: PeerError) -> None:
    server.metrics.errors_total[error.code] += 1
    await _send(transport, server, error_message(error))


async def _handshake(transport: Transport, server: ConnectionHost, session_id: str, pacing: ReadPacing) -> Start | None:
    """Read until an acceptable start (its subject named); None if the connection is to
    close. A start returned holds a slot and its subject."""
    config = server.config
    loop = asyncio.get_running_loop()
    deadline = loop.time() + config.start_timeout_s
    while True:
        receive = asyncio.ensure_future(transport.receive(pacing))
        stopping = asyncio.ensure_future(server.stopping.wait())
        try:
            await asyncio.wait([receive, stopping], timeout=max(0.0, deadline - loop.time()), return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopping.cancel()
        if not receive.done():
            receive.cancel()
            code = "shutting_down" if server.stopping.is_set() else "start_timeout"
            await _send_error(transport, server, PeerError(code, f"no session started ({code})"))
            return None
        try:
            message = receive.result()
            if message is None:
                return None
            assert isinstance(message, Start)  # the protocol admits nothing else here
            if server.config.token is not None and (guess_refusal := server.auth_backoff.refusal(transport.peer_host)):
                # A wrong token from this address waits for its refusal, or the server has
                # compared its share of wrong tokens from many: no token is compared now
                # (parallel guesses learn nothing), and this one holds no slot.
                raise PeerError("unauthorized", guess_refusal)
            if not _authorized(message, server):
                # Refused after a delay that doubles per wrong token from this address.
                await asyncio.sleep(server.auth_backoff.failed(transport.peer_host))
                raise PeerError("unauthorized", "missing or wrong access token")
            server.auth_backoff.succeeded(transport.peer_host)
            if message.face_subject is not None and server.face_input is None:
                raise PeerError("unsupported_option", "start.face_subject needs a server started with --livelinkface-port")
            refusal = await _room_for(message, server)
            if server.draining.is_set():  # checked after the wait for room: a drain may begin in it
                raise PeerError("draining", "this server is draining and starts no new session: start it again (elsewhere)")
            if refusal is not None:
                raise refusal
            if message.target_skeleton is not None:  # built off the loop; refused here if it cannot be
                await server.targets.prepare(server.sources[message.source].skeleton(), message.target_skeleton)
            if not server.take_slot():
                raise PeerError("server_full", f"the server holds its maximum of {config.max_sessions} sessions")
            try:
                subject = server.subjects.claim(message.subject, session_id, _joint_names(message, server), bool(server.sinks))
            except PeerError:
                server.release_slot()
                raise
            return dataclasses.replace(message, subject=subject)
        except PeerError as error:
            if error.code in ("server_full", "server_busy", "unauthorized", "draining"):
                server.metrics.sessions_refused_total += 1
            await _send_error(transport, server, error)
            if error.fatal:
                return None


ADMISSION_RECHECK_S = 0.25  # a load reading comes every 0.5 s


async def _room_for(start: Start, server: ConnectionHost) -> PeerError | None:
    """Why the start's source cannot take it (None: it can). A refusal for load
    (``server_busy``) is rechecked until ``admission_wait_s`` has passed; the caller
    admits on the same loop step as the last check, so nothing else is let in between."""
    source = server.sources[start.source]
    loop = asyncio.get_running_loop()
    deadline = loop.time() + server.config.admission_wait_s
    while (refusal := source.unavailable()) is not None and refusal.code == "server_busy":
        if loop.time() + ADMISSION_RECHECK_S > deadline or server.stopping.is_set() or server.draining.is_set():
            break
        await asyncio.sleep(ADMISSION_RECHECK_S)
    return refusal


def _joint_names(start: Start, server: ConnectionHost) -> tuple[str, ...]:
    """The bones this session will stream (what a LiveLink subject caches): its source's,
    or its target skeleton's (``unmappable_skeleton`` for one that cannot be mapped)."""
    skeleton = server.sources[start.source].skeleton()
    if start.target_skeleton is None:
        return skeleton.names
    return server.targets.mapping(skeleton, start.target_skeleton).skeleton.names


def _authorized(start: Start, server: ConnectionHost) -> bool:
    expected = server.config.token
    if expected is None:
        return True
    return start.token is not None and hmac.compare_digest(start.token.encode(), expected.encode())


async def _run_session(transport: Transport, server: ConnectionHost, start: Start, session_id: str, pacing: ReadPacing) -> None:
    session = server.sources[start.source].open(session_id, start)
    # Live from here, before any await: admission (a source's ``unavailable``) counts it.
    server.sessions[session_id] = session
    try:
        session.outputs.add_own(await server.session_sinks(start, transport.peer_host))
        transport.protocol.accept_start(start)
        transport.session_started()
        ready = Ready(
            session_id=session_id,
            fps=session.fps,
            subject=start.subject or "",
            source=start.source,
            format=start.format,
            encoding=start.encoding,
            pacing=start.pacing,
            conventions=session.framer.conventions_description(),
            skeleton=session.framer.skeleton_description(),
            clips=server.library.describe_clips(),
            send_queue_frames=server.config.send_queue_frames,
            duration_s=start.duration_s,
            model=session.model_description(),
            curves=session.framer.curve_names,
        )
        await _send(transport, server, ready)
        await _stream(transport, server, session, pacing)
    finally:
        del server.sessions[session_id]
        session.outputs.close()


async def _stream(transport: Transport, server: ConnectionHost, session: SourceSession, pacing: ReadPacing) -> None:
    session_id = session.session_id
    server.metrics.sessions_started_total += 1
    server.metrics.sessions_active += 1
    log.info("session %s started for %s: %s", session_id, transport.peer, session.start)
    reader = asyncio.ensure_future(_read_loop(transport, session, server, pacing))
    producer = asyncio.ensure_future(session.produce())
    writer = asyncio.ensure_future(_write_loop(transport, session, server))
    stopping = asyncio.ensure_future(server.stopping.wait())
    tasks = (reader, producer, writer, stopping)
    waiting: set[asyncio.Future[Any]] = {reader, producer, writer, stopping}
    try:
        while not writer.done():
            done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
            waiting -= done
            if reader in done:
                if reader.exception() is not None:
                    raise reader.exception()  # type: ignore[misc]
                if not reader.result():
                    break  # the client vanished before its end: nobody to send to
            if producer in done and not producer.cancelled() and producer.exception() is not None:
                log.error("session %s: producer failed", session_id, exc_info=producer.exception())
                session.queue.put_final(error_message(PeerError("internal_error", "internal server error")))
            if stopping in done and not producer.done():
                producer.cancel()
                session.queue.put_final(session.end_message("shutdown"))
        if writer.done() and writer.exception() is not None:
            raise writer.exception()  # type: ignore[misc]
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        server.metrics.sessions_active -= 1
        server.metrics.frames_dropped_total += session.queue.unreported_dropped
        log.info("session %s ended: %d frames, %d dropped", session_id, session.frames_made, session.queue.dropped_total)


async def _read_loop(transport: Transport, session: SourceSession, server: ConnectionHost, pacing: ReadPacing) -> bool:
    """Feed client messages to the session. Returns True if the client ended the
    session with ``end`` (or a fatal error ended it) before closing, False if it vanished."""
    idle_timeout_s = session.idle_timeout_s
    idle = RepeatingDeadline(None)  # one timer for every read, not one per read
    pacing.tell = session.queue.put_control  # the budget's notice, in turn with the frames
    try:
        while True:
            try:
                try:
                    idle.seconds = idle_timeout_s if transport.protocol.state is State.STREAMING else None
                    with idle:
                        message = await transport.receive(pacing)
                except ConnectionError:
                    message = None  # reset by the peer: the same as a close
                except TimeoutError:
                    server.metrics.errors_total["idle_timeout"] += 1
                    text = f"no audio or words for {idle_timeout_s:g} s; send silence to keep a session open"
                    session.queue.put_final(error_message(PeerError("idle_timeout", text)))
                    return True
                if message is None:
                    return transport.protocol.state is not State.STREAMING
                session.handle(message)
                # Messages already buffered come without a wait: let the other sessions' tasks
                # run between them, so one client's flood is served in turn with them (a style
                # flood beside a speech session, its worst frame gap: 2.1 s without, 0.23-0.57 s
                # with; every 16th message only: 1.35 s).
                await asyncio.sleep(0)
            except PeerError as error:
                server.metrics.errors_total[error.code] += 1
                if error.fatal:
                    session.queue.put_final(error_message(error))
                    return True
                await session.queue.put_control(error_message(error))
            except Exception:
                log.exception("session %s: internal error handling a message", session.session_id)
                server.metrics.errors_total["internal_error"] += 1
                session.queue.put_final(error_message(PeerError("internal_error", "internal server error")))
                return True
    finally:
        idle.close()


async def _write_loop(transport: Transport, session: SourceSession, server: ConnectionHost) -> None:
    loop = asyncio.get_running_loop()
    deadline = RepeatingDeadline(server.config.write_timeout_s)  # _send's timeout, one timer for every send
    try:
        while True:
            message = await session.queue.get()
            with deadline:
                await transport.send(message)
            if isinstance(message, FrameMessage):
                server.metrics.frames_sent_total += 1
                session.frame_sent(message, loop.time())
            elif isinstance(message, Dropped):
                server.metrics.frames_dropped_total += message.count
            elif isinstance(message, EndMessage) or (isinstance(message, ErrorMessage) and message.fatal):
                return
    finally:
        deadline.close()
