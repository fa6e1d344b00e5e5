"""``gesturestream serve``: arguments to one ServerConfig, logging to stderr, run."""

from __future__ import annotations

import argparse
import logging
import os
import ssl
import sys
from pathlib import Path

from gesturestream.models.motion.bvh import BvhError
from gesturestream.models.motion.clips import UnknownClip
from gesturestream.models.motion.humanoid import HumanoidMapError
from gesturestream.models.speech.onnx_model import ModelLoadError
from gesturestream.server import event_loop
from gesturestream.server.app import WEBSOCKETS_LOG, GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.sinks import SINKS, SinkPlugin, add_sink_arguments, sink_settings_from_args


def _port_or_off(text: str) -> int | None:
    return None if text == "off" else int(text)


def add_arguments(parser: argparse.ArgumentParser, sinks: tuple[SinkPlugin, ...] = SINKS) -> None:
    defaults = ServerConfig()
    _listener_arguments(parser, defaults, sinks)
    _connection_limit_arguments(parser, defaults)
    _speech_load_arguments(parser, defaults)
    _message_and_clip_arguments(parser, defaults)
    _access_arguments(parser, defaults)
    _model_arguments(parser, defaults)


def _listener_arguments(parser: argparse.ArgumentParser, defaults: ServerConfig, sinks: tuple[SinkPlugin, ...]) -> None:
    """`serve`: listeners and outputs."""
    parser.add_argument("--host", default=defaults.host, help="bind address (default: localhost only)")
    parser.add_argument("--ws-port", type=_port_or_off, default=defaults.ws_port, help="WebSocket + HTTP port, or 'off'")
    parser.add_argument("--tcp-port", type=_port_or_off, default=defaults.tcp_port, help="TCP port, or 'off'")
    add_sink_arguments(parser, "serve", sinks)  # --udp-target, --vmc-target, ... (server/sinks/)
    parser.add_argument(
        "--humanoid-map", type=Path, metavar="FILE",
        help="JSON map of HumanBodyBones to the --clips skeleton's joints, for --vmc-target (models/humanoid_maps/README.md)",
    )  # fmt: skip


def _connection_limit_arguments(parser: argparse.ArgumentParser, defaults: ServerConfig) -> None:
    """`serve`: connections and their limits."""
    parser.add_argument("--max-sessions", type=int, default=defaults.max_sessions)
    parser.add_argument(
        "--max-pending-connections",
        type=int,
        default=defaults.max_pending_connections,
        help="connections that have not started a session yet, counted from accept (TLS handshakes and HTTP"
        " upgrades included); more are refused at once (server_full; HTTP 503 on the WebSocket port)",
    )
    parser.add_argument(
        "--max-pending-per-address",
        type=int,
        default=defaults.max_pending_per_address,
        help="of those, from one client address (behind --trusted-proxies: the client it names)",
    )
    parser.add_argument(
        "--handshake-timeout-s",
        type=float,
        default=defaults.handshake_timeout_s,
        help="a TLS handshake or WebSocket upgrade not done by then is closed",
    )
    parser.add_argument(
        "--drain-grace-s",
        type=float,
        default=defaults.drain_grace_s,
        help="on SIGTERM, how long running sessions may go on while new ones are refused (draining;"
        " SIGINT or a second SIGTERM stops at once)",
    )
    parser.add_argument(
        "--max-start-message-bytes",
        type=int,
        default=defaults.max_start_message_bytes,
        help="largest message before a session starts",
    )
    parser.add_argument(
        "--speech-idle-timeout-s",
        type=float,
        default=defaults.speech_idle_timeout_s,
        help="a speech session with no input for this long ends (idle_timeout)",
    )


def _speech_load_arguments(parser: argparse.ArgumentParser, defaults: ServerConfig) -> None:
    """`serve`: speech sessions' pacing, batching and load."""
    parser.add_argument(
        "--speech-margin-ms",
        type=float,
        default=1000 * defaults.speech_pacing_margin_s,
        help="realtime speech frames leave this long after their audio allows, for compute (docs/BENCHMARKS.md has the tails)",
    )
    parser.add_argument(
        "--inference-pass-ms",
        type=float,
        default=1000 * defaults.inference_pass_interval_s,
        help="inference passes at most this often, batching the sessions whose audio came meanwhile",
    )
    parser.add_argument(
        "--max-inference-load",
        type=float,
        default=100 * defaults.max_inference_load if defaults.max_inference_load is not None else 0,
        metavar="PERCENT",
        help="refuse a speech session (server_busy) when the speech sessions would need more than this %% of an"
        " inference worker's time, at what a second of audio costs there now; 0: off (only --max-sessions)",
    )
    parser.add_argument(
        "--admission-wait-s",
        type=float,
        default=defaults.admission_wait_s,
        help="a speech start refused for load waits this long for room before server_busy",
    )
    parser.add_argument(
        "--shed-late-s",
        type=float,
        default=defaults.shed_late_s if defaults.shed_late_s is not None else 0,
        help="when real-time speech frames come this late from inference, end the newest speech sessions past"
        " --max-inference-load (server_busy); 0: never",
    )


def _message_and_clip_arguments(parser: argparse.ArgumentParser, defaults: ServerConfig) -> None:
    """`serve`: messages and the clip library."""
    parser.add_argument("--max-message-bytes", type=int, default=defaults.max_message_bytes)
    parser.add_argument(
        "--max-messages-per-s",
        type=float,
        default=defaults.max_messages_per_s,
        help="a session's messages are read at most this fast after --message-burst (past it: read slower, told once)",
    )
    parser.add_argument("--message-burst", type=int, default=defaults.message_burst)
    parser.add_argument("--send-queue-frames", type=int, default=defaults.send_queue_frames)
    parser.add_argument("--clips", type=Path, default=None, help="directory of BVH clips (default: the bundled library)")
    parser.add_argument("--rest-clip", default=None, help="clip whose first frame is the rest pose")


def _access_arguments(parser: argparse.ArgumentParser, defaults: ServerConfig) -> None:
    """`serve`: who may connect."""
    parser.add_argument("--token-file", type=Path, help="file holding the access token (or set GESTURESTREAM_TOKEN)")
    parser.add_argument(
        "--allowed-origins", nargs="+", default=[], metavar="ORIGIN",
        help="web pages from these origins (http://app.example:3000; '*': any) may open WebSocket sessions; by default only"
        " the server's own page and clients that send no Origin (engines, tools)",
    )  # fmt: skip
    parser.add_argument(
        "--trusted-proxies", nargs="+", default=[], metavar="ADDRESS",
        help="load balancers (addresses or networks, 10.0.0.0/8) whose connections name their client: WebSocket by"
        " X-Forwarded-For, TCP by a PROXY protocol v1 line (HAProxy: option forwardfor, send-proxy); per-address"
        " limits then count the client, not the balancer",
    )  # fmt: skip
    parser.add_argument("--tls-cert", type=Path, help="PEM certificate: TLS on WebSocket and TCP")
    parser.add_argument("--tls-key", type=Path, help="PEM private key for --tls-cert")


def _model_arguments(parser: argparse.ArgumentParser, defaults: ServerConfig) -> None:
    """`serve`: the models, inference and logging."""
    parser.add_argument("--model", type=Path, default=None, help="exported speech model directory (default: the bundled one)")
    parser.add_argument("--no-speech", action="store_true", help="load no speech model: clip sessions only")
    parser.add_argument(
        "--face-model",
        type=Path,
        default=None,
        help="face model directory for speech sessions' curves (default: the bundled one)",
    )
    parser.add_argument("--no-face", action="store_true", help="speech sessions without a face (no ARKit curves)")
    parser.add_argument(
        "--livelinkface-port", type=int, default=None, metavar="PORT",
        help="listen for the Live Link Face app's packets here (UDP, on --host; the app's default target port is 11111):"
        " a session's start.face_subject then takes that phone's face",
    )  # fmt: skip
    parser.add_argument("--words-wait-s", type=float, default=defaults.words_wait_s, help="how late an ASR word may arrive (s)")
    parser.add_argument("--max-batch-sessions", type=int, default=defaults.max_batch_sessions)
    parser.add_argument(
        "--inference",
        choices=["process", "thread"],
        default=defaults.inference,
        help="model work in a child process (default: its own core) or a thread of the server",
    )
    parser.add_argument(
        "--inference-processes",
        type=int,
        default=defaults.inference_processes,
        help="with --inference process: how many child processes share the sessions (more cores)",
    )
    parser.add_argument(
        "--event-loop",
        choices=event_loop.EVENT_LOOPS,
        default=defaults.event_loop,
        help="auto: uvloop where installed (less CPU per session), else asyncio's; with TLS asyncio's (memory levels off)",
    )
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], type=str.upper)


class ServeSetupError(Exception):
    """A serve option that cannot work (a missing folder or file): one line, exit 2."""


def _check_paths(args: argparse.Namespace) -> None:
    for option, path, kind in (
        ("--clips", args.clips, "folder"),
        ("--model", args.model, "folder"),
        ("--face-model", args.face_model, "folder"),
        ("--token-file", args.token_file, "file"),
        ("--tls-cert", args.tls_cert, "file"),
        ("--tls-key", args.tls_key, "file"),
        ("--humanoid-map", args.humanoid_map, "file"),
    ):
        if path is None:
            continue
        if not path.exists():
            raise ServeSetupError(f"{option} {path}: no such {kind}")
        if (kind == "folder") != path.is_dir():
            raise ServeSetupError(f"{option} {path}: not a {kind}")


def config_from_args(args: argparse.Namespace, sinks: tuple[SinkPlugin, ...] = SINKS) -> ServerConfig:
    token = os.environ.get("GESTURESTREAM_TOKEN") or None
    if args.token_file is not None:
        token = args.token_file.read_text(encoding="utf-8").strip()
    return ServerConfig(
        host=args.host,
        ws_port=args.ws_port,
        tcp_port=args.tcp_port,
        sinks=sink_settings_from_args(args, sinks),
        humanoid_map=args.humanoid_map,
        max_sessions=args.max_sessions,
        max_message_bytes=args.max_message_bytes,
        max_messages_per_s=args.max_messages_per_s,
        message_burst=args.message_burst,
        max_pending_connections=args.max_pending_connections,
        max_pending_per_address=args.max_pending_per_address,
        handshake_timeout_s=args.handshake_timeout_s,
        drain_grace_s=args.drain_grace_s,
        max_start_message_bytes=args.max_start_message_bytes,
        speech_idle_timeout_s=args.speech_idle_timeout_s,
        speech_pacing_margin_s=args.speech_margin_ms / 1000,
        inference_pass_interval_s=args.inference_pass_ms / 1000,
        max_inference_load=args.max_inference_load / 100 if args.max_inference_load > 0 else None,
        admission_wait_s=args.admission_wait_s,
        shed_late_s=args.shed_late_s if args.shed_late_s > 0 else None,
        send_queue_frames=args.send_queue_frames,
        clip_dir=args.clips,
        rest_clip=args.rest_clip,
        token=token,
        allowed_origins=tuple(args.allowed_origins),
        trusted_proxies=tuple(args.trusted_proxies),
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
        model_dir=args.model,
        speech=not args.no_speech,
        face=not args.no_face,
        face_model_dir=args.face_model,
        livelinkface_port=args.livelinkface_port,
        words_wait_s=args.words_wait_s,
        max_batch_sessions=args.max_batch_sessions,
        inference=args.inference,
        event_loop=args.event_loop,
        inference_processes=args.inference_processes,
    )


def run(args: argparse.Namespace) -> int:
    try:
        _check_paths(args)
        config = config_from_args(args)
        logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        # websockets' own logger is pinned at INFO (never DEBUG: its frame log holds tokens);
        # above INFO it follows --log-level (it logged each connection at WARNING too).
        WEBSOCKETS_LOG.setLevel(max(logging.INFO, logging.getLogger().level))
        server = GestureServer(config)
    except (ServeSetupError, ModelLoadError, BvhError, HumanoidMapError, ValueError) as error:
        return _refuse(f"{'--model ' if isinstance(error, ModelLoadError) else ''}{error}")
    except UnknownClip as error:
        return _refuse(f"--rest-clip {error.args[0]}: no such clip in the library")
    except FileNotFoundError as error:
        return _refuse(str(error))
    try:
        event_loop.run(server.serve_until_signalled(), config.serving_loop())
    except ssl.SSLError as error:
        return _refuse(f"--tls-cert/--tls-key: {error.reason or error}")
    return 0


def _refuse(message: str) -> int:
    print(f"gesturestream serve: {message}", file=sys.stderr)
    return 2
