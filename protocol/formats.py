"""Frame bodies for the three output formats, built from arrays already in the
session's conventions (the caller converts units, axes and rotation order).

- ``livelink``: Epic's JSONLiveLink record per joint, exactly
  ``{"Name", "Parent", "Location": [x, y, z], "Rotation": [4 numbers], "Scale": [1, 1, 1]}``,
  parents before children, -1 for the root.
- ``livelink-euler``: the thesis's variant, ``Rotation`` as Euler degrees
  ``[θx, θy, θz]`` of the rotation decomposed in the joint's BVH channel order.
- ``arrays``: ``locations`` (J x 3) and ``rotations`` (J x 4) in skeleton order, for
  msgpack clients; scales are all 1 and not sent.

A session whose source has named curves (face blendshapes, ...; names announced in
``ready.curves``) adds one member per frame: ``"curves": {name: value}`` in the livelink
formats, ``"curves": [values]`` (a block in the announced order) in ``arrays``. Without
curves the bodies are exactly as above.

JSON sessions' livelink frames are written by ``LiveLinkJson`` from a per-skeleton
template (the same numbers as the records through ``json.dumps``, a third of the time),
msgpack sessions' arrays frames by ``ArraysMsgpack`` straight from numpy (the bytes
``msgpack.packb`` writes for the lists, without making the lists).
"""

from __future__ import annotations

import functools
import json
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

DECIMALS = 6
# Curves (blendshape weights, mostly in 0..1) carry 4 decimals: a step of 1e-4 of a
# shape's full range is far below what a face shows, and a text per step made once
# (``_curve_text_table``) is looked up, not formatted, for a face's ~40 moving values a frame
# (with the joined pieces below, the face's share of framing fell from 80 k to 28 k
# instructions a frame: docs/BENCHMARKS.md, session 27).
CURVE_DECIMALS = 4
_CURVE_STEPS = 10**CURVE_DECIMALS
_CURVE_ZERO_TEXT = f"{0.0:.{CURVE_DECIMALS}f}"  # 0.0 as the table writes it


@functools.cache
def _curve_text_table() -> NDArray[np.object_]:
    """Step k's text at [k]: 0..+1 first, then -1..-1e-4, so a negative step indexes from
    the end. Made on first use, not at import (20,001 strings: ~100 M instructions, 1.3
    MB), so a process that writes no curves never makes it."""
    steps = [*range(_CURVE_STEPS + 1), *range(-_CURVE_STEPS, 0)]
    return np.array([f"{step / _CURVE_STEPS:.{CURVE_DECIMALS}f}" for step in steps], dtype=object)


def _rounded(array: NDArray[np.float64], decimals: int = DECIMALS) -> list[Any]:
    # +0.0 turns -0.0 into 0.0 so equal poses give equal bytes.
    return (np.round(array, decimals) + 0.0).tolist()


def _curve_texts(steps: NDArray[np.float64]) -> NDArray[np.object_] | None:
    """Curve values in steps of 1e-4 (``np.rint(value * 1e4)``, the rounding ``np.round``
    does) -> their texts: from the table within +-1, formatted beyond it; None if one
    is not finite. (Few numpy calls: each costs more than a frame's lookups.)"""
    if not steps.size:
        return steps.astype(object)
    if np.abs(steps).max() <= _CURVE_STEPS:  # False for inf and NaN too
        return _curve_text_table()[steps.astype(np.intp)]
    if not np.isfinite(steps).all():
        return None
    inside = np.abs(steps) <= _CURVE_STEPS
    texts = np.empty(steps.shape, dtype=object)
    texts[inside] = _curve_text_table()[steps[inside].astype(np.intp)]
    texts[~inside] = [f"{value:.{CURVE_DECIMALS}f}" for value in (steps[~inside] / _CURVE_STEPS).tolist()]
    return texts


def livelink_records(
    names: tuple[str, ...], parents: tuple[int, ...], locations: NDArray[np.float64], rotations: NDArray[np.float64]
) -> list[dict[str, Any]]:
    """``rotations``: (J, 4) quaternions in wire order, or (J, 3) Euler degrees."""
    return _records(names, parents, _rounded(locations), _rounded(rotations))


def _records(
    names: tuple[str, ...], parents: tuple[int, ...], location_lists: list[Any], rotation_lists: list[Any]
) -> list[dict[str, Any]]:
    return [
        {"Name": name, "Parent": parent, "Location": location, "Rotation": rotation, "Scale": [1.0, 1.0, 1.0]}
        for name, parent, location, rotation in zip(names, parents, location_lists, rotation_lists, strict=False)
    ]


def livelink_body(
    names: tuple[str, ...], parents: tuple[int, ...], locations: NDArray[np.float64], rotations: NDArray[np.float64]
) -> dict[str, Any]:
    return {"joints": livelink_records(names, parents, locations, rotations)}


def livelink_bodies(
    names: tuple[str, ...],
    parents: tuple[int, ...],
    locations: NDArray[np.float64],
    rotations: NDArray[np.float64],
    curve_names: tuple[str, ...] = (),
    curves: NDArray[np.float64] | None = None,
) -> list[dict[str, Any]]:
    """``livelink_body`` for n frames at once: (n, J, 3) and (n, J, 4 or 3), rounded in
    one numpy call; ``curves`` (n, C) in ``curve_names`` order, when there are any."""
    bodies: list[dict[str, Any]] = [
        {"joints": _records(names, parents, location_lists, rotation_lists)}
        for location_lists, rotation_lists in zip(_rounded(locations), _rounded(rotations), strict=True)
    ]
    if curves is not None:
        for body, values in zip(bodies, _rounded(curves, CURVE_DECIMALS), strict=True):
            body["curves"] = dict(zip(curve_names, values, strict=True))
    return bodies


class LiveLinkJson:
    """The ``"joints":[...]`` member of livelink frames as JSON text, from a template
    made once per skeleton: numbers written ``%.6f`` after the same rounding as
    ``livelink_records`` (so they parse to exactly its floats), names and parents fixed.
    ``json.dumps`` spent most of a frame's time on float reprs and the records' dicts.

    With ``rest_locations`` (J, 3), the joints whose Location is exactly that in every
    frame of a call are written from a template with those numbers already in it (the
    same text): a speech session moves only its root, so 63 of 154 numbers a frame are
    never formatted again. One template per set of such joints, made when first seen.
    Curves likewise: those exactly 0 in every frame of a call are written into the
    curves' text pieces; the rest, at ``CURVE_DECIMALS``, are texts from a table (one
    per step), not formatted."""

    def __init__(
        self,
        names: tuple[str, ...],
        parents: tuple[int, ...],
        rotation_width: int,
        curve_names: tuple[str, ...] = (),
        rest_locations: NDArray[np.float64] | None = None,
    ) -> None:
        self._names, self._parents, self._curve_names = names, parents, curve_names
        self._rotation_width = rotation_width
        self._rest = None if rest_locations is None else np.round(np.asarray(rest_locations, np.float64), DECIMALS) + 0.0
        self._templates: dict[bytes, tuple[str, NDArray[np.bool_]]] = {}
        self._curve_templates: dict[bytes, list[str]] = {}
        self.template = self._build(np.zeros(len(names), dtype=bool))

    def _build(self, fixed: NDArray[np.bool_]) -> str:
        """The template with the Location of each ``fixed`` joint written out."""
        rotation = ",".join(["%.6f"] * self._rotation_width)
        records = []
        for joint, (name, parent) in enumerate(zip(self._names, self._parents, strict=True)):
            if fixed[joint]:
                assert self._rest is not None
                location = ",".join(f"{value:.6f}" for value in self._rest[joint].tolist())  # as %.6f writes it
            else:
                location = ",".join(["%.6f"] * 3)
            records.append(
                f'{{"Name":{_template_text(name)},"Parent":{parent:d},'
                f'"Location":[{location}],"Rotation":[{rotation}],"Scale":[1.0,1.0,1.0]}}'
            )
        return '"joints":[' + ",".join(records) + "]"

    def _curve_pieces_for(self, moving: NDArray[np.bool_]) -> list[str]:
        """The ``"curves"`` member as pieces to join: ``["", text, "", text, ..., text]``:
        the joints' text goes in at ``[0]``, a frame's moving values at ``[2::2]``, and
        each text between is names and colons, with the value of every curve not
        ``moving`` (exactly 0 in every frame of the call: 78 % of a speech session's
        values) written in. Joined, not %-formatted: ``%`` reads its whole template
        character by character every frame."""
        key = moving.tobytes()
        pieces = self._curve_templates.get(key)
        if pieces is None:
            if len(self._curve_templates) > 256:  # faces whose resting curves keep changing: do not grow
                self._curve_templates.clear()
            pieces, text = [""], ',"curves":{'
            for index, (name, is_moving) in enumerate(zip(self._curve_names, moving.tolist(), strict=True)):
                text += ("," if index else "") + json.dumps(name) + ":"
                if is_moving:
                    pieces += [text, ""]
                    text = ""
                else:
                    text += _CURVE_ZERO_TEXT
            pieces.append(text + "}")
            self._curve_templates[key] = pieces
        return list(pieces)

    def _template_for(self, fixed: NDArray[np.bool_]) -> tuple[str, NDArray[np.bool_]]:
        """The template for these fixed joints and the mask of the numbers it leaves."""
        key = fixed.tobytes()
        if key not in self._templates:
            if len(self._templates) > 64:  # a source whose joints come and go: do not grow
                self._templates.clear()
            left = np.ones((len(fixed), 3 + self._rotation_width), dtype=bool)
            left[fixed, :3] = False
            self._templates[key] = (self._build(fixed), left.ravel())
        return self._templates[key]

    def members(
        self, locations: NDArray[np.float64], rotations: NDArray[np.float64], curves: NDArray[np.float64] | None = None
    ) -> list[str]:
        """(n, J, 3), (n, J, rotation_width) and, with curve names, (n, C) -> n texts.
        Raises ValueError on a non-finite number, as ``json.dumps(allow_nan=False)`` does."""
        rounded_locations = np.round(locations, DECIMALS) + 0.0
        joints = np.concatenate([rounded_locations, np.round(rotations, DECIMALS)], axis=-1)
        values = joints.reshape(len(joints), -1) + 0.0  # per joint: its location, then its rotation
        if not np.isfinite(values).all():
            raise ValueError("a frame with a non-finite number is not JSON")
        curve_texts = None
        if curves is not None and self._curve_names:
            steps = np.rint(curves * _CURVE_STEPS)
            moving = steps.any(axis=0)  # curves not exactly 0 in every frame (NaN counts as moving)
            curve_texts = _curve_texts(steps[:, moving])
            if curve_texts is None:
                raise ValueError("a frame with a non-finite number is not JSON")
        template = self.template
        if self._rest is not None and len(values):
            fixed = (rounded_locations == self._rest).all(axis=(0, 2))
            if fixed.any():
                template, left = self._template_for(fixed)
                values = values[:, left]
        texts = [template % tuple(frame) for frame in values.tolist()]
        if curve_texts is None:
            return texts
        pieces = self._curve_pieces_for(moving)
        joined = []
        for text, frame in zip(texts, curve_texts.tolist(), strict=True):
            pieces[0] = text
            pieces[2::2] = frame
            joined.append("".join(pieces))
        return joined


def _template_text(name: str) -> str:
    """A JSON string for a %-template: its own % signs doubled."""
    return json.dumps(name).replace("%", "%%")


def _vector_record(width: int) -> np.dtype[np.void]:
    """One W-vector as msgpack writes a list of W Python floats: a fixarray header, then
    each number as float 64 (tag 0xcb, big-endian value)."""
    fields: list[tuple[str, str]] = [("header", "u1")]
    for index in range(width):
        fields += [(f"tag{index}", "u1"), (f"value{index}", ">f8")]
    return np.dtype(fields)


def _packed_vectors(values: NDArray[np.float64], record: np.dtype[np.void]) -> NDArray[np.void]:
    """(..., W) floats -> (...) records of ``record = _vector_record(W)``."""
    width = values.shape[-1]
    packed = np.empty(values.shape[:-1], dtype=record)
    packed["header"] = 0x90 | width
    for index in range(width):
        packed[f"tag{index}"] = 0xCB
        packed[f"value{index}"] = values[..., index]
    return packed


class ArraysMsgpack:
    """The ``locations`` and ``rotations`` members of arrays frames (and ``curves``, with
    any) as msgpack bytes, written from numpy: byte for byte what ``msgpack.packb`` gives
    for ``arrays_bodies``' lists (same rounding), without building 7 x J Python floats."""

    def __init__(self, joints: int, curves: int = 0) -> None:
        header = msgpack.Packer().pack_array_header(joints)
        self._locations_key = b"\xa9locations" + header
        self._rotations_key = b"\xa9rotations" + header
        self._location_record, self._rotation_record = _vector_record(3), _vector_record(4)
        # Curves are one list of C floats (C may pass fixarray's 15: ARKit has 52), so
        # its header is written once here and each float as tag + big-endian value.
        self.entries = 3 if curves else 2  # map entries per frame
        self._curves_key = b"\xa6curves" + msgpack.Packer().pack_array_header(curves)
        self._curve_floats = np.dtype([("tag", "u1"), ("value", ">f8")])

    def members(
        self, locations: NDArray[np.float64], rotations: NDArray[np.float64], curves: NDArray[np.float64] | None = None
    ) -> list[bytes]:
        """(n, J, 3), (n, J, 4) and, with curves, (n, C) -> n byte strings (``entries``
        map entries each)."""
        packed_locations = _packed_vectors(np.round(locations, DECIMALS) + 0.0, self._location_record)
        packed_rotations = _packed_vectors(np.round(rotations, DECIMALS) + 0.0, self._rotation_record)
        members = [
            self._locations_key + frame_locations.tobytes() + self._rotations_key + frame_rotations.tobytes()
            for frame_locations, frame_rotations in zip(packed_locations, packed_rotations, strict=True)
        ]
        if curves is None:
            return members
        packed_curves = np.empty(np.shape(curves), dtype=self._curve_floats)
        packed_curves["tag"] = 0xCB
        packed_curves["value"] = np.round(curves, CURVE_DECIMALS) + 0.0
        return [member + self._curves_key + row.tobytes() for member, row in zip(members, packed_curves, strict=True)]


def arrays_bodies(
    locations: NDArray[np.float64], rotations: NDArray[np.float64], curves: NDArray[np.float64] | None = None
) -> list[dict[str, Any]]:
    """The ``arrays`` body of n frames, (n, J, 3) and (n, J, 4), rounded in one call:
    ``{"locations": J x 3, "rotations": J x 4}`` each, plus ``"curves": C`` with curves."""
    bodies: list[dict[str, Any]] = [
        {"locations": location_lists, "rotations": rotation_lists}
        for location_lists, rotation_lists in zip(_rounded(locations), _rounded(rotations), strict=True)
    ]
    if curves is not None:
        for body, values in zip(bodies, _rounded(curves, CURVE_DECIMALS), strict=True):
            body["curves"] = values
    return bodies


def livelink_datagram(subject: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    """Epic's JSONLiveLink UDP datagram: one object, the subject name as its only key."""
    return {subject: records}
