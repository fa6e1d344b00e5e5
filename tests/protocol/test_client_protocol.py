"""The client side of the protocol, Sans-I/O (protocol/client.py), against the server's
own state machine (protocol/session.py): what one writes the other reads, on both
transports and in both encodings; mistakes are caught before they are sent."""

import pytest

from gesturestream.protocol import client as messages
from gesturestream.protocol import messages as server_messages
from gesturestream.protocol.client import ClientProtocol, ClientState
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.framing import FrameDecoder
from gesturestream.protocol.messages import Audio, End, Play, Start, Words
from gesturestream.protocol.session import ServerProtocol, State

pytestmark = pytest.mark.unit


def _ready(protocol: ServerProtocol, start: Start) -> bytes | str:
    protocol.accept_start(start)
    ready = server_messages.Ready("id", 30.0, "s", start.source, start.format, start.encoding, "asap", {}, {}, (), 16, None)
    return protocol.encode(ready)


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_a_websocket_session_both_ways(encoding):
    client, server = ClientProtocol("websocket"), ServerProtocol()
    start = server.receive_text(client.encode(messages.start(source="speech", encoding=encoding)))
    assert isinstance(start, Start) and start.encoding == encoding and client.state is ClientState.AWAITING_READY
    ready = client.receive_websocket(_ready(server, start))
    assert ready["type"] == "ready" and client.state is ClientState.STREAMING and client.encoding == encoding
    audio = client.encode_audio(b"\x01\x00" * 160)
    assert isinstance(audio, bytes)
    assert server.receive_binary(audio) == Audio(b"\x01\x00" * 160)
    said = client.encode(messages.words([{"word": "hi", "start_s": 0.0, "end_s": 0.2}]))
    assert isinstance(said, bytes if encoding == "msgpack" else str)
    heard = server.receive_binary(said) if isinstance(said, bytes) else server.receive_text(said)
    assert isinstance(heard, Words) and heard.words[0].word == "hi"
    closing = client.encode(messages.end())
    assert isinstance(server.receive_binary(closing) if isinstance(closing, bytes) else server.receive_text(closing), End)
    assert server.state is State.DRAINING
    client.receive_websocket(server.encode(server_messages.EndMessage(frames=0, dropped=0, reason="client_end")))
    assert client.state is ClientState.CLOSED


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_a_tcp_session_byte_by_byte(encoding):
    client, server, frames = ClientProtocol("tcp"), ServerProtocol(), FrameDecoder(1 << 20)
    (frame,) = frames.receive_data(client.encode(messages.start(encoding=encoding)))
    start = server.receive_frame(frame)
    assert isinstance(start, Start)
    server.accept_start(start)
    wire = server.encode_frame(server_messages.Ready("id", 30.0, "s", "clip", "livelink", encoding, "asap", {}, {}, (), 16, None))
    received = [m for byte in wire for m in client.receive_tcp(bytes([byte]))]  # split at every byte
    assert [m["type"] for m in received] == ["ready"] and client.encoding == encoding
    (frame,) = frames.receive_data(client.encode(messages.play("bye", blend_s=0.2, at_s=1.0 / 3)))
    assert server.receive_frame(frame) == Play(clip="bye", loop=False, blend_s=0.2, at_s=0.333333)
    (frame,) = frames.receive_data(client.encode_audio(b"\x00\x00"))
    with pytest.raises(PeerError) as refused:  # a clip session takes no binary payloads
        server.receive_frame(frame)
    assert refused.value.code == "unexpected_input"


def test_mistakes_are_caught_before_sending():
    with pytest.raises(ValueError, match="invalid_message"):
        messages.words([{"word": "hi", "start_s": 2.0, "end_s": 1.0}])
    with pytest.raises(ValueError, match="unsupported_option"):
        messages.start(format="fbx")
    with pytest.raises(ValueError):
        messages.style(gain=-1.0)
    with pytest.raises(ValueError):
        ClientProtocol("udp")
    with pytest.raises(ValueError, match="non-object"):
        ClientProtocol("websocket").receive_websocket("[1, 2]")
