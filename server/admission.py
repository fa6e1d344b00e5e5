"""Admission helpers that hold per-client state: the wrong-token back-off."""

from __future__ import annotations

import time
from collections import OrderedDict

from gesturestream.protocol.errors import PeerError


class AuthBackoff:
    """How long to delay the refusal of a wrong token, per client address.

    The delay doubles with each wrong token from an address (``base_s``, 2x, 4x, ... up
    to ``max_s``), a right token forgets the address, and so does a minute without a
    wrong one. At most ``max_addresses`` are remembered (the oldest go first), so a
    spray of addresses costs bounded memory.
    """

    FORGET_AFTER_S = 60.0

    def __init__(self, base_s: float, max_s: float, max_addresses: int = 4096) -> None:
        self.base_s = base_s
        self.max_s = max_s
        self.max_addresses = max_addresses
        self._failures: OrderedDict[str, tuple[int, float]] = OrderedDict()  # host -> (count, last time)

    def failed(self, host: str) -> float:
        """Record a wrong token from ``host``; the seconds to wait before refusing it."""
        now = time.monotonic()
        count, last = self._failures.pop(host, (0, now))
        if now - last > self.FORGET_AFTER_S:
            count = 0
        self._failures[host] = (count + 1, now)
        while len(self._failures) > self.max_addresses:
            self._failures.popitem(last=False)
        return min(self.max_s, self.base_s * 2.0**count)

    def succeeded(self, host: str) -> None:
        self._failures.pop(host, None)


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
