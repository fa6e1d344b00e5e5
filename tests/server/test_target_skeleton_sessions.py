"""Sessions in another skeleton (``start.target_skeleton``) on a real server: clips and
speech from the bundled model in the presets and in an uploaded BVH rig, every output
(LiveLink JSON, msgpack arrays, VMC, the client's BVH read by bvhio), and the refusal
of a rig that cannot carry the motion, naming the bones it lacks."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
from pathlib import Path

import bvhio
import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation

from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR
from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.models.motion.humanoid import MAP_DIR
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.motion.skeleton_map import PRESET_DIR
from gesturestream.protocol import client as messages
from gesturestream.protocol.target_skeleton import TARGET_SKELETON_PRESETS
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.sinks.jsonlivelink_udp import JsonLiveLinkUdpSettings
from gesturestream.tools.cli import main
from gesturestream.tools.client.frames import frame_arrays
from gesturestream.tools.client.run import SessionRefused, clip_inputs, run_session, speech_inputs
from gesturestream.tools.client.speech_files import read_speech_file
from gesturestream.tools.client.wire import ClientConnection
from tests.conftest import FIXTURES, scaled

pytestmark = pytest.mark.sockets

BANDAI_BONES = json.loads((MAP_DIR / "bandai-namco.json").read_text())["bones"]
# Humanoid bones and the bone whose joint ends them, for the direction checks.
SEGMENTS = (
    ("Hips", "Spine"), ("Spine", "Chest"), ("Chest", "Neck"), ("Neck", "Head"),
    *((f"{s}Shoulder", f"{s}UpperArm") for s in ("Left", "Right")),
    *((f"{s}UpperArm", f"{s}LowerArm") for s in ("Left", "Right")),
    *((f"{s}LowerArm", f"{s}Hand") for s in ("Left", "Right")),
    *((f"{s}UpperLeg", f"{s}LowerLeg") for s in ("Left", "Right")),
    *((f"{s}LowerLeg", f"{s}Foot") for s in ("Left", "Right")),
    *((f"{s}Foot", f"{s}Toes") for s in ("Left", "Right")),
)  # fmt: skip


def preset_bones(name: str) -> dict[str, str]:
    return json.loads((PRESET_DIR / f"{name}.json").read_text())["bones"]


def world_positions(result) -> np.ndarray:
    """(F, J, 3) in the authored frame, from what the client received alone."""
    ready = result.ready
    arrays = [frame_arrays(frame, ready) for frame in result.frames]
    convention = CONVENTIONS[ready["conventions"]["coordinates"]]
    translations = convention.to_authored_locations(np.stack([t for t, _ in arrays]))
    rotations = convention.to_authored_rotations(np.stack([r for _, r in arrays]))
    positions, _ = forward_kinematics(tuple(ready["skeleton"]["parents"]), translations, rotations)
    return positions


def worst_angle_deg(served, served_names, served_bones, target, target_names, target_bones, segments=SEGMENTS) -> float:
    worst = 0.0
    for start, end in segments:
        a = served[:, served_names.index(served_bones[end])] - served[:, served_names.index(served_bones[start])]
        b = target[:, target_names.index(target_bones[end])] - target[:, target_names.index(target_bones[start])]
        cosine = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        worst = max(worst, float(np.degrees(np.arccos(np.clip(cosine, -1, 1))).max()))
    return worst


async def test_clip_sessions_in_each_preset_point_every_bone_where_the_served_skeleton_does(ws_url, tcp_url):
    plain = await run_session(ws_url, messages.start(pacing="asap"), clip_inputs(["guide", "wave_right_hand"]))
    served = world_positions(plain)
    names = plain.ready["skeleton"]["names"]
    for preset, url, options in (
        ("ue5-mannequin", ws_url, {"coordinates": "unreal"}),
        ("mixamo", tcp_url, {"format": "arrays", "encoding": "msgpack", "rotation_order": "wxyz"}),
        ("vrm", ws_url, {"format": "livelink-euler", "coordinates": "unity"}),
    ):
        start = messages.start(pacing="asap", target_skeleton=preset, **options)
        result = await run_session(url, start, clip_inputs(["guide", "wave_right_hand"]))
        preset_joints = json.loads((PRESET_DIR / f"{preset}.json").read_text())["joints"]
        assert sorted(result.ready["skeleton"]["names"]) == sorted(j["name"] for j in preset_joints)
        assert len(result.frames) == len(plain.frames) > 150
        target = world_positions(result)
        worst = worst_angle_deg(served, names, BANDAI_BONES, target, result.ready["skeleton"]["names"], preset_bones(preset))
        assert worst < 2.0, (preset, worst)
        assert worst < 0.2  # measured 0.06 (the capture stretches a shin 0.04 cm); Euler degrees to 6 places


def renamed_capture_rig() -> tuple[dict[str, str], str, dict[str, str]]:
    """A client's own BVH rig: the bundled capture's file under other joint names (its
    first frame the rest pose); its joint names and its humanoid map."""
    renamed = {name: f"my_{name.lower()}" for name in BANDAI_BONES.values() | {"joint_Root": 0}.keys()}
    text = (BUNDLED_CLIP_DIR / "bow.bvh").read_text()
    for old, new in sorted(renamed.items(), key=lambda item: -len(item[0])):
        text = text.replace(f" {old}\n", f" {new}\n")
    return renamed, text, {bone: renamed[joint] for bone, joint in BANDAI_BONES.items()}


async def test_a_speech_session_in_each_preset_and_an_uploaded_rig_moves_as_the_served_one_does(server, ws_url):
    audio = read_speech_file(FIXTURES / "speech_hello.wav")

    def inputs():
        return speech_inputs(audio.pcm_s16le(), audio.sample_rate_hz, [], 40, realtime=False)

    speech = {"source": "speech", "pacing": "asap", "words_wait_s": 0.0, "sample_rate_hz": audio.sample_rate_hz}
    plain = await run_session(ws_url, messages.start(**speech), inputs())
    served = world_positions(plain)
    assert np.ptp(served, axis=0).max() > 5  # the arms do move
    _, rig_text, rig_bones = renamed_capture_rig()
    first_frame = rig_text.split("MOTION")[0] + "MOTION\nFrames: 1\n" + "\n".join(rig_text.split("MOTION")[1].split("\n")[2:4])
    targets = [(preset, preset, preset_bones(preset)) for preset in TARGET_SKELETON_PRESETS]
    targets.append(("uploaded BVH", {"name": "my-rig", "bones": rig_bones, "bvh": first_frame}, rig_bones))
    for label, target, bones in targets:
        mapped = await run_session(ws_url, messages.start(**speech, target_skeleton=target), inputs())
        assert len(mapped.frames) == len(plain.frames) > 60
        assert mapped.ready["curves"] == plain.ready["curves"]  # the face rides along unchanged
        worst = worst_angle_deg(
            served, plain.ready["skeleton"]["names"], BANDAI_BONES,
            world_positions(mapped), mapped.ready["skeleton"]["names"], bones,
        )  # fmt: skip
        assert worst < 2.0, (label, worst)  # measured 0.05 deg


async def test_an_uploaded_bvh_rig_comes_back_as_bvh_that_bvhio_reads_with_the_served_directions(tmp_path, ws_url):
    """The client uploads a rig's BVH (its hierarchy and first frame) with its humanoid map;
    its --bvh output, read by bvhio, points every bone where the served skeleton's does."""
    renamed, text, rig_bones = renamed_capture_rig()
    rig, rig_map = tmp_path / "rig.bvh", tmp_path / "rig-map.json"
    rig.write_text(text)  # the whole clip: the client sends its hierarchy and first frame only
    rig_map.write_text(json.dumps({"name": "my-rig", "bones": rig_bones}))
    out, plain_out = tmp_path / "mapped.bvh", tmp_path / "plain.bvh"
    common = ["client", "--url", ws_url, "--play", "guide", "--asap"]
    args = [*common, "--target-skeleton", str(rig), "--target-map", str(rig_map), "--bvh", str(out)]
    assert await asyncio.to_thread(main, args) == 0
    assert await asyncio.to_thread(main, [*common, "--bvh", str(plain_out)]) == 0
    theirs, plain = bvhio.readAsHierarchy(str(out)), bvhio.readAsHierarchy(str(plain_out))
    target_names = [joint.Name for joint, _, _ in theirs.layout()]
    served_names = [joint.Name for joint, _, _ in plain.layout()]
    assert set(target_names) == set(renamed.values())
    for frame in (10, 40, 80):
        theirs.loadPose(frame)
        plain.loadPose(frame)
        target = np.array([[list(j.PositionWorld) for j, _, _ in theirs.layout()]])
        served = np.array([[list(j.PositionWorld) for j, _, _ in plain.layout()]])
        assert worst_angle_deg(served, served_names, BANDAI_BONES, target, target_names, rig_bones) < 2.0


async def test_a_rig_that_cannot_carry_the_motion_is_refused_naming_what_it_lacks_and_the_connection_goes_on(ws_url):
    rig = json.loads((PRESET_DIR / "vrm.json").read_text())
    rig.pop("about")
    rig["bones"] = {k: v for k, v in rig["bones"].items() if k not in ("LeftHand", "Spine")}
    connection = await ClientConnection.open(ws_url)
    try:
        await connection.send(messages.start(target_skeleton=rig, duration_s=0.2))
        refused = await connection.receive()
        assert (refused["type"], refused["code"], refused["fatal"]) == ("error", "unmappable_skeleton", False)
        assert "LeftHand" in refused["message"] and "Spine" in refused["message"]
        await connection.send(messages.start(target_skeleton="vrm", duration_s=0.2))
        ready = await connection.receive()
        assert ready["type"] == "ready" and "leftHand" in ready["skeleton"]["names"]
    finally:
        await connection.close()
    with pytest.raises(SessionRefused, match="unsupported_option"):
        await run_session(ws_url, {"type": "start", "version": 1, "target_skeleton": "nosuchpreset"}, clip_inputs(["bow"]))


async def _collector():
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # an asap session's datagrams come at once
    sock.bind(("127.0.0.1", 0))
    received: list[bytes] = []

    class Collect(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):
            received.append(data)

    transport, _ = await loop.create_datagram_endpoint(Collect, sock=sock)
    return transport, received, sock.getsockname()[1]


def _vmc_rotations(datagram: bytes) -> dict[str, np.ndarray]:
    return {m.params[0]: np.array(m.params[4:8]) for m in OscBundle(datagram) if m.address == "/VMC/Ext/Bone/Pos"}


async def test_vmc_and_udp_from_a_session_in_a_preset_carry_that_rig():
    """VMC turns the avatar's bones as the served session's do; Epic's JSONLiveLink
    datagrams carry the rig's bones, in Unreal's coordinates as always."""
    udp_transport, datagrams, udp_port = await _collector()
    transport, received, port = await _collector()
    config = ServerConfig(
        ws_port=0, tcp_port=None, speech=False, sinks={"jsonlivelink-udp": JsonLiveLinkUdpSettings(("127.0.0.1", udp_port))}
    )
    server = GestureServer(config)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        for target in (None, "ue5-mannequin"):
            start = messages.start(pacing="asap", vmc_port=port, target_skeleton=target, subject=target or "served")
            await run_session(url, start, clip_inputs(["wave_right_hand"]))
            await asyncio.sleep(scaled(0.2))
    finally:
        transport.close()
        udp_transport.close()
        await server.stop()
    mannequin = [json.loads(d)["ue5-mannequin"] for d in datagrams if b'"ue5-mannequin"' in d]
    assert len(mannequin) > 30  # UDP: a datagram may be lost; what arrives is the rig's
    names = [bone["Name"] for bone in mannequin[0]]
    assert "pelvis" in names and "upperarm_twist_01_l" in names
    parents = tuple(b["Parent"] for b in mannequin[-1])
    locations = np.array([[b["Location"] for b in mannequin[-1]]])
    positions, _ = forward_kinematics(parents, locations, np.array([[b["Rotation"] for b in mannequin[-1]]]))
    assert 140 < positions[0, names.index("head"), 2] < 180  # Unreal: cm, Z up
    half = len(received) // 2
    assert half > 60 and len(received) == 2 * half
    worst = {}
    for plain, mapped in zip(received[:half], received[half:], strict=True):
        served, ours = _vmc_rotations(plain), _vmc_rotations(mapped)
        for bone in served.keys() & ours.keys():
            turned = np.degrees((Rotation.from_quat(ours[bone]) * Rotation.from_quat(served[bone]).inv()).magnitude())
            worst[bone] = max(worst.get(bone, 0.0), turned)
    assert {"LeftUpperArm", "RightLowerArm", "RightHand", "Head", "Hips"} <= worst.keys()
    assert max(worst.values()) < 0.2, worst  # measured 0.02 deg (the shoulders), 2 the bar


async def test_the_flood_benchs_rig_is_built_and_refused_and_a_session_beside_it_plays_on(ws_url):
    """bench --scenario flood --floods rigs: its 256-joint rig costs the server a whole
    build (in a worker thread) before it is refused; the connection stays open."""
    from gesturestream.tools.bench.flood import _lying_rig

    rig = _lying_rig(3)
    assert len(rig["joints"]) == 256
    connection = await ClientConnection.open(ws_url)
    try:
        beside = asyncio.ensure_future(run_session(ws_url, messages.start(duration_s=1.0), clip_inputs(["bow"])))
        for serial in range(3):
            await connection.send(messages.start(target_skeleton=_lying_rig(serial)))
            refused = await connection.receive()
            assert (refused["code"], refused["fatal"]) == ("unmappable_skeleton", False)
            assert "hips are not above its feet" in refused["message"]
        assert len((await beside).frames) == 30
    finally:
        await connection.close()


def _as_vrm0_facing_back(vrm1: Path, out: Path) -> Path:
    """The same avatar as a VRM 0.x file (its humanoid in the 0.x extension's list form)
    facing -Z, as 0.x avatars do: the hips node turned half a turn about Y."""
    data = vrm1.read_bytes()
    length = struct.unpack_from("<I", data, 12)[0]
    document = json.loads(data[20 : 20 + length])
    bones = document["extensions"].pop("VRMC_vrm")["humanoid"]["humanBones"]
    document["extensions"]["VRM"] = {"humanoid": {"humanBones": [{"bone": b, "node": v["node"]} for b, v in bones.items()]}}
    hips = document["nodes"][bones["hips"]["node"]]
    hips["rotation"] = (Rotation.from_euler("y", 180, degrees=True) * Rotation.from_quat(hips["rotation"])).as_quat().tolist()
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + length :]
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    out.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return out


async def test_a_vrm_avatars_own_rig_read_from_its_file_gets_the_served_directions(tmp_path, ws_url):
    """``client --target-skeleton avatar.vrm``: the avatar's nodes (their local axes turned
    at random, as real rigs' are) and its humanoid from the file; VRM 1.0, 0.x facing -Z
    (which the server turns to face where the served skeleton faces), and a plain glTF
    whose bones are named as Mixamo's (found by the preset's names, no map given)."""
    from tests.vrm_builder import SKELETON, write_vrm

    vrm1 = write_vrm(tmp_path / "avatar.vrm", seed=4)
    vrm0 = _as_vrm0_facing_back(vrm1, tmp_path / "avatar0.vrm")
    mixamo = preset_bones("mixamo")
    as_mixamo = {bone: mixamo[bone[0].upper() + bone[1:]] for bone in SKELETON}
    gltf = write_vrm(tmp_path / "mixamo-named.glb", seed=4, plain_names=as_mixamo)
    common = ["client", "--url", ws_url, "--play", "guide", "--asap"]
    assert await asyncio.to_thread(main, [*common, "--bvh", str(tmp_path / "plain.bvh")]) == 0
    plain = bvhio.readAsHierarchy(str(tmp_path / "plain.bvh"))
    served_names = [joint.Name for joint, _, _ in plain.layout()]
    vrm_bones = {bone[0].upper() + bone[1:]: bone for bone in SKELETON}
    for avatar, names in ((vrm1, vrm_bones), (vrm0, vrm_bones), (gltf, {b: as_mixamo[v] for b, v in vrm_bones.items()})):
        out = tmp_path / f"{avatar.stem}.bvh"
        assert await asyncio.to_thread(main, [*common, "--target-skeleton", str(avatar), "--bvh", str(out)]) == 0
        theirs = bvhio.readAsHierarchy(str(out))
        target_names = [joint.Name for joint, _, _ in theirs.layout()]
        assert "face" not in target_names and names["LeftHand"] in target_names  # the rig, not the meshes
        for frame in (10, 40, 80):
            theirs.loadPose(frame)
            plain.loadPose(frame)
            target = np.array([[list(j.PositionWorld) for j, _, _ in theirs.layout()]])
            served = np.array([[list(j.PositionWorld) for j, _, _ in plain.layout()]])
            segments = [(a, b) for a, b in SEGMENTS if a in names and b in names]
            worst = worst_angle_deg(served, served_names, BANDAI_BONES, target, target_names, names, segments)
            assert len(segments) >= 11 and worst < 2.0, (avatar.name, frame, worst)


async def test_a_pose_session_in_a_preset_points_every_bone_where_the_served_one_does(library):
    """The video-driven source too: the same landmarks into a plain pose session and one in
    the VRM preset, frame for frame."""
    from gesturestream.models.motion.humanoid import retarget_for
    from tests.landmark_helpers import synthetic_landmarks

    clip = library.clips["call"]
    landmarks = synthetic_landmarks(retarget_for(library.skeleton, library), clip.translations[:20], clip.rotations[:20])
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:

        async def send(connection, ready):
            for frame, points in enumerate(landmarks):
                await connection.send(messages.landmarks(np.round(points, 5).tolist(), frame / 30))
                await asyncio.sleep(1 / 30)
            await connection.send(messages.end())

        url = f"ws://127.0.0.1:{server.ws_port}/"
        plain = await run_session(url, messages.start(source="pose"), send)
        mapped = await run_session(url, messages.start(source="pose", target_skeleton="vrm"), send)
    finally:
        await server.stop()
    assert len(plain.frames) == len(mapped.frames) == len(landmarks)
    assert "leftUpperArm" in mapped.ready["skeleton"]["names"]
    worst = worst_angle_deg(
        world_positions(plain), plain.ready["skeleton"]["names"], BANDAI_BONES,
        world_positions(mapped), mapped.ready["skeleton"]["names"], preset_bones("vrm"),
    )  # fmt: skip
    assert worst < 2.0, worst
