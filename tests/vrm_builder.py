"""A small VRM 1.0 avatar written from scratch for the viewer's tests: a humanoid skeleton
in its T-pose (facing +z, metres), whose nodes' local axes are turned every which way
(as real rigs' are: a retarget that copied local rotations would bend it wrongly), a
body of boxes skinned to its bones (one box per bone, each vertex wholly its bone's), and
a little mouth mesh with one morph target bound to the ``aa`` expression. GLB layout
(glTF 2.0 binary: a JSON chunk, then a BIN chunk), VRMC_vrm 1.0 extension."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

# humanoid bone -> (parent, T-pose position relative to the parent, metres)
SKELETON: dict[str, tuple[str | None, tuple[float, float, float]]] = {
    "hips": (None, (0.0, 0.95, 0.0)),
    "spine": ("hips", (0.0, 0.1, 0.0)),
    "chest": ("spine", (0.0, 0.15, 0.0)),
    "neck": ("chest", (0.0, 0.22, 0.0)),
    "head": ("neck", (0.0, 0.1, 0.0)),
    "leftUpperArm": ("chest", (0.17, 0.17, 0.0)),
    "leftLowerArm": ("leftUpperArm", (0.27, 0.0, 0.0)),
    "leftHand": ("leftLowerArm", (0.25, 0.0, 0.0)),
    "rightUpperArm": ("chest", (-0.17, 0.17, 0.0)),
    "rightLowerArm": ("rightUpperArm", (-0.27, 0.0, 0.0)),
    "rightHand": ("rightLowerArm", (-0.25, 0.0, 0.0)),
    "leftUpperLeg": ("hips", (0.09, -0.05, 0.0)),
    "leftLowerLeg": ("leftUpperLeg", (0.0, -0.42, 0.0)),
    "leftFoot": ("leftLowerLeg", (0.0, -0.42, 0.0)),
    "rightUpperLeg": ("hips", (-0.09, -0.05, 0.0)),
    "rightLowerLeg": ("rightUpperLeg", (0.0, -0.42, 0.0)),
    "rightFoot": ("rightLowerLeg", (0.0, -0.42, 0.0)),
}


def write_vrm(
    path: Path, seed: int = 0, perfect_sync: bool = False, vrm0: bool = False, plain_names: dict[str, str] | None = None
) -> Path:
    """``perfect_sync``: the mouth's morph is also a custom expression named as ARKit's
    ``jawOpen`` (as perfect-sync avatars name theirs). ``vrm0``: a VRM 0.x file instead
    (the ``VRM`` extension: its humanoid a list, its expressions blend shape groups with
    weights 0-100), facing -Z as 0.x avatars do (the hips node turned half a turn).
    ``plain_names``: a plain glTF humanoid instead, no VRM extension, its bone nodes
    named by this map from the VRM bone names (e.g. Mixamo's ``mixamorig:Hips``)."""
    rng = np.random.default_rng(seed)
    names = list(SKELETON)
    world_position: dict[str, np.ndarray] = {}
    world_rotation: dict[str, Rotation] = {}
    nodes: list[dict] = []
    for name in names:
        parent, offset = SKELETON[name]
        world_position[name] = (world_position[parent] if parent else np.zeros(3)) + np.array(offset)
        world_rotation[name] = Rotation.random(random_state=int(rng.integers(1 << 30)))  # the rig's own axes
        if parent is None:
            local_rotation, local_translation = world_rotation[name], world_position[name]
        else:
            inverse = world_rotation[parent].inv()
            local_rotation = inverse * world_rotation[name]
            local_translation = inverse.apply(world_position[name] - world_position[parent])
        nodes.append(
            {
                "name": name,
                "translation": [float(v) for v in local_translation],
                "rotation": [float(v) for v in local_rotation.as_quat()],  # x, y, z, w as glTF has it
                "children": [],
            }
        )
    for index, name in enumerate(names):
        parent = SKELETON[name][0]
        if parent is not None:
            nodes[names.index(parent)]["children"].append(index)
    body = _skinned_boxes(names, world_position, world_rotation)
    # The mouth: a small triangle on the head's front, its morph target opening it (aa).
    head = names.index("head")
    face_local = world_rotation["head"].inv()
    positions = np.array([[-0.03, 0.0, 0.1], [0.03, 0.0, 0.1], [0.0, -0.01, 0.1]], np.float32)
    positions = face_local.apply(positions).astype(np.float32)
    opened = face_local.apply(np.array([[0, 0, 0], [0, 0, 0], [0, -0.04, 0]], np.float32)).astype(np.float32)
    face_node = len(nodes)
    nodes.append({"name": "face", "mesh": 0})
    nodes[head]["children"].append(face_node)
    body_node = len(nodes)
    nodes.append({"name": "body", "mesh": 1, "skin": 0})
    binary, views, accessors = b"", [], []
    mouth = [(positions, "VEC3", 5126), (opened, "VEC3", 5126), (np.array([0, 1, 2], np.uint16), "SCALAR", 5123)]
    for array, kind, component in mouth + body:  # accessors 0-2: the mouth; 3-7: the body
        views.append({"buffer": 0, "byteOffset": len(binary), "byteLength": array.nbytes})
        accessor = {"bufferView": len(views) - 1, "componentType": component, "count": len(array), "type": kind}
        if kind == "VEC3":
            accessor |= {"min": array.min(0).tolist(), "max": array.max(0).tolist()}
        accessors.append(accessor)
        binary += array.tobytes()
        binary += b"\0" * (-len(binary) % 4)
    mouth_bind = [{"node": face_node, "index": 0, "weight": 1.0}]
    gltf = {
        "asset": {"version": "2.0", "generator": "gesturestream tests/vrm_builder.py"},
        "extensionsUsed": ["VRMC_vrm"],
        "scene": 0,
        "scenes": [{"nodes": [0, body_node]}],
        "nodes": nodes,
        "meshes": [
            {
                "primitives": [{"attributes": {"POSITION": 0}, "indices": 2, "targets": [{"POSITION": 1}]}],
                "weights": [0.0],
            },
            {"primitives": [{"attributes": {"POSITION": 3, "JOINTS_0": 4, "WEIGHTS_0": 5}, "indices": 6, "material": 0}]},
        ],
        "materials": [{"doubleSided": True, "pbrMetallicRoughness": {"baseColorFactor": [0.85, 0.62, 0.45, 1.0]}}],
        "skins": [{"joints": list(range(len(names))), "inverseBindMatrices": 7}],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": views,
        "accessors": accessors,
        "extensions": {
            "VRMC_vrm": {
                "specVersion": "1.0",
                "meta": {
                    "name": "gesturestream test avatar",
                    "version": "1",
                    "authors": ["gesturestream tests"],
                    "licenseUrl": "https://vrm.dev/licenses/1.0/",
                    "avatarPermission": "everyone",
                    "commercialUsage": "personalNonProfit",
                },
                "humanoid": {"humanBones": {name: {"node": index} for index, name in enumerate(names)}},
                "expressions": {
                    "preset": {"aa": {"morphTargetBinds": mouth_bind}},
                    **({"custom": {"jawOpen": {"morphTargetBinds": mouth_bind}}} if perfect_sync else {}),
                },
            }
        },
    }
    if vrm0:
        _as_vrm0(gltf, names, perfect_sync)
    if plain_names is not None:
        del gltf["extensions"], gltf["extensionsUsed"]
        for node in gltf["nodes"]:
            node["name"] = plain_names.get(node["name"], node["name"])
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return path


def _as_vrm0(gltf: dict, names: list[str], perfect_sync: bool) -> None:
    gltf["extensionsUsed"] = ["VRM"]
    del gltf["extensions"]["VRMC_vrm"]
    groups = [{"name": "A", "presetName": "a", "binds": [{"mesh": 0, "index": 0, "weight": 100}]}]
    if perfect_sync:
        groups.append({"name": "jawOpen", "presetName": "unknown", "binds": [{"mesh": 0, "index": 0, "weight": 100}]})
    gltf["extensions"]["VRM"] = {
        "exporterVersion": "gesturestream tests/vrm_builder.py",
        "specVersion": "0.0",
        "meta": {"title": "gesturestream test avatar (VRM 0.x)", "version": "1", "author": "gesturestream tests",
                 "allowedUserName": "Everyone", "commercialUssageName": "Disallow", "licenseName": "Other"},
        "humanoid": {"humanBones": [{"bone": name, "node": index, "useDefaultValues": True} for index, name in enumerate(names)]},
        "blendShapeMaster": {"blendShapeGroups": groups},
    }  # fmt: skip
    hips = gltf["nodes"][names.index("hips")]
    hips["rotation"] = (Rotation.from_euler("y", 180, degrees=True) * Rotation.from_quat(hips["rotation"])).as_quat().tolist()


# Where a leaf bone's box goes (the T-pose's world directions) and each box's half width.
LEAF_EXTENT = {"head": (0.0, 0.22, 0.0), "leftHand": (0.09, 0.0, 0.0), "rightHand": (-0.09, 0.0, 0.0)}
FOOT_EXTENT = (0.0, -0.03, 0.14)
TORSO = ("hips", "spine", "chest")


def _skinned_boxes(names: list[str], position: dict, rotation: dict) -> list[tuple[np.ndarray, str, int]]:
    """(array, accessor type, component type) of the body mesh: positions, joints, weights,
    indices, and the skin's inverse bind matrices (column-major, as glTF stores them)."""
    children = {name: [c for c in names if SKELETON[c][0] == name] for name in names}
    corners, joints, indices = [], [], []
    for bone_index, name in enumerate(names):
        start = position[name]
        ends = [position[c] for c in children[name] if not c.endswith("UpperLeg")] or [
            start + np.array(LEAF_EXTENT.get(name, FOOT_EXTENT))
        ]
        for end in ends:
            axis = (end - start) / np.linalg.norm(end - start)
            helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            u = np.cross(axis, helper)
            u /= np.linalg.norm(u)
            v = np.cross(axis, u)
            half = 0.09 if name in TORSO else 0.05 if name == "head" else 0.035
            base = len(corners)
            for point in (start, end):
                for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    corners.append(point + half * (su * u + sv * v))
                    joints.append(bone_index)
            for a, b, c in ((0, 1, 2), (0, 2, 3), (4, 6, 5), (4, 7, 6), (0, 4, 5), (0, 5, 1),
                            (1, 5, 6), (1, 6, 2), (2, 6, 7), (2, 7, 3), (3, 7, 4), (3, 4, 0)):  # fmt: skip
                indices += [base + a, base + b, base + c]
    count = len(corners)
    joint_rows = np.zeros((count, 4), np.uint16)
    joint_rows[:, 0] = joints
    weights = np.zeros((count, 4), np.float32)
    weights[:, 0] = 1.0
    inverse_bind = []
    for name in names:
        world = np.eye(4)
        world[:3, :3] = rotation[name].as_matrix()
        world[:3, 3] = position[name]
        inverse_bind.append(np.linalg.inv(world).T.ravel())  # column-major
    return [
        (np.array(corners, np.float32), "VEC3", 5126),
        (joint_rows, "VEC4", 5123),
        (weights, "VEC4", 5126),
        (np.array(indices, np.uint16), "SCALAR", 5123),
        (np.array(inverse_bind, np.float32), "MAT4", 5126),
    ]
