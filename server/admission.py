"""Admission helpers: the wrong-token back-off, LiveLink subject names, and how busy the
inference worker is (what a new speech session would cost)."""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from collections.abc import Callable

from gesturestream.protocol.errors import PeerError


class AuthBackoff:
    """How long to delay the refusal of a wrong token, per client address, and how many
    wrong tokens the whole server compares.

    Per address: the delay doubles with each wrong token (``base_s``, 2x, 4x, ... up to
    ``max_s``), a right token forgets the address, and so does a minute without a wrong
    one. While an address waits for a refusal it is in penalty: a start with a token from
    it is refused at once, its token not even compared, so guesses sent in parallel learn
    no more than sequential ones and hold no slot while they wait (an outside probe's 120
    parallel guesses got 25/s when each waited only its own delay).

    In all: wrong tokens compared are a bucket of ``global_burst`` refilled at one per
    ``max_s`` (what one address guessing in sequence gets at most), so a spray from many
    addresses learns no more than one address would. While the bucket is empty, starts
    from addresses not known to the server are refused uncompared (a retryable
    ``unauthorized`` that says so); an address that gave a right token in the last
    ``KNOWN_FOR_S`` is still compared, so a spray does not lock out the clients already
    in use. At most ``max_addresses`` of each are remembered (the oldest go first), so a
    spray of addresses costs bounded memory.
    """

    FORGET_AFTER_S = 60.0
    KNOWN_FOR_S = 24 * 3600.0

    def __init__(self, base_s: float, max_s: float, max_addresses: int = 4096, global_burst: int = 16) -> None:
        self.base_s = base_s
        self.max_s = max_s
        self.max_addresses = max_addresses
        # host -> (wrong tokens, last wrong token, end of its penalty), monotonic seconds
        self._failures: OrderedDict[str, tuple[int, float, float]] = OrderedDict()
        self._known: OrderedDict[str, float] = OrderedDict()  # host -> its last right token
        self._server_wide = MessageBudget(1.0 / max_s, global_burst)  # wrong tokens compared
        self.compared_wrong_total = 0

    def refusal(self, host: str) -> str | None:
        """Why a token from ``host`` is not compared now (None: it is)."""
        now = time.monotonic()
        entry = self._failures.get(host)
        if entry is not None and entry[2] > now:
            return f"too many wrong tokens from this address; try again in {entry[2] - now:.1f} s"
        known = self._known.get(host)
        if (known is None or now - known > self.KNOWN_FOR_S) and (wait_s := self._server_wide.wait_s()) > 0:
            return f"too many wrong tokens on this server from many addresses; try again in {wait_s:.1f} s"
        return None

    def failed(self, host: str) -> float:
        """Record a wrong token from ``host``; the seconds to wait before refusing it."""
        now = time.monotonic()
        self.compared_wrong_total += 1
        self._server_wide.take()
        count, last, _ = self._failures.pop(host, (0, now, now))
        if now - last > self.FORGET_AFTER_S:
            count = 0
        delay = min(self.max_s, self.base_s * 2.0**count)
        self._failures[host] = (count + 1, now, now + delay)
        while len(self._failures) > self.max_addresses:
            self._failures.popitem(last=False)
        return delay

    def succeeded(self, host: str) -> None:
        self._failures.pop(host, None)
        self._known.pop(host, None)
        self._known[host] = time.monotonic()
        while len(self._known) > self.max_addresses:
            self._known.popitem(last=False)


class MessageBudget:
    """A connection's message rate: a token bucket of ``burst`` messages refilled at
    ``per_s``; a message costs one, ``TEXT_KIB_COST`` more per whole KiB of text
    (parsing and checking JSON is what a large message costs the loop: ~130 us a KiB of
    words against ~10 us for a small message) and one more per 64 KiB of binary.
    ``take`` answers how long to wait before
    the next message may be read: a client over its budget is read slower (its socket
    fills, its sends block), so its flood costs the loop no more than ``per_s`` small
    messages a second and stalls nobody else."""

    # 4: a 60 fps pose client (2-3 KiB of landmarks a frame) costs 540 a second, within
    # the default 1,000; a words flood (500-word messages) is read at ~11 a second.
    TEXT_KIB_COST = 4.0

    # Binary messages (audio, msgpack) are cheap to take in: one more per whole 64 KiB
    # bounds a flood of large ones (1 MiB each: ~60 a second) and costs a client that
    # streams even 48 kHz float audio as fast as it can nothing it would notice.
    BINARY_CHUNK_BYTES = 65_536

    @classmethod
    def cost(cls, size_bytes: int, text: bool) -> float:
        """What one message of ``size_bytes`` costs: JSON text, or binary."""
        if text:
            return 1.0 + cls.TEXT_KIB_COST * (size_bytes // 1024)
        return 1.0 + size_bytes // cls.BINARY_CHUNK_BYTES

    def __init__(self, per_s: float, burst: int) -> None:
        self.per_s = per_s
        self.burst = float(burst)
        self._tokens = float(burst)
        self._at = time.monotonic()

    def take(self, cost: float = 1.0) -> float:
        self._refill()
        self._tokens -= cost
        return 0.0 if self._tokens >= 0 else -self._tokens / self.per_s

    def wait_s(self) -> float:
        """Seconds until one more unit could be taken without a wait (0: now)."""
        self._refill()
        return 0.0 if self._tokens >= 1.0 else (1.0 - self._tokens) / self.per_s

    def _refill(self) -> None:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._at) * self.per_s)
        self._at = now


class SubjectRegistry:
    """LiveLink subject names of the live sessions.

    A session that names no subject gets ``gesturestream-<n>``, the lowest n not live
    and not last used with another skeleton (so one character that reconnects keeps
    its name, and two at once never share one). Where subjects meet in one receiver
    (``exclusive``: the server has a UDP target), an explicit subject already live, or
    last used with another skeleton (Epic's plugin keeps the first skeleton a subject
    came with and drops the bones that differ), is refused with ``subject_in_use``.
    """

    MAX_REMEMBERED = 4096

    def __init__(self) -> None:
        self._live: dict[str, str] = {}  # subject -> session id
        self._skeletons: OrderedDict[str, tuple[str, ...]] = OrderedDict()  # subject -> joint names last used

    def claim(self, requested: str | None, session_id: str, joint_names: tuple[str, ...], exclusive: bool) -> str:
        if requested is None:
            n = 1
            while f"gesturestream-{n}" in self._live or self._skeletons.get(f"gesturestream-{n}", joint_names) != joint_names:
                n += 1
            subject = f"gesturestream-{n}"
        else:
            subject = requested
            if exclusive and subject in self._live:
                raise PeerError("subject_in_use", f"subject {subject!r} is live in another session; pick another")
            if exclusive and self._skeletons.get(subject, joint_names) != joint_names:
                raise PeerError(
                    "subject_in_use",
                    f"subject {subject!r} was streamed with another skeleton ({len(self._skeletons[subject])} bones);"
                    " LiveLink keeps a subject's first skeleton: pick another subject",
                )
        self._live[subject] = session_id
        self._skeletons.pop(subject, None)
        self._skeletons[subject] = joint_names
        while len(self._skeletons) > self.MAX_REMEMBERED:
            oldest = next(name for name in self._skeletons if name not in self._live)
            del self._skeletons[oldest]
        return subject

    def release(self, subject: str, session_id: str) -> None:
        if self._live.get(subject) == session_id:
            del self._live[subject]


class InferenceLoad:
    """How busy one inference worker is, from readings of two running totals it keeps
    on its own clock and reports about every half second: its busy seconds (the wall
    time of its rounds of passes, starved time included) and the seconds of session
    audio its passes took in (``BatchRunner.audio_s_total``), with the sessions it holds.

    ``share``: busy seconds over wall seconds across the last ``window_s``.
    ``per_session``: busy seconds per second of audio there, which is the share one
    real-time session takes (it sends a second of audio a second) on this machine at
    this hour, batching with its company included; the last figure measured stands
    while no audio comes (a burst after a quiet spell is judged by it). Measured per
    second of audio, a session that sends faster than real time (``asap``) costs what
    its audio costs, not the whole worker it keeps busy. ``expected_share(n)`` is
    ``n * per_session``. ``trusted_sessions``: how many sessions that figure may speak
    for, twice as many as it was measured with (at least ``BLIND_SESSIONS``): a cost
    measured with a few young sessions (no decoder steps yet, small batches) is no
    guide to a crowd, so a burst is let in in doublings, a reading apart. Readings are
    appended from the worker's thread (deque appends are atomic) and read on the loop.
    """

    BLIND_SESSIONS = 8  # admitted before anything is measured
    TRUST_FACTOR = 2.0

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._readings: deque[tuple[float, float, float, int]] = deque()  # (clock, busy, audio) s, sessions
        self._known_cost: float | None = None  # per_session, as last measured with audio
        self._measured_sessions = 0  # the sessions held at the reading that measured it

    def add(self, clock_s: float, busy_s: float, audio_s: float, sessions: int) -> None:
        readings = self._readings
        if readings and (clock_s < readings[-1][0] or busy_s < readings[-1][1] or audio_s < readings[-1][2]):
            readings.clear()  # a new worker (its clock and totals start again)
        readings.append((clock_s, busy_s, audio_s, sessions))
        while len(readings) > 2 and readings[1][0] <= clock_s - self.window_s:
            readings.popleft()
        first, last = readings[0], readings[-1]
        if last[2] > first[2]:
            self._known_cost = (last[1] - first[1]) / (last[2] - first[2])
            self._measured_sessions = last[3]

    @property
    def share(self) -> float | None:
        readings = list(self._readings)  # a copy: the worker may append meanwhile
        if len(readings) < 2 or readings[-1][0] <= readings[0][0]:
            return None
        return (readings[-1][1] - readings[0][1]) / (readings[-1][0] - readings[0][0])

    @property
    def per_session(self) -> float | None:
        return self._known_cost

    @property
    def trusted_sessions(self) -> int:
        return max(self.BLIND_SESSIONS, int(self.TRUST_FACTOR * self._measured_sessions))

    def expected_share(self, sessions: int) -> float | None:
        """The share ``sessions`` real-time sessions would take; None until audio was measured."""
        cost = self.per_session
        return None if cost is None else sessions * cost


def sessions_to_shed(
    ready_lateness_s: list[float], expected_load: Callable[[int], float | None], limit: float, late_s: float
) -> int:
    """How many of the newest speech sessions to end when the machine slowed after they
    were admitted: none unless some session's frames come from inference more than
    ``late_s`` after they were due (``ready_lateness_s``: each live speech session's
    latest, oldest session first); then as many as must go for the rest to fit under
    ``limit`` at the cost measured now. Never the last one (alone it is as late either
    way), and none while no cost is measured."""
    if not ready_lateness_s or max(ready_lateness_s) <= late_s:
        return 0
    keep = len(ready_lateness_s)
    while keep > 1 and (expected := expected_load(keep)) is not None and expected > limit:
        keep -= 1
    return len(ready_lateness_s) - keep
