"""Served motion on other skeletons (models/motion/skeleton_map.py): the presets, a rig
with its own local axes, a BVH file's hierarchy; world-space bone directions against the
served skeleton's, measured by our forward kinematics and by bvhio's."""

from __future__ import annotations

import json

import bvhio
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesturestream.models.motion.bvh import BvhMotion, format_bvh, read_bvh
from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR
from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.models.motion.humanoid import retarget_for
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.motion.skeleton_map import (
    PRESET_DIR,
    SkeletonMap,
    TargetSkeleton,
    TargetSkeletonError,
    preset_names,
)
from gesturestream.protocol.target_skeleton import TARGET_SKELETON_PRESETS

pytestmark = pytest.mark.unit

# Each humanoid bone with the bone whose joint gives its direction (the first both map).
BONE_ENDS = {
    "Hips": ("Spine",), "Spine": ("Chest", "UpperChest", "Neck"), "Chest": ("UpperChest", "Neck"),
    "UpperChest": ("Neck",), "Neck": ("Head",),
    **{f"{s}Shoulder": (f"{s}UpperArm",) for s in ("Left", "Right")},
    **{f"{s}UpperArm": (f"{s}LowerArm",) for s in ("Left", "Right")},
    **{f"{s}LowerArm": (f"{s}Hand",) for s in ("Left", "Right")},
    **{f"{s}UpperLeg": (f"{s}LowerLeg",) for s in ("Left", "Right")},
    **{f"{s}LowerLeg": (f"{s}Foot",) for s in ("Left", "Right")},
    **{f"{s}Foot": (f"{s}Toes",) for s in ("Left", "Right")},
}  # fmt: skip


@pytest.fixture(scope="module")
def source(library):
    return retarget_for(library.skeleton, library)


def worst_direction_error_deg(mapping: SkeletonMap, source_positions, target_positions) -> dict[str, float]:
    """Per mapped bone, the largest angle over frames between its world-space direction
    in the served skeleton and in the target."""
    source, goal = mapping.source, mapping.target.retarget
    errors = {}
    for bone, ends in BONE_ENDS.items():
        end = next((e for e in ends if e in source.bones and e in goal.bones), None)
        if end is None or bone not in source.bones or bone not in goal.bones:
            continue
        s = [source.joints[source.bones.index(b)] for b in (bone, end)]
        t = [goal.joints[goal.bones.index(b)] for b in (bone, end)]
        wanted = source_positions[:, s[1]] - source_positions[:, s[0]]
        got = target_positions[:, t[1]] - target_positions[:, t[0]]
        cosine = (wanted * got).sum(-1) / np.linalg.norm(wanted, axis=-1) / np.linalg.norm(got, axis=-1)
        errors[bone] = float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).max())
    return errors


def mapped_positions(mapping: SkeletonMap, translations, rotations):
    source_positions, _ = forward_kinematics(mapping.source.skeleton.parents, translations, rotations)
    out_translations, out_rotations = mapping.frames(translations, rotations)
    target_positions, _ = forward_kinematics(mapping.skeleton.parents, out_translations, out_rotations)
    return source_positions, target_positions, out_translations, out_rotations


def test_the_protocols_preset_names_are_the_bundled_files():
    assert preset_names() == TARGET_SKELETON_PRESETS
    for name in preset_names():
        assert json.loads((PRESET_DIR / f"{name}.json").read_text())["name"] == name


@pytest.mark.parametrize("preset", TARGET_SKELETON_PRESETS)
def test_every_mapped_bone_points_where_the_served_one_does_on_every_clip(preset, library, source):
    mapping = SkeletonMap(source, TargetSkeleton.preset(preset))
    assert len(mapping.source_joints) >= 17  # every bone of the served skeleton but its root
    for clip in library.clips.values():
        source_positions, target_positions, _, rotations = mapped_positions(mapping, clip.translations, clip.rotations)
        errors = worst_direction_error_deg(mapping, source_positions, target_positions)
        assert len(errors) >= 15
        # Rounding only, but where a clip stretches a bone (byebye's right shin by 0.04 cm).
        assert max(errors.values()) < 0.1, (clip.name, errors)
        assert np.allclose(np.linalg.norm(rotations, axis=-1), 1.0)


def test_unmapped_joints_keep_their_rest_rotation_and_bones_their_length(library, source):
    target = TargetSkeleton.preset("ue5-mannequin")
    mapping = SkeletonMap(source, target)
    clip = library.clips["wave_right_hand"]
    translations, rotations = mapping.frames(clip.translations, clip.rotations)
    names = target.skeleton.names
    for unmapped in ("spine_02", "upperarm_twist_01_l", "lowerarm_twist_01_r", "thigh_twist_01_r", "neck_02"):
        joint = names.index(unmapped)
        assert np.allclose(np.abs(rotations[:, joint] @ target.rest_rotations[joint]), 1.0, atol=1e-9)
    # The root carries one constant turn: the whole rig faces where the served skeleton
    # does (the capture's actor stands turned about 14 deg from +Z in its rest pose).
    root_turn = Rotation.from_quat(rotations[:, 0])
    assert np.allclose((root_turn * root_turn[0].inv()).magnitude(), 0.0, atol=1e-9)
    assert 5 < np.degrees(root_turn[0].magnitude()) < 25
    hips = names.index("pelvis")
    others = [j for j in range(len(names)) if j != hips]
    assert np.allclose(translations[:, others], target.skeleton.offsets[others])


def test_the_hips_travel_by_the_served_hips_travel_scaled_to_the_targets_height(library, source):
    clip = library.clips["byebye"]  # steps about
    served, _ = forward_kinematics(library.skeleton.parents, clip.translations, clip.rotations)
    served_travel = served[:, 1] - source.rest_positions[1]
    for preset, hips_name in (("mixamo", "mixamorig:Hips"), ("vrm", "hips")):
        mapping = SkeletonMap(source, TargetSkeleton.preset(preset))
        _, target_positions, *_ = mapped_positions(mapping, clip.translations, clip.rotations)
        hips = mapping.skeleton.names.index(hips_name)
        travel = target_positions[:, hips] - target_positions[0, hips] + served_travel[0] * mapping.travel_scale
        expected = served_travel * mapping.travel_scale
        assert np.abs(travel - expected).max() < 1e-6
        assert 0.9 < mapping.travel_scale < 1.2  # both adults: their hips 95-100 cm against the capture's ~90
        assert np.linalg.norm(served_travel, axis=-1).max() > 5  # the clip does travel


def _random_axes_rig(positions, parents, names, rng):
    """A rig whose rest pose puts its joints at ``positions`` with every joint's local axes
    turned at random (as a glTF or engine rig has them): offsets in each parent's axes."""
    world = Rotation.random(len(names), random_state=rng)
    joints = []
    for j, (name, parent) in enumerate(zip(names, parents, strict=True)):
        if parent < 0:
            local, offset = world[j], positions[j]
        else:
            local = world[parent].inv() * world[j]
            offset = world[parent].inv().apply(positions[j] - positions[parent])
        joints.append({"name": name, "parent": None if parent < 0 else names[parent],
                       "offset": offset.tolist(), "rotation": local.as_quat().tolist()})  # fmt: skip
    return joints


def test_a_rig_with_its_own_local_axes_and_in_unreal_coordinates_gets_the_same_directions(library, source):
    preset = json.loads((PRESET_DIR / "mixamo.json").read_text())
    plain = TargetSkeleton.from_description(preset)
    rest, _ = forward_kinematics(plain.skeleton.parents, plain.skeleton.offsets[None], plain.rest_rotations[None])
    names = plain.skeleton.names
    joints = _random_axes_rig(rest[0], plain.skeleton.parents, names, np.random.default_rng(5))
    turned = TargetSkeleton.from_description({"name": "turned", "bones": preset["bones"], "joints": joints})
    assert not np.allclose(np.abs(turned.rest_rotations[:, 3]), 1.0)  # the axes are turned
    unreal = CONVENTIONS["unreal"]
    in_unreal = [
        {**j, "offset": unreal.convert_locations(np.array(j["offset"])).tolist(),
         "rotation": unreal.convert_rotations(np.array(j["rotation"])).tolist()}
        for j in joints
    ]  # fmt: skip
    from_unreal = TargetSkeleton.from_description(
        {"name": "unreal", "bones": preset["bones"], "joints": in_unreal, "coordinates": "unreal"}
    )
    clip = library.clips["guide"]
    for target in (turned, from_unreal):
        mapping = SkeletonMap(source, target)
        source_positions, target_positions, *_ = mapped_positions(mapping, clip.translations, clip.rotations)
        errors = worst_direction_error_deg(mapping, source_positions, target_positions)
        assert max(errors.values()) < 0.1, errors  # the capture stretches a shin by 0.04 cm
    # The same rig: the same world positions whatever its local axes or coordinates.
    _, plain_positions, *_ = mapped_positions(SkeletonMap(source, plain), clip.translations, clip.rotations)
    _, unreal_positions, *_ = mapped_positions(SkeletonMap(source, from_unreal), clip.translations, clip.rotations)
    assert np.abs(plain_positions - unreal_positions).max() < 1e-6


def test_a_bvh_files_hierarchy_is_a_target_and_bvhio_reads_the_mapped_motion_alike(library, source, tmp_path):
    """The GENEA-style case: a client's BVH rig (here the bundled capture's own file, under
    other names), its first frame its rest pose; the mapped motion written as BVH and read
    back by bvhio points every bone where the served skeleton's does."""
    text = (BUNDLED_CLIP_DIR / "bow.bvh").read_text()
    renamed = {name: f"rig_{name.lower()}" for name in library.skeleton.names}
    for old, new in sorted(renamed.items(), key=lambda item: -len(item[0])):
        text = text.replace(f" {old}\n", f" {new}\n")
    bones = json.loads((BUNDLED_CLIP_DIR.parent / "humanoid_maps" / "bandai-namco.json").read_text())["bones"]
    target = TargetSkeleton.from_description({"name": "rig", "bones": {b: renamed[j] for b, j in bones.items()}, "bvh": text})
    assert target.skeleton.names == tuple(renamed[n] for n in library.skeleton.names)
    mapping = SkeletonMap(source, target)
    clip = library.clips["guide"]
    source_positions, target_positions, translations, rotations = mapped_positions(mapping, clip.translations, clip.rotations)
    assert max(worst_direction_error_deg(mapping, source_positions, target_positions).values()) < 0.1
    # Same bone lengths: the same motion, joint for joint, about the hips (but for the
    # 0.04 cm the guide clip stretches a shin that the bow clip's rest pose does not).
    about_hips = (target_positions - target_positions[:, 1:2]) - (source_positions - source_positions[:, 1:2])
    assert np.abs(about_hips).max() < 0.05
    path = tmp_path / "mapped.bvh"
    path.write_text(format_bvh(BvhMotion.from_transforms(target.skeleton, 1 / 30, translations, rotations)))
    assert read_bvh(path).skeleton.names == target.skeleton.names
    root = bvhio.readAsHierarchy(str(path))
    for frame in (0, 40, 80):
        root.loadPose(frame)
        theirs = np.array([list(j.PositionWorld) for j, _, _ in root.layout()])
        assert np.abs(theirs - target_positions[frame]).max() < 1e-3


def test_a_rig_that_lacks_humanoid_bones_is_refused_naming_them():
    preset = json.loads((PRESET_DIR / "vrm.json").read_text())
    bones = {k: v for k, v in preset["bones"].items() if k not in ("LeftHand", "RightLowerLeg")}
    with pytest.raises(TargetSkeletonError, match=r"LeftHand.*RightLowerLeg|RightLowerLeg.*LeftHand"):
        TargetSkeleton.from_description({**preset, "bones": bones})
    with pytest.raises(TargetSkeletonError, match=r"no joints.*nosuchjoint"):
        TargetSkeleton.from_description({**preset, "bones": {**preset["bones"], "Head": "nosuchjoint"}})
    with pytest.raises(TargetSkeletonError, match="one root"):
        second_root = {"name": "x", "parent": None, "offset": [0, 0, 0]}
        TargetSkeleton.from_description({**preset, "joints": [*preset["joints"], second_root]})
    looped = [dict(j) for j in preset["joints"]]
    looped[0]["parent"] = "leftToes"
    with pytest.raises(TargetSkeletonError):
        TargetSkeleton.from_description({**preset, "joints": looped})
    with pytest.raises(TargetSkeletonError, match="not a BVH"):
        TargetSkeleton.from_description({"name": "b", "bones": preset["bones"], "bvh": "HIERARCHY\nROOT x {\n"})
    accented = "HIERARCHY\nROOT h\u00e4\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition Zposition\n}\n"
    with pytest.raises(TargetSkeletonError, match="printable ASCII"):
        TargetSkeleton.from_description({"name": "b", "bones": {"Hips": "h\u00e4"}, "bvh": accented})
    with pytest.raises(TargetSkeletonError, match="no target skeleton preset"):
        TargetSkeleton.preset("../humanoid_maps/bandai-namco")


def test_a_rig_lying_down_is_refused(source):
    """A rest pose whose hips are not above its feet cannot be stood up: said, not guessed."""
    preset = json.loads((PRESET_DIR / "vrm.json").read_text())
    lying = [{**j, "offset": [j["offset"][0], j["offset"][2], -j["offset"][1]]} for j in preset["joints"]]
    with pytest.raises(TargetSkeletonError):
        SkeletonMap(source, TargetSkeleton.from_description({**preset, "joints": lying}))
