"""Face curves as the Live Link Face app's CSV takes: ``Timecode,BlendShapeCount,`` then
the 61 names (models/face/model.ARKIT_CURVES), one row per frame at the session's rate; the
timecode is the frame's session time as ``HH:MM:SS:FF.mmm`` (FF: frames at ``fps``).
What ``gesturestream generate --curves`` and ``client --curves`` write; Unreal's Live
Link Face importer and the many scripts written for the app read it."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from gesturestream.models.face.model import ARKIT_CURVES


def timecode(time_s: float, fps: float) -> str:
    whole = math.floor(time_s)
    frame_float = (time_s - whole) * fps
    hours, rest = divmod(whole, 3600)
    minutes, seconds = divmod(rest, 60)
    frame = min(math.floor(frame_float + 1e-3), max(0, math.ceil(fps) - 1))  # wire times have 6 decimals
    return f"{hours:02d}:{minutes:02d}:{seconds:02d}:{frame:02d}.{max(0, round((frame_float - frame) * 1000)) % 1000:03d}"


def write_face_csv(
    path: Path, rows: Iterable[tuple[float, Sequence[float]]], fps: float, names: Sequence[str] = ARKIT_CURVES
) -> int:
    """``rows``: (session time s, values in ``names`` order); written in the app's order
    (names the session lacks as 0). Returns the rows written."""
    where = {name: index for index, name in enumerate(names)}
    path.parent.mkdir(parents=True, exist_ok=True)
    count = 0
    with path.open("w", newline="", encoding="utf-8") as file:
        writer = csv.writer(file)
        writer.writerow(["Timecode", "BlendShapeCount", *ARKIT_CURVES])
        for time_s, values in rows:
            out = [float(values[where[name]]) if name in where else 0.0 for name in ARKIT_CURVES]
            writer.writerow([timecode(time_s, fps), len(ARKIT_CURVES), *(f"{value:.6g}" for value in out)])
            count += 1
    return count


def read_face_csv(path: Path) -> tuple[list[str], list[list[float]]]:
    """A Live Link Face CSV's timecodes and rows of values (in its header's name order,
    which this writer makes ``ARKIT_CURVES``)."""
    with path.open(newline="", encoding="utf-8") as file:
        reader = csv.reader(file)
        header = next(reader)
        if header[:2] != ["Timecode", "BlendShapeCount"]:
            raise ValueError(f"{path}: not a Live Link Face CSV (header {header[:2]})")
        names = header[2:]
        where = [names.index(name) for name in ARKIT_CURVES]
        times, rows = [], []
        for row in reader:
            values = [float(v) for v in row[2:]]
            times.append(row[0])
            rows.append([values[i] for i in where])
    return times, rows
