"""A glTF or VRM avatar's rig as a ``start.target_skeleton`` (docs/PROTOCOL.md, "Your own
skeleton"): its joints' names, parents and rest transforms from the file's nodes, and,
in a VRM file, its humanoid map from the file's own VRM extension (1.0's ``VRMC_vrm`` or
0.x's ``VRM``); in a plain glTF whose bones are named as a preset's rig (an engine's
mannequin or a Mixamo character exported as glTF), from those names; else a map file.

The joints sent are the humanoid bones and the nodes above them (an "Armature" root, a
spine bone the map skips), their translations and rotations as the file's nodes hold
them (glTF: metres, Y up, right-handed; here centimetres, the server's authored frame).
Node scales are not read: a uniform scale (an armature exported at 0.01) changes no
bone's direction, only the rest offsets the frames carry. A VRM 0.x avatar faces -Z: the
server turns a rig to face where the served skeleton faces, so it needs nothing here.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

from gesturestream.models.motion.humanoid import REQUIRED_BONES
from gesturestream.models.motion.skeleton_map import TargetSkeleton, preset_names
from gesturestream.tools.errors import CommandError

GLB_MAGIC = 0x46546C67  # "glTF"
JSON_CHUNK = 0x4E4F534A  # "JSON"
CENTIMETRES_PER_METRE = 100.0
# VRM 1.0's thumb bones are one further from the hand than Unity's (and VRM 0.x's).
_VRM1_THUMBS = {"ThumbMetacarpal": "ThumbProximal", "ThumbProximal": "ThumbIntermediate", "ThumbDistal": "ThumbDistal"}


def gltf_document(path: Path) -> dict[str, Any]:
    """The glTF JSON of a ``.gltf`` file or of a binary ``.glb`` / ``.vrm`` (its first chunk)."""
    data = path.read_bytes()
    if len(data) >= 12 and struct.unpack_from("<I", data)[0] == GLB_MAGIC:
        length, kind = struct.unpack_from("<II", data, 12)
        if kind != JSON_CHUNK:
            raise CommandError(f"{path}: a binary glTF whose first chunk is not its JSON")
        return dict(json.loads(data[20 : 20 + length]))
    return dict(json.loads(data))


def vrm_bones(document: dict[str, Any]) -> dict[str, int]:
    """Unity ``HumanBodyBones`` name -> node index, from the file's VRM extension ({} if none)."""
    extensions = document.get("extensions", {})
    if "VRMC_vrm" in extensions:  # VRM 1.0: {"hips": {"node": 3}, ...}
        found = extensions["VRMC_vrm"]["humanoid"]["humanBones"]
        return {_unity_name(name, vrm1=True): int(bone["node"]) for name, bone in found.items()}
    if "VRM" in extensions:  # VRM 0.x: [{"bone": "hips", "node": 3}, ...]
        found = extensions["VRM"]["humanoid"]["humanBones"]
        return {_unity_name(bone["bone"], vrm1=False): int(bone["node"]) for bone in found}
    return {}


def preset_named_bones(names: list[str]) -> dict[str, int]:
    """Unity bone -> node index, for nodes named as one of the target presets' rigs
    (Mixamo's ``mixamorig:Hips``, the UE5 mannequin's ``pelvis`` ...): the preset that
    names the most of them, if it finds every bone a humanoid needs ({} otherwise)."""
    index = {name: at for at, name in enumerate(names)}
    best: dict[str, int] = {}
    for preset in preset_names():
        found = {bone: index[joint] for bone, joint in TargetSkeleton.preset(preset).humanoid.bones.items() if joint in index}
        if set(REQUIRED_BONES) <= set(found) and len(found) > len(best):
            best = found
    return best


def _unity_name(vrm_name: str, vrm1: bool) -> str:
    name = vrm_name[0].upper() + vrm_name[1:]
    for side in ("Left", "Right"):
        rest = name.removeprefix(side)
        if vrm1 and rest != name and rest in _VRM1_THUMBS:
            return side + _VRM1_THUMBS[rest]
    return name


def rig_from_gltf(path: Path, map_path: Path | None = None) -> dict[str, Any]:
    """``start.target_skeleton`` for the avatar in ``path``; ``map_path``: a humanoid map
    file (bone -> node name) for a glTF without a VRM extension."""
    try:
        document = gltf_document(path)
        nodes = document["nodes"]
        names = [str(node.get("name") or f"node{index}") for index, node in enumerate(nodes)]
        if map_path is not None:
            by_name = json.loads(map_path.read_text())["bones"]
            bones = {bone: names.index(joint) for bone, joint in by_name.items()}
        else:
            bones = vrm_bones(document) or preset_named_bones(names)
    except (OSError, ValueError, KeyError, TypeError, IndexError) as error:
        raise CommandError(f"--target-skeleton {path}: not a glTF rig we can read ({error})") from None
    if "Hips" not in bones:
        raise CommandError(
            f"--target-skeleton {path}: no humanoid map (a VRM file has one; a glTF's bones named as a preset's rig, "
            f"{', '.join(preset_names())}, are found by their names; else give --target-map)"
        )
    parent_of = {child: index for index, node in enumerate(nodes) for child in node.get("children", ())}
    top = bones["Hips"]
    while top in parent_of:
        top = parent_of[top]
    joints = []
    stack = [top]
    while stack:  # the hips' root's subtree, parents first
        index = stack.pop()
        node = nodes[index]
        if "matrix" in node:
            raise CommandError(f"--target-skeleton {path}: node {names[index]!r} has a matrix; only TRS nodes are read")
        offset = [CENTIMETRES_PER_METRE * float(v) for v in node.get("translation", (0.0, 0.0, 0.0))]
        parent = None if index == top else names[parent_of[index]]
        joints.append({"name": names[index], "parent": parent, "offset": offset,
                       "rotation": [float(v) for v in node.get("rotation", (0.0, 0.0, 0.0, 1.0))]})  # fmt: skip
        stack.extend(reversed([c for c in node.get("children", ()) if _has_joint_below(c, nodes, set(bones.values()))]))
    return {"name": path.stem[:64], "bones": {bone: names[node] for bone, node in bones.items()}, "joints": joints}


def _has_joint_below(index: int, nodes: list[dict[str, Any]], humanoid: set[int]) -> bool:
    """Whether a node is a humanoid bone or above one. Nodes below none (meshes, hair and
    cloth bones, twist bones) are not sent: their engine keeps them at their rest pose
    relative to their parent, which is what the server would send for them."""
    if index in humanoid:
        return True
    return any(_has_joint_below(child, nodes, humanoid) for child in nodes[index].get("children", ()))
