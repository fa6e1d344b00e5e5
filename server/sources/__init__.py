"""Session sources: what a ``start`` with ``source: <name>`` opens.

``default_sources`` is the literal list of the server's sources, one module each here
(the protocols they implement and ``StreamCore``, the part of a session they share, are
in ``base.py``): clips from the library (``clip.py``), speech through the model
(``speech.py``, its sessions in ``speech_session.py``), tracked video landmarks
(``pose.py``). A server may be given others (``GestureServer(extra_sources=...)``).

A new source: its client messages and options in protocol/messages.py with one
``SOURCE_INPUTS`` entry there, one module here, one line in ``default_sources``
(docs/ARCHITECTURE.md has a toy one).
"""

from __future__ import annotations

from collections.abc import Iterable

from gesturestream.models.speech.onnx_model import OnnxGestureModel
from gesturestream.protocol.messages import SOURCE_INPUTS
from gesturestream.server.config import ServerConfig
from gesturestream.server.metrics import Metrics
from gesturestream.server.sources.base import LibrarySource, Source, SourceContext, SourceSession, StreamCore
from gesturestream.server.sources.clip import ClipSource
from gesturestream.server.sources.pose import PoseSource
from gesturestream.server.sources.speech import SpeechSource

__all__ = ["LibrarySource", "Source", "SourceContext", "SourceSession", "StreamCore", "default_sources", "source_registry"]


def default_sources(config: ServerConfig, metrics: Metrics, model: OnnxGestureModel | None = None) -> tuple[Source, ...]:
    """One of each source this server serves (``model``: the speech model, else the
    configured or bundled one)."""
    return (
        ClipSource(),
        SpeechSource(config, metrics, model),
        PoseSource(),
    )


def source_registry(sources: Iterable[Source]) -> dict[str, Source]:
    """The sources by name; each must have its inputs routed by the protocol."""
    registry: dict[str, Source] = {}
    for source in sources:
        if source.name not in SOURCE_INPUTS:
            raise ValueError(f"source {source.name!r} has no SOURCE_INPUTS entry in protocol/messages.py")
        if source.name in registry:
            raise ValueError(f"two sources named {source.name!r}")
        registry[source.name] = source
    return registry
