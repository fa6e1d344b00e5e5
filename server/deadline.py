"""A timeout around each of a task's many short awaits (every message a session reads,
every frame it writes) with one timer per task instead of one per await.

``async with asyncio.timeout(s)`` makes and cancels a loop timer on every use: 4.4 us
measured on uvloop, and at 100 speech sessions the read and write loops use it about
8,000 times a second (~3.5 % of a core). ``RepeatingDeadline`` notes when an await
began; its one timer re-arms only when it fires (at most once per ``seconds`` while the
awaits are short), and then cancels the task if the current await has run too long.
"""

from __future__ import annotations

import asyncio
from types import TracebackType


class RepeatingDeadline:
    """``with deadline: await ...`` raises ``TimeoutError`` if that await takes longer
    than ``seconds`` (None: never), as ``async with asyncio.timeout(seconds)`` would each
    time. Made and used inside one task; ``close()`` when done with it."""

    def __init__(self, seconds: float | None) -> None:
        self.seconds = seconds
        self._loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None, "a RepeatingDeadline belongs to a task"
        self._task = task
        self._began: float | None = None  # loop time the current await began; None: none
        self._timer: asyncio.TimerHandle | None = None
        self._expired = False
        self._cancelling = 0

    def __enter__(self) -> RepeatingDeadline:
        if self.seconds is None:
            return self
        self._began = self._loop.time()
        self._expired = False
        self._cancelling = self._task.cancelling()
        if self._timer is None:
            self._timer = self._loop.call_at(self._began + self.seconds, self._check)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None) -> None:
        self._began = None
        if self._expired:
            self._expired = False
            # As asyncio.timeout does: a cancellation that was ours becomes TimeoutError;
            # one from elsewhere as well (the count stays above) goes on as it is.
            if self._task.uncancel() <= self._cancelling and exc_type is asyncio.CancelledError:
                raise TimeoutError from exc

    def _check(self) -> None:
        self._timer = None
        if self._began is None or self.seconds is None:
            return  # nothing waiting: the next ``with`` arms the timer again
        due = self._began + self.seconds
        if self._loop.time() >= due:
            self._expired = True
            self._task.cancel()
        else:
            self._timer = self._loop.call_at(due, self._check)

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
