"""The stance layer (models/motion/stance.py): planted feet and weight shifts.

Driven with real capture (the bundled Bandai Namco clips' legs, scipy's rotations as
the reference for the synthetic step) and, through the pipeline, the bundled model."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR as CLIPS_DIR
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.motion.stance import LegRig, Stance, StanceConfig, WeightShift, plant_rows

pytestmark = pytest.mark.unit


def _clip(name="respond", seconds=20.0):
    """A clip played forward and back to ``seconds`` (its legs' motion, continuous)."""
    motion = read_bvh(CLIPS_DIR / f"{name}.bvh")
    skeleton = motion.skeleton
    translations, rotations = motion.local_translations(), motion.local_rotations()
    repeats = int(np.ceil(seconds * 30 / (2 * len(rotations))))
    translations = np.concatenate([translations, translations[::-1]] * repeats)[: round(seconds * 30)]
    rotations = np.concatenate([rotations, rotations[::-1]] * repeats)[: round(seconds * 30)]
    hips = skeleton.names.index("Hips")
    rig = LegRig.of(skeleton.names, skeleton.parents, hips, translations[0])
    return skeleton, hips, rig, translations, rotations


def _positions(skeleton, hips, translations, roots, rotations):
    moved = translations.copy()
    moved[:, hips] = roots
    return forward_kinematics(skeleton.parents, moved, rotations)


def _apply(rig, roots, rotations, chunks=None, speaker=0, seed=0):
    stance = Stance(StanceConfig(), 30.0, speaker, seed)
    sizes = chunks or [len(roots)]
    out, at = [], 0
    for size in sizes:
        out.append(stance.apply(rig, roots[at : at + size], rotations[at : at + size]))
        at += size
    return np.concatenate([r for r, _ in out]), np.concatenate([q for _, q in out])


def test_the_feet_stay_where_they_stood_the_legs_keep_their_length_and_the_hips_shift():
    skeleton, hips, rig, translations, rotations = _clip()
    roots, turned = _apply(rig, translations[:, hips], rotations)
    before, _ = forward_kinematics(skeleton.parents, translations, rotations)
    after, _ = _positions(skeleton, hips, translations, roots, turned)
    names = list(skeleton.names)
    for joint in ("Foot_L", "Foot_R", "Toes_L", "Toes_R"):
        at = after[:, names.index(joint)]
        assert np.abs(at - at[0]).max() < 1e-6, joint  # the capture's own feet move up to 3 cm (respond)
        assert np.linalg.norm(at[0] - before[0, names.index(joint)]) < 1e-6  # planted where the first frame stood
    for joint in ("LowerLeg_L", "Foot_L", "Toes_L", "LowerLeg_R", "Foot_R", "Toes_R"):
        child, parent = names.index(joint), skeleton.parents[names.index(joint)]
        length = np.linalg.norm(after[:, child] - after[:, parent], axis=-1)
        np.testing.assert_allclose(length, np.linalg.norm(translations[0, child]), atol=1e-9)
    moved = after[:, names.index("Hips")] - before[:, names.index("Hips")]
    assert np.abs(moved[:, 1]).max() < 1.5  # sideways; down a little where a straight leg cannot reach
    assert np.sqrt(moved[:, [0, 2]].var(axis=0).sum()) > 1.5  # the shifts, several cm
    # Arms, head and fingers turn as captured (only the spine leans and the legs are solved).
    kept = [j for j, n in enumerate(names) if not n.startswith(("UpperLeg", "LowerLeg", "Foot", "Spine"))]
    np.testing.assert_allclose(turned[:, kept], rotations[:, kept], atol=1e-12)


def test_the_shifts_scale_with_the_sessions_gain():
    _, hips, rig, translations, rotations = _clip()
    stance = Stance(StanceConfig(), 30.0, 0, 0)
    roots, _ = stance.apply(rig, translations[:, hips], rotations, gain=0.0)
    still = _apply(rig, translations[:, hips], rotations)[0] - translations[:, hips]
    assert np.abs(roots - translations[:, hips]).max() < 1.0  # only the capture's own reach (the drop)
    assert np.abs(still).max() > 3.0  # at gain 1 the hips travel several cm
    halved = Stance(StanceConfig(), 30.0, 0, 0).row(600, 0.5).offsets_cm
    np.testing.assert_allclose(halved, 0.5 * Stance(StanceConfig(), 30.0, 0, 0).row(600).offsets_cm)


def test_the_head_moves_half_the_hips_shift():
    skeleton, hips, rig, translations, rotations = _clip()
    still = np.broadcast_to(rotations[:1], rotations.shape).copy()  # no motion of its own: the shift alone
    roots, turned = _apply(rig, np.broadcast_to(translations[:1, hips], (len(still), 3)).copy(), still)
    before, _ = forward_kinematics(skeleton.parents, translations[:1].repeat(len(still), 0), still)
    after, _ = _positions(skeleton, hips, translations[:1].repeat(len(still), 0), roots, turned)
    head, hip = skeleton.names.index("Head"), skeleton.names.index("Hips")
    hips_moved = np.linalg.norm((after[:, hip] - before[:, hip])[:, [0, 2]], axis=-1)
    head_moved = np.linalg.norm((after[:, head] - before[:, head])[:, [0, 2]], axis=-1)
    far = hips_moved > 1.0
    assert far.any()
    np.testing.assert_allclose(head_moved[far] / hips_moved[far], 0.5, atol=0.01)


def test_any_chunking_and_any_batch_give_the_same_frames():
    _skeleton, hips, rig, translations, rotations = _clip("guide")
    whole = _apply(rig, translations[:, hips], rotations)
    rng = np.random.default_rng(3)
    sizes, left = [], len(rotations)
    while left:
        sizes.append(min(left, int(rng.integers(1, 14))))
        left -= sizes[-1]
    pieces = _apply(rig, translations[:, hips], rotations, sizes)
    np.testing.assert_array_equal(whole[0], pieces[0])
    np.testing.assert_array_equal(whole[1], pieces[1])
    # Three sessions in one call: each row's frames are those it gets alone.
    config = StanceConfig()
    stances = [Stance(config, 30.0, speaker, 0) for speaker in (0, 1, 2)]
    spans = [(0, 40), (10, 17), (5, 90)]
    batch = plant_rows(
        rig, config, [s.row(b - a) for s, (a, b) in zip(stances, spans, strict=True)],
        [translations[a:b, hips] for a, b in spans], [rotations[a:b] for a, b in spans],
    )  # fmt: skip
    for speaker, (a, b), (roots, turned, _) in zip((0, 1, 2), spans, batch, strict=True):
        alone = Stance(config, 30.0, speaker, 0).apply(rig, translations[a:b, hips], rotations[a:b])
        np.testing.assert_array_equal(roots, alone[0])
        np.testing.assert_array_equal(turned, alone[1])


def test_a_step_the_generator_takes_is_followed_and_the_foot_plants_where_it_lands():
    """The capture made to step: the left knee bends 50 deg and back (the heel lifts ~20
    cm) over frames 40-55 while the thigh swings 7 deg outward and stays there (the foot
    lands ~9 cm out). The layer lets the foot go, follows it, and plants it at the
    landing, on the floor."""
    skeleton, hips, rig, translations, rotations = _clip()
    names = list(skeleton.names)
    upper, lower = names.index("UpperLeg_L"), names.index("LowerLeg_L")
    _, world = forward_kinematics(skeleton.parents, translations, rotations)
    frames = np.arange(len(rotations))
    phase = np.clip((frames - 40) / 15, 0.0, 1.0)
    # In world axes (the capture faces +z, its left is +x): the knee bends about x, the
    # thigh swings out about z; each turned into its joint's local rotation.
    bend = Rotation.from_rotvec(np.sin(np.pi * phase)[:, None] * np.radians(50) * [1.0, 0, 0])
    outward = Rotation.from_rotvec(phase[:, None] * np.radians(7) * [0, 0, 1.0])
    hips_world, thigh_world = Rotation.from_quat(world[:, names.index("Hips")]), Rotation.from_quat(world[:, upper])
    stepped = rotations.copy()
    stepped[:, upper] = (hips_world.inv() * outward * hips_world * Rotation.from_quat(rotations[:, upper])).as_quat()
    stepped[:, lower] = (thigh_world.inv() * bend * thigh_world * Rotation.from_quat(rotations[:, lower])).as_quat()
    generated, _ = forward_kinematics(skeleton.parents, translations, stepped)
    roots, turned = _apply(rig, translations[:, hips], stepped)
    after, _ = _positions(skeleton, hips, translations, roots, turned)
    foot = names.index("Foot_L")
    landed = generated[-1, foot]
    assert np.linalg.norm((landed - generated[0, foot])[[0, 2]]) > 8  # the generator stepped
    assert after[:, foot, 1].max() - after[0, foot, 1] > 4  # the foot lifted with it
    end = after[90:, foot]
    assert np.abs(end - end[0]).max() < 1e-6  # planted again, and still
    assert np.linalg.norm((end[0] - landed)[[0, 2]]) < 6  # where it landed (the shift moves it a little)
    assert abs(end[0, 1] - after[0, foot, 1]) < 1e-6  # on the floor it stood on
    # No pops: the foot never moves faster than the generator's own swing (+1 cm a frame).
    step_cm = np.linalg.norm(np.diff(after[:, foot], axis=0), axis=-1)
    assert step_cm.max() < np.linalg.norm(np.diff(generated[:, foot], axis=0), axis=-1).max() + 1.0
    right = after[:, names.index("Foot_R")]
    assert np.abs(right - right[0]).max() < 1e-6  # the other foot stood throughout


def test_speakers_shift_their_own_way_and_seeds_move_the_moments():
    config = StanceConfig()
    offsets = {
        (speaker, seed): WeightShift(config, 30.0, speaker, seed).offsets_cm(0, 1800) for speaker in range(8) for seed in range(2)
    }
    distances = [np.abs(offsets[s, 0]).max() for s in range(8)]
    assert len({round(d, 3) for d in distances}) == 8
    assert all(config.shift_cm[0] * 0.6 <= d <= config.shift_cm[1] for d in distances)
    assert all(1.0 < np.std(o) < config.shift_cm[1] for o in offsets.values())
    for speaker in range(8):
        assert abs(np.corrcoef(offsets[speaker, 0], offsets[speaker, 1])[0, 1]) < 0.9
    # A function of the frame: asked in pieces, the same offsets.
    shift = WeightShift(config, 30.0, 3, 1)
    pieces = np.concatenate([shift.offsets_cm(a, 100) for a in range(0, 1800, 100)])
    np.testing.assert_array_equal(pieces, offsets[3, 1])
    assert np.abs(np.diff(offsets[3, 1])).max() < 1.0  # cm a frame: a transfer over 0.9 s, not a jump


@pytest.mark.parametrize("options", [dict(shift_cm=(3.0, 1.0)), dict(hold_s=(0.0, 1.0)), dict(shift_s=0), dict(blend_frames=0)])
def test_a_config_out_of_range_is_refused(options):
    with pytest.raises(ValueError, match="stance"):
        StanceConfig(**options)


def test_the_config_survives_the_metadata_and_a_skeleton_without_legs_is_refused():
    config = StanceConfig(shift_cm=(1.0, 2.0), blend_frames=4)
    assert StanceConfig.from_dict(config.to_dict()) == config
    names, parents = ("Hips", "Spine", "Head"), (-1, 0, 1)
    with pytest.raises(ValueError, match="no"):
        LegRig.of(names, parents, 0, np.zeros((3, 3)))
