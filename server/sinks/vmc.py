"""VMC (Virtual Motion Capture protocol) output: every session's frames as OSC bundles
over UDP, for VTuber and avatar apps (VSeeFace, VMagicMirror, Warudo, VNyan, Unity with
EVMC4U; default port 39539).

One bundle per frame, built with python-osc:

- ``/VMC/Ext/OK 1`` (a model is loaded), ``/VMC/Ext/T <session time s>``;
- ``/VMC/Ext/Root/Pos "root" 0 0 0 0 0 0 1``: the avatar's root stays where the
  receiver put it; the body moves by its hips;
- ``/VMC/Ext/Bone/Pos <HumanBodyBones name> px py pz qx qy qz qw`` per mapped bone:
  the local rotation a receiver sets on the avatar's bone (relative to its T-pose,
  Unity axes: left-handed, Y up, facing +Z; models/motion/humanoid.py), and the bone's
  position: the hips' in metres, every other bone's T-pose offset from its parent in
  this skeleton's proportions (receivers that copy bone positions, like EVMC4U with
  ``BonePositionSynchronize``, then keep this skeleton's proportions: turn that off for an
  avatar of another build);
- with curves (``ready.curves``): ``/VMC/Ext/Blend/Val <name> <value>`` each (for a
  face, the ARKit names, as "perfect sync" avatars read them), with a face also the VRM
  presets made from them (``A I U E O Blink Blink_L Blink_R``: models/face/model.vrm_presets),
  then one ``/VMC/Ext/Blend/Apply``.

A skeleton with no humanoid map (models/humanoid_maps/, or ``--humanoid-map``) cannot
drive a humanoid: its sessions send nothing here, logged once per skeleton.

``serve --vmc-target HOST:PORT`` sends every session's bundles; a ``start`` with
``vmc_port`` gets its own, to the client's host only; the tools that send frames
themselves take ``--vmc HOST:PORT``.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from typing import Any

from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from gesturestream.models.face.model import ARKIT_CURVES, vrm_presets
from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import HumanoidMap, HumanoidPose, Retarget, retarget_for
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.protocol.messages import Start
from gesturestream.server.metrics import Metrics
from gesturestream.server.sinks.base import Role, SinkContext, UdpSink, UdpTarget, parse_host_port

log = logging.getLogger(__name__)

DEFAULT_VMC_PORT = 39539


def _message(address: str, *arguments: Any) -> Any:
    builder = OscMessageBuilder(address=address)
    for argument in arguments:
        builder.add_arg(argument)
    return builder.build()


def vmc_bundle(retarget: Retarget, pose: HumanoidPose, time_s: float, curves: tuple[tuple[str, float], ...] = ()) -> bytes:
    """One frame's bundle (see the module docstring)."""
    bundle = OscBundleBuilder(IMMEDIATELY)
    bundle.add_content(_message("/VMC/Ext/OK", 1))
    bundle.add_content(_message("/VMC/Ext/T", float(time_s)))
    bundle.add_content(_message("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    positions = retarget.tpose_offsets.copy()
    positions[0] = pose.hips_position
    for name, position, rotation in zip(retarget.bones, positions.tolist(), pose.rotations.tolist(), strict=True):
        bundle.add_content(_message("/VMC/Ext/Bone/Pos", name, *position, *rotation))
    if curves:
        for name, value in curves:
            bundle.add_content(_message("/VMC/Ext/Blend/Val", name, float(value)))
        bundle.add_content(_message("/VMC/Ext/Blend/Apply"))
    return bytes(bundle.build().dgram)


class Retargets:
    """One ``Retarget`` per served skeleton, made on first use; the rest pose it starts
    from is the clip library's (same joints) or else the skeleton's bind pose."""

    def __init__(self, library: ClipLibrary | None, extra_map: HumanoidMap | None) -> None:
        self._library = library
        self._extra_map = extra_map
        self._made: dict[tuple[str, ...], Retarget | None] = {}

    def get(self, skeleton: Skeleton) -> Retarget | None:
        key = skeleton.names
        if key not in self._made:
            self._made[key] = self._make(skeleton)
        return self._made[key]

    def _make(self, skeleton: Skeleton) -> Retarget | None:
        retarget = retarget_for(skeleton, self._library, self._extra_map)
        if retarget is None:
            log.warning("vmc: no humanoid map for a skeleton of %d joints (%s, ...): its sessions send no VMC",
                        skeleton.joint_count, ", ".join(skeleton.names[:3]))  # fmt: skip
        return retarget


@dataclass(frozen=True)
class VmcSettings:
    target: tuple[str, int]


class VmcSink(UdpSink):
    name = "vmc"

    def __init__(self, udp: UdpTarget, retargets: Retargets, metrics: Metrics | None) -> None:
        super().__init__(udp, metrics)
        self._retargets = retargets

    def open(
        self, subject: str, skeleton: Skeleton, curve_names: tuple[str, ...] = (), humanoid: Retarget | None = None
    ) -> VmcStream:
        """``humanoid``: a session's target skeleton as a humanoid (its own rest pose and
        map); else the served skeleton's, found here."""
        return VmcStream(self, humanoid or self._retargets.get(skeleton), curve_names)

    def _count(self, metrics: Metrics) -> None:
        metrics.vmc_bundles_sent_total += 1


class VmcStream:
    def __init__(self, sink: VmcSink, retarget: Retarget | None, curve_names: tuple[str, ...]) -> None:
        self._sink, self._retarget, self._curve_names = sink, retarget, curve_names
        self._face = set(ARKIT_CURVES) <= set(curve_names)

    def publish(self, frame: MotionFrame) -> None:
        if self._retarget is None:
            return
        pose = self._retarget.pose(frame.translations, frame.rotations)
        curves: tuple[tuple[str, float], ...] = ()
        if frame.curves is not None:
            named = dict(zip(self._curve_names, frame.curves.tolist(), strict=True))
            curves = (*named.items(), *(vrm_presets(named) if self._face else ()))
        self._sink.send(vmc_bundle(self._retarget, pose, frame.time_s, curves))

    def close(self) -> None:
        pass


class VmcPlugin:
    name = VmcSink.name

    def add_arguments(self, parser: argparse.ArgumentParser, role: Role) -> None:
        flag, what = ("--vmc-target", "also send every frame") if role == "serve" else ("--vmc", "send the frames")
        parser.add_argument(
            flag, dest="vmc_target", type=parse_host_port, metavar="HOST:PORT",
            help=f"{what} as VMC (OSC over UDP) bundles for VTuber apps; their default port is {DEFAULT_VMC_PORT}",
        )  # fmt: skip

    def settings_from_args(self, args: argparse.Namespace) -> VmcSettings | None:
        return None if args.vmc_target is None else VmcSettings(args.vmc_target)

    async def build(self, settings: VmcSettings, ctx: SinkContext) -> VmcSink:
        # The rest poses come from the server's clip library (the tools: the bundled one).
        retargets = Retargets(ctx.library or ClipLibrary.load(), ctx.humanoid_map)
        return VmcSink(await UdpTarget.open(settings.target), retargets, ctx.metrics)

    async def for_session(self, start: Start, peer_host: str, ctx: SinkContext) -> VmcSink | None:
        """``start.vmc_port``: this session's bundles to the client's own host only (a
        client cannot aim the server's datagrams at a third machine)."""
        if start.vmc_port is None:
            return None
        return await self.build(VmcSettings((peer_host, start.vmc_port)), ctx)


PLUGIN = VmcPlugin()
