"""Pose landmarks (MediaPipe's 33, world coordinates in metres) onto a served skeleton:
the thesis's video path (section 3.3, figure 3.14), on the humanoid T-pose of
models/motion/humanoid.py.

Landmark axes (MediaPipe's world landmarks): origin between the hips, x to the image's
right, y down, z away from the camera. A person facing a camera that is not mirrored has
its left on the image's right, so the character axes are left = +x, up = -y, forward =
-z (a selfie view is turned into that first: ``mirror_landmarks``).

Each humanoid bone gets ``U_b``, its turn away from the T-pose (authored axes, as in
models/motion/humanoid.py):

- hips: the thesis's equations 3.3-3.10: X = left hip - right hip, Y = mid-shoulders -
  mid-hips, Z = X x Y, re-orthogonalised; the chest the same from the shoulders' line,
  the spine halfway between; the head from its ears' line and its eyes (forward);
- arms and legs: the smallest swing of the bone's T-pose direction, carried by its
  parent's turn, onto the landmarks' direction; twist from the elbow's or knee's bend
  plane for the upper arm and thigh (the rest pose's hinge axis onto the observed one,
  fully from 20 degrees of bend, none when straight), from the hand's index-pinky line
  for the forearm (pronation happens there, not in the wrist); the shin's from the thigh;
- hands: the swing onto wrist -> middle of index and pinky, twist from the index-pinky
  line; feet: the swing onto ankle -> foot index (the skeleton's ankle -> toes);
- bones with no landmark (shoulders, toes, fingers, jaw) keep their rest pose relative
  to their parent; the neck is halfway between the chest and the head.

A bone whose landmarks are not visible (visibility < ``min_visibility``) keeps its last
good turn relative to its parent, gliding to the rest pose's over ``lost_glide_s``:
never a jump. Every skeleton joint then gets the world rotation ``U_owner Q_j`` (its
nearest mapped ancestor's turn times its own T-pose rotation), and local rotations follow.
World landmarks carry no global position (they are centred between the hips): the hips
stand at their rest place, moved by a ``root_offset_m`` the caller estimates from the
picture (tools/commands/track.RootEstimator: the thesis's mid-hips of equation 3.3, in pixels,
scaled to metres).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gesturestream.models.motion.humanoid import Retarget, rotation_between
from gesturestream.models.motion.rotations import FloatArray, matrix_to_quat
from gesturestream.models.pose.filters import PoseFilter, PoseFilterSettings

LANDMARKS = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye", "right_eye_outer",
    "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder", "right_shoulder", "left_elbow",
    "right_elbow", "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index", "right_index",
    "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip
L = {name: index for index, name in enumerate(LANDMARKS)}

# limb bone -> (landmark at its joint, landmark at its child)
_LIMBS = {
    f"{Side}{bone}": (f"{side}_{a}", f"{side}_{b}")
    for Side, side in (("Left", "left"), ("Right", "right"))
    for bone, a, b in (("UpperArm", "shoulder", "elbow"), ("LowerArm", "elbow", "wrist"), ("UpperLeg", "hip", "knee"),
                       ("LowerLeg", "knee", "ankle"))
}  # fmt: skip


@dataclass
class TrackingSettings:
    min_visibility: float = 0.5
    lost_glide_s: float = 0.5  # a lost bone glides to its rest pose over about this long


def _frame(primary: FloatArray, secondary: FloatArray) -> FloatArray:
    """An orthonormal frame (3 x 3, columns) with its first axis along ``primary`` and its
    second in the plane of ``primary`` and ``secondary``."""
    a = primary / np.linalg.norm(primary)
    b = secondary - a * (a @ secondary)
    b /= np.linalg.norm(b)
    return np.stack([a, b, np.cross(a, b)], axis=1)


def _trunk_frame(left: FloatArray, up: FloatArray) -> FloatArray:
    """The thesis's trunk frame: X = left, Y = up (kept), X re-orthogonalised, Z = X x Y."""
    frame = _frame(up, left)[:, [1, 0, 2]]  # columns: left', up, left' x up
    frame[:, 2] = np.cross(frame[:, 0], frame[:, 1])
    return frame


def mirror_landmarks(points: FloatArray, visibility: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A selfie view's landmarks as the unmirrored view's: x flipped, left and right swapped."""
    swap = [L[n.replace("left_", "right_")] if n.startswith("left_") else L[n.replace("right_", "left_")]
            if n.startswith("right_") else L[n] for n in LANDMARKS]  # fmt: skip
    flipped = points * np.array([-1.0, 1.0, 1.0])
    return flipped[swap], visibility[swap]


def _slerp_matrix(a: FloatArray, b: FloatArray, t: float) -> FloatArray:
    """Rotation a -> b, a fraction t of the way (3 x 3)."""
    relative = a.T @ b
    angle = np.arccos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0))
    if angle < 1e-9:
        return b.copy()
    axis = np.array([relative[2, 1] - relative[1, 2], relative[0, 2] - relative[2, 0], relative[1, 0] - relative[0, 1]])
    axis /= np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    turned = np.eye(3) + np.sin(t * angle) * k + (1.0 - np.cos(t * angle)) * k @ k
    return a @ turned


class LandmarkRetarget:
    """One tracked person onto one skeleton; keeps what a lost bone needs."""

    def __init__(self, retarget: Retarget, settings: TrackingSettings | None = None) -> None:
        self.retarget = retarget
        self.settings = settings or TrackingSettings()
        skeleton = retarget.skeleton
        bones = retarget.bones
        self._bone_of_joint = self._owners()
        # T-pose bone directions (authored axes) from each mapped bone to its chain child.
        t = retarget.tpose_positions
        index = skeleton.names.index
        joint = {name: index(retarget.map.bones[name]) for name in bones}
        self._joint = joint
        self._tdir = {}
        for bone, child in (("LeftUpperArm", "LeftLowerArm"), ("LeftLowerArm", "LeftHand"), ("RightUpperArm", "RightLowerArm"),
                            ("RightLowerArm", "RightHand"), ("LeftUpperLeg", "LeftLowerLeg"), ("LeftLowerLeg", "LeftFoot"),
                            ("RightUpperLeg", "RightLowerLeg"), ("RightLowerLeg", "RightFoot")):  # fmt: skip
            self._tdir[bone] = t[joint[child]] - t[joint[bone]]
        for side in ("Left", "Right"):
            self._tdir[f"{side}Hand"] = self._tdir[f"{side}LowerArm"]
            toes = f"{side}Toes"
            # ankle -> toe tip: the skeleton's toes joint, else forward and 30 degrees down
            tip = t[joint[toes]] - t[joint[f"{side}Foot"]] if toes in joint else retarget.basis @ np.array([0.0, -0.5, 0.866])
            self._tdir[f"{side}Foot"] = tip
        # Elbow and knee hinge axes, in each upper bone's T-pose frame, from the rest pose
        # (its elbows and knees are a little bent): they give the upper bones their twist.
        rest_p, rest_turn_all = retarget.rest_positions, retarget.rest_world @ np.swapaxes(retarget.tpose_world, -1, -2)
        self._hinge: dict[str, FloatArray] = {}
        chains = [(f"{side}Upper{limb}", f"{side}Lower{limb}", f"{side}{end}")
                  for side in ("Left", "Right") for limb, end in (("Arm", "Hand"), ("Leg", "Foot"))]  # fmt: skip
        for upper, lower, end in chains:
            a, b, c = joint[upper], joint[lower], joint[end]
            hinge = np.cross(rest_p[b] - rest_p[a], rest_p[c] - rest_p[b])
            if np.linalg.norm(hinge) > 1e-6 * np.linalg.norm(rest_p[b] - rest_p[a]) * np.linalg.norm(rest_p[c] - rest_p[b]):
                self._hinge[upper] = rest_turn_all[a].T @ (hinge / np.linalg.norm(hinge))

        # The trunk frames the same landmarks' joints make standing (the T-pose keeps the
        # rest's trunk; a skeleton whose shoulders sit forward of its hips has them tilted):
        # the trunk's turns are measured from them.
        def at(bone: str) -> FloatArray:
            return retarget.rest_positions[joint[bone]]

        up = (at("LeftUpperArm") + at("RightUpperArm")) / 2 - (at("LeftUpperLeg") + at("RightUpperLeg")) / 2
        self._hips_tpose = _trunk_frame(at("LeftUpperLeg") - at("RightUpperLeg"), up)
        self._chest_tpose = _trunk_frame(at("LeftUpperArm") - at("RightUpperArm"), up)
        # the rest pose's turn of each bone relative to its parent's: where a lost bone glides
        rest_turn = retarget.rest_world[retarget.joints] @ retarget.tpose_inverse
        self._rest_relative = {
            name: (rest_turn[retarget.parent_index[b]].T if retarget.parent_index[b] >= 0 else np.eye(3)) @ rest_turn[b]
            for b, name in enumerate(bones)
        }
        self._last_relative: dict[str, FloatArray] = {}

    def _owners(self) -> list[int]:
        """For each skeleton joint, the index (in ``retarget.bones``) of its nearest
        mapped ancestor-or-self, or -1 above the hips."""
        retarget = self.retarget
        mapped = {int(j): b for b, j in enumerate(retarget.joints)}
        owners: list[int] = []
        for joint, parent in enumerate(retarget.skeleton.parents):
            owners.append(mapped.get(joint, owners[parent] if parent >= 0 else -1))
        return owners

    def _character_points(self, landmarks: FloatArray) -> FloatArray:
        """Landmarks (33, 3) in MediaPipe's world axes -> the skeleton's authored axes, cm."""
        left_up_forward = np.stack([landmarks[:, 0], -landmarks[:, 1], -landmarks[:, 2]], axis=1)
        return left_up_forward @ self.retarget.basis.T * self.retarget.map.units_per_metre

    def turns(self, landmarks: FloatArray, visibility: FloatArray, dt_s: float) -> dict[str, FloatArray]:
        """Each humanoid bone's turn from the T-pose, ``U_b`` (3 x 3, authored axes)."""
        p = self._character_points(np.asarray(landmarks, dtype=np.float64))
        seen = np.asarray(visibility) >= self.settings.min_visibility
        basis = self.retarget.basis  # the T-pose frame of the trunk: left, up, forward
        turns: dict[str, FloatArray] = {}

        def mid(a: str, b: str) -> FloatArray:
            return (p[L[a]] + p[L[b]]) / 2

        def trunk(left: FloatArray, up: FloatArray, tpose_frame: FloatArray) -> FloatArray:
            return _trunk_frame(left, up) @ tpose_frame.T

        def visible(*names: str) -> bool:
            return bool(all(seen[L[n]] for n in names))

        up = mid("left_shoulder", "right_shoulder") - mid("left_hip", "right_hip")
        self._set(turns, "Hips", visible("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
                  lambda: trunk(p[L["left_hip"]] - p[L["right_hip"]], up, self._hips_tpose), None, dt_s)  # fmt: skip
        self._set(turns, "Chest", visible("left_hip", "right_hip", "left_shoulder", "right_shoulder"),
                  lambda: trunk(p[L["left_shoulder"]] - p[L["right_shoulder"]], up, self._chest_tpose), "Hips", dt_s)  # fmt: skip
        if "Chest" in turns and "Spine" in self._joint:
            turns["Spine"] = _slerp_matrix(turns["Hips"], turns["Chest"], 0.5)
        for name in ("UpperChest", "Neck"):
            if name in self._joint:
                turns[name] = turns["Chest"] @ self._rest_relative[name]

        def head() -> FloatArray:
            left = p[L["left_ear"]] - p[L["right_ear"]]
            forward = mid("left_eye", "right_eye") - mid("left_ear", "right_ear")  # eyes and ears are about level
            frame = _frame(left, forward)  # left, forward', left x forward' (= down)
            return np.stack([frame[:, 0], -frame[:, 2], frame[:, 1]], axis=1) @ basis.T

        self._set(
            turns,
            "Head",
            visible("left_ear", "right_ear", "left_eye", "right_eye"),
            head,
            "Neck" if "Neck" in self._joint else "Chest",
            dt_s,
        )
        if "Neck" in self._joint and "Head" in turns:
            turns["Neck"] = _slerp_matrix(turns["Chest"], turns["Head"], 0.5)
        for side, s in (("Left", "left"), ("Right", "right")):
            self._side_turns(turns, p, visible, side, s, dt_s)
        return turns

    def _side_turns(
        self,
        turns: dict[str, FloatArray],
        p: FloatArray,
        visible: Callable[..., bool],
        side: str,
        s: str,
        dt_s: float,
    ) -> None:
        """One side's clavicle, arm, hand, leg and foot (``side`` "Left", ``s`` "left")."""
        basis = self.retarget.basis
        shoulder = f"{side}Shoulder"
        if shoulder in self._joint:
            turns[shoulder] = turns["Chest"] @ self._rest_relative[shoulder]  # the clavicle as it stands
        arm_parent = shoulder if shoulder in self._joint else "Chest"
        upper_arm, forearm = p[L[f"{s}_elbow"]] - p[L[f"{s}_shoulder"]], p[L[f"{s}_wrist"]] - p[L[f"{s}_elbow"]]
        thigh, shin = p[L[f"{s}_knee"]] - p[L[f"{s}_hip"]], p[L[f"{s}_ankle"]] - p[L[f"{s}_knee"]]
        across = p[L[f"{s}_index"]] - p[L[f"{s}_pinky"]]
        hand_seen = float(visible(f"{s}_index", f"{s}_pinky"))
        twists = {
            f"{side}UpperArm": self._hinge_twist(f"{side}UpperArm", upper_arm, forearm),
            # the forearm carries the hand's roll (a wrist hardly twists): palm down in the T-pose
            f"{side}LowerArm": lambda across=across, w=hand_seen: (basis[:, 2], across, w),
            f"{side}UpperLeg": self._hinge_twist(f"{side}UpperLeg", thigh, shin),
            f"{side}LowerLeg": None,  # a knee is a hinge: the shin twists with the thigh
        }
        for bone, parent in ((f"{side}UpperArm", arm_parent), (f"{side}LowerArm", f"{side}UpperArm"),
                             (f"{side}UpperLeg", "Hips"), (f"{side}LowerLeg", f"{side}UpperLeg")):  # fmt: skip
            a, b = _LIMBS[bone]
            limb = self._limb(turns, parent, bone, p[L[b]] - p[L[a]], twists[bone])
            self._set(turns, bone, visible(a, b), limb, parent, dt_s)

        def hand() -> FloatArray:
            fingers = (p[L[f"{s}_index"]] + p[L[f"{s}_pinky"]]) / 2 - p[L[f"{s}_wrist"]]
            parent_turn = turns[f"{side}LowerArm"]
            t_primary = parent_turn @ self._tdir[f"{side}Hand"]
            t_across = parent_turn @ basis[:, 2]  # T-pose palm down: index forward of pinky
            return _frame(fingers, across) @ _frame(t_primary, t_across).T @ parent_turn

        self._set(turns, f"{side}Hand", visible(f"{s}_wrist", f"{s}_index", f"{s}_pinky"), hand, f"{side}LowerArm", dt_s)
        self._set(turns, f"{side}Foot", visible(f"{s}_ankle", f"{s}_foot_index"),
                  self._limb(turns, f"{side}LowerLeg", f"{side}Foot", p[L[f"{s}_foot_index"]] - p[L[f"{s}_ankle"]]),
                  f"{side}LowerLeg", dt_s)  # fmt: skip
        if f"{side}Toes" in self._joint:
            turns[f"{side}Toes"] = turns[f"{side}Foot"] @ self._rest_relative[f"{side}Toes"]

    def _limb(self, turns: dict[str, FloatArray], parent: str, bone: str, observed: FloatArray, twist=None):  # type: ignore[no-untyped-def]
        """The bone's turn: swung from its parent's onto ``observed``; ``twist`` (a T-pose
        reference axis and its observed direction, with a weight 0..1) turns it about
        itself too where the landmarks show it (a bent elbow or knee, the hand, the foot)."""

        def turn() -> FloatArray:
            carried = turns[parent] @ self._tdir[bone]
            swung = rotation_between(carried, observed) @ turns[parent]
            if twist is None:
                return swung
            reference, seen, weight = twist()
            if weight <= 0.0:
                return swung
            aligned = _frame(observed, seen) @ _frame(self._tdir[bone], reference).T
            return _slerp_matrix(swung, aligned, min(weight, 1.0))

        return turn

    def _hinge_twist(self, bone: str, upper: FloatArray, lower: FloatArray):  # type: ignore[no-untyped-def]
        """The elbow's or knee's bend plane: full weight from 20 degrees of bend, none when straight."""

        def twist() -> tuple[FloatArray, FloatArray, float]:
            if bone not in self._hinge:
                return np.zeros(3), np.zeros(3), 0.0
            axis = np.cross(upper, lower)
            sine = np.linalg.norm(axis) / (np.linalg.norm(upper) * np.linalg.norm(lower))
            return self._hinge[bone], axis, float(np.clip((sine - np.sin(np.radians(5))) / np.sin(np.radians(15)), 0.0, 1.0))

        return twist

    def _set(self, turns: dict[str, FloatArray], bone: str, visible: bool, make, parent: str | None, dt_s: float) -> None:  # type: ignore[no-untyped-def]
        if bone not in self._joint:
            return
        parent_turn = turns[parent] if parent is not None else np.eye(3)
        if visible:
            with np.errstate(invalid="ignore", divide="ignore"):
                turn = make()
            # Landmarks on top of each other (or on one line) define no direction: unseen.
            if np.isfinite(turn).all() and abs(np.linalg.det(turn) - 1.0) < 1e-6:
                self._last_relative[bone] = parent_turn.T @ turn
                turns[bone] = turn
                return
        rest = self._rest_relative[bone]
        last = self._last_relative.get(bone, rest)
        glide = 1.0 - np.exp(-dt_s / max(self.settings.lost_glide_s, 1e-6))
        relative = _slerp_matrix(last, rest, glide)
        self._last_relative[bone] = relative
        turns[bone] = parent_turn @ relative

    def pose(
        self, landmarks: FloatArray, visibility: FloatArray, dt_s: float, root_offset_m: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """The skeleton's local translations (J, 3) and rotations (J, 4) for one frame.
        ``root_offset_m``: how far the body has moved since tracking began (metres,
        MediaPipe's axes); the hips move by it from their rest place."""
        turns = self.turns(landmarks, visibility, dt_s)
        retarget = self.retarget
        for bone, parent_bone in zip(retarget.bones, retarget.parent_bone, strict=True):
            if bone not in turns:  # no landmark of its own (fingers, jaw, eyes): held as it stands
                turns[bone] = (turns[parent_bone] if parent_bone is not None else np.eye(3)) @ self._rest_relative[bone]
        skeleton = retarget.skeleton
        world = retarget.tpose_world.copy()
        for joint, owner in enumerate(self._bone_of_joint):
            if owner >= 0:
                world[joint] = turns[retarget.bones[owner]] @ retarget.tpose_world[joint]
        local = world.copy()
        for joint, parent in enumerate(skeleton.parents):
            if parent >= 0:
                local[joint] = world[parent].T @ world[joint]
        translations = skeleton.offsets.copy()
        if root_offset_m is not None:
            hips = self._joint["Hips"]
            moved = self._character_points(np.asarray(root_offset_m, dtype=np.float64)[None])[0]
            parent = skeleton.parents[hips]
            translations[hips] += world[parent].T @ moved if parent >= 0 else moved
        return translations, matrix_to_quat(local)


MAX_STEP_S = 0.5  # a longer gap between two frames (a dropped detection, a paused video) is filtered as this one


class PoseSolver:
    """One person's landmarks, frame after frame, to filtered local transforms: the
    retarget above, then the 1-euro filter of models/pose/filters.py on the rotations
    and the hips' place. The one solver of pose sessions (server/sources/pose.py) and
    of ``gesturestream track`` without a server; per-person state, so one per stream."""

    def __init__(self, retarget: Retarget, first_step_s: float, filter_settings: PoseFilterSettings | None = None) -> None:
        """``first_step_s``: the step the first frame is filtered with (a frame of the
        video or of the session's nominal rate)."""
        self.retarget = LandmarkRetarget(retarget)
        self._filter = PoseFilter(filter_settings)
        self._hips = int(retarget.joints[0])
        self._first_step_s = first_step_s
        self._last_time_s: float | None = None

    @property
    def last_time_s(self) -> float | None:
        """The time of the last frame solved (None before the first)."""
        return self._last_time_s

    def solve(
        self, landmarks: FloatArray, visibility: FloatArray, time_s: float, root_offset_m: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Local translations (J, 3) and rotations (J, 4) at ``time_s`` (seconds, the
        video's clock): the step since the last frame, kept within 1 ms .. ``MAX_STEP_S``
        (a repeated or a long-missing time would blow the filter up or freeze it)."""
        step_s = self._first_step_s if self._last_time_s is None else time_s - self._last_time_s
        step_s = min(max(step_s, 1e-3), MAX_STEP_S)
        self._last_time_s = time_s
        translations, rotations = self.retarget.pose(landmarks, visibility, step_s, root_offset_m)
        rotations, translations[self._hips] = self._filter(rotations, translations[self._hips], step_s)
        return translations, rotations
