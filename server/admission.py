"""Admission helpers that hold per-client state: the wrong-token back-off."""

from __future__ import annotations

import time
from collections import OrderedDict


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
