"""Pose sessions: a tracked body's landmarks (``landmarks``) in; the pose filter's start options."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from gesturestream.protocol.fields import MAX_SESSION_TIME_S, check_keys, invalid, number

LANDMARK_COUNT = 33  # MediaPipe's pose landmarks, in its order (models/pose/retarget.LANDMARKS)
MAX_LANDMARK_M = 10.0  # world landmarks are metres from the hips: a body fits well inside
MAX_ROOT_M = 100.0  # how far a tracked body may walk from where it started


@dataclass(frozen=True)
class PoseOptions:
    filter_min_cutoff_hz: float = 1.0  # the 1-euro filter's cutoff at rest (lower: smoother, more lag)
    filter_beta: float = 0.7  # how fast its cutoff rises with speed (higher: less lag in fast motion)


OPTION_KEYS = frozenset(PoseOptions.__dataclass_fields__)


@dataclass(frozen=True)
class Landmarks:
    """One video frame's body landmarks, MediaPipe's 33 world landmarks (metres, origin
    between the hips, x to the image's right, y down, z away from the camera), each
    one's visibility 0..1, and the frame's capture time."""

    time_s: float
    points: tuple[tuple[float, float, float], ...]
    visibility: tuple[float, ...]
    root_m: tuple[float, float, float] | None = None  # the body's move since tracking began, same axes


def parse_options(obj: dict[str, Any]) -> PoseOptions:
    """The pose fields of a (flat) start object."""
    filter_min_cutoff_hz = number(obj, "filter_min_cutoff_hz", PoseOptions.filter_min_cutoff_hz, "start", maximum=30.0)
    if filter_min_cutoff_hz <= 0:
        raise invalid("start.filter_min_cutoff_hz must be above 0")
    filter_beta = number(obj, "filter_beta", PoseOptions.filter_beta, "start", maximum=100.0)
    return PoseOptions(filter_min_cutoff_hz=filter_min_cutoff_hz, filter_beta=filter_beta)


def parse_landmarks(obj: dict[str, Any]) -> Landmarks:
    check_keys(obj, frozenset({"time_s", "points", "visibility", "root_m"}), "landmarks")
    time_s = number(obj, "time_s", None, "landmarks", maximum=MAX_SESSION_TIME_S)
    points = obj.get("points")
    if not isinstance(points, list) or len(points) != LANDMARK_COUNT:
        raise invalid(f"landmarks.points must be a list of {LANDMARK_COUNT} [x, y, z] points")
    parsed = []
    for index, point in enumerate(points):
        if not isinstance(point, list) or len(point) != 3:
            raise invalid(f"landmarks.points[{index}] must be [x, y, z]")
        parsed.append(tuple(_coordinate(value, f"landmarks.points[{index}]") for value in point))
    visibility = obj.get("visibility", [1.0] * LANDMARK_COUNT)
    if not isinstance(visibility, list) or len(visibility) != LANDMARK_COUNT:
        raise invalid(f"landmarks.visibility must be a list of {LANDMARK_COUNT} numbers")
    seen = tuple(number({"v": v}, "v", None, f"landmarks.visibility[{i}]", maximum=1.0) for i, v in enumerate(visibility))
    root_m = obj.get("root_m")
    if root_m is not None:
        if not isinstance(root_m, list) or len(root_m) != 3:
            raise invalid("landmarks.root_m must be [x, y, z] metres")
        root_m = tuple(_coordinate(value, "landmarks.root_m", MAX_ROOT_M) for value in root_m)
    return Landmarks(time_s=time_s, points=tuple(parsed), visibility=seen, root_m=root_m)  # type: ignore[arg-type]


def _coordinate(value: object, kind: str, bound: float = MAX_LANDMARK_M) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise invalid(f"{kind} must hold numbers")
    try:
        coordinate = float(value)
    except OverflowError:
        coordinate = math.inf
    if not math.isfinite(coordinate) or abs(coordinate) > bound:
        raise invalid(f"{kind}: coordinates must be finite metres within +-{bound}")
    return coordinate


PARSERS = {"landmarks": parse_landmarks}
BINARY = None
