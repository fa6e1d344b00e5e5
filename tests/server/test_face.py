"""The face channel: the bundled face model through the streaming pipeline (curves on
every frame, independent of chunking, ready before the body, the body unchanged), what
it does with speech and silence, the Live Link Face packet against a reader written
here from the layout, and a real server's sessions: ready.curves, the frames' curves,
Live Link Face packets and VMC blend values over real UDP sockets."""

import asyncio
import csv
import socket
import struct

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle

from gesturestream.models.dataset.genea import read_audio
from gesturestream.models.face.model import ARKIT_CURVES, CURVE_INDEX, FaceStream, load_face_model, vrm_presets
from gesturestream.models.speech.audio_features import AudioFeatureConfig, extract_features
from gesturestream.models.speech.pipeline import SpeechPipeline, generate_offline
from gesturestream.protocol import livelinkface
from gesturestream.protocol.formats import CURVE_DECIMALS
from gesturestream.protocol.livelinkface import LiveLinkFaceError, LiveLinkFacePacket
from tests.conftest import FIXTURES, inference_ready, scaled

SPEECH_WAV = FIXTURES / "speech_hello.wav"


@pytest.fixture(scope="module")
def face():
    model = load_face_model()
    assert model is not None, "the face model ships in models/face_model/"
    return model


@pytest.fixture(scope="module")
def speech_16k():
    return read_audio(SPEECH_WAV, 16000)


def _aperture(curves):
    return np.maximum(0.0, curves[:, CURVE_INDEX["JawOpen"]] - curves[:, CURVE_INDEX["MouthClose"]])


# ------------------------------------------------------------------ the model in the pipe


@pytest.mark.unit
def test_the_curves_do_not_depend_on_how_the_rows_arrive(face, speech_16k):
    rows = extract_features(speech_16k, AudioFeatureConfig())
    whole = FaceStream(face, seed=3)
    whole.push_rows(rows)
    whole.finish()
    whole.advance()
    chunked = FaceStream(face, seed=3)
    rng = np.random.default_rng(0)
    at = 0
    while at < len(rows):
        step = int(rng.integers(1, 9))
        chunked.push_rows(rows[at : at + step])
        chunked.advance()  # curves made as the rows allow, a few frames at a time
        at += step
    chunked.finish()
    chunked.advance()
    frames = len(rows) // 2
    assert whole.frames_ready >= frames and chunked.frames_ready >= frames
    a = np.stack([whole.curves_for(n) for n in range(frames)])
    b = np.stack([chunked.curves_for(n) for n in range(frames)])
    assert a.shape == (frames, 61)
    np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.unit
def test_faces_made_for_many_sessions_at_once_are_each_sessions_own(face, speech_16k):
    from gesturestream.models.face.model import advance_faces

    rows = extract_features(speech_16k, AudioFeatureConfig())
    clips = [rows, rows[::-1].copy(), rows[100:]]  # three sessions, three different voices' worth of rows

    def alone(clip, seed):
        stream = FaceStream(face, seed)
        stream.push_rows(clip)
        stream.finish()
        stream.advance()
        return np.stack([stream.curves_for(n) for n in range(len(clip) // 2)])

    together = [FaceStream(face, seed) for seed in range(3)]
    for start in range(0, len(rows), 25):  # arriving in steps, advanced together
        for stream, clip in zip(together, clips, strict=True):
            stream.push_rows(clip[start : start + 25])
        advance_faces(together)
    for stream in together:
        stream.finish()
    advance_faces(together)
    for seed, (stream, clip) in enumerate(zip(together, clips, strict=True)):
        np.testing.assert_array_equal(np.stack([stream.curves_for(n) for n in range(len(clip) // 2)]), alone(clip, seed))


@pytest.mark.unit
def test_the_running_spectral_mean_is_the_same_in_chunks_and_follows_speech_only(speech_16k):
    from gesturestream.models.face.inputs import N_MELS, FaceInputs, subtract_spectral_mean

    rows = FaceInputs().rows(extract_features(speech_16k, AudioFeatureConfig()))
    start = np.zeros(N_MELS, np.float32)
    whole, whole_mean = subtract_spectral_mean(rows, start)
    first, mean = subtract_spectral_mean(rows[:37], start)
    second, mean = subtract_spectral_mean(rows[37:], mean)
    np.testing.assert_allclose(np.concatenate([first, second]), whole, atol=1e-6)
    np.testing.assert_allclose(mean, whole_mean, atol=1e-6)
    quiet = rows.copy()
    quiet[:, N_MELS] = -9.0  # all below the speech level: the mean never moves
    assert np.array_equal(subtract_spectral_mean(quiet, start)[1], start)


@pytest.mark.unit
def test_every_frame_carries_the_face_and_the_body_is_what_it_was_without(onnx_model, word_vectors, face, speech_16k):
    with_face = generate_offline(onnx_model, word_vectors, speech_16k, 16000, seed=1, face=face)
    without = generate_offline(onnx_model, word_vectors, speech_16k, 16000, seed=1)
    assert len(with_face) == len(without) == int(len(speech_16k) * 30 // 16000)
    for a, b in zip(with_face, without, strict=True):
        assert a.curves is not None and a.curves.shape == (61,) and b.curves is None
        np.testing.assert_array_equal(a.rotations, b.rotations)
        np.testing.assert_array_equal(a.translations, b.translations)


@pytest.mark.unit
def test_streamed_in_small_chunks_the_face_is_ready_with_each_body_frame(onnx_model, word_vectors, face, speech_16k):
    offline = generate_offline(onnx_model, word_vectors, speech_16k, 16000, seed=2, face=face)
    pipeline = SpeechPipeline(onnx_model, word_vectors, seed=2, input_rate_hz=16000, face=face)
    frames = []
    for start in range(0, len(speech_16k), 320):  # 20 ms chunks, frames taken after each
        pipeline.push_audio(speech_16k[start : start + 320])
        pipeline.run_until_blocked()
        frames += pipeline.take_frames()  # a face not ready would raise here
    pipeline.finish()
    pipeline.run_until_blocked()
    frames += pipeline.take_frames()
    assert len(frames) == len(offline)
    np.testing.assert_allclose(np.stack([f.curves for f in frames]), np.stack([f.curves for f in offline]), atol=1e-6)


@pytest.mark.unit
def test_the_mouth_moves_with_speech_and_shuts_in_silence(face, speech_16k):
    from gesturestream.tools.commands.face_metrics import face_curves, frame_loudness

    silence_s = 1.5
    rng = np.random.default_rng(0)
    quiet = rng.normal(0, 5e-4, int(silence_s * 16000)).astype(np.float32)  # a microphone's floor
    samples = np.concatenate([quiet, speech_16k, quiet])
    curves = face_curves(face, samples)
    aperture = _aperture(curves)
    lead = int(silence_s * 30)
    assert aperture[5 : lead - 5].max() < 0.1  # closed before the speech
    assert aperture[-lead + 8 : -3].max() < 0.1  # and after it
    speech = slice(lead, len(curves) - lead)
    assert np.percentile(aperture[speech], 90) > 0.15  # open while speaking
    loudness = frame_loudness(samples, 16000, len(curves))
    assert np.corrcoef(curves[speech, CURVE_INDEX["JawOpen"]], loudness[speech])[0, 1] > 0.4
    assert np.all(curves[:, :52] >= 0) and np.all(curves[:, :52] <= 1)
    assert not curves[:, CURVE_INDEX["HeadYaw"] : CURVE_INDEX["HeadRoll"] + 1].any()  # the head is the body's


@pytest.mark.unit
def test_the_lips_meet_on_a_peak_of_the_pbm_probability_and_not_beside_it(face):
    """A frame whose p/b/m probability is a peak of at least PBM_PEAK over its
    neighbours shuts the lips (aperture 0, however open the jaw); the same probability
    on a rising slope, or a peak under PBM_PEAK, closes them only in proportion."""
    from gesturestream.models.face.model import PBM_PEAK, VISEMES, _mouth_curves

    pbm, open_vowel = VISEMES.index("PBM"), VISEMES.index("open")
    frames = [(0.05, 0.10, 0.05), (0.05, PBM_PEAK, 0.05), (0.05, PBM_PEAK, PBM_PEAK + 0.1), (0.02, PBM_PEAK - 0.02, 0.02)]
    probabilities = []
    for row in frames:
        for value in row:
            p = np.zeros(len(VISEMES))
            p[pbm], p[open_vowel] = value, 1.0 - value
            probabilities.append(p)
    before, own, after = ([3 * frame + step for frame in range(len(frames))] for step in range(3))
    loud = [0.0] * (2 * len(frames))  # at the running peak: the jaw fully scaled
    curves, _, _ = _mouth_curves(face, np.array(probabilities), (before, own, after), loud, [0.0] * len(loud))
    aperture = _aperture(curves)
    jaw = curves[:, CURVE_INDEX["JawOpen"]]
    assert (jaw > 0.3).all()  # an open vowel around each
    assert aperture[1] == 0.0  # the peak
    assert aperture[2] == pytest.approx(jaw[2] * (1 - 2 * PBM_PEAK))  # not a peak: its next frame is higher
    assert aperture[3] == pytest.approx(jaw[3] * (1 - 2 * (PBM_PEAK - 0.02)))  # a peak, but a low one
    assert aperture[0] > 0.5 * jaw[0]


@pytest.mark.unit
def test_blinks_come_at_a_human_rate(face):
    rng = np.random.default_rng(1)
    quiet = rng.normal(0, 5e-4, 60 * 16000).astype(np.float32)
    from gesturestream.tools.commands.face_metrics import face_curves

    blink = face_curves(face, quiet, seed=4)[:, CURVE_INDEX["EyeBlinkLeft"]]
    per_minute = int(np.sum((blink[1:] >= 0.5) & (blink[:-1] < 0.5)))
    assert 6 <= per_minute <= 30


@pytest.mark.unit
def test_vrm_presets_follow_the_mouth():
    closed = dict.fromkeys(ARKIT_CURVES, 0.0)
    assert all(value == 0.0 for _, value in vrm_presets(closed))
    open_a = {**closed, "JawOpen": 0.5}
    assert dict(vrm_presets(open_a))["A"] == pytest.approx(1.0)
    rounded = {**closed, "JawOpen": 0.1, "MouthPucker": 0.6}
    presets = dict(vrm_presets(rounded))
    assert presets["U"] > 0.7 and presets["A"] < 0.2
    blink = dict(vrm_presets({**closed, "EyeBlinkLeft": 1.0, "EyeBlinkRight": 0.4}))
    assert (blink["Blink_L"], blink["Blink_R"], blink["Blink"]) == (1.0, 0.4, 0.4)


# ------------------------------------------------------------------ the Live Link Face packet


def _read_packet(data: bytes):
    """The layout, read here without the project's code: u8 version, two (i32 length,
    UTF-8), i32 frame, f32 sub-frame, i32 numerator, i32 denominator, u8 count, floats;
    all big-endian."""
    version = data[0]
    (device_length,) = struct.unpack(">i", data[1:5])
    device = data[5 : 5 + device_length].decode()
    at = 5 + device_length
    (subject_length,) = struct.unpack(">i", data[at : at + 4])
    subject = data[at + 4 : at + 4 + subject_length].decode()
    at += 4 + subject_length
    frame, sub_frame, numerator, denominator = struct.unpack(">ifii", data[at : at + 16])
    count = data[at + 16]
    values = struct.unpack(f">{count}f", data[at + 17 :])
    return version, device, subject, frame, sub_frame, numerator, denominator, values


@pytest.mark.unit
def test_a_packet_is_the_apps_layout_byte_for_byte():
    values = tuple(np.linspace(0, 1, 61).astype(np.float32).tolist())
    packet = LiveLinkFacePacket("iPhone-é", "Face1", 1234, 0.5, 60, 1, values)
    data = livelinkface.encode(packet)
    assert len(data) == 1 + 4 + len("iPhone-é".encode()) + 4 + 5 + 16 + 1 + 61 * 4
    assert _read_packet(data) == (6, "iPhone-é", "Face1", 1234, 0.5, 60, 1, values)
    assert livelinkface.decode(data) == packet
    announcement = livelinkface.encode(LiveLinkFacePacket("dev", "Face1"))
    assert livelinkface.decode(announcement) == LiveLinkFacePacket("dev", "Face1")


@pytest.mark.unit
@pytest.mark.parametrize(
    ("mutate", "code"),
    [
        (lambda d: d[:7], "truncated"),
        (lambda d: b"\x05" + d[1:], "bad_version"),
        (lambda d: d[:1] + struct.pack(">i", 9999) + d[5:], "bad_length"),
        (lambda d: d[:1] + struct.pack(">i", -1) + d[5:], "bad_length"),
        (lambda d: d + b"\x00", "bad_length"),
        (lambda d: d[:-3], "bad_length"),
        (lambda d: d[:1] + struct.pack(">i", 2) + b"\xff\xfe" + d[5 + 3 :], "bad_text"),
        (lambda d: d[:-245] + b"\x3c" + d[-244:], "bad_count"),
        (lambda d: d[:-4] + struct.pack(">f", float("nan")), "bad_value"),
        (lambda d: d + b"\x00" * 2000, "too_long"),
    ],
)
def test_a_bad_packet_is_refused_with_its_reason(mutate, code):
    data = livelinkface.encode(LiveLinkFacePacket("dev", "Face1", 1, 0.0, 60, 1, (0.25,) * 61))
    with pytest.raises(LiveLinkFaceError) as caught:
        livelinkface.decode(mutate(data))
    assert caught.value.code == code


# ------------------------------------------------------------------ a real server


class _Collect(asyncio.DatagramProtocol):
    def __init__(self):
        self.datagrams = []

    def datagram_received(self, data, addr):
        self.datagrams.append(data)


async def _udp_receiver():
    """A real UDP socket on port 0, read by the loop as datagrams come (a burst of an
    asap session overflows a socket buffer read only at the end)."""
    transport, protocol = await asyncio.get_running_loop().create_datagram_endpoint(_Collect, local_addr=("127.0.0.1", 0))
    return transport, protocol


@pytest.mark.sockets
async def test_a_speech_session_names_its_curves_and_sends_them_everywhere(onnx_model, tmp_path):
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig
    from gesturestream.server.sinks.livelinkface_udp import LiveLinkFaceSettings
    from gesturestream.server.sinks.vmc import VmcSettings
    from gesturestream.tools.client.run import read_speech_pcm16, run_session, save_curves, speech_inputs

    (face_transport, face_in), (vmc_transport, vmc_in) = await _udp_receiver(), await _udp_receiver()
    sinks = {
        "livelinkface": LiveLinkFaceSettings(face_transport.get_extra_info("sockname")),
        "vmc": VmcSettings(vmc_transport.get_extra_info("sockname")),
    }
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, sinks=sinks), model=onnx_model)
    await server.start()
    try:
        await inference_ready(server)  # else the first frames come in a burst, more than a socket buffer holds
        pcm, rate = read_speech_pcm16(SPEECH_WAV)
        pcm = pcm[: 2 * rate * 3]  # 3 s, paced in real time: the UDP readers keep up
        url = f"ws://127.0.0.1:{server.ws_port}/"
        start = {"type": "start", "version": 1, "source": "speech", "sample_rate_hz": rate, "subject": "Talker"}
        result, plain = await asyncio.wait_for(
            asyncio.gather(
                run_session(url, start, speech_inputs(pcm, rate, [], 100, realtime=False)),
                run_session(
                    url, {**start, "face": False, "subject": "NoFace"}, speech_inputs(pcm, rate, [], 100, realtime=False)
                ),
            ),
            scaled(60),
        )
        await asyncio.sleep(0.3)
    finally:
        await server.stop()
        face_transport.close()
        vmc_transport.close()
    assert tuple(result.ready["curves"]) == ARKIT_CURVES
    assert all(set(frame["curves"]) == set(ARKIT_CURVES) for frame in result.frames)
    assert "curves" not in plain.ready and all("curves" not in frame for frame in plain.frames)

    packets = [_read_packet(p) for p in face_in.datagrams]
    assert len(packets) == len(result.frames)  # one a frame, none for the session without a face
    for (version, device, subject, frame, sub_frame, numerator, _, values), sent in zip(packets, result.frames, strict=True):
        assert (version, device, subject, numerator) == (6, "gesturestream", "Talker", 60)
        assert frame + sub_frame == pytest.approx(sent["time_s"] * 60, abs=1e-3)
        # The packet's float32 values against the frame's, which carry CURVE_DECIMALS: half a step apart at most.
        np.testing.assert_allclose(values, [sent["curves"][name] for name in ARKIT_CURVES], atol=0.5 * 10**-CURVE_DECIMALS + 1e-6)

    bundles = [OscBundle(p) for p in vmc_in.datagrams]
    assert len(bundles) == len(result.frames) + len(plain.frames)
    with_face = [b for b in bundles if any(m.address == "/VMC/Ext/Blend/Val" for m in b)]
    assert len(with_face) == len(result.frames)
    names = [m.params[0] for m in with_face[10] if m.address == "/VMC/Ext/Blend/Val"]
    assert names == [*ARKIT_CURVES, "A", "I", "U", "E", "O", "Blink", "Blink_L", "Blink_R"]
    assert [m.address for m in with_face[10]][-1] == "/VMC/Ext/Blend/Apply"
    # The independent receiver (osc4py3's parser, vmcp's events) reads the same blend values.
    from osc4py3.oscbuildparse import OSCMessage, decode_packet
    from vmcp.events import BlendShapeEvent

    raw = next(p for p in vmc_in.datagrams if b"/VMC/Ext/Blend/Val" in p)
    theirs = [m for m in decode_packet(raw).elements if isinstance(m, OSCMessage) and m.addrpattern == "/VMC/Ext/Blend/Val"]
    events = [BlendShapeEvent.from_message_data("test", m.addrpattern, tuple(m.arguments)) for m in theirs]
    ours = [m for m in OscBundle(raw) if m.address == "/VMC/Ext/Blend/Val"]
    assert [e.key for e in events] == [m.params[0] for m in ours] and len(events) == 69
    np.testing.assert_allclose([e.value for e in events], [m.params[1] for m in ours], atol=1e-6)

    out = tmp_path / "face.csv"
    save_curves(out, result)
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["Timecode", "BlendShapeCount", *ARKIT_CURVES]
    assert len(rows) == 1 + len(result.frames) and rows[1][:2] == ["00:00:00:00.000", "61"]
    assert rows[31][0] == "00:00:01:00.000"


# ------------------------------------------------------------------ a phone's face in


@pytest.mark.sockets
async def test_a_phones_face_is_passed_through_to_the_session_that_names_it():
    """Packets built byte by byte from the layout reach a clip session bound to their
    subject: each frame carries the latest face as it leaves; bad packets are counted
    and dropped; a session of another subject and an unbound one are untouched."""
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig
    from gesturestream.tools.client.run import clip_inputs, run_session

    def packet(subject: str, values) -> bytes:
        device, name = b"phone-1", subject.encode()
        head = bytes([6]) + struct.pack(">i", len(device)) + device + struct.pack(">i", len(name)) + name
        return head + struct.pack(">ifii", 10, 0.0, 60, 1) + bytes([61]) + struct.pack(">61f", *values)

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False, livelinkface_port=0))
    await server.start()
    phone = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", server.face_input.port)
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        start = {"type": "start", "version": 1, "source": "clip", "duration_s": 2.0}
        seen = []

        async def phone_talks():
            await asyncio.sleep(0.3)
            for garbage in (b"", b"\x06", b"\x07" + bytes(300), packet("iPhone", [0.5] * 61)[:-3]):
                phone.sendto(garbage, target)
            for step in range(1, 13):  # a new face every 0.1 s, JawOpen = step / 20
                values = [0.0] * 61
                values[CURVE_INDEX["JawOpen"]] = step / 20
                phone.sendto(packet("iPhone", values), target)
                seen.append(step / 20)
                await asyncio.sleep(0.1)

        bound, other, plain, _ = await asyncio.wait_for(
            asyncio.gather(
                run_session(url, {**start, "subject": "Body", "face_subject": "iPhone"}, clip_inputs(["bye"], send_end=False)),
                run_session(url, {**start, "subject": "Other", "face_subject": "iPad"}, clip_inputs(["bye"], send_end=False)),
                run_session(url, {**start, "subject": "Plain"}, clip_inputs(["bye"], send_end=False)),
                phone_talks(),
            ),
            scaled(30),
        )
    finally:
        phone.close()
        await server.stop()
    assert tuple(bound.ready["curves"]) == ARKIT_CURVES and len(bound.frames) == 60
    jaw = [frame["curves"]["JawOpen"] for frame in bound.frames]
    assert jaw[0] == 0.0  # at rest before the phone's first packet
    assert [value for value in dict.fromkeys(jaw) if value] == seen  # every face, in order, none skipped
    runs = [jaw.count(value) for value in seen[:-1]]
    assert max(runs) <= 5, runs  # each held ~3 frames (0.1 s at 30 fps), not late by a burst
    assert {frame["curves"]["JawOpen"] for frame in other.frames} == {0.0}  # the iPad never sent
    assert "curves" not in plain.ready and all("curves" not in frame for frame in plain.frames)
    dropped = server.metrics.livelinkface_packets_dropped_total
    assert dropped["truncated"] == 2 and dropped["bad_version"] == 1 and dropped["bad_length"] == 1
    assert server.metrics.livelinkface_packets_received_total == 12


@pytest.mark.sockets
async def test_a_face_subject_without_a_listener_is_refused_with_a_reason():
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig
    from gesturestream.tools.client.run import SessionRefused, clip_inputs, run_session

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        start = {"type": "start", "version": 1, "source": "clip", "face_subject": "iPhone"}
        with pytest.raises(SessionRefused) as refused:
            await asyncio.wait_for(run_session(f"ws://127.0.0.1:{server.ws_port}/", start, clip_inputs(["bye"])), scaled(10))
    finally:
        await server.stop()
    assert refused.value.error["code"] == "unsupported_option" and "--livelinkface-port" in refused.value.error["message"]


@pytest.mark.sockets
async def test_a_speech_session_can_take_its_face_from_a_phone(onnx_model):
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig
    from gesturestream.tools.client.run import read_speech_pcm16, run_session, speech_inputs

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, livelinkface_port=0), model=onnx_model)
    await server.start()
    phone = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        values = np.linspace(0.0, 0.6, 61)
        face = livelinkface.encode(LiveLinkFacePacket("phone", "iPhone", 1, 0.0, 60, 1, tuple(values.tolist())))
        pcm, rate = read_speech_pcm16(SPEECH_WAV)
        pcm = pcm[: 2 * rate]
        start = {"type": "start", "version": 1, "source": "speech", "sample_rate_hz": rate, "face_subject": "iPhone"}

        async def keep_sending():
            while True:
                phone.sendto(face, ("127.0.0.1", server.face_input.port))
                await asyncio.sleep(0.05)

        sender = asyncio.ensure_future(keep_sending())
        try:
            result = await asyncio.wait_for(
                run_session(f"ws://127.0.0.1:{server.ws_port}/", start, speech_inputs(pcm, rate, [], 100, realtime=True)),
                scaled(60),
            )
        finally:
            sender.cancel()
    finally:
        phone.close()
        await server.stop()
    assert tuple(result.ready["curves"]) == ARKIT_CURVES and len(result.frames) == 30
    for frame in result.frames:  # the phone's face, not the speech face
        np.testing.assert_allclose([frame["curves"][name] for name in ARKIT_CURVES], values, atol=1e-6)
