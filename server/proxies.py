"""The client behind a load balancer: who a connection from a trusted proxy is for.

Behind HAProxy every connection comes from the balancer's address, so everything counted
per address (the waiting room's cap, the wrong-token back-off) would count every client
as one, and one client guessing tokens would hold everyone's starts back. From an
address in ``--trusted-proxies`` (only those: anyone else could claim any address) the
client is the one the proxy names: on WebSocket the last ``X-Forwarded-For`` entry
(HAProxy's ``option forwardfor`` appends the address it accepted), on TCP the PROXY
protocol v1 line the proxy sends first (HAProxy's ``send-proxy``).
"""

from __future__ import annotations

import asyncio
import ipaddress
from collections.abc import Iterable

from gesturestream.protocol.errors import PeerError

Network = ipaddress.IPv4Network | ipaddress.IPv6Network
PROXY_V1_MAX_BYTES = 107  # the specification's longest header, CRLF included


def parse_networks(specs: Iterable[str]) -> tuple[Network, ...]:
    """``["127.0.0.1", "10.0.0.0/8"]`` -> networks; ValueError names a bad one."""
    networks = []
    for spec in specs:
        try:
            networks.append(ipaddress.ip_network(spec, strict=False))
        except ValueError:
            raise ValueError(f"--trusted-proxies {spec}: not an IP address or network") from None
    return tuple(networks)


def is_trusted(host: str, networks: tuple[Network, ...]) -> bool:
    if not networks:
        return False
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return False
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return any(address in network for network in networks)


def forwarded_client(header_values: list[str]) -> str | None:
    """The client a proxy names in ``X-Forwarded-For`` (the last entry of the last
    header: the one the trusted proxy added), None when absent or not an address."""
    if not header_values:
        return None
    last = header_values[-1].split(",")[-1].strip()
    try:
        return str(ipaddress.ip_address(last))
    except ValueError:
        return None


def _no_proxy_line() -> PeerError:
    return PeerError("malformed_frame", "a connection from a trusted proxy must begin with a PROXY protocol v1 line")


def parse_proxy_v1(line: bytes) -> str | None:
    """``PROXY TCP4 <src> <dst> <sport> <dport>\\r\\n`` -> the source address; ``PROXY
    UNKNOWN ...``: None (the proxy's own address stands). Raises PeerError
    (malformed_frame) for anything else."""
    if not line.startswith(b"PROXY ") or not line.endswith(b"\r\n") or len(line) > PROXY_V1_MAX_BYTES:
        raise _no_proxy_line()
    parts = line[:-2].decode("ascii", errors="replace").split(" ")
    if len(parts) >= 2 and parts[1] == "UNKNOWN":
        return None
    if len(parts) != 6 or parts[1] not in ("TCP4", "TCP6"):
        raise PeerError("malformed_frame", "PROXY line: expected PROXY TCP4|TCP6 src dst sport dport")
    try:
        source = ipaddress.ip_address(parts[2])
    except ValueError:
        raise PeerError("malformed_frame", "PROXY line: the source is not an address") from None
    return str(source)


async def read_proxy_v1(reader: asyncio.StreamReader, timeout_s: float) -> str | None:
    """Read a PROXY v1 line from a trusted proxy's connection (within ``timeout_s``)."""
    try:
        async with asyncio.timeout(timeout_s):
            line = await reader.readexactly(6)
            if line != b"PROXY ":  # refused at once, not after the timeout
                raise _no_proxy_line()
            line += await reader.readuntil(b"\r\n")
    except asyncio.LimitOverrunError:
        raise PeerError("malformed_frame", "PROXY line too long") from None
    except asyncio.IncompleteReadError as error:
        if not error.partial:
            raise ConnectionResetError("closed before its PROXY line") from None
        raise PeerError("malformed_frame", "the connection ended inside its PROXY line") from None
    return parse_proxy_v1(line)
