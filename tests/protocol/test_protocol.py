"""Pure protocol tests: no event loop, no sockets."""

import json
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest

from gesturestream.protocol import messages
from gesturestream.protocol.codec import encode_json, encode_msgpack
from gesturestream.protocol.errors import ERROR_CODES, PeerError
from gesturestream.protocol.formats import (
    CURVE_DECIMALS,
    ArraysMsgpack,
    LiveLinkJson,
    arrays_bodies,
    livelink_bodies,
    livelink_body,
    livelink_datagram,
)
from gesturestream.protocol.framing import HEADER, KIND_AUDIO, KIND_JSON, KIND_MSGPACK, FrameDecoder, encode_frame
from gesturestream.protocol.messages import Audio, ClipOptions, End, Play, SpeechOptions, Start, Words, parse_client_message
from gesturestream.protocol.session import ServerProtocol, State

pytestmark = pytest.mark.unit

SCHEMA = json.loads((Path(messages.__file__).parent / "schema.json").read_text())


def validator(definition: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator({"$ref": f"#/$defs/{definition}", "$defs": SCHEMA["$defs"]})


START = {"type": "start", "version": 1}

# ---------------------------------------------------------------- framing


def test_frames_split_at_every_byte_come_out_whole():
    stream = b"".join(
        encode_frame(kind, payload)
        for kind, payload in [(KIND_JSON, b'{"type":"end"}'), (KIND_AUDIO, b"\x01\x02" * 50), (KIND_MSGPACK, b"")]
    )
    decoder = FrameDecoder(1024)
    frames = []
    for byte in stream:
        frames += decoder.receive_data(bytes([byte]))
    assert [(f.kind, f.payload) for f in frames] == [
        (KIND_JSON, b'{"type":"end"}'),
        (KIND_AUDIO, b"\x01\x02" * 50),
        (KIND_MSGPACK, b""),
    ]
    decoder.receive_eof()


def test_oversized_length_is_refused_before_the_payload_is_buffered():
    decoder = FrameDecoder(1000)
    with pytest.raises(PeerError) as caught:
        decoder.receive_data(HEADER.pack(2**40, KIND_AUDIO))  # the header alone, no payload
    assert caught.value.code == "payload_too_large" and caught.value.fatal
    assert decoder.buffered_bytes <= HEADER.size  # the header, none of the 1 TiB


def test_frames_before_a_bad_header_are_delivered_first():
    decoder = FrameDecoder(1000)
    good = encode_frame(KIND_JSON, b"{}")
    frames = decoder.receive_data(good + HEADER.pack(5, ord("?")) + b"hello")
    assert len(frames) == 1
    with pytest.raises(PeerError, match="kind"):
        decoder.receive_data(b"")


def test_truncated_frame_at_end_of_stream():
    decoder = FrameDecoder(1000)
    assert decoder.receive_data(encode_frame(KIND_JSON, b'{"type":"end"}')[:-3]) == []
    with pytest.raises(PeerError) as caught:
        decoder.receive_eof()
    assert caught.value.code == "malformed_frame"


# ---------------------------------------------------------------- messages


def test_start_defaults_and_full_form():
    assert parse_client_message(START) == Start()
    full = {
        **START,
        "subject": "Avatar",
        "source": "speech",
        "speaker": 3,
        "sample_rate_hz": 48000,
        "audio_format": "f32le",
        "format": "arrays",
        "encoding": "msgpack",
        "pacing": "asap",
        "rotation_order": "wxyz",
        "coordinates": "unity",
        "duration_s": 2.5,
        "token": "t",
    }
    parsed = parse_client_message(full)
    assert isinstance(parsed, Start) and parsed.format == "arrays" and parsed.duration_s == 2.5
    assert parsed.speech == SpeechOptions(speaker=3, sample_rate_hz=48000, audio_format="f32le")
    # The wire is flat: a clip start may carry speech fields; they are checked, and the
    # session keeps its own source's block.
    clip = parse_client_message({**full, "source": "clip"})
    assert isinstance(clip, Start) and clip.options == ClipOptions()
    with pytest.raises(TypeError, match="no speech options"):
        _ = clip.speech
    with pytest.raises(PeerError) as refused:
        parse_client_message({**full, "source": "clip", "sample_rate_hz": 12345})
    assert refused.value.code == "unsupported_sample_rate"
    with pytest.raises(TypeError, match="takes SpeechOptions"):
        Start(source="speech")  # a start in code names its source's block too


BAD_MESSAGES = [
    ([1, 2], "malformed_message"),
    ({"version": 1}, "invalid_message"),
    ({"type": 5}, "invalid_message"),
    ({"type": "dance"}, "unknown_message_type"),
    ({"type": "start"}, "invalid_message"),
    ({**START, "version": 2}, "unsupported_version"),
    ({**START, "version": "1"}, "invalid_message"),
    ({**START, "format": "fbx"}, "unsupported_option"),
    ({**START, "encoding": "xml"}, "unsupported_option"),
    ({**START, "coordinates": "blender"}, "unsupported_option"),
    ({**START, "sample_rate_hz": 12345}, "unsupported_sample_rate"),
    ({**START, "sample_rate_hz": 16000.5}, "invalid_message"),
    ({**START, "audio_format": "mp3"}, "unsupported_audio_format"),
    ({**START, "speaker": -1}, "invalid_message"),
    ({**START, "speaker": True}, "invalid_message"),
    ({**START, "subject": ""}, "invalid_message"),
    ({**START, "subject": "Avatär"}, "invalid_message"),
    ({**START, "duration_s": -1}, "invalid_message"),
    ({**START, "colour": "red"}, "invalid_message"),
    ({"type": "words", "words": "hello"}, "invalid_message"),
    ({"type": "words", "words": [{"word": "hi", "start_s": 1.0}]}, "invalid_message"),
    ({"type": "words", "words": [{"word": "hi", "start_s": 2.0, "end_s": 1.0}]}, "invalid_message"),
    ({"type": "words", "words": [{"word": "hi", "start_s": "0", "end_s": 1.0}]}, "invalid_message"),
    ({"type": "play"}, "invalid_message"),
    ({"type": "play", "clip": "bye", "loop": "yes"}, "invalid_message"),
    ({"type": "play", "clip": "bye", "blend_s": 60}, "invalid_message"),
    ({"type": "end", "now": True}, "invalid_message"),
]


@pytest.mark.parametrize("obj, code", BAD_MESSAGES)
def test_bad_messages_get_their_code(obj, code):
    with pytest.raises(PeerError) as caught:
        parse_client_message(obj)
    assert caught.value.code == code
    assert caught.value.message


GOOD_CLIENT_MESSAGES = [
    START,
    {**START, "speaker": None, "duration_s": None, "token": None},
    {**START, "sample_rate_hz": 16000.0, "speaker": 2.0},  # JSON numbers: 16000.0 is 16000
    {"type": "words", "words": []},
    {"type": "words", "words": [{"word": "hello", "start_s": 0.1, "end_s": 0.4}]},
    {"type": "play", "clip": "bye", "loop": True, "blend_s": 0.5, "at_s": 1.0},
    {"type": "end"},
]


@pytest.mark.parametrize("obj", GOOD_CLIENT_MESSAGES)
def test_schema_accepts_what_the_code_accepts(obj):
    parse_client_message(obj)
    validator("client_message").validate(obj)


# What JSON Schema cannot say: an interval's end before its start.
SEMANTIC_ONLY = [{"type": "words", "words": [{"word": "hi", "start_s": 2.0, "end_s": 1.0}]}]


@pytest.mark.parametrize("obj, code", [(o, c) for o, c in BAD_MESSAGES if isinstance(o, dict) and o not in SEMANTIC_ONLY])
def test_schema_rejects_what_the_code_rejects(obj, code):
    assert not validator("client_message").is_valid(obj)


def test_schema_enums_are_the_codes_constants():
    start = SCHEMA["$defs"]["start"]["properties"]
    assert tuple(start["source"]["enum"]) == messages.SOURCES
    assert tuple(start["format"]["enum"]) == messages.FRAME_FORMATS
    assert tuple(start["encoding"]["enum"]) == messages.ENCODINGS
    assert tuple(start["pacing"]["enum"]) == messages.PACINGS
    assert tuple(start["rotation_order"]["enum"]) == messages.ROTATION_ORDERS
    assert tuple(start["coordinates"]["enum"]) == messages.COORDINATES
    assert tuple(start["audio_format"]["enum"]) == messages.AUDIO_FORMATS
    assert tuple(start["sample_rate_hz"]["enum"]) == messages.SAMPLE_RATES_HZ
    assert set(start) - {"type"} == messages.START_FIELDS  # the wire is flat: common fields and every source's
    assert SCHEMA["$defs"]["error"]["properties"]["code"]["enum"] == list(ERROR_CODES)


def test_server_messages_validate_against_the_schema():
    names, parents = ("Root", "Spine"), (-1, 0)
    body = livelink_body(names, parents, np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    for message in (
        messages.FrameMessage(seq=0, time_s=0.0, body=body),
        messages.FrameMessage(seq=3, time_s=0.1, body={"locations": [[0, 0, 0]], "rotations": [[0, 0, 0, 1]]}),
        messages.Dropped(count=2, total=5),
        messages.EndMessage(frames=10, dropped=0, reason="complete"),
        messages.ErrorMessage(code="bad_audio", message="x", fatal=False),
    ):
        validator("server_message").validate(message.to_wire())
    validator("livelink_datagram").validate(livelink_datagram("Avatar", body["joints"]))
    assert list(body["joints"][0]) == ["Name", "Parent", "Location", "Rotation", "Scale"]


@pytest.mark.parametrize("rotation_width", [4, 3])
def test_livelink_json_template_writes_the_numbers_json_dumps_writes(rotation_width):
    """JSON sessions' livelink frames come from a per-skeleton template: parsed, each
    frame equals the records through json.dumps exactly (names with quotes, a percent
    sign and non-ASCII; tiny negatives, halves at the sixth decimal, large values)."""
    names, parents = ('Hips "root"', "Spine%d", "Kopfé", "Hand\\L"), (-1, 0, 1, 2)
    rng = np.random.default_rng(0)
    locations = rng.normal(scale=80.0, size=(6, 4, 3))
    rotations = rng.normal(size=(6, 4, rotation_width)) * (180.0 if rotation_width == 3 else 1.0)
    locations[0, 0] = [-4e-7, 1234567.0000005, 2.5e-6]
    rotations[1, 1, :3] = [-0.0, 1e-300, -0.9999995]
    expected = livelink_bodies(names, parents, locations, rotations)
    texts = LiveLinkJson(names, parents, rotation_width).members(locations, rotations)
    assert len(texts) == 6
    for time_s, (text, body) in enumerate(zip(texts, expected, strict=True)):
        message = messages.FrameMessage(seq=time_s, time_s=time_s / 30, body_json=text)
        assert json.loads(message.json_text()) == json.loads(
            encode_json(messages.FrameMessage(time_s, time_s / 30, body).to_wire())
        )
        assert message.to_wire() == {"type": "frame", "seq": time_s, "time_s": time_s / 30, **body}
    rotations[2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        LiveLinkJson(names, parents, rotation_width).members(locations, rotations)


@pytest.mark.parametrize("curves", [0, 2])
def test_livelink_json_with_locations_at_rest_baked_in_writes_the_same_text(curves):
    """Joints whose Location is the rest one in every frame of a call come from a
    template with those numbers written in: the text is exactly the plain template's
    (a rest of -0.0 and a location of +0.0, a joint at rest in some frames only, a
    location one rounding step off its rest)."""
    names, parents = ("Root", "Hips", "Spine", "Head", "Hand"), (-1, 0, 1, 2, 3)
    rng = np.random.default_rng(1)
    rest = rng.normal(scale=30.0, size=(5, 3))
    rest[2] = [-0.0, 0.0, 12.5]
    frames = 7
    locations = np.repeat(rest[None], frames, axis=0)
    locations[:, 0] = rng.normal(size=(frames, 3))  # the root moves
    locations[:, 2, 0] = 0.0  # +0.0 where the rest has -0.0: the same text
    locations[3, 3] += 0.3  # at rest in 6 frames of 7: not baked for this call
    locations[:, 4, 1] += 1e-6  # one rounding step off: not baked
    rotations = rng.normal(size=(frames, 5, 4))
    curve_names = ("jawOpen", "blink")[:curves]
    curve_values = rng.random((frames, curves)) if curves else None
    plain = LiveLinkJson(names, parents, 4, curve_names).members(locations, rotations, curve_values)
    baked = LiveLinkJson(names, parents, 4, curve_names, rest_locations=rest)
    assert baked.members(locations, rotations, curve_values) == plain
    one_at_a_time = [
        baked.members(locations[i : i + 1], rotations[i : i + 1], None if curves == 0 else curve_values[i : i + 1])[0]
        for i in range(frames)
    ]
    assert one_at_a_time == plain
    assert len(baked._templates) >= 2  # a call with joint 3 at rest and one without


def test_livelink_json_curves_at_zero_come_from_a_template_and_parse_as_json_dumps_writes():
    """A face's curves are mostly exactly 0: those at 0 in every frame of a call are
    written into the curves' pieces; the rest are texts of 1e-4 steps from a table
    within +-1 and formatted beyond it. Parsed, each frame still equals json.dumps of
    the records and curves at CURVE_DECIMALS (a curve 0 in some frames only, -0.0,
    values that round to 0 or to -0.0, to +-1 exactly, beyond +-1, every curve at 0,
    none at 0), and a non-finite curve is refused."""
    names, parents = ("Root", "Jaw"), (-1, 0)
    curve_names = ("JawOpen", "Mouth%Close", "EyeBlinkLeft", "TongueOut", "CheekPuff", "HeadYaw")
    rng = np.random.default_rng(2)
    locations, rotations = rng.normal(size=(4, 2, 3)), rng.normal(size=(4, 2, 4))
    curves = rng.random((4, 6))
    curves[:, 1] = 0.0  # at rest in every frame
    curves[:, 3] = [-0.0, 4e-5, -4e-5, 0.0]  # each rounds to 0 at 4 decimals
    curves[1:, 4] = 0.0  # at rest in 3 frames of 4
    curves[:, 5] = [-1.0, 0.99996, -0.99996, 1e-4]  # the table's ends and its first step
    writer = LiveLinkJson(names, parents, 4, curve_names)
    for values in (curves, np.zeros_like(curves), curves + 1.0, -3.5 * curves):
        expected = livelink_bodies(names, parents, locations, rotations, curve_names, values)
        texts = writer.members(locations, rotations, values)
        for seq, (text, body) in enumerate(zip(texts, expected, strict=True)):
            message = messages.FrameMessage(seq=seq, time_s=seq / 30, body_json=text)
            wire = encode_json(messages.FrameMessage(seq, seq / 30, body).to_wire())
            assert json.loads(message.json_text()) == json.loads(wire)
            parsed = json.loads(message.json_text())["curves"]
            assert list(parsed.values()) == np.round(values[seq], CURVE_DECIMALS).tolist()
    assert len(writer._curve_templates) == 4  # one per set of curves at rest
    first = writer.members(locations, rotations, curves)[0]
    assert '"Mouth%Close":0.0000,' in first and '"TongueOut":0.0000,' in first and '"HeadYaw":-1.0000}' in first
    for bad in (np.inf, np.nan):
        curves[2, 0] = bad
        with pytest.raises(ValueError, match="non-finite"):
            writer.members(locations, rotations, curves)


@pytest.mark.parametrize("joints", [4, 22, 83])
def test_arrays_msgpack_writer_gives_the_bytes_msgpack_packb_gives(joints):
    """msgpack sessions' arrays frames are written from numpy: byte for byte the message
    msgpack.packb makes of the lists (array headers for fewer and more than 15 joints,
    tiny negatives, large values, seq and time of every msgpack integer width)."""
    rng = np.random.default_rng(joints)
    locations = rng.normal(scale=80.0, size=(4, joints, 3))
    rotations = rng.normal(size=(4, joints, 4))
    locations[0, 0] = [-4e-7, 1234567.0000005, 2.5e-6]
    packed = ArraysMsgpack(joints).members(locations, rotations)
    bodies = arrays_bodies(locations, rotations)
    for seq, (raw, body) in zip((0, 200, 70000, 2**33), zip(packed, bodies, strict=True), strict=True):
        fast = messages.FrameMessage(seq=seq, time_s=seq / 30, body_msgpack=raw)
        slow = messages.FrameMessage(seq=seq, time_s=seq / 30, body=body)
        assert fast.msgpack_bytes() == encode_msgpack(slow.to_wire())
        assert fast.to_wire() == slow.to_wire()
    protocol = started(encoding="msgpack")
    assert protocol.encode(messages.FrameMessage(seq=1, time_s=0.5, body_msgpack=packed[1])) == encode_msgpack(
        messages.FrameMessage(seq=1, time_s=0.5, body=bodies[1]).to_wire()
    )


# ---------------------------------------------------------------- the state machine


def started(source: str = "clip", encoding: str = "json", audio_format: str = "pcm_s16le") -> ServerProtocol:
    protocol = ServerProtocol()
    start = protocol.receive_text(encode_json({**START, "source": source, "encoding": encoding, "audio_format": audio_format}))
    assert isinstance(start, Start)
    protocol.accept_start(start)
    ready = messages.Ready("id", 30.0, "s", source, "livelink", encoding, "realtime", {}, {}, (), 16, None)
    protocol.encode(ready)
    assert protocol.state is State.STREAMING
    return protocol


def code_of(call) -> str:
    with pytest.raises(PeerError) as caught:
        call()
    return caught.value.code


def test_input_before_start_is_refused_not_a_crash():
    protocol = ServerProtocol()
    assert code_of(lambda: protocol.receive_binary(b"\x00\x01" * 100)) == "not_started"
    assert (
        code_of(lambda: protocol.receive_frame(next(iter(FrameDecoder(99).receive_data(encode_frame(KIND_AUDIO, b"ab"))))))
        == "not_started"
    )
    assert code_of(lambda: protocol.receive_text('{"type":"end"}')) == "not_started"
    assert code_of(lambda: protocol.receive_text("{not json")) == "malformed_message"
    assert protocol.state is State.AWAITING_START
    assert isinstance(protocol.receive_text(encode_json(START)), Start)


def test_msgpack_start_over_websocket_binary():
    protocol = ServerProtocol()
    assert isinstance(protocol.receive_binary(msgpack.packb(START)), Start)
    assert protocol.encoding == "msgpack"


def test_transitions_in_a_clip_session():
    protocol = started("clip")
    assert isinstance(protocol.receive_text('{"type":"play","clip":"bye"}'), Play)
    assert code_of(lambda: protocol.receive_binary(b"\x00\x00")) == "unexpected_input"
    assert code_of(lambda: protocol.receive_text('{"type":"words","words":[]}')) == "unexpected_input"
    assert code_of(lambda: protocol.receive_text(encode_json(START))) == "already_started"
    assert isinstance(protocol.receive_text('{"type":"end"}'), End)
    assert protocol.state is State.DRAINING
    assert code_of(lambda: protocol.receive_text('{"type":"play","clip":"bye"}')) == "already_ended"
    protocol.encode(messages.EndMessage(1, 0, "client_end"))
    assert protocol.state is State.CLOSED


def test_audio_checks_in_a_speech_session():
    protocol = started("speech")
    assert isinstance(protocol.receive_binary(b"\x00\x00" * 160), Audio)
    assert code_of(lambda: protocol.receive_binary(b"\x00\x00\x00")) == "bad_audio"  # half a sample
    assert code_of(lambda: protocol.receive_binary(b"")) == "bad_audio"
    assert isinstance(protocol.receive_text('{"type":"words","words":[{"word":"hi","start_s":0,"end_s":0.2}]}'), Words)
    assert code_of(lambda: protocol.receive_text('{"type":"play","clip":"bye"}')) == "unexpected_input"
    floats = started("speech", audio_format="f32le")
    assert isinstance(floats.receive_binary(np.zeros(160, "<f4").tobytes()), Audio)
    assert code_of(lambda: floats.receive_binary(np.full(4, np.nan, "<f4").tobytes())) == "bad_audio"
    assert code_of(lambda: floats.receive_binary(np.full(4, 12345.0, "<f4").tobytes())) == "bad_audio"  # int16 sent as float


def test_msgpack_session_audio_and_replies():
    protocol = started("speech", encoding="msgpack")
    message = protocol.receive_binary(msgpack.packb({"type": "audio", "data": b"\x01\x00" * 10}, use_bin_type=True))
    assert isinstance(message, Audio) and len(message.data) == 20
    reply = protocol.encode(messages.ErrorMessage("bad_audio", "x", False))
    assert isinstance(reply, bytes) and msgpack.unpackb(reply)["code"] == "bad_audio"
    frame = protocol.encode_frame(messages.Dropped(1, 1))
    assert frame[8] == KIND_MSGPACK


def test_fuzz_only_peer_errors_escape():
    """Random and mutated input never raises anything but PeerError."""
    rng = np.random.default_rng(11)
    seeds = [encode_json(m).encode() for m in GOOD_CLIENT_MESSAGES] + [msgpack.packb(m) for m in GOOD_CLIENT_MESSAGES]
    for _ in range(3000):
        seed = bytearray(seeds[rng.integers(len(seeds))])
        for _ in range(rng.integers(1, 4)):
            if seed:
                seed[rng.integers(len(seed))] = rng.integers(256)
        protocol = started("speech") if rng.random() < 0.5 else ServerProtocol()
        for feed, payload in ((protocol.receive_binary, bytes(seed)), (protocol.receive_text, seed.decode("utf-8", "replace"))):
            try:
                feed(payload)  # type: ignore[operator]
            except PeerError as error:
                assert error.code in ERROR_CODES
        decoder = FrameDecoder(4096)
        try:
            for frame in decoder.receive_data(bytes(seed)):
                protocol.receive_frame(frame)
            decoder.receive_eof()
        except PeerError as error:
            assert error.code in ERROR_CODES


def test_the_protocol_and_the_pipeline_agree_on_the_largest_gain():
    """`start.gain` / `style.gain` are refused above protocol's MAX_GAIN and the pipeline
    refuses gains above its own: the import contract keeps the two packages apart, so
    the one number is written twice and must stay the same."""
    from gesturestream.models.speech import pipeline_parts
    from gesturestream.protocol import messages

    assert messages.MAX_GAIN == pipeline_parts.MAX_GAIN


def test_a_words_message_holds_at_most_max_words_per_message_and_the_schema_says_so():
    """Each word costs the server's loop ~6 us to check: a 20,000-word message took it
    0.1 s. The parser and the schema agree on the cap."""
    word = {"word": "hi", "start_s": 0.0, "end_s": 0.1}
    most = messages.MAX_WORDS_PER_MESSAGE
    assert len(parse_client_message({"type": "words", "words": [word] * most}).words) == most
    with pytest.raises(PeerError) as refused:
        parse_client_message({"type": "words", "words": [word] * (most + 1)})
    assert refused.value.code == "invalid_message" and f"at most {most}" in refused.value.message
    words = validator("words")
    assert words.is_valid({"type": "words", "words": [word] * most})
    assert not words.is_valid({"type": "words", "words": [word] * (most + 1)})
