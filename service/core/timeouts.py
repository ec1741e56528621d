"""Waiting with a time bound that never swallows a cancellation.

`asyncio.wait_for` on Python 3.11 swallows a cancellation that arrives as its awaitable completes (CPython
gh-86296, fixed in 3.12): the cancelled task gets the result and goes on. A worker slot's task cancelled at
shutdown just as its job answered then went back to the queue, and the service's stop waited for it forever.
`asyncio.timeout` always delivers the cancellation.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


async def within(aw: Awaitable[T], seconds: float) -> T:
    """`aw`'s result, or TimeoutError once `seconds` have passed (at once when seconds <= 0 and `aw` is not
    done); a cancellation of the waiting task always raises CancelledError, even as `aw` completes."""
    async with asyncio.timeout(seconds):
        return await aw
