"""A task awaiting a MAVSDK worker's future stops when cancelled, however the two race.

Python 3.11's ``asyncio.wait_for`` returns the result when the cancellation arrives as the
future completes, and the cancellation is lost (CPython gh-86296): the setpoint sender ran
on through a stop and every way out waited 2 s for it before braking (CI, twice). The
link's ``_within`` must not lose one."""

from __future__ import annotations

import asyncio
import threading

import pytest

from companion.errors import LinkError
from companion.service.link import _within


async def _sender(loop: asyncio.AbstractEventLoop, sent: list[int], give_up: threading.Event) -> None:
    """The setpoint sender's shape: await a future another thread resolves, again and again
    (``give_up`` ends it when cancelling could not, so the test always ends)."""
    while not give_up.is_set():
        future: asyncio.Future[int] = loop.create_future()

        def resolve(f: asyncio.Future[int] = future) -> None:
            loop.call_soon_threadsafe(lambda: f.done() or f.set_result(1))

        threading.Timer(0.0005, resolve).start()
        sent.append(await _within(future, 1.0, "velocity setpoint"))


def test_a_cancelled_sender_always_stops() -> None:
    async def main() -> int:
        loop = asyncio.get_running_loop()
        lost = 0
        for i in range(200):  # cancel at phases spread over the resolve's time
            sent: list[int] = []
            give_up = threading.Event()
            task = asyncio.create_task(_sender(loop, sent, give_up))
            await asyncio.sleep(0.002 + (i % 9) * 0.0002)
            task.cancel()
            _, pending = await asyncio.wait([task], timeout=0.5)
            if pending:
                lost += 1
                give_up.set()
                await asyncio.wait([task], timeout=2.0)
        await asyncio.sleep(0.01)  # let the last timers' callbacks land
        return lost

    assert asyncio.run(main()) == 0


def test_within_names_what_timed_out() -> None:
    async def main() -> None:
        future: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        await _within(future, 0.05, "stop offboard")

    with pytest.raises(LinkError, match=r"stop offboard: no answer within 0\.05 s"):
        asyncio.run(main())
