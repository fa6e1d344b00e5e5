"""RepeatingDeadline: the per-await timeout the read and write loops use (tier 1, a real
event loop, short real waits)."""

from __future__ import annotations

import asyncio

import pytest

from gesturestream.server.deadline import RepeatingDeadline

pytestmark = pytest.mark.unit

SECONDS = 0.05


async def test_an_await_longer_than_the_deadline_raises_timeout_error_and_not_before() -> None:
    loop = asyncio.get_running_loop()
    deadline = RepeatingDeadline(SECONDS)
    began = loop.time()
    with pytest.raises(TimeoutError), deadline:
        await asyncio.sleep(10 * SECONDS)
    assert SECONDS <= loop.time() - began < 5 * SECONDS
    deadline.close()


async def test_many_short_awaits_longer_in_total_than_the_deadline_do_not_time_out() -> None:
    loop = asyncio.get_running_loop()
    deadline = RepeatingDeadline(SECONDS)
    began = loop.time()
    while loop.time() - began < 6 * SECONDS:  # the one timer fires and re-arms several times
        with deadline:
            await asyncio.sleep(SECONDS / 10)
    deadline.close()


async def test_time_between_awaits_does_not_count() -> None:
    deadline = RepeatingDeadline(SECONDS)
    with deadline:
        await asyncio.sleep(0)
    await asyncio.sleep(3 * SECONDS)  # outside: the timer fires, finds nothing waiting
    with deadline:
        await asyncio.sleep(SECONDS / 5)
    deadline.close()


async def test_it_times_out_again_after_a_timeout_and_after_being_switched_off() -> None:
    deadline = RepeatingDeadline(SECONDS)
    for _ in range(2):
        with pytest.raises(TimeoutError), deadline:
            await asyncio.sleep(10 * SECONDS)
    deadline.seconds = None
    with deadline:
        await asyncio.sleep(2 * SECONDS)  # switched off: no timeout
    deadline.seconds = SECONDS
    with pytest.raises(TimeoutError), deadline:
        await asyncio.sleep(10 * SECONDS)
    deadline.close()


async def test_a_cancellation_from_outside_stays_a_cancellation() -> None:
    async def waiter() -> None:
        deadline = RepeatingDeadline(10.0)
        try:
            with deadline:
                await asyncio.sleep(10)
        finally:
            deadline.close()

    task = asyncio.create_task(waiter())
    await asyncio.sleep(SECONDS)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
