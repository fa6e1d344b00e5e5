"""``start.target_skeleton`` on the wire (protocol/target_skeleton.py): what the parser and
schema.json accept and refuse, with the same verdicts."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest

from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.protocol import messages
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.messages import parse_client_message
from gesturestream.protocol.target_skeleton import MAX_BVH_CHARS, MAX_TARGET_JOINTS, TARGET_SKELETON_PRESETS

pytestmark = pytest.mark.unit

SCHEMA = json.loads((Path(messages.__file__).parent / "schema.json").read_text())
START = {"type": "start", "version": 1}
RIG = {
    "name": "rig",
    "bones": {"Hips": "pelvis", "Spine": "spine"},
    "joints": [
        {"name": "pelvis", "parent": None, "offset": [0, 95, 0]},
        {"name": "spine", "parent": "pelvis", "offset": [0, 10, 0], "rotation": [0, 0, 0.7071, 0.7071]},
    ],
}


def validate(obj):
    jsonschema.Draft202012Validator({"$ref": "#/$defs/client_message", "$defs": SCHEMA["$defs"]}).validate(obj)


GOOD = [
    *TARGET_SKELETON_PRESETS,
    RIG,
    {**RIG, "coordinates": "unreal", "units_per_metre": 100},
    {"name": "from-bvh", "bones": {"Hips": "Hips"}, "bvh": "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n}\n"},
]


@pytest.mark.parametrize("target", GOOD)
def test_presets_and_rigs_parse_and_the_schema_agrees(target):
    start = parse_client_message({**START, "target_skeleton": target})
    spec = start.target_skeleton
    assert spec is not None and spec.name
    hash(spec)  # the server shares a map among sessions that ask alike
    validate({**START, "target_skeleton": target})
    if isinstance(target, dict) and "joints" in target:
        described = spec.description()
        assert [j["name"] for j in described["joints"]] == [j["name"] for j in target["joints"]]
        assert described["joints"][0]["rotation"] == [0.0, 0.0, 0.0, 1.0]


def _joint(**changes):
    return {**RIG, "joints": [{**RIG["joints"][0], **changes}, RIG["joints"][1]]}


BAD = [
    ("mannequin", "unsupported_option"),
    (42, "invalid_message"),
    ({**RIG, "extra": 1}, "invalid_message"),
    ({k: v for k, v in RIG.items() if k != "joints"}, "invalid_message"),  # no rest pose
    ({**RIG, "bvh": "HIERARCHY"}, "invalid_message"),  # two rest poses
    ({**RIG, "name": ""}, "invalid_message"),
    ({**RIG, "name": "caf\u00e9"}, "invalid_message"),
    ({**RIG, "bones": {}}, "invalid_message"),
    ({**RIG, "bones": {"Hips": 3}}, "invalid_message"),
    ({**RIG, "joints": []}, "invalid_message"),
    ({**RIG, "joints": [RIG["joints"][0]] * (MAX_TARGET_JOINTS + 1)}, "invalid_message"),
    (_joint(offset=[0, 1]), "invalid_message"),
    (_joint(offset=[0, 1, "2"]), "invalid_message"),
    (_joint(offset=[0, 1, True]), "invalid_message"),
    (_joint(rotation=[0, 0, 0, 0]), "invalid_message"),
    (_joint(rotation=[0, 0, 0, 10**400]), "invalid_message"),
    (_joint(scale=[1, 1, 1]), "invalid_message"),
    ({"name": "b", "bones": {"Hips": "Hips"}, "bvh": "x" * (MAX_BVH_CHARS + 1)}, "invalid_message"),
    ({**RIG, "coordinates": "blender"}, "unsupported_option"),
    ({**RIG, "units_per_metre": 0}, "invalid_message"),
]

# What JSON Schema here does not say: a zero quaternion, a number too large for a float.
SEMANTIC_ONLY = [_joint(rotation=[0, 0, 0, 0]), _joint(rotation=[0, 0, 0, 10**400])]


@pytest.mark.parametrize("target, code", BAD)
def test_bad_targets_get_their_code_and_the_schema_refuses_them(target, code):
    with pytest.raises(PeerError) as caught:
        parse_client_message({**START, "target_skeleton": target})
    assert caught.value.code == code and "target_skeleton" in caught.value.message
    if target not in SEMANTIC_ONLY:
        with pytest.raises(jsonschema.ValidationError):
            validate({**START, "target_skeleton": target})


def test_the_schema_names_the_presets():
    enum = SCHEMA["$defs"]["start"]["properties"]["target_skeleton"]["oneOf"][1]["enum"]
    assert tuple(enum) == TARGET_SKELETON_PRESETS
    rig_coordinates = SCHEMA["$defs"]["target_skeleton"]["properties"]["coordinates"]["enum"]
    assert tuple(rig_coordinates) == messages.COORDINATES == tuple(CONVENTIONS)  # one list: a session's and a rig's
