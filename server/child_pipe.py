"""The framing of the pipe between the server and its inference processes, both ends.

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
from typing import Any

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
