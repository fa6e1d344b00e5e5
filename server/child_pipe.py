"""The pipe between the server and its inference processes: its typed messages and its
framing, both ends.

The messages (frozen dataclasses, read with ``match``): parent -> child ``OpenSession``,
``ToSession`` (one ``SessionInput``), ``CloseSession``; child -> parent ``ChildReady``,
``FramesMade`` (frames, samples the pipeline has taken in, late words), ``SessionFailed``
(an error code and a description), ``ChildMetrics`` (every 0.5 s).

One stream socket (a ``socket.socketpair``) carries batches of typed messages, each
batch one record: an 8-byte big-endian length, then the batch's pickle. Ours, written
down here and used on both ends, so neither side depends on how
``multiprocessing.Connection`` happens to frame its bytes (it has no public API for a
non-blocking reader on an event loop).

- ``encode(batch)``: the record for one batch;
- ``RecordReader``: bytes in, in any pieces, whole batches out (the parent's end, an
  asyncio protocol in server/inference_process.py, feeds it what arrives);
- ``BlockingEnd``: ``send`` / ``poll`` / ``recv`` over a blocking socket, for the child's
  loop and the parent's wait for the child's first message. It reads a record's bytes
  exactly (never past its end), so the socket can change hands after any record.
"""

from __future__ import annotations

import pickle
import select
import socket
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.speech.batch import PipelineFailure, PipelineOptions, SessionInput

HEADER_BYTES = 8


def encode(batch: list[Any]) -> bytes:
    payload = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
    return len(payload).to_bytes(HEADER_BYTES, "big") + payload


class RecordReader:
    """Whole batches out of bytes that arrive in any pieces."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[list[Any]]:
        buffer = self._buffer
        buffer += data
        batches = []
        start = 0
        while len(buffer) - start >= HEADER_BYTES:
            end = start + HEADER_BYTES + int.from_bytes(buffer[start : start + HEADER_BYTES], "big")
            if len(buffer) < end:
                break
            batches.append(pickle.loads(memoryview(buffer)[start + HEADER_BYTES : end]))
            start = end
        del buffer[:start]
        return batches


class BlockingEnd:
    """One end of the pipe on a blocking socket."""

    def __init__(self, sock: socket.socket) -> None:
        self.socket = sock

    def send(self, batch: list[Any]) -> None:
        self.socket.sendall(encode(batch))

    def poll(self, timeout_s: float | None = 0.0) -> bool:
        """True once there is something to read (a record, or the peer's end)."""
        return bool(select.select([self.socket], [], [], timeout_s)[0])

    def recv(self) -> list[Any]:
        """The next batch; EOFError once the peer has closed its end."""
        size = int.from_bytes(self._exactly(HEADER_BYTES), "big")
        return pickle.loads(self._exactly(size))

    def _exactly(self, count: int) -> bytes:
        parts, left = [], count
        while left:
            part = self.socket.recv(min(left, 1 << 20))
            if not part:
                raise EOFError("the other end of the pipe closed")
            parts.append(part)
            left -= len(part)
        return b"".join(parts)

    def close(self) -> None:
        self.socket.close()


# ------------------------------------------------------------------ parent -> child


@dataclass(frozen=True)
class OpenSession:
    session_id: str
    options: PipelineOptions


@dataclass(frozen=True)
class ToSession:
    session_id: str
    item: SessionInput


@dataclass(frozen=True)
class CloseSession:
    session_id: str


ToChild = OpenSession | ToSession | CloseSession


# ------------------------------------------------------------------ child -> parent


@dataclass(frozen=True)
class ChildReady:
    pass


@dataclass(frozen=True)
class FramesMade:
    session_id: str
    frames: list[MotionFrame]
    drained_samples: int  # input samples the pipeline has taken in, since the start
    late_words: int

    def __reduce__(self) -> tuple[Any, ...]:
        # Across the pipe as two stacked arrays, not two small ones per frame: 3,000
        # frames a second pickled 6.9 -> 3.1 us a frame, loaded 3.6 -> 1.7 (measured).
        frames = self.frames
        with_curves = [frame.curves is not None for frame in frames]
        if not frames or (any(with_curves) and not all(with_curves)):
            return (FramesMade, (self.session_id, frames, self.drained_samples, self.late_words))
        translations = np.stack([frame.translations for frame in frames])
        rotations = np.stack([frame.rotations for frame in frames])
        curves = np.stack([frame.curves for frame in frames]) if with_curves[0] else None  # type: ignore[misc]
        seqs, times_s = [frame.seq for frame in frames], [frame.time_s for frame in frames]
        arrays = (translations, rotations, curves)
        return (_frames_made, (self.session_id, seqs, times_s, *arrays, self.drained_samples, self.late_words))


def _frames_made(
    session_id: str,
    seqs: list[int],
    times_s: list[float],
    translations: NDArray[np.float64],
    rotations: NDArray[np.float64],
    curves: NDArray[np.float64] | None,
    drained_samples: int,
    late_words: int,
) -> FramesMade:
    frames = [
        MotionFrame(seq, time_s, translations[index], rotations[index], None if curves is None else curves[index])
        for index, (seq, time_s) in enumerate(zip(seqs, times_s, strict=True))
    ]
    return FramesMade(session_id, frames, drained_samples, late_words)


@dataclass(frozen=True)
class SessionFailed:
    session_id: str
    code: str  # a protocol error code (protocol/errors.py)
    message: str


@dataclass(frozen=True)
class ChildMetrics:
    samples: dict[str, list[float]]  # BatchMetrics name -> values since the last report
    sessions: int  # sessions the child holds
    clock_s: float  # the child's monotonic clock at this report
    busy_s: float  # wall seconds its rounds of passes took since it started (admission.InferenceLoad)
    audio_s: float  # seconds of session audio its passes took in since it started


FromChild = ChildReady | FramesMade | SessionFailed | ChildMetrics


def failure_message(session_id: str, error: BaseException) -> SessionFailed:
    """An error as it crosses the pipe: its code (``internal_error`` unless it is a
    ``PipelineFailure`` with one) and a one-line description."""
    if isinstance(error, PipelineFailure):
        return SessionFailed(session_id, error.code, error.message)
    return SessionFailed(session_id, "internal_error", f"{type(error).__name__}: {error}")
