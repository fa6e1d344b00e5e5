"""Turns a pose (authored units, xyzw) into a frame message in a session's format and
conventions, and into Epic's JSONLiveLink datagram. A framer made with curve names
(the session's source has curves) adds their values to every frame message."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.rotations import FloatArray, quat_to_euler, to_wxyz
from gesturestream.models.motion.skeleton import Skeleton
from gesturestream.protocol.formats import ArraysMsgpack, LiveLinkJson, arrays_bodies, livelink_bodies, livelink_records
from gesturestream.protocol.messages import FrameMessage, Start

DEFAULT_EULER_ORDER = "XYZ"  # for joints that have no rotation channels


class Framer:
    @classmethod
    def for_start(cls, skeleton: Skeleton, start: Start, curve_names: tuple[str, ...] = ()) -> Framer:
        """The framer a session's ``start`` asks for (format, rotation order,
        coordinates, encoding): one place for what every source's session needs."""
        return cls(skeleton, start.format, start.rotation_order, start.coordinates, start.encoding, curve_names)

    def __init__(
        self,
        skeleton: Skeleton,
        frame_format: str,
        rotation_order: str,
        coordinates: str,
        encoding: str | None = None,
        curve_names: tuple[str, ...] = (),
    ) -> None:
        """``encoding``: the session's; frames then carry their body already encoded
        where there is a fast writer (livelink in JSON: ``body_json``; arrays in
        msgpack: ``body_msgpack``). None: ``body`` dicts only. ``curve_names``: the
        curves every frame carries (``ready.curves``); curve values are unitless and
        not converted."""
        self.skeleton = skeleton
        self.curve_names = curve_names
        self.frame_format = frame_format
        self.rotation_order = rotation_order
        self.convention = CONVENTIONS[coordinates]
        orders = [skeleton.rotation_order(j) or DEFAULT_EULER_ORDER for j in range(skeleton.joint_count)]
        self.euler_orders = tuple(orders)
        self._joints_by_order = {o: np.array([j for j, jo in enumerate(orders) if jo == o]) for o in set(orders)}
        rest_locations = self.convention.convert_locations(skeleton.offsets[None])[0]  # as frames convert them
        self._json = (
            LiveLinkJson(
                skeleton.names, skeleton.parents, 3 if frame_format == "livelink-euler" else 4, curve_names, rest_locations
            )
            if encoding == "json" and frame_format != "arrays"
            else None
        )
        self._msgpack = (
            ArraysMsgpack(skeleton.joint_count, len(curve_names)) if encoding == "msgpack" and frame_format == "arrays" else None
        )

    def skeleton_description(self) -> dict[str, Any]:
        return {
            "names": list(self.skeleton.names),
            "parents": list(self.skeleton.parents),
            "rest_offsets": np.round(self.convention.convert_locations(self.skeleton.offsets), 6).tolist(),
            "euler_orders": list(self.euler_orders),
        }

    def conventions_description(self) -> dict[str, str]:
        euler = "degrees, intrinsic, per joint in skeleton.euler_orders" if self.frame_format == "livelink-euler" else "n/a"
        return {**self.convention.describe(), "rotation_order": self.rotation_order, "euler": euler}

    def _wire_rotations(self, rotations: FloatArray) -> FloatArray:
        """(..., J, 4) xyzw in the session's conventions -> the wire's rotations."""
        if self.frame_format == "livelink-euler":
            euler_deg = np.empty((*rotations.shape[:-1], 3))
            for order, joints in self._joints_by_order.items():
                angles = np.degrees(quat_to_euler(rotations[..., joints, :], order))
                # Stored as [θx, θy, θz] whatever the order they are applied in.
                for position, axis in enumerate(order):
                    euler_deg[..., joints, "XYZ".index(axis)] = angles[..., position]
            return euler_deg
        return to_wxyz(rotations) if self.rotation_order == "wxyz" else rotations

    def frame(
        self, seq: int, time_s: float, translations: FloatArray, rotations: FloatArray, curves: FloatArray | None = None
    ) -> FrameMessage:
        batch_curves = None if curves is None else np.asarray(curves)[None]
        return self.frames([seq], [time_s], np.asarray(translations)[None], np.asarray(rotations)[None], batch_curves)[0]

    def motion_frames(self, frames: Sequence[MotionFrame]) -> list[FrameMessage]:
        """``frames`` for a run of ``MotionFrame``s."""
        curves = None if not self.curve_names else np.array([_curves_of(frame) for frame in frames])  # one call: np.stack is ~10
        translations = np.stack([frame.translations for frame in frames])
        rotations = np.stack([frame.rotations for frame in frames])
        return self.frames([f.seq for f in frames], [f.time_s for f in frames], translations, rotations, curves)

    def frames(
        self,
        seqs: list[int],
        times_s: list[float],
        translations: FloatArray,
        rotations: FloatArray,
        curves: FloatArray | None = None,
    ) -> list[FrameMessage]:
        """Several frames, (n, J, 3), (n, J, 4) and with curve names (n, C), converted in
        one go (numpy per-call overhead dominated one frame at a time); each equals its
        own ``frame``."""
        self._check_curves(len(seqs), curves)
        locations = self.convention.convert_locations(translations)
        wire_rotations = self._wire_rotations(self.convention.convert_rotations(rotations))
        if self._json is not None:
            texts = self._json.members(locations, wire_rotations, curves)
            return [
                FrameMessage(seq=seq, time_s=round(time_s, 6), body_json=text)
                for seq, time_s, text in zip(seqs, times_s, texts, strict=True)
            ]
        if self._msgpack is not None:
            packed_bodies, entries = self._msgpack.members(locations, wire_rotations, curves), self._msgpack.entries
            return [
                FrameMessage(seq=seq, time_s=round(time_s, 6), body_msgpack=packed, body_msgpack_entries=entries)
                for seq, time_s, packed in zip(seqs, times_s, packed_bodies, strict=True)
            ]
        if self.frame_format == "arrays":
            bodies = arrays_bodies(locations, wire_rotations, curves)
        else:
            names, parents = self.skeleton.names, self.skeleton.parents
            bodies = livelink_bodies(names, parents, locations, wire_rotations, self.curve_names, curves)
        return [
            FrameMessage(seq=seq, time_s=round(time_s, 6), body=body)
            for seq, time_s, body in zip(seqs, times_s, bodies, strict=True)
        ]

    def _check_curves(self, count: int, curves: FloatArray | None) -> None:
        if not self.curve_names:
            if curves is not None:
                raise ValueError("curves given to a session that announced none")
            return
        expected = (count, len(self.curve_names))
        if curves is None or np.shape(curves) != expected:
            got = None if curves is None else np.shape(curves)
            raise ValueError(f"curves must be {expected} (frames, announced curves), got {got}")

    def livelink_records(self, translations: FloatArray, rotations: FloatArray) -> list[dict[str, Any]]:
        locations = self.convention.convert_locations(translations)
        return livelink_records(
            self.skeleton.names,
            self.skeleton.parents,
            locations,
            self._wire_rotations(self.convention.convert_rotations(rotations)),
        )


def _curves_of(frame: MotionFrame) -> FloatArray:
    if frame.curves is None:
        raise ValueError(f"frame {frame.seq} has no curves; its session announced some")
    return frame.curves
