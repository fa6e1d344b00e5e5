"""The VMC output: the humanoid retarget (models/motion/humanoid.py) against the skeleton's own
forward kinematics, and the bundles a real server sends over a real UDP socket, parsed
by python-osc and by an independent VMC receiver (vmcp's event model on osc4py3's OSC
parser)."""

import asyncio
import socket

import numpy as np
import pytest
from osc4py3.oscbuildparse import OSCBundle, OSCMessage, decode_packet
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation
from vmcp.events import (
    BlendShapeApplyEvent,
    BlendShapeEvent,
    BoneTransformEvent,
    RelativeTimeEvent,
    RootTransformEvent,
    StateEvent,
)

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.humanoid import HUMAN_BONE_NAMES, MAP_DIR, HumanoidMap, Retarget, humanoid_positions, map_for
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.protocol import client as messages
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.sinks.vmc import VmcSettings
from gesturestream.tools.client.run import SessionRefused, run_session
from tests.conftest import GENEA_SKELETON, scaled

VMC_EVENTS = {
    event.ADDRESS_PATTERN: event
    for event in (StateEvent, RelativeTimeEvent, RootTransformEvent, BoneTransformEvent, BlendShapeEvent, BlendShapeApplyEvent)
}


@pytest.fixture(scope="module")
def genea():
    skeleton = read_bvh(GENEA_SKELETON).skeleton
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (skeleton.joint_count, 1))
    return Retarget(skeleton, HumanoidMap.load(MAP_DIR / "genea-2022.json"), skeleton.offsets, identity)


def _world_rotations(retarget, rotations):
    """Each bone's world rotation (F, B, 3, 3) from local ones, as a receiver composes them."""
    local = Rotation.from_quat(rotations.reshape(-1, 4)).as_matrix().reshape(*rotations.shape[:-1], 3, 3)
    world = np.empty_like(local)
    for bone, parent in enumerate(retarget.parent_index):
        world[:, bone] = local[:, bone] if parent < 0 else world[:, parent] @ local[:, bone]
    return world


# ------------------------------------------------------------------ the retarget


@pytest.mark.unit
def test_bundled_clips_through_the_map_and_back_keep_every_mapped_joint_within_a_centimetre(library, bandai):
    for name, clip in library.clips.items():
        hips, rotations = bandai.poses(clip.translations, clip.rotations)
        assert np.allclose(np.linalg.norm(rotations, axis=-1), 1.0)
        shown = humanoid_positions(bandai, hips, rotations)
        positions, _ = forward_kinematics(library.skeleton.parents, clip.translations, clip.rotations)
        ours = positions[:, bandai.joints] @ bandai.to_unity.T / 100.0  # cm -> m, Unity axes
        error_cm = 100 * np.linalg.norm(shown - ours, axis=-1)
        assert error_cm.max() < 1.0, (name, error_cm.max())


@pytest.mark.unit
def test_the_rest_pose_stands_upright_facing_plus_z_left_hand_on_the_left(library, bandai):
    hips, rotations = bandai.poses(library.rest_translations[None], library.rest_rotations[None])
    shown = humanoid_positions(bandai, hips, rotations)[0]
    at = {name: shown[index] for index, name in enumerate(bandai.bones)}
    assert at["Head"][1] > at["Neck"][1] > at["Chest"][1] > at["Hips"][1] > at["LeftFoot"][1] + 0.6
    # Unity is left-handed: facing +Z, the character's left is -X.
    assert at["LeftHand"][0] < -0.1 and at["RightHand"][0] > 0.1
    assert at["LeftToes"][2] > at["LeftFoot"][2] + 0.05  # toes forward (+Z)
    # Standing arms down: the hands hang below the shoulders.
    assert at["LeftHand"][1] < at["LeftShoulder"][1] - 0.3


@pytest.mark.unit
def test_in_the_t_pose_every_bone_has_the_identity_rotation(bandai, genea):
    for retarget in (bandai, genea):
        skeleton = retarget.skeleton
        # The T-pose's world rotations, as local ones of the skeleton:
        world = retarget.tpose_inverse.swapaxes(-1, -2)
        rotations = np.tile([0.0, 0.0, 0.0, 1.0], (skeleton.joint_count, 1))
        _, rest_world = forward_kinematics(skeleton.parents, skeleton.offsets[None], rotations[None])
        target = Rotation.from_quat(rest_world[0]).as_matrix()
        target[retarget.joints] = world
        local = target.copy()
        for joint, parent in enumerate(skeleton.parents):
            if parent >= 0:
                local[joint] = target[parent].T @ target[joint]
        translations = skeleton.offsets.copy()
        # through the skeleton's own rest translations of the T-pose source pose
        _, bone_rotations = retarget.poses(translations[None], Rotation.from_matrix(local).as_quat()[None])
        angles = np.degrees(Rotation.from_quat(bone_rotations[0]).magnitude())
        assert angles.max() < 1e-6, dict(zip(retarget.bones, angles.round(3), strict=True))


@pytest.mark.unit
def test_unmapped_joints_are_folded_into_the_bone_below_not_dropped(genea):
    """GENEA's spine0 (between the mapped hips and spine), arm twist and scapula bones have
    no HumanBodyBones name: turning them still turns the avatar, and every mapped bone's
    world rotation is what the skeleton's is."""
    skeleton = genea.skeleton
    rng = np.random.default_rng(3)
    rotations = Rotation.from_rotvec(rng.normal(0, 0.3, (4, skeleton.joint_count, 3))).as_quat()
    translations = np.broadcast_to(skeleton.offsets, (4, skeleton.joint_count, 3))
    _, bone_rotations = genea.poses(translations, rotations)
    _, world = forward_kinematics(skeleton.parents, translations, rotations)
    expected = genea.to_unity @ Rotation.from_quat(world[:, genea.joints].reshape(-1, 4)).as_matrix().reshape(4, -1, 3, 3)
    expected = expected @ genea.tpose_inverse @ genea.to_unity.T
    assert np.allclose(_world_rotations(genea, bone_rotations), expected, atol=1e-9)
    # and an unmapped joint alone changes the humanoid bone below it
    still = np.tile([0.0, 0.0, 0.0, 1.0], (1, skeleton.joint_count, 1))
    turned = still.copy()
    turned[0, skeleton.names.index("b_spine0")] = Rotation.from_euler("x", 20, degrees=True).as_quat()
    _, before = genea.poses(skeleton.offsets[None], still)
    _, after = genea.poses(skeleton.offsets[None], turned)
    spine = genea.bones.index("Spine")
    changed = np.degrees((Rotation.from_quat(after[0, spine]) * Rotation.from_quat(before[0, spine]).inv()).magnitude())
    assert changed == pytest.approx(20.0, abs=1e-6)


@pytest.mark.unit
def test_each_bundled_skeleton_finds_its_map_and_a_bad_map_says_why(library, tmp_path):
    assert map_for(library.skeleton).name == "bandai-namco"
    assert map_for(read_bvh(GENEA_SKELETON).skeleton).name == "genea-2022"
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "bad", "bones": {"Hips": "Hips", "Tail": "Spine"}}')
    with pytest.raises(ValueError, match="Tail"):
        HumanoidMap.load(bad).check(library.skeleton)
    (tmp_path / "short.json").write_text('{"name": "short", "bones": {"Hips": "Hips"}}')
    with pytest.raises(ValueError, match="needs"):
        HumanoidMap.load(tmp_path / "short.json").check(library.skeleton)


# ------------------------------------------------------------------ the wire


class _Collector(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.datagrams: list[tuple[float, bytes]] = []

    def datagram_received(self, data: bytes, addr) -> None:
        self.datagrams.append((asyncio.get_running_loop().time(), data))


def _parse_both_ways(datagram: bytes) -> list[tuple[str, tuple]]:
    """The bundle's messages by python-osc, checked against osc4py3's own parse, each
    then read as a VMC event by vmcp (it raises for an unknown bone or a bad argument)."""
    ours = [(m.address, tuple(m.params)) for m in OscBundle(datagram)]
    packet = decode_packet(datagram)
    assert isinstance(packet, OSCBundle)
    theirs = [(m.addrpattern, tuple(m.arguments)) for m in packet.elements if isinstance(m, OSCMessage)]
    assert [a for a, _ in ours] == [a for a, _ in theirs]
    for (address, ours_args), (_, their_args) in zip(ours, theirs, strict=True):
        assert np.allclose([a for a in ours_args if not isinstance(a, str)], [a for a in their_args if not isinstance(a, str)])
        event = VMC_EVENTS[address].from_message_data("test", address, their_args)
        if isinstance(event, BoneTransformEvent):
            assert event.joint.value in HUMAN_BONE_NAMES
    return ours


@pytest.mark.sockets
@pytest.mark.slow
async def test_a_server_sends_every_frame_as_one_valid_vmc_bundle():
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    transport, collector = await loop.create_datagram_endpoint(_Collector, sock=sock)
    server = GestureServer(
        ServerConfig(ws_port=0, tcp_port=None, speech=False, sinks={"vmc": VmcSettings(("127.0.0.1", sock.getsockname()[1]))})
    )
    await server.start()
    try:

        async def plays(connection, ready):
            await connection.send(messages.play("wave_right_hand", at_s=0.2))

        start = messages.start(subject="Avatar", duration_s=3.0)
        result = await asyncio.wait_for(run_session(f"ws://127.0.0.1:{server.ws_port}/", start, plays), scaled(30))
        await asyncio.sleep(0.2)
    finally:
        await server.stop()
        transport.close()
    assert len(result.frames) == 90
    assert len(collector.datagrams) == 90
    bundles = [_parse_both_ways(datagram) for _, datagram in collector.datagrams]
    first = bundles[0]
    assert [address for address, _ in first[:3]] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    bone_names = [args[0] for address, args in first if address == "/VMC/Ext/Bone/Pos"]
    assert bone_names[0] == "Hips" and len(bone_names) == len(set(bone_names)) == 21
    times = [next(args[0] for address, args in bundle if address == "/VMC/Ext/T") for bundle in bundles]
    assert np.allclose(np.diff(times), 1 / 30, atol=1e-5)  # session time, 30 fps
    for bundle in bundles:
        quaternions = np.array([args[4:8] for address, args in bundle if address == "/VMC/Ext/Bone/Pos"])
        assert np.allclose(np.linalg.norm(quaternions, axis=1), 1.0, atol=1e-5)
    # Paced like the JSONLiveLink datagrams: one per frame, 33 ms apart, no drift.
    arrivals = np.array([at for at, _ in collector.datagrams])
    assert np.median(np.diff(arrivals)) == pytest.approx(1 / 30, abs=0.004)
    assert arrivals[-1] - arrivals[0] == pytest.approx(89 / 30, abs=0.1)


@pytest.mark.unit
def test_the_wave_arrives_as_an_upright_figure_waving_its_right_hand(library, bandai, tmp_path):
    """What a receiver's avatar does with the bundles of ``wave_right_hand``: composed
    from the received local rotations only (no knowledge of our skeleton but the T-pose
    offsets it sends), the figure stands and its right hand, not its left, rises past
    its head. Rendered to a strip (docs/images/vmc-wave-right-hand.png, looked at)."""
    from gesturestream.server.sinks.vmc import vmc_bundle

    clip = library.clips["wave_right_hand"]
    frames = range(0, len(clip.translations), 3)
    received = []
    for frame in frames:
        bundle = _parse_both_ways(vmc_bundle(bandai, bandai.pose(clip.translations[frame], clip.rotations[frame]), frame / 30))
        bones = {args[0]: np.array(args[1:8], dtype=np.float64) for address, args in bundle if address == "/VMC/Ext/Bone/Pos"}
        received.append(bones)
    hips = np.array([bones["Hips"][:3] for bones in received])
    rotations = np.array([[bones[name][3:] for name in bandai.bones] for bones in received])
    shown = humanoid_positions(bandai, hips, rotations)
    at = {name: shown[:, index] for index, name in enumerate(bandai.bones)}
    assert (at["Head"][:, 1] > at["Hips"][:, 1] + 0.4).all() and (at["Hips"][:, 1] > at["LeftFoot"][:, 1] + 0.6).all()
    assert (at["RightHand"][:, 1] > at["Head"][:, 1]).any()
    assert not (at["LeftHand"][:, 1] > at["Neck"][:, 1]).any()
    assert (at["RightHand"][:, 0] > 0).mean() > 0.9  # +X: the character's right in Unity
    pytest.importorskip("matplotlib")
    from gesturestream.tools.commands.render import render_humanoid_strip

    out = tmp_path / "wave.png"
    render_humanoid_strip(shown, bandai.parent_index, out, title="VMC wave_right_hand (Unity axes, as received)")
    assert out.stat().st_size > 10_000


# ------------------------------------------------------------------ the tools and the per-session port


async def _udp_collector():
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("127.0.0.1", 0))
    transport, collector = await loop.create_datagram_endpoint(_Collector, sock=sock)
    return transport, collector, sock.getsockname()[1]


def _bone_rotations(datagram: bytes) -> dict[str, np.ndarray]:
    return {args[0]: np.array(args[4:8]) for address, args in _parse_both_ways(datagram) if address == "/VMC/Ext/Bone/Pos"}


def _same_rotations(received: dict[str, np.ndarray], expected: dict[str, np.ndarray], degrees: float) -> None:
    assert received.keys() == expected.keys()
    for name, rotation in received.items():
        turned = np.degrees((Rotation.from_quat(rotation) * Rotation.from_quat(expected[name]).inv()).magnitude())
        assert turned < degrees, (name, turned)


@pytest.mark.sockets
@pytest.mark.slow
async def test_play_bvh_and_replay_send_the_same_bundles_as_the_sink(library, bandai, tmp_path):
    from gesturestream.server.sinks.vmc import vmc_bundle
    from gesturestream.tools.cli import main
    from gesturestream.tools.client.recording import Recorder

    clip_path = library.clips["raise_right_hand"]
    expected = [
        _bone_rotations(vmc_bundle(bandai, bandai.pose(clip_path.translations[n], clip_path.rotations[n]), n / 30))
        for n in range(len(clip_path.translations))
    ]
    transport, collector, port = await _udp_collector()
    from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR

    code = await asyncio.to_thread(
        main, ["play-bvh", str(BUNDLED_CLIP_DIR / "raise_right_hand.bvh"), "--vmc", f"127.0.0.1:{port}"]
    )
    await asyncio.sleep(0.1)
    assert code == 0 and len(collector.datagrams) == len(expected)
    for (_, datagram), bones in zip(collector.datagrams, expected, strict=True):
        _same_rotations(_bone_rotations(datagram), bones, degrees=0.01)  # through 6-decimal Unreal frames
    # A recording in Unity coordinates and Euler degrees, replayed as VMC: the same motion.
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    recording = tmp_path / "session.jsonl"
    try:

        async def plays(connection, ready):
            await connection.send(messages.play("raise_right_hand", at_s=0.5, blend_s=0.0))

        url = f"ws://127.0.0.1:{server.ws_port}/"
        start = messages.start(coordinates="unity", format="livelink-euler", duration_s=2.5)  # realtime: the play is in by 0.5 s
        await run_session(url, start, plays, recorder=Recorder(recording, url))
    finally:
        await server.stop()
    collector.datagrams.clear()
    code = await asyncio.to_thread(main, ["replay", str(recording), "--vmc", f"127.0.0.1:{port}"])
    await asyncio.sleep(0.1)
    transport.close()
    assert code == 0 and len(collector.datagrams) == 75
    for frame in (20, 40, 70):  # frame 15 + n is the clip's frame n (played at 0.5 s, no blend)
        _same_rotations(_bone_rotations(collector.datagrams[frame][1]), expected[frame - 15], degrees=0.05)


@pytest.mark.sockets
async def test_a_session_can_ask_for_its_own_vmc_port_on_its_own_host():
    transport, collector, port = await _udp_collector()
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))  # no server-wide target
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"

        async def plays(connection, ready):
            await connection.send(messages.play("bye"))

        with_vmc = await run_session(url, messages.start(duration_s=1.0, vmc_port=port), plays)
        without = await run_session(url, messages.start(duration_s=1.0), plays)
        await asyncio.sleep(0.2)
        with pytest.raises(SessionRefused, match=r"invalid_message: start\.vmc_port"):
            await run_session(url, {"type": "start", "version": 1, "vmc_port": 70000}, plays)
    finally:
        await server.stop()
        transport.close()
    assert len(with_vmc.frames) == len(without.frames) == 30
    assert len(collector.datagrams) == 30  # the first session's, only


@pytest.mark.sockets
async def test_a_sessions_own_vmc_sink_uses_the_servers_clips_and_humanoid_map(tmp_path):
    """``--clips`` with a skeleton no bundled map fits, plus ``--humanoid-map``: a
    session's own VMC output (``start.vmc_port``) retargets with that map too (it once
    loaded the bundled clips instead and sent nothing for such a skeleton)."""
    import json
    import re

    from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR

    clips = tmp_path / "clips"
    clips.mkdir()
    renamed = re.sub(r"\b(ROOT|JOINT) (\w+)", r"\1 rig_\2", (BUNDLED_CLIP_DIR / "bye.bvh").read_text())
    (clips / "bye.bvh").write_text(renamed)
    bundled = json.loads((MAP_DIR / "bandai-namco.json").read_text())
    humanoid = {**bundled, "name": "rig", "bones": {bone: f"rig_{joint}" for bone, joint in bundled["bones"].items()}}
    (tmp_path / "rig.json").write_text(json.dumps(humanoid))
    transport, collector, port = await _udp_collector()
    config = ServerConfig(ws_port=0, tcp_port=None, speech=False, clip_dir=clips, humanoid_map=tmp_path / "rig.json")
    server = GestureServer(config)
    await server.start()
    try:

        async def plays(connection, ready):
            await connection.send(messages.play("bye"))

        url = f"ws://127.0.0.1:{server.ws_port}/"
        result = await asyncio.wait_for(run_session(url, messages.start(duration_s=1.0, vmc_port=port), plays), scaled(30))
        await asyncio.sleep(0.2)
    finally:
        await server.stop()
        transport.close()
    assert result.ready["skeleton"]["names"][1].startswith("rig_")
    assert len(collector.datagrams) == len(result.frames) == 30
    bones = [args[0] for address, args in _parse_both_ways(collector.datagrams[10][1]) if address == "/VMC/Ext/Bone/Pos"]
    assert bones[0] == "Hips" and len(bones) == 21
