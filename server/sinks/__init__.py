"""Where frames go besides a session's own connection: sinks.

``SINKS`` is the literal list of output kinds (one module each here; the protocols they
implement are in ``base.py``). The server builds, once at start, every sink whose
settings block ``ServerConfig.sinks`` holds (``build_sinks``) and, at each session's
start, the sinks that session's ``start`` asks for (``build_session_sinks``). The tools
that send frames themselves (track, replay, play-bvh) take the same options and build
the same sinks (``add_sink_arguments`` / ``sink_settings_from_args``).

The session's own connection is not a sink: it is the one output with backpressure
(asap sessions wait for their client) and batched framing (server/framer.py).

A new output: one module with a plug-in (docs/ARCHITECTURE.md has a toy one) and one
line in ``SINKS``.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from gesturestream.protocol.messages import Start
from gesturestream.server.sinks import jsonlivelink_udp, livelinkface_udp, vmc
from gesturestream.server.sinks.base import Role, SessionOutputs, Sink, SinkContext, SinkPlugin, SinkStream, UdpTarget

SINKS: tuple[SinkPlugin, ...] = (
    jsonlivelink_udp.PLUGIN,
    vmc.PLUGIN,
    livelinkface_udp.PLUGIN,
)

__all__ = [
    "SINKS",
    "SessionOutputs",
    "Sink",
    "SinkContext",
    "SinkPlugin",
    "SinkStream",
    "UdpTarget",
    "add_sink_arguments",
    "build_session_sinks",
    "build_sinks",
    "sink_settings_from_args",
]


def add_sink_arguments(parser: argparse.ArgumentParser, role: Role, plugins: tuple[SinkPlugin, ...] = SINKS) -> None:
    for plugin in plugins:
        plugin.add_arguments(parser, role)


def sink_settings_from_args(args: argparse.Namespace, plugins: tuple[SinkPlugin, ...] = SINKS) -> dict[str, Any]:
    """Each asked-for sink's settings block, by sink name (what ``ServerConfig.sinks`` holds)."""
    settings = {plugin.name: plugin.settings_from_args(args) for plugin in plugins}
    return {name: block for name, block in settings.items() if block is not None}


async def build_sinks(settings: Mapping[str, Any], ctx: SinkContext, plugins: tuple[SinkPlugin, ...] = SINKS) -> list[Sink]:
    """The sinks these settings ask for, in ``plugins`` order."""
    unknown = set(settings) - {plugin.name for plugin in plugins}
    if unknown:
        raise ValueError(f"no such sink: {', '.join(sorted(unknown))}")
    built: list[Sink] = []
    try:
        for plugin in plugins:
            if plugin.name in settings:
                built.append(await plugin.build(settings[plugin.name], ctx))
    except BaseException:
        for sink in built:
            sink.close()
        raise
    return built


async def build_session_sinks(
    start: Start, peer_host: str, ctx: SinkContext, plugins: tuple[SinkPlugin, ...] = SINKS
) -> list[Sink]:
    """The sinks this session's ``start`` asks for."""
    built: list[Sink] = []
    for plugin in plugins:
        sink = await plugin.for_session(start, peer_host, ctx)
        if sink is not None:
            built.append(sink)
    return built
