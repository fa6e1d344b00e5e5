"""Measuring a server process from outside: a ``gesturestream serve`` started on free
ports, its CPU (process and inference children) and memory, from Linux /proc. What the
benches (tools/bench/command.py, tools/bench/speech.py), the soak and the fuzzer share."""

from __future__ import annotations

import asyncio
import os
import ssl
import subprocess
import sys
import time
from pathlib import Path


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def rss_mb_and_fds(pid: int) -> tuple[float, int]:
    """Resident memory (MB) and open files of a live process (0, 0 once it is gone)."""
    try:
        return rss_kb(pid) / 1024, len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0.0, 0


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of one live process (Linux /proc; 0 elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def steal_s() -> float:
    """CPU seconds the hypervisor took from this virtual machine, all CPUs (Linux)."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return 0.0
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def child_pids(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


class CpuUse:
    """CPU the server (its process and its inference children) and this process (the
    clients) spend between ``__init__`` and ``stop()``, as percent of one core; and the
    time the hypervisor stole from this machine meanwhile (a noisy neighbour)."""

    def __init__(self, server_pid: int) -> None:
        self.server_pid = server_pid
        self._began = time.monotonic()
        self._server = process_cpu_s(server_pid)
        self._children = {c: process_cpu_s(c) for c in child_pids(server_pid)}
        self._clients = sum(os.times()[:2])
        self._steal = steal_s()

    def stop(self) -> dict[str, float]:
        elapsed = time.monotonic() - self._began
        children = sum(process_cpu_s(c) - self._children.get(c, 0.0) for c in child_pids(self.server_pid))
        used_s = {
            "server_loop_process": process_cpu_s(self.server_pid) - self._server,
            "server_inference_processes": children,
            "clients": sum(os.times()[:2]) - self._clients,
            "stolen_by_host": steal_s() - self._steal,
        }
        return {name: round(100 * seconds / elapsed, 1) for name, seconds in used_s.items()}


class PeakRss:
    """The server process's resident memory idle (at creation) and at its peak while
    ``sample()`` runs (cancel it to stop)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.idle_kb = rss_kb(pid)
        self.peak_kb = 0

    async def sample(self) -> None:
        while True:
            self.peak_kb = max(self.peak_kb, rss_kb(self.pid))
            await asyncio.sleep(0.25)


def listening_ports(line: str) -> tuple[int, int | None]:
    """``serve``'s first line ("gesturestream: websocket on H:P, tcp on H:P" or "... tcp
    on off") -> (WebSocket port, TCP port or None)."""
    if "websocket on " not in line:
        raise RuntimeError(f"the server did not start: {line!r}")
    ws_part, tcp_part = line.split("websocket on ")[1].split(", tcp on ")
    tcp = tcp_part.strip()
    return int(ws_part.rsplit(":", 1)[1]), None if tcp == "off" else int(tcp.rsplit(":", 1)[1])


async def start_server_with_ports(*extra: str) -> tuple[asyncio.subprocess.Process, int, int | None]:
    """A fresh ``gesturestream serve`` (WebSocket on an ephemeral port, TCP off unless
    ``extra`` says ``--tcp-port 0``), its WebSocket and TCP ports. Benchmarks run the
    sessions they ask for: no session limit, no load limit (``extra`` may set one: the
    last of a flag wins)."""
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "gesturestream.tools.cli", "serve", "--ws-port", "0", "--tcp-port", "off", "--max-sessions", "1000",
        "--max-inference-load", "0", "--log-level", "WARNING", *extra,
        stdout=asyncio.subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert process.stdout is not None
    line = (await asyncio.wait_for(process.stdout.readline(), 60)).decode()
    return process, *listening_ports(line)


async def start_server(*extra: str) -> tuple[asyncio.subprocess.Process, int]:
    """``start_server_with_ports`` for benches that need only the WebSocket port."""
    process, ws_port, _ = await start_server_with_ports(*extra)
    return process, ws_port


def start_server_logged(log_path: Path, extra: list[str] | None = None) -> tuple[subprocess.Popen[bytes], int, int]:
    """``gesturestream serve`` on free ports, its log to ``log_path``, started without a
    loop (the fuzzer's own); (process, websocket port, tcp port)."""
    log = log_path.open("wb")
    process = subprocess.Popen(
        [sys.executable, "-m", "gesturestream.tools.cli", "serve", "--ws-port", "0", "--tcp-port", "0", *(extra or [])],
        stdout=subprocess.PIPE,
        stderr=log,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert process.stdout is not None
    line = process.stdout.readline().decode()  # "gesturestream: websocket on H:P, tcp on H:P"
    if "websocket on" not in line:
        process.kill()
        raise RuntimeError(f"the server did not start: {log_path.read_text()[-2000:]}")
    ws_port, tcp_port = listening_ports(line)
    assert tcp_port is not None  # asked for above
    return process, ws_port, tcp_port


def local_tls(folder: Path) -> tuple[Path, Path, ssl.SSLContext]:
    """A certificate for localhost / 127.0.0.1 from a throwaway authority (the test extra's
    trustme), as PEM files in ``folder``, and a client context that trusts it."""
    import trustme

    authority = trustme.CA()
    certificate = authority.issue_cert("localhost", "127.0.0.1")
    cert_path, key_path = folder / "cert.pem", folder / "key.pem"
    certificate.cert_chain_pems[0].write_to_path(cert_path)
    certificate.private_key_pem.write_to_path(key_path)
    context = ssl.create_default_context()
    authority.configure_trust(context)
    return cert_path, key_path, context
