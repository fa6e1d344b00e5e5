"""``gesturestream bench --scenario replicas``: three ``gesturestream serve`` replicas
behind HAProxy (the shipped deploy/haproxy/haproxy.cfg, its addresses from the
environment), real-time clip sessions through it; then one replica drained (SIGTERM)
and another killed (SIGKILL) under them. Reports how the sessions spread, the healthy
sessions' lateness, and what the drain and the kill cost. tests/product/test_haproxy.py runs it
and judges the figures; docs/BENCHMARKS.md has a run's.
"""

from __future__ import annotations

import asyncio
import gc
import os
import shutil
import signal
import socket
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.protocol import client as messages
from gesturestream.tools.bench.measure import process_cpu_s, start_server_with_ports
from gesturestream.tools.client.run import SessionResult, clip_inputs, run_session

REPLICAS = 3
# ~24 s of real time each, then the client's end: long enough to drain and kill under them.
LONG_PLAYS = ("call", "wave_both_hands", "call", "wave_right_hand")
SHORT_PLAYS = ("bye",)
BACKENDS = ("replicas_websocket", "replicas_tcp")


def find_haproxy() -> str | None:
    return shutil.which("haproxy") or next((p for p in ("/usr/sbin/haproxy",) if os.path.exists(p)), None)


@dataclass
class Replica:
    process: asyncio.subprocess.Process
    ws_port: int
    tcp_port: int


@dataclass
class Outcome:
    """One client session: its result, or why it did not get its end (and then the
    session it started again at once through the balancer)."""

    result: SessionResult | None = None
    lost: BaseException | None = None
    again: Outcome | None = None
    lost_to_ready_s: float | None = None  # from the loss to the new session's ready

    @property
    def whole(self) -> bool:
        """Its own end (the client's), every frame it made, none dropped."""
        result = self.result
        return (
            result is not None
            and result.end is not None
            and result.end["reason"] == "client_end"
            and result.end["frames"] == len(result.frames)
            and not result.dropped_notices
        )


async def _session(url: str, plays: tuple[str, ...]) -> Outcome:
    try:
        result = await run_session(url, messages.start(), clip_inputs(list(plays)))
    except Exception as error:  # the connection lost: websockets' ConnectionClosed, OSError, ...
        return Outcome(lost=error)
    if result.end is None:
        return Outcome(lost=ConnectionError("closed before its end"))
    return Outcome(result=result)


async def _session_started_again_if_lost(url: str, plays: tuple[str, ...]) -> Outcome:
    """A client as a balancer's user writes it: a session lost with its server is started
    again at once, through the balancer (a short one here)."""
    outcome = await _session(url, plays)
    if outcome.lost is not None:
        lost_at = time.monotonic()
        outcome.again = await _session(url, SHORT_PLAYS)
        if outcome.again.result is not None:
            outcome.lost_to_ready_s = time.monotonic() - lost_at - _played_s(outcome.again.result)
    return outcome


def _played_s(result: SessionResult) -> float:
    """How long a finished session ran after its ready (its frames' real time)."""
    return result.arrivals_s[-1] - result.arrivals_s[0] + (result.ready_to_first_frame_s or 0.0) if result.arrivals_s else 0.0


async def _start_replica() -> Replica:
    process, ws_port, tcp_port = await start_server_with_ports(
        "--tcp-port", "0", "--no-speech", "--drain-grace-s", "60", "--trusted-proxies", "127.0.0.1"
    )
    assert tcp_port is not None  # asked for
    return Replica(process, ws_port, tcp_port)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def server_states(stats_socket: str) -> dict[tuple[str, str], str]:
    """HAProxy's view from its admin socket: (backend, server) -> UP, DOWN, ..."""
    with socket.socket(socket.AF_UNIX) as admin:
        admin.connect(stats_socket)
        admin.sendall(b"show stat\n")
        data = b""
        while chunk := admin.recv(65536):
            data += chunk
    rows = [line.split(",") for line in data.decode().splitlines() if line and not line.startswith("#")]
    return {(row[0], row[1]): row[17] for row in rows if row[1].startswith("replica")}


async def _until_states(stats_socket: str, wanted: dict[str, str], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        states = await asyncio.to_thread(server_states, stats_socket)
        if all(states.get((backend, name), "").startswith(state) for name, state in wanted.items() for backend in BACKENDS):
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"HAProxy did not reach {wanted}: {states}")
        await asyncio.sleep(0.1)


def gauge(metrics_text: str, name: str) -> float:
    """One unlabelled figure of a /metrics page."""
    return float(next(line.split()[1] for line in metrics_text.splitlines() if line.startswith(name + " ")))


async def _metric(port: int, name: str) -> float:
    url = f"http://127.0.0.1:{port}/metrics"
    text = await asyncio.to_thread(lambda: urllib.request.urlopen(url, timeout=10).read().decode())
    return gauge(text, name)


def _lateness_s(result: SessionResult) -> np.ndarray:
    arrivals = np.asarray(result.arrivals_s)
    return arrivals - arrivals[0] - np.arange(arrivals.size) / float(result.ready["fps"])


async def replica_scenario(
    haproxy: str, config: Path, websocket_sessions: int = 45, tcp_sessions: int = 15, workdir: Path | None = None
) -> dict[str, Any]:
    """Run the scenario once; its figures (what tests/product/test_haproxy.py judges)."""
    with tempfile.TemporaryDirectory() as scratch:
        stats_socket = str((workdir or Path(scratch)) / "haproxy.sock")
        replicas = [await _start_replica() for _ in range(REPLICAS)]
        lb_ws, lb_tcp = _free_port(), _free_port()
        env = {**os.environ, "GS_LB_WS_PORT": str(lb_ws), "GS_LB_TCP_PORT": str(lb_tcp), "GS_HAPROXY_STATS_SOCKET": stats_socket}
        for index, replica in enumerate(replicas, 1):
            env[f"GS_REPLICA{index}_WS_PORT"], env[f"GS_REPLICA{index}_TCP_PORT"] = str(replica.ws_port), str(replica.tcp_port)
        balancer = await asyncio.create_subprocess_exec(
            haproxy, "-f", str(config), "-db", env=env, stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE
        )
        # The sessions' frames kept in this client come to ~1.5 M objects: a full collection
        # of them stalled it 0.6 s (every session's frame 644 at once, while the replicas'
        # own send lateness stayed under 20 ms). This client's pauses are not what is measured.
        gc.disable()
        try:
            began = time.monotonic()
            figures = await _scenario(replicas, balancer, stats_socket, lb_ws, lb_tcp, websocket_sessions, tcp_sessions)
            figures["balancer_cpu_percent_of_a_core"] = round(100 * process_cpu_s(balancer.pid) / (time.monotonic() - began), 2)
            return figures
        finally:
            gc.enable()
            for replica in replicas:
                if replica.process.returncode is None:
                    replica.process.kill()
                await replica.process.wait()
            if balancer.returncode is None:
                balancer.kill()
            await balancer.wait()


async def _balancer_up(balancer: asyncio.subprocess.Process, stats_socket: str) -> None:
    """haproxy's stats socket there and every replica UP in it."""
    deadline = time.monotonic() + 15
    while not os.path.exists(stats_socket):
        if balancer.returncode is not None or time.monotonic() > deadline:
            assert balancer.stderr is not None
            raise RuntimeError(f"haproxy did not start: {(await balancer.stderr.read()).decode()}")
        await asyncio.sleep(0.1)
    await _until_states(stats_socket, {f"replica{i}": "UP" for i in range(1, REPLICAS + 1)})


async def _all_running(replicas: list[Replica], count: int, began: float) -> list[float]:
    """Each replica's held sessions once all ``count`` are running (30 s at most)."""
    per_replica: list[float] = []
    while sum(per_replica) < count:
        if time.monotonic() - began > 30:
            raise TimeoutError(f"only {per_replica} sessions running")
        await asyncio.sleep(0.2)
        per_replica = [await _metric(replica.ws_port, "gesturestream_sessions_held") for replica in replicas]
    return per_replica


async def _drained(
    drained: Replica, drain_began: float, stats_socket: str, ws_url: str, tcp_url: str
) -> tuple[float, list[Any], float]:
    """A replica told to drain at ``drain_began``: out of the rotation within a check or
    two, no new session on it (how long it took, the newcomers' outcomes, how many of
    them it started)."""
    await _until_states(stats_socket, {"replica1": "DOWN"})
    out_of_rotation_s = time.monotonic() - drain_began
    started_before = await _metric(drained.ws_port, "gesturestream_sessions_started_total")
    newcomers = await asyncio.gather(*(_session(url, SHORT_PLAYS) for url in [ws_url] * 4 + [tcp_url] * 2))
    newcomers_on_drained = await _metric(drained.ws_port, "gesturestream_sessions_started_total") - started_before
    return out_of_rotation_s, list(newcomers), newcomers_on_drained


async def _scenario(
    replicas: list[Replica],
    balancer: asyncio.subprocess.Process,
    stats_socket: str,
    lb_ws: int,
    lb_tcp: int,
    websocket_sessions: int,
    tcp_sessions: int,
) -> dict[str, Any]:
    await _balancer_up(balancer, stats_socket)
    ws_url, tcp_url = f"ws://127.0.0.1:{lb_ws}/", f"tcp://127.0.0.1:{lb_tcp}"
    urls = [ws_url] * websocket_sessions + [tcp_url] * tcp_sessions
    began = time.monotonic()
    sessions = [asyncio.ensure_future(_session_started_again_if_lost(url, LONG_PLAYS)) for url in urls]
    per_replica = await _all_running(replicas, len(sessions), began)
    all_started_s = time.monotonic() - began

    drained = replicas[0]
    drained.process.send_signal(signal.SIGTERM)
    drain_began = time.monotonic()
    out_of_rotation_s, newcomers, newcomers_on_drained = await _drained(drained, drain_began, stats_socket, ws_url, tcp_url)

    # Kill replica 2: its sessions are lost; they start again through the balancer.
    replicas[1].process.kill()
    done = await asyncio.wait_for(asyncio.gather(*sessions), 90)
    lost = [outcome for outcome in done if outcome.lost is not None]
    healthy = [outcome for outcome in done if outcome.result is not None]
    again_ready_s = [outcome.lost_to_ready_s for outcome in lost if outcome.lost_to_ready_s is not None]
    drained_exit = await asyncio.wait_for(drained.process.wait(), 30)
    drained_exit_s = time.monotonic() - drain_began
    lateness = np.concatenate([_lateness_s(o.result) for o in healthy if o.result is not None])
    return {
        "replicas": REPLICAS,
        "sessions": {"websocket": websocket_sessions, "tcp": tcp_sessions},
        "sessions_per_replica": [int(count) for count in per_replica],
        "all_started_s": round(all_started_s, 2),
        "healthy_sessions": len(healthy),
        "healthy_whole": sum(outcome.whole for outcome in healthy),
        "healthy_lateness_ms": {
            "p50": round(1000 * float(np.percentile(lateness, 50)), 2),
            "p99": round(1000 * float(np.percentile(lateness, 99)), 2),
            "max": round(1000 * float(lateness.max()), 2),
        },
        "drain": {
            "out_of_rotation_s": round(out_of_rotation_s, 2),
            "newcomers": len(newcomers),
            "newcomers_whole": sum(outcome.whole for outcome in newcomers),
            "newcomers_on_drained_replica": int(newcomers_on_drained),
            "drained_replica_exit_code": drained_exit,
            "drained_replica_exit_after_s": round(drained_exit_s, 2),
        },
        "kill": {
            "sessions_on_killed_replica": int(per_replica[1]),
            "sessions_lost": len(lost),
            "started_again_whole": sum(outcome.again is not None and outcome.again.whole for outcome in lost),
            "lost_to_ready_again_s_max": round(max(again_ready_s, default=float("nan")), 3),
        },
    }


def markdown(result: dict[str, Any]) -> str:
    late, drain, kill = result["healthy_lateness_ms"], result["drain"], result["kill"]
    return (
        "| replicas | sessions (WebSocket + TCP) | per replica | healthy whole | healthy lateness p50 / p99 / max (ms) "
        "| drain: out of rotation (s) / newcomers on it / exit after (s) | kill: lost / on it / started again whole |\n"
        "|---|---|---|---|---|---|---|\n"
        f"| {result['replicas']} | {result['sessions']['websocket']} + {result['sessions']['tcp']} "
        f"| {' / '.join(str(c) for c in result['sessions_per_replica'])} "
        f"| {result['healthy_whole']} of {result['healthy_sessions']} | {late['p50']} / {late['p99']} / {late['max']} "
        f"| {drain['out_of_rotation_s']} / {drain['newcomers_on_drained_replica']} of {drain['newcomers']} "
        f"/ {drain['drained_replica_exit_after_s']} "
        f"| {kill['sessions_lost']} / {kill['sessions_on_killed_replica']} / {kill['started_again_whole']} "
        f"(ready again within {kill['lost_to_ready_again_s_max']} s) |\n"
        f"\nHAProxy's CPU over the run: {result['balancer_cpu_percent_of_a_core']} % of a core.\n"
    )
