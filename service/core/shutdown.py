"""The signal that the server has begun to stop (SIGTERM), raised before it waits for open connections.

Without it, a Server-Sent Events stream or a long-poll would learn of the shutdown only when the server
cancels it at its graceful timeout: the client gets no final event or answer, and the log a traceback.
`service.main` raises it as uvicorn starts to shut down; the routes that wait end early with an answer.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Annotated

from fastapi import Depends, Request

SHUTTING_DOWN = "the service is shutting down; try again after it restarts"


def _wake(waiter: asyncio.Future) -> None:
    if not waiter.done():
        waiter.set_result(None)


class Shutdown:
    """The flag the routes that wait watch beside their own event. Each wait registers a future on its own
    event loop (an app may serve from more than one, as in-process test clients do), and `begin` wakes them."""

    def __init__(self) -> None:
        self.begun = False
        self._waiters: set[asyncio.Future] = set()

    @property
    def waiting(self) -> int:
        """Routes waiting now (in `wait_for`)."""
        return len(self._waiters)

    def begin(self) -> None:
        """Ask every waiting route to answer now (safe from any thread)."""
        self.begun = True
        for waiter in list(self._waiters):
            waiter.get_loop().call_soon_threadsafe(_wake, waiter)

    async def wait_for(self, event: asyncio.Event, timeout: float | None) -> None:
        """Return when `event` is set, the shutdown begins, or `timeout` seconds pass, whichever is first."""
        if self.begun:
            return
        waiter = asyncio.get_running_loop().create_future()
        done = asyncio.ensure_future(event.wait())
        self._waiters.add(waiter)
        if self.begun:  # begun from another thread since the check above
            _wake(waiter)
        try:
            await asyncio.wait([done, waiter], timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self._waiters.discard(waiter)
            waiter.cancel()
            done.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await done


def get_shutdown(request: Request) -> Shutdown:
    return request.app.state.shutdown


Stopping = Annotated[Shutdown, Depends(get_shutdown)]  # a route's parameter: the app's shutdown signal
