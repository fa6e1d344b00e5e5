"""The server's one frozen configuration object, with safe defaults."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gesturestream.server.event_loop import EVENT_LOOPS


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"  # localhost only unless asked
    ws_port: int | None = 8765  # WebSocket + HTTP /healthz, /metrics; None: off
    tcp_port: int | None = 8766  # length-prefixed TCP; None: off
    # Outputs every session also goes to: each sink's own settings block by its name
    # (server/sinks/, e.g. {"jsonlivelink-udp": JsonLiveLinkUdpSettings(("127.0.0.1", 54321))}).
    sinks: dict[str, Any] = field(default_factory=dict)
    humanoid_map: Path | None = None  # a --clips skeleton's HumanBodyBones map, for VMC
    max_sessions: int = 64
    max_message_bytes: int = 1 << 20  # one client message, checked before buffering
    # Before its session starts a connection costs us memory and a task but is nobody's
    # session yet: at most this many such connections, each buffering at most
    # max_start_message_bytes (a start message is a few hundred bytes).
    max_pending_connections: int = 128
    # ... and at most this many of them from one address, so that one client cannot fill
    # the waiting room for everyone (an outside probe's 128 idle TCP connections did).
    max_pending_per_address: int = 64
    # A TLS handshake, and a WebSocket's HTTP upgrade, must be done within this: a silent
    # connection holds a file descriptor and no session (TLS-TCP held them 60 s).
    handshake_timeout_s: float = 5.0
    max_start_message_bytes: int = 65_536
    send_queue_frames: int = 16  # frames buffered per session before realtime drops
    # A session's messages are read at most this fast (after a burst): real-time audio is
    # 50-100 a second, a pose session's landmarks 30-60, a file sent asap fits the burst
    # (5,000 chunks of 20 ms = 100 s of audio). Past it the client is read slower and told
    # once (rate_limited, not fatal): a flood stalls no other session.
    max_messages_per_s: float = 1000.0
    message_burst: int = 5000
    # Kernel send buffer per client socket. Small on purpose: a realtime consumer that
    # falls behind should lose old frames (counted, told) rather than queue seconds of
    # stale ones in the kernel. Autotuned buffers reach megabytes on loopback.
    socket_send_buffer_bytes: int | None = 65_536
    control_queue_messages: int = 32  # errors / notices waiting to be written
    start_timeout_s: float = 10.0
    write_timeout_s: float = 10.0  # a client that reads nothing for this long is dropped
    shutdown_grace_s: float = 5.0  # after the end messages, for connections to close
    # SIGTERM drains: new sessions are refused (draining), /readyz says 503, the running
    # ones may finish for up to this long before they get end (shutdown). 8 s fits inside
    # `docker stop`'s 10 s; a Kubernetes pod gives its own (deploy/k8s: 300 s).
    drain_grace_s: float = 8.0
    token: str | None = field(default=None, repr=False)  # a secret: never in a log line
    # A wrong token delays its refusal, per client address, doubling from this to
    # auth_backoff_max_s (reset by a right token): guessing gets slow.
    auth_backoff_s: float = 0.05
    auth_backoff_max_s: float = 2.0
    # Browser pages from these origins may open WebSocket sessions ("*": any); without
    # them only clients that send no Origin (engines, tools) and the server's own page
    # (by IP address or localhost) may (server/app.origin_allowed).
    allowed_origins: tuple[str, ...] = ()
    # Load balancers whose connections name their client (server/proxies.py): WebSocket
    # by X-Forwarded-For, TCP by a PROXY v1 line; addresses or networks ("10.0.0.0/8").
    trusted_proxies: tuple[str, ...] = ()
    tls_cert: Path | None = None
    tls_key: Path | None = None
    clip_dir: Path | None = None  # None: the bundled clip library
    rest_clip: str | None = None
    default_blend_s: float = 0.3
    # Speech: the exported model directory; None: the bundled default model, if present.
    model_dir: Path | None = None
    speech: bool = True  # False: serve clip sessions only (no model loaded)
    # Speech sessions' face (ARKit curves, models/face/model.py): the model directory, None: the
    # bundled one; face False: no face model loaded, no session has curves.
    face: bool = True
    face_model_dir: Path | None = None
    # The Live Link Face app in (server/face_input.py): the UDP port phones send to, on
    # ``host``; None: no listener (``start.face_subject`` is refused).
    livelinkface_port: int | None = None
    # Default for start.words_wait_s: how late (after its frames' audio) an ASR word may
    # arrive and still count. A live recogniser finalises a word after its end: 0.5 s
    # covers a word of up to 0.5 s sent at its end (or a 0.3 s word 0.2 s after it). It
    # adds to the latency; audio-only sessions start with words_wait_s 0.
    words_wait_s: float = 0.5
    max_audio_backlog_s: float = 120.0  # audio a session may queue ahead of inference
    max_batch_sessions: int = 128  # sessions per batched model call
    # Where the model work runs: "process" (a child process: its own core, no shared
    # interpreter lock with the sockets) or "thread" (in the server's process).
    inference: str = "process"
    inference_processes: int = 1  # with inference "process": sessions shared among this many children
    # A speech session makes nothing without input: one that sends no message for this
    # long (audio, silence included, or words) ends with idle_timeout and frees its slot.
    speech_idle_timeout_s: float = 30.0
    speech_queue_s: float = 2.0  # speech frames a session may queue before dropping the oldest
    # Realtime speech pacing: frame n leaves at (first audio sample's capture time) + n / fps
    # + the model's largest algorithmic latency + this margin for compute.
    speech_pacing_margin_s: float = 0.06
    # Inference passes at most this often, so model calls batch the sessions whose input
    # came meanwhile (models/speech/batch.PassSpacing); part of what the margin above covers.
    inference_pass_interval_s: float = 0.02
    # A new speech session is refused (server_busy) when the speech sessions it would make
    # would need more than this share of an inference worker's time, at what a second of
    # audio costs there now (server/admission.InferenceLoad): past it, every session's frames
    # fall behind together. None: no such check (only max_sessions).
    max_inference_load: float | None = 0.7
    # A speech start refused for load waits this long for room (rechecked every 0.25 s,
    # as load readings come) before server_busy is the answer: a burst of starts is let
    # in as far as the readings allow instead of refused at once.
    admission_wait_s: float = 5.0
    # When realtime speech frames come from inference more than this long after they were
    # due (the machine slowed after admission), the newest speech sessions beyond what
    # fits under max_inference_load at the cost measured now end with server_busy, so the
    # rest catch up (server/admission.sessions_to_shed). None: never.
    shed_late_s: float | None = 1.0
    event_loop: str = "auto"  # "auto" (uvloop where installed; asyncio's with TLS), "asyncio" or "uvloop"

    def serving_loop(self) -> str:
        """The event loop ``serve`` runs on: ``auto`` with TLS is asyncio's, because a TLS
        server's memory creeps on uvloop (~0.3 MB per 1,000 sessions, levelling off on
        asyncio's: docs/BENCHMARKS.md session 24; MagicStack/uvloop#565); otherwise as
        ``event_loop.resolve`` says (uvloop where installed)."""
        if self.event_loop == "auto" and self.tls_cert is not None:
            return "asyncio"
        return self.event_loop

    def __post_init__(self) -> None:
        if self.max_sessions < 1 or self.send_queue_frames < 1 or self.control_queue_messages < 1:
            raise ValueError("max_sessions, send_queue_frames and control_queue_messages must be >= 1")
        if self.max_message_bytes < 1024 or self.max_start_message_bytes < 1024:
            raise ValueError("max_message_bytes and max_start_message_bytes must be at least 1024")
        if self.max_pending_connections < 1 or self.max_pending_per_address < 1:
            raise ValueError("max_pending_connections and max_pending_per_address must be >= 1")
        if self.max_messages_per_s <= 0 or self.message_burst < 1:
            raise ValueError("max_messages_per_s must be > 0 and message_burst >= 1")
        if self.handshake_timeout_s <= 0:
            raise ValueError("handshake_timeout_s must be > 0")
        if self.inference not in ("process", "thread"):
            raise ValueError("inference must be 'process' or 'thread'")
        if self.event_loop not in EVENT_LOOPS:
            raise ValueError(f"event_loop must be one of {', '.join(EVENT_LOOPS)}")
        if self.inference_processes < 1:
            raise ValueError("inference_processes must be >= 1")
        if not 0 <= self.speech_pacing_margin_s <= 10:
            raise ValueError("speech_pacing_margin_s must be within 0-10 s")
        if self.max_inference_load is not None and not 0 < self.max_inference_load <= 10:
            raise ValueError("max_inference_load must be within (0, 10], or None")
        if self.shed_late_s is not None and not 0 <= self.shed_late_s <= 60:
            raise ValueError("shed_late_s must be within 0-60 s, or None")
        if not 0 <= self.admission_wait_s <= 60:
            raise ValueError("admission_wait_s must be within 0-60 s")
        if not 0 <= self.inference_pass_interval_s <= 1:
            raise ValueError("inference_pass_interval_s must be within 0-1 s")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("give both tls_cert and tls_key, or neither")
