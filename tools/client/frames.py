"""Received frames back to arrays and to BVH, whatever format the session used."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.models.motion.bvh import BvhError, BvhMotion, read_bvh
from gesturestream.models.motion.rotations import FloatArray, euler_to_quat, from_wxyz
from gesturestream.models.motion.skeleton import POSITION_CHANNELS, Skeleton


def read_bvh_for_command(path: Path, short_ok: bool = False) -> BvhMotion:
    """A BVH named on the command line; missing, unreadable or not BVH is one CommandError
    line. ``short_ok``: a file cut short gives the frames it has (models/motion/bvh.read_bvh)."""
    from gesturestream.tools.errors import CommandError

    if not path.is_file():
        raise CommandError(f"no such BVH file: {path}")
    try:
        return read_bvh(path, short_ok)
    except UnicodeDecodeError:
        raise CommandError(f"{path}: not a BVH file (BVH is plain text: HIERARCHY, then MOTION)") from None
    except BvhError as error:
        detail = str(error) if str(error).startswith(str(path)) else f"{path}: {error}"
        raise CommandError(f"not a BVH file we can read ({detail})") from None


def frame_arrays(frame: dict[str, Any], ready: dict[str, Any]) -> tuple[FloatArray, FloatArray]:
    """``(locations (J, 3), rotations (J, 4) xyzw)`` in the session's coordinates."""
    frame_format = ready["format"]
    if frame_format == "arrays":
        locations = np.asarray(frame["locations"], dtype=np.float64)
        rotations = np.asarray(frame["rotations"], dtype=np.float64)
    else:
        locations = np.asarray([joint["Location"] for joint in frame["joints"]], dtype=np.float64)
        rotations = np.asarray([joint["Rotation"] for joint in frame["joints"]], dtype=np.float64)
    if frame_format == "livelink-euler":
        quats = np.empty((rotations.shape[0], 4))
        for joint, order in enumerate(ready["skeleton"]["euler_orders"]):
            angles = [rotations[joint, "XYZ".index(axis)] for axis in order]
            quats[joint] = euler_to_quat(np.radians(angles), order)
        return locations, quats
    if ready["conventions"]["rotation_order"] == "wxyz":
        rotations = from_wxyz(rotations)
    return locations, rotations


def frame_curves(frame: dict[str, Any], ready: dict[str, Any]) -> list[float] | None:
    """A wire frame's curve values in ``ready.curves`` order (a livelink frame names them,
    an arrays frame lists them); None when the session has none."""
    curves = frame.get("curves")
    if curves is None:
        return None
    if isinstance(curves, dict):
        return [float(curves[name]) for name in ready.get("curves", ())]
    return [float(value) for value in curves]


def skeleton_from_ready(ready: dict[str, Any]) -> Skeleton:
    description = ready["skeleton"]
    channels = tuple(POSITION_CHANNELS + tuple(f"{axis}rotation" for axis in order) for order in description["euler_orders"])
    return Skeleton(
        names=tuple(description["names"]),
        parents=tuple(description["parents"]),
        offsets=np.asarray(description["rest_offsets"], dtype=np.float64),
        channels=channels,
    )


def frames_to_bvh(ready: dict[str, Any], frames: list[dict[str, Any]]) -> BvhMotion:
    """A BVH of the received frames: every joint with 3 position + 3 rotation channels
    (the rotations in the skeleton's Euler orders), in the session's coordinates."""
    skeleton = skeleton_from_ready(ready)
    joint_count = skeleton.joint_count
    locations = np.empty((len(frames), joint_count, 3))
    rotations = np.empty((len(frames), joint_count, 4))
    for index, frame in enumerate(frames):
        locations[index], rotations[index] = frame_arrays(frame, ready)
    return BvhMotion.from_transforms(skeleton, 1.0 / float(ready["fps"]), locations, rotations)
