"""Golden recordings: what a fixed clip session and a fixed speech session put on the
wire, in every frame format, encoding and coordinate convention, plus the JSONLiveLink
datagrams of the UDP output. Captured from a real server (WebSocket, port 0) with the
bundled clips and the bundled default model, so a refactor can show it changed nothing.

- Clip sessions (BVH keyframes and Slerp in numpy): the exact bytes, stored as the first
  16 hex digits of a SHA-256 per message (and per datagram) in tests/golden/recordings.json.
- Speech sessions: the numbers, not the bytes. The model's arithmetic (onnxruntime's
  and OpenBLAS's kernels) is chosen per CPU, so another processor rounds the 6th decimal
  of some frames the other way (seen: an AMD EPYC without AVX-512 against the Intel
  machine of the first capture, first byte difference at frame 78 of 384, the code
  unchanged). Each speech stream, in every format and convention, is decoded back to
  the skeleton's authored local transforms and compared with one reference,
  tests/golden/speech_reference.npz, within SPEECH_TOLERANCE.

Regenerate (only when the output is meant to change, e.g. a new default model; then
capture with the code *before* any refactor, in a worktree of that commit):

    python -m tests.golden_capture tests/golden/recordings.json
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np
import websockets

FIXTURES = Path(__file__).parent / "fixtures"
SPEECH_WAV = FIXTURES / "speech_hello.wav"
SPEECH_TSV = FIXTURES / "speech_hello.tsv"
GOLDEN = Path(__file__).parent / "golden" / "recordings.json"
SPEECH_REFERENCE = Path(__file__).parent / "golden" / "speech_reference.npz"
# How far a speech stream may be from the reference. Measured on the capture's machine:
# the same code gives 5.2e-5 cm (the wire's 6 decimals in metres, Unity's convention) and
# 6e-7 (quaternion components); with onnxruntime's graph optimisations off (other kernels,
# other rounding: a stand-in for another CPU) 5.2e-5 cm and 1.1e-6; any OPENBLAS_CORETYPE
# the same. The bounds are 20x and 90x those, far under what a change of the code moves.
SPEECH_TOLERANCE = {"location_cm": 1e-3, "rotation": 1e-4}

# (name, start fields): every frame format, both encodings, both rotation orders, the
# three coordinate conventions.
VARIANTS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("livelink-json-authored", {"format": "livelink", "encoding": "json"}),
    ("livelink-euler-json-authored", {"format": "livelink-euler", "encoding": "json"}),
    ("arrays-msgpack-authored", {"format": "arrays", "encoding": "msgpack"}),
    ("livelink-json-unreal", {"format": "livelink", "encoding": "json", "coordinates": "unreal"}),
    ("livelink-json-unity", {"format": "livelink", "encoding": "json", "coordinates": "unity"}),
    (
        "livelink-msgpack-unity-wxyz",
        {"format": "livelink", "encoding": "msgpack", "coordinates": "unity", "rotation_order": "wxyz"},
    ),
    ("arrays-json-unreal", {"format": "arrays", "encoding": "json", "coordinates": "unreal"}),
)
CLIP_SECONDS = 3.0
# Clip sessions pace in real time; plays are scheduled ahead (at_s) so the frames do not
# depend on when the messages arrive.
CLIP_PLAYS = (
    {"type": "play", "clip": "bye", "at_s": 0.5, "blend_s": 0.3},
    {"type": "play", "clip": "wave_right_hand", "at_s": 1.6, "blend_s": 0.4},
)
SPEECH_START = {"source": "speech", "pacing": "asap", "speaker": 2, "seed": 7, "sample_rate_hz": 22050, "words_wait_s": 1.0}
CHUNK_SAMPLES = 2205  # 0.1 s at 22.05 kHz


def _digest(data: bytes | str) -> str:
    # 64 bits per message: enough to notice any change, a third of the file.
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()[:16]


def _as_msgpack(item: bytes | str) -> bytes:
    """A msgpack session's WebSocket client writes every message as msgpack, audio as
    ``{"type": "audio", "data": <bin>}`` (docs/PROTOCOL.md)."""
    import msgpack

    obj = json.loads(item) if isinstance(item, str) else {"type": "audio", "data": item}
    return bytes(msgpack.packb(obj))


def _type(message: bytes | str) -> str:
    if isinstance(message, str):
        return str(json.loads(message).get("type"))
    import msgpack

    return str(msgpack.unpackb(message).get("type"))


def _decode(message: bytes | str) -> dict[str, Any]:
    import msgpack

    return dict(json.loads(message) if isinstance(message, str) else msgpack.unpackb(message))


async def _session(url: str, start: dict[str, Any], inputs: list[bytes | str]) -> tuple[dict[str, Any], list[bytes | str]]:
    """The ready message and every frame message of one session, raw as it came off the socket."""
    frames: list[bytes | str] = []
    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(json.dumps({"type": "start", "version": 1, **start}))
        ready = await ws.recv()
        assert _type(ready) == "ready", ready
        for item in inputs:
            await ws.send(_as_msgpack(item) if start.get("encoding") == "msgpack" else item)
        await ws.send(json.dumps({"type": "end"}))
        async for message in ws:
            kind = _type(message)
            if kind == "frame":
                frames.append(message)
            elif kind == "end":
                break
            elif kind == "error":
                raise RuntimeError(f"server error: {message!r}")
    return _decode(ready), frames


def authored_transforms(ready: dict[str, Any], frames: list[bytes | str]) -> tuple[np.ndarray, np.ndarray]:
    """A session's frames as the skeleton's authored local locations (F, J, 3) and xyzw
    rotations (F, J, 4, sign made canonical), whatever format and convention it used."""
    from gesturestream.models.motion.conventions import CONVENTIONS
    from gesturestream.models.motion.rotations import quat_canonical
    from gesturestream.tools.client.frames import frame_arrays

    convention = CONVENTIONS[ready["conventions"]["coordinates"]]
    arrays = [frame_arrays(_decode(frame), ready) for frame in frames]
    locations = convention.to_authored_locations(np.array([a for a, _ in arrays]))
    rotations = quat_canonical(convention.to_authored_rotations(np.array([b for _, b in arrays])))
    return locations, rotations


def datagram_transforms(datagrams: list[bytes], coordinates: str) -> tuple[np.ndarray, np.ndarray]:
    """JSONLiveLink datagrams ({subject: bones}) as authored local transforms, as above."""
    from gesturestream.models.motion.conventions import CONVENTIONS
    from gesturestream.models.motion.rotations import quat_canonical

    convention = CONVENTIONS[coordinates]
    bones = [next(iter(json.loads(data).values())) for data in datagrams]
    locations = np.array([[bone["Location"] for bone in frame] for frame in bones], dtype=np.float64)
    rotations = np.array([[bone["Rotation"] for bone in frame] for frame in bones], dtype=np.float64)
    return convention.to_authored_locations(locations), quat_canonical(convention.to_authored_rotations(rotations))


def _speech_inputs() -> list[bytes | str]:
    import soundfile

    from gesturestream.models.dataset.genea import read_words

    samples, rate = soundfile.read(SPEECH_WAV, dtype="int16")
    assert rate == 22050
    words = [{"word": w.word, "start_s": w.start_s, "end_s": w.end_s} for w in read_words(SPEECH_TSV)]
    inputs: list[bytes | str] = [json.dumps({"type": "words", "words": words})]
    pcm = np.asarray(samples, "<i2")
    inputs += [pcm[i : i + CHUNK_SAMPLES].tobytes() for i in range(0, len(pcm), CHUNK_SAMPLES)]
    return inputs


async def capture() -> dict[str, Any]:
    """The recordings: {session name: [sha256 of each frame message]} and the UDP
    datagrams' digests (sorted by subject, then in arrival order)."""
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig
    from gesturestream.server.sinks.jsonlivelink_udp import JsonLiveLinkUdpSettings

    received: list[bytes] = []

    class Receiver(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: Any) -> None:
            received.append(data)

    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(Receiver, local_addr=("127.0.0.1", 0))
    transport.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    target = transport.get_extra_info("sockname")[:2]
    config = ServerConfig(
        ws_port=0, tcp_port=None, sinks={"jsonlivelink-udp": JsonLiveLinkUdpSettings(target)}, inference="thread"
    )
    server = GestureServer(config)
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        clip_inputs: list[bytes | str] = [json.dumps(play) for play in CLIP_PLAYS]
        clip_runs = [
            _session(url, {"source": "clip", "subject": f"clip-{name}", "duration_s": CLIP_SECONDS, **fields}, clip_inputs)
            for name, fields in VARIANTS
        ]
        clip_frames = [frames for _, frames in await asyncio.gather(*clip_runs)]  # together: one real-time run
        speech_runs = []
        for name, fields in VARIANTS:  # one at a time: each alone in its batches
            speech_runs.append(await _session(url, {**SPEECH_START, "subject": f"speech-{name}", **fields}, _speech_inputs()))
        await asyncio.sleep(0.2)
    finally:
        await server.stop()
    transport.close()
    datagrams: dict[str, list[bytes]] = {}
    for data in received:
        datagrams.setdefault(next(iter(json.loads(data))), []).append(data)
    sessions: dict[str, list[str]] = {}
    for (name, _), frames in zip(VARIANTS, clip_frames, strict=True):
        sessions[f"clip-{name}"] = [_digest(f) for f in frames]
    speech = {
        f"sessions/speech-{name}": authored_transforms(ready, frames)
        for (name, _), (ready, frames) in zip(VARIANTS, speech_runs, strict=True)
    }
    for subject, data in sorted(datagrams.items()):
        if subject.startswith("speech-"):
            speech[f"udp/{subject}"] = datagram_transforms(data, config.sinks["jsonlivelink-udp"].coordinates)
    udp = {subject: [_digest(d) for d in data] for subject, data in sorted(datagrams.items()) if subject.startswith("clip-")}
    return {"sessions": sessions, "udp": udp, "speech": speech}


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else GOLDEN
    recordings = asyncio.run(capture())
    out.parent.mkdir(parents=True, exist_ok=True)
    speech = recordings.pop("speech")
    out.write_text(json.dumps(recordings, indent=1) + "\n")
    locations, rotations = speech["sessions/speech-livelink-json-authored"]
    np.savez_compressed(
        out.parent / SPEECH_REFERENCE.name, locations=locations.astype(np.float32), rotations=rotations.astype(np.float32)
    )
    counts = {name: len(digests) for name, digests in recordings["sessions"].items()}
    print(
        json.dumps(
            {"sessions": counts, "udp": {k: len(v) for k, v in recordings["udp"].items()}, "speech frames": len(locations)},
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
