"""A take's motion for the evaluation: the capture's, from the feature store's
denormalised features, or the exported model's, generated from the take's encoder
inputs as a session would serve it (keyframes interpolated as the server does, and
voice-paced and standing for a model exported with pacing and a stance:
models/speech/voice_pacing.py, models/motion/stance.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.keyframes import Keyframe, KeyframeInterpolator
from gesturestream.models.motion.rotations import matrix_to_6d, quat_to_axis_angle, quat_to_matrix
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.motion.stance import Stance
from gesturestream.models.speech.onnx_model import OnnxGestureModel

Array = NDArray[np.float64]


@dataclass
class Motion:
    translations: Array  # (F, J, 3)
    rotations: Array  # (F, J, 4)
    positions: Array  # (F, J, 3) global
    normalised: NDArray[np.float32] | None = None  # (F, D) model features, for the discriminators

    @property
    def axis_angle(self) -> Array:
        return quat_to_axis_angle(self.rotations)

    @property
    def sixd(self) -> Array:
        return matrix_to_6d(quat_to_matrix(self.rotations)).reshape(len(self.rotations), -1)


def _motion(model: OnnxGestureModel, translations: Array, rotations: Array) -> Motion:
    positions, _ = forward_kinematics(model.layout.skeleton.parents, translations, rotations)
    return Motion(translations, rotations, positions)


def from_features(model: OnnxGestureModel, features: NDArray[np.float32]) -> Motion:
    """Denormalised model features (F, D) -> Motion."""
    translations, rotations = model.layout.decode(features)
    return _motion(model, translations, rotations)


def generate(model: OnnxGestureModel, inputs: NDArray[np.float32], speaker: int | None, seed: int, frames: int) -> Motion:
    """The model on one take's encoder inputs; keyframes Slerp-interpolated to ``frames``."""
    keyframes = model.generate_keyframes(inputs, model.speaker_style(speaker, seed), seed=seed)
    denormalised = model.denormalise_motion(keyframes)
    translations, rotations = model.layout.decode(denormalised)
    joint = model.layout.translation_joint
    interpolator = KeyframeInterpolator(model.keyframe_interval)
    roots, rots = [], []
    for k in range(len(keyframes)):
        root, rot = interpolator.push(Keyframe(translations[k, joint], rotations[k]))
        roots.append(root)
        rots.append(rot)
    root, rot = interpolator.finish(frames)
    roots.append(root)
    rots.append(rot)
    all_roots, all_rots = np.concatenate(roots)[:frames], np.concatenate(rots)[:frames]
    if model.voice_pacing is not None:  # as a session serves it (models/speech/voice_pacing.py)
        all_rots = _paced(model, inputs, speaker, seed, all_rots)
    if model.stance is not None and model.leg_rig is not None:  # the same (models/motion/stance.py)
        all_roots, all_rots = Stance(model.stance, model.fps, speaker, seed).apply(model.leg_rig, all_roots, all_rots)
    full_translations = np.broadcast_to(translations[:1], (frames, *translations.shape[1:])).copy()
    full_translations[:, joint] = all_roots
    motion = _motion(model, full_translations, all_rots)
    motion.normalised = keyframes
    return motion


def _paced(model: OnnxGestureModel, inputs: NDArray[np.float32], speaker: int | None, seed: int, rotations: Array) -> Array:
    """The frames' rotations voice-paced from the take's own audio features (the encoder
    inputs' normalised log-energy column, denormalised), as a session paces them."""
    from gesturestream.models.speech.voice_pacing import VoicePacing

    assert model.voice_pacing is not None
    per, dim, energy_column = model.audio_frames_per_motion_frame, model.audio_dim, model.audio_config.n_mels
    audio = inputs[:, : per * dim].reshape(-1, dim) * model.audio_std + model.audio_mean
    pacing = VoicePacing(model.voice_pacing, model.layout.skeleton.names, model.fps, per)
    pacing.set_speaker(speaker, seed)
    # The last frames' look-ahead: the take's end padded with its last loudness.
    reach = model.voice_pacing.reach_frames + 1
    log_energy = np.concatenate([audio[:, energy_column], np.repeat(audio[-1:, energy_column], reach * per)])
    pacing.push_log_energy(log_energy)
    return pacing.pace(rotations)


def speed_per_frame(positions: Array, fps: float, joints: list[int] | None = None) -> Array:
    chosen = positions if joints is None else positions[:, joints]
    speed = np.linalg.norm(np.diff(chosen, axis=0), axis=-1).mean(axis=1) * fps
    return np.concatenate([speed[:1], speed])
