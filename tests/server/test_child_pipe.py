"""The pipe between the server and its inference child (server/child_pipe.py): the
parent's end (server/inference_process._ChildPipe) and the child's blocking end read
each other's records, whatever pieces the bytes arrive in (tier 1: a real socket pair,
no event loop needed)."""

from __future__ import annotations

import random
import socket
from typing import Any

import numpy as np
import pytest

from gesturestream.models.speech.batch import PcmChunk
from gesturestream.server.child_pipe import BlockingEnd, CloseSession, FramesMade, RecordReader, ToSession, encode
from gesturestream.server.inference_process import _ChildPipe

pytestmark = pytest.mark.unit


class _Transport:
    """Collects what _ChildPipe writes (its only use of the transport)."""

    def __init__(self) -> None:
        self.written = bytearray()

    def write(self, data: bytes) -> None:
        self.written += data


def _drain(raw_socket: socket.socket) -> bytes:
    raw_socket.setblocking(False)
    raw = b""
    while True:  # everything sent is in the kernel's buffer already
        try:
            raw += raw_socket.recv(1 << 20)
        except BlockingIOError:
            return raw


def test_what_the_child_sends_arrives_whole_in_any_pieces() -> None:
    ours, theirs = socket.socketpair()
    child = BlockingEnd(theirs)
    batches = [[FramesMade("a" * 16, [], 16_000 * k, k)] for k in range(5)] + [
        [CloseSession("b" * 16)],
        [FramesMade("c" * 16, [], 3, 0)] * 200,
    ]
    for batch in batches:
        child.send(batch)
    raw = _drain(ours)
    received: list[Any] = []
    pipe = _ChildPipe(received.append, lambda _: None)
    pieces = random.Random(1)
    at = 0
    while at < len(raw):  # 1- to 40-byte pieces: headers and pickles cut anywhere
        step = pieces.randint(1, 40)
        pipe.data_received(raw[at : at + step])
        at += step
    assert received == batches
    ours.close()
    child.close()


def test_what_the_parent_sends_the_child_reads() -> None:
    ours, theirs = socket.socketpair()
    pipe = _ChildPipe(lambda _: None, lambda _: None)
    transport = _Transport()
    pipe.connection_made(transport)  # type: ignore[arg-type]
    pcm = np.arange(640, dtype="<i2").tobytes()
    batches = [[ToSession("s" * 16, PcmChunk(pcm, 320))], [CloseSession("t" * 16)] * 3]
    for batch in batches:
        pipe.send(batch)  # type: ignore[arg-type]
    ours.sendall(bytes(transport.written))
    child = BlockingEnd(theirs)
    assert child.poll(1.0)
    assert [child.recv() for _ in batches] == batches
    assert not child.poll(0.0)
    ours.close()
    assert child.poll(1.0)  # the parent's end closed: readable, and recv says so
    with pytest.raises(EOFError):
        child.recv()
    child.close()


def test_a_blocking_end_reads_no_byte_past_its_record() -> None:
    """The parent waits for the child's first message on a blocking end, then hands the
    socket to the event loop: what followed that message must still be in the socket."""
    ours, theirs = socket.socketpair()
    child = BlockingEnd(theirs)
    child.send([CloseSession("first")])
    child.send([CloseSession("second")])
    parent = BlockingEnd(ours)
    assert parent.recv() == [CloseSession("first")]
    assert RecordReader().feed(_drain(ours)) == [[CloseSession("second")]]
    ours.close()
    child.close()


def test_frames_cross_the_pipe_exactly_stacked_or_not() -> None:
    import pickle

    from gesturestream.models.motion.frame import MotionFrame

    values = np.random.default_rng(3)
    plain = [MotionFrame(7 + i, (7 + i) / 30, values.normal(size=(22, 3)), values.normal(size=(22, 4))) for i in range(5)]
    curved = [MotionFrame(i, i / 30, values.normal(size=(2, 3)), values.normal(size=(2, 4)), values.random(52)) for i in range(2)]
    for frames in (plain, curved, []):
        sent = FramesMade("s" * 16, frames, 12_345, 2)
        received = pickle.loads(pickle.dumps(sent, protocol=pickle.HIGHEST_PROTOCOL))
        assert (received.session_id, received.drained_samples, received.late_words) == ("s" * 16, 12_345, 2)
        assert len(received.frames) == len(frames)
        for got, want in zip(received.frames, frames, strict=True):
            assert (got.seq, got.time_s) == (want.seq, want.time_s)
            for name in ("translations", "rotations", "curves"):
                a, b = getattr(got, name), getattr(want, name)
                assert (a is None and b is None) or (a.dtype == b.dtype and np.array_equal(a, b))


def test_a_message_whose_handling_raises_does_not_stop_the_ones_after_it() -> None:
    raw = b"".join(encode([CloseSession(str(index))]) for index in range(3))
    handled: list[Any] = []

    def handle(batch: list[Any]) -> None:
        if batch[0].session_id == "1":
            raise RuntimeError("a bug")
        handled.append(batch)

    _ChildPipe(handle, lambda _: None).data_received(raw)
    assert handled == [[CloseSession("0")], [CloseSession("2")]]
