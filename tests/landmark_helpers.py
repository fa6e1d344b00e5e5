"""MediaPipe-layout pose landmarks made from a skeleton's own motion (forward kinematics):
each landmark is a joint of the skeleton or a point carried by a bone (ears, eyes, nose
on the head; index and pinky on the hand; heel and foot index on the foot), in
MediaPipe's world axes (metres, origin between the hips, x to the image's right, y down,
z away from the camera, the person facing the camera)."""

from __future__ import annotations

import numpy as np

from gesturestream.models.motion.humanoid import Retarget
from gesturestream.models.motion.rotations import quat_to_matrix
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.pose.retarget import LANDMARKS, L

# Points on a bone, in the bone's T-pose frame: (left, up, forward) cm from its joint.
_ON_HEAD = {
    "nose": (0, 3, 11), "left_eye": (3.2, 6, 8), "right_eye": (-3.2, 6, 8), "left_eye_inner": (1.5, 6, 9),
    "right_eye_inner": (-1.5, 6, 9), "left_eye_outer": (4.5, 6, 7.5), "right_eye_outer": (-4.5, 6, 7.5),
    "left_ear": (7.5, 5, 0), "right_ear": (-7.5, 5, 0), "mouth_left": (2.5, -1, 9.5), "mouth_right": (-2.5, -1, 9.5),
}  # fmt: skip


def synthetic_landmarks(retarget: Retarget, translations: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """(F, 33, 3) landmarks for frames (F, J, 3) and (F, J, 4) of ``retarget``'s skeleton."""
    skeleton = retarget.skeleton
    positions, world = forward_kinematics(skeleton.parents, translations, rotations)
    turns = quat_to_matrix(world) @ np.swapaxes(retarget.tpose_world, -1, -2)  # (F, J, 3, 3)
    basis = retarget.basis  # authored columns: left, up, forward
    bones = retarget.map.bones
    joint = {name: skeleton.names.index(bones[name]) for name in retarget.bones}
    out = np.zeros((len(positions), len(LANDMARKS), 3))

    def carried(bone: str, offset_cm) -> np.ndarray:
        j = joint[bone]
        return positions[:, j] + (turns[:, j] @ (basis @ np.asarray(offset_cm, dtype=np.float64)))

    for name, offset in _ON_HEAD.items():
        out[:, L[name]] = carried("Head", offset)
    for side, s in (("Left", "left"), ("Right", "right")):
        out[:, L[f"{s}_shoulder"]] = positions[:, joint[f"{side}UpperArm"]]
        out[:, L[f"{s}_elbow"]] = positions[:, joint[f"{side}LowerArm"]]
        out[:, L[f"{s}_wrist"]] = positions[:, joint[f"{side}Hand"]]
        outward = 1.0 if side == "Left" else -1.0  # the hand points along the arm, out to its side
        out[:, L[f"{s}_index"]] = carried(f"{side}Hand", (outward * 8, 0, 2.5))
        out[:, L[f"{s}_pinky"]] = carried(f"{side}Hand", (outward * 7, 0, -2.5))
        out[:, L[f"{s}_thumb"]] = carried(f"{side}Hand", (outward * 4, -1, 4))
        out[:, L[f"{s}_hip"]] = positions[:, joint[f"{side}UpperLeg"]]
        out[:, L[f"{s}_knee"]] = positions[:, joint[f"{side}LowerLeg"]]
        out[:, L[f"{s}_ankle"]] = positions[:, joint[f"{side}Foot"]]
        out[:, L[f"{s}_heel"]] = carried(f"{side}Foot", (0, -7, -5))
        toes = f"{side}Toes"
        tip = positions[:, joint[toes]] if toes in joint else carried(f"{side}Foot", (0, -8, 14))
        out[:, L[f"{s}_foot_index"]] = tip
    hips = (out[:, L["left_hip"]] + out[:, L["right_hip"]]) / 2
    character = (out - hips[:, None]) @ basis  # authored -> (left, up, forward), cm
    return np.stack([character[..., 0], -character[..., 1], -character[..., 2]], axis=-1) / retarget.map.units_per_metre
