"""The skeleton maps sessions ask for with ``start.target_skeleton``, built once and shared.

A ``SkeletonMap`` (models/motion/skeleton_map.py) is read-only once built, so every
session that asks for the same target on the same source skeleton uses one; at most
``capacity`` are kept (the least recently asked for goes first), so uploaded rigs
cannot grow the server's memory without bound. A rig that cannot carry the served motion
is refused at the handshake with ``unmappable_skeleton`` and a message naming what it
lacks.

The handshake builds a map with ``prepare``: in a worker thread (a rig of 256 joints
takes ~30 ms of CPU, the bundled presets ~8 ms: not on the loop that paces every
session's frames), one build at a time, so a client that uploads rig after rig queues
behind its own builds instead of taking the server's time.
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict

from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.humanoid import HumanoidMap
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.models.motion.skeleton_map import SkeletonMap, TargetSkeletonError, skeleton_map_for
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.target_skeleton import TargetSkeletonSpec


class TargetSkeletons:
    def __init__(self, library: ClipLibrary, humanoid_map: HumanoidMap | None = None, capacity: int = 32) -> None:
        """``library``: the rest pose of its skeleton (the bundled one is the default
        model's too); ``humanoid_map``: a ``--clips`` skeleton's map (``--humanoid-map``)."""
        self._library = library
        self._humanoid_map = humanoid_map
        self._capacity = capacity
        self._maps: OrderedDict[tuple[tuple[str, ...], TargetSkeletonSpec], SkeletonMap] = OrderedDict()
        self._building = asyncio.Lock()

    async def prepare(self, source: Skeleton, spec: TargetSkeletonSpec) -> SkeletonMap:
        """``mapping``, built off the loop if it is not kept already."""
        if (known := self._known(source, spec)) is not None:
            return known
        async with self._building:
            if (known := self._known(source, spec)) is not None:
                return known
            return self._keep(source, spec, await asyncio.to_thread(self._build, source, spec))

    def mapping(self, source: Skeleton, spec: TargetSkeletonSpec) -> SkeletonMap:
        """The map from ``source`` to what ``spec`` names (built here if not kept: after
        ``prepare``, only if 32 others were asked for since); ``PeerError``
        (unmappable_skeleton) when it cannot be built."""
        if (known := self._known(source, spec)) is not None:
            return known
        return self._keep(source, spec, self._build(source, spec))

    def _known(self, source: Skeleton, spec: TargetSkeletonSpec) -> SkeletonMap | None:
        key = (source.names, spec)
        if key in self._maps:
            self._maps.move_to_end(key)
            return self._maps[key]
        return None

    def _keep(self, source: Skeleton, spec: TargetSkeletonSpec, mapping: SkeletonMap) -> SkeletonMap:
        self._maps[(source.names, spec)] = mapping
        while len(self._maps) > self._capacity:
            self._maps.popitem(last=False)
        return mapping

    def _build(self, source: Skeleton, spec: TargetSkeletonSpec) -> SkeletonMap:
        target = spec.preset if spec.preset else spec.description()
        try:
            return skeleton_map_for(source, self._library, target, self._humanoid_map)
        except TargetSkeletonError as error:
            raise PeerError("unmappable_skeleton", str(error)) from None
