"""BVH read and write, numpy only.

Any channel set and order per joint (3 or 6 channels, rotations in any of the six
orders), End Sites, root translation and frame time. Position channels replace the
joint's OFFSET on their axes (the convention of MotionBuilder exports such as the
Bandai Namco and GENEA files, and of the bvhio parser). Angles in the file are degrees.
Values are kept exactly as parsed, and written back with the shortest representation
that parses to the same float, so a read-write round trip loses nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gesturestream.models.motion.rotations import FloatArray, euler_to_quat, quat_identity, quat_to_euler
from gesturestream.models.motion.skeleton import POSITION_CHANNELS, ROTATION_CHANNELS, Skeleton

_KNOWN_CHANNELS = POSITION_CHANNELS + ROTATION_CHANNELS


class BvhError(ValueError):
    """The text is not a BVH file we can read; the message says where and why."""


@dataclass
class BvhMotion:
    skeleton: Skeleton
    frame_time_s: float
    channel_values: FloatArray  # (F, total channels), as in the file (degrees)

    @property
    def frame_count(self) -> int:
        return int(self.channel_values.shape[0])

    @property
    def fps(self) -> float:
        """The whole frame rate the file means (see ``nominal_fps``)."""
        return nominal_fps(self.frame_time_s)

    def _channel_columns(self) -> list[dict[str, int]]:
        columns: list[dict[str, int]] = []
        column = 0
        for joint_channels in self.skeleton.channels:
            columns.append({name: column + n for n, name in enumerate(joint_channels)})
            column += len(joint_channels)
        return columns

    def local_translations(self) -> FloatArray:
        """``(F, J, 3)``: the OFFSET, with position channels replacing it per axis."""
        skeleton = self.skeleton
        result = np.broadcast_to(skeleton.offsets, (self.frame_count, skeleton.joint_count, 3)).copy()
        for joint, columns in enumerate(self._channel_columns()):
            for axis, name in enumerate(POSITION_CHANNELS):
                if name in columns:
                    result[:, joint, axis] = self.channel_values[:, columns[name]]
        return result

    def local_rotations(self) -> FloatArray:
        """``(F, J, 4)`` quaternions xyzw; joints without rotation channels are identity."""
        skeleton = self.skeleton
        result = quat_identity((self.frame_count, skeleton.joint_count))
        for joint, columns in enumerate(self._channel_columns()):
            order = skeleton.rotation_order(joint)
            if not order:
                continue
            if len(order) != 3:
                raise BvhError(f"joint {skeleton.names[joint]!r}: need 0 or 3 rotation channels, got {order}")
            degrees = np.stack([self.channel_values[:, columns[f"{axis}rotation"]] for axis in order], axis=-1)
            result[:, joint] = euler_to_quat(np.radians(degrees), order)
        return result

    @classmethod
    def from_transforms(
        cls, skeleton: Skeleton, frame_time_s: float, local_translations: FloatArray, local_rotations: FloatArray
    ) -> BvhMotion:
        """Channel values for ``skeleton`` from local transforms (the inverse of the two above)."""
        frame_count = local_rotations.shape[0]
        total = sum(len(c) for c in skeleton.channels)
        values = np.zeros((frame_count, total))
        column = 0
        for joint, joint_channels in enumerate(skeleton.channels):
            order = skeleton.rotation_order(joint)
            euler_deg = np.degrees(quat_to_euler(local_rotations[:, joint], order)) if len(order) == 3 else None
            for name in joint_channels:
                if name in POSITION_CHANNELS:
                    values[:, column] = local_translations[:, joint, POSITION_CHANNELS.index(name)]
                elif euler_deg is not None:
                    values[:, column] = euler_deg[:, order.index(name[0].upper())]
                column += 1
        return cls(skeleton=skeleton, frame_time_s=frame_time_s, channel_values=values)


def nominal_fps(frame_time_s: float) -> float:
    """BVH prints 1/30 s as 0.0333333; take the whole rate it means, so pacing and
    frame counts use exactly 30 fps and not 30.00003."""
    fps = 1.0 / frame_time_s
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 else fps


class _Tokens:
    def __init__(self, text: str) -> None:
        self.lines = text.splitlines()
        self.line_index = 0
        self.words: list[str] = []

    def _fill(self) -> bool:
        while not self.words:
            if self.line_index >= len(self.lines):
                return False
            self.words = self.lines[self.line_index].split()
            self.line_index += 1
        return True

    def next(self, what: str) -> str:
        if not self._fill():
            raise BvhError(f"unexpected end of file, expected {what}")
        return self.words.pop(0)

    def expect(self, word: str) -> None:
        got = self.next(repr(word))
        if got.upper() != word.upper():
            raise BvhError(f"line {self.line_index}: expected {word!r}, got {got!r}")

    def floats(self, count: int, what: str) -> tuple[float, ...]:
        try:
            return tuple(float(self.next(what)) for _ in range(count))
        except ValueError as error:
            raise BvhError(f"line {self.line_index}: bad number in {what}: {error}") from None


def parse_bvh(text: str, short_ok: bool = False) -> BvhMotion:
    tokens = _Tokens(text)
    skeleton = _Hierarchy(tokens).read()
    frame_time_s, values = _read_motion(tokens, sum(len(c) for c in skeleton.channels), short_ok)
    return BvhMotion(skeleton=skeleton, frame_time_s=frame_time_s, channel_values=values)


class _Hierarchy:
    """The HIERARCHY section: joints in file order (a child after its parent)."""

    def __init__(self, tokens: _Tokens) -> None:
        self.tokens = tokens
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[tuple[float, ...]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_sites: list[tuple[int, tuple[float, float, float]]] = []

    def read(self) -> Skeleton:
        self.tokens.expect("HIERARCHY")
        self.tokens.expect("ROOT")
        self._joint(-1)
        return Skeleton(
            names=tuple(self.names),
            parents=tuple(self.parents),
            offsets=np.asarray(self.offsets, dtype=np.float64).reshape(len(self.names), 3),
            channels=tuple(self.channels),
            end_sites=tuple(self.end_sites),
        )

    def _joint(self, parent: int) -> None:
        tokens = self.tokens
        name = tokens.next("joint name")
        tokens.expect("{")
        index = len(self.names)
        self.names.append(name)
        self.parents.append(parent)
        # Filled in below; children are appended after this joint, keeping file order.
        self.offsets.append(())
        self.channels.append(())
        while True:
            word = tokens.next("OFFSET, CHANNELS, JOINT, End Site or }")
            upper = word.upper()
            if upper == "OFFSET":
                self.offsets[index] = tokens.floats(3, f"OFFSET of {name}")
            elif upper == "CHANNELS":
                self.channels[index] = self._channels(name)
            elif upper == "JOINT":
                self._joint(index)
            elif upper == "END":
                tokens.expect("Site")
                tokens.expect("{")
                tokens.expect("OFFSET")
                site = tokens.floats(3, f"End Site of {name}")
                self.end_sites.append((index, (site[0], site[1], site[2])))
                tokens.expect("}")
            elif word == "}":
                break
            else:
                raise BvhError(f"line {tokens.line_index}: unexpected {word!r} in joint {name!r}")
        if len(self.offsets[index]) != 3:
            raise BvhError(f"joint {name!r} has no OFFSET")

    def _channels(self, name: str) -> tuple[str, ...]:
        try:
            count = int(self.tokens.next("channel count"))
        except ValueError:
            raise BvhError(f"line {self.tokens.line_index}: bad channel count for {name}") from None
        channels = tuple(self.tokens.next("channel name") for _ in range(count))
        unknown = [c for c in channels if c not in _KNOWN_CHANNELS]
        if unknown:
            raise BvhError(f"joint {name!r}: unknown channels {unknown}")
        return channels


def _read_motion(tokens: _Tokens, channel_count: int, short_ok: bool) -> tuple[float, np.ndarray]:
    """The MOTION section: the frame time and one row of channel values per frame."""
    tokens.expect("MOTION")
    tokens.expect("Frames:")
    try:
        frame_count = int(tokens.next("frame count"))
    except ValueError:
        raise BvhError("bad frame count") from None
    tokens.expect("Frame")
    tokens.expect("Time:")
    (frame_time_s,) = tokens.floats(1, "frame time")
    if frame_time_s <= 0:
        raise BvhError(f"frame time must be positive, got {frame_time_s}")
    body = " ".join([" ".join(tokens.words), *tokens.lines[tokens.line_index :]])
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError as error:
        raise BvhError(f"bad number in MOTION: {error}") from None
    if short_ok and values.size < frame_count * channel_count and values.size % channel_count == 0:
        frame_count = values.size // channel_count  # a file cut short: the whole frames it has
    if values.size != frame_count * channel_count:
        raise BvhError(f"MOTION has {values.size} values, expected {frame_count} frames x {channel_count} channels")
    return frame_time_s, values.reshape(frame_count, channel_count)


def read_bvh(path: str | Path, short_ok: bool = False) -> BvhMotion:
    """``short_ok``: a file with fewer frames than its header says (a cut-short copy)
    gives the whole frames it has instead of an error."""
    return parse_bvh(Path(path).read_text(encoding="ascii", errors="strict"), short_ok)


def _format_number(value: float) -> str:
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def format_bvh(motion: BvhMotion) -> str:
    skeleton = motion.skeleton
    children: dict[int, list[int]] = {i: [] for i in range(skeleton.joint_count)}
    for index, parent in enumerate(skeleton.parents):
        if parent >= 0:
            children[parent].append(index)
    sites: dict[int, list[tuple[float, float, float]]] = {}
    for parent, offset in skeleton.end_sites:
        sites.setdefault(parent, []).append(offset)
    lines = ["HIERARCHY"]

    def write_joint(index: int, depth: int) -> None:
        pad = "  " * depth
        keyword = "ROOT" if skeleton.parents[index] < 0 else "JOINT"
        lines.append(f"{pad}{keyword} {skeleton.names[index]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {' '.join(_format_number(v) for v in skeleton.offsets[index])}")
        joint_channels = skeleton.channels[index]
        lines.append(f"{pad}  CHANNELS {len(joint_channels)} {' '.join(joint_channels)}".rstrip())
        for child in children[index]:
            write_joint(child, depth + 1)
        for site in sites.get(index, []):
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {' '.join(_format_number(v) for v in site)}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    write_joint(0, 0)
    lines.append("MOTION")
    lines.append(f"Frames: {motion.frame_count}")
    lines.append(f"Frame Time: {_format_number(motion.frame_time_s)}")
    for row in motion.channel_values.tolist():
        lines.append(" ".join(_format_number(v) for v in row))
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, motion: BvhMotion) -> None:
    Path(path).write_text(format_bvh(motion), encoding="ascii")
