"""Work done while a client waits, stopped when the client goes (issue 12).

A mesh built for a request's export options runs in a worker thread for seconds; once the
client has closed the connection nobody reads the answer, so the work stops: the request
watches for the disconnect, sets a :class:`CancelToken`, and the work calls the token's
``checkpoint`` between its steps (``pipeline.model.export_meshes`` between blocks of frames),
which raises :class:`Cancelled`.
"""

from __future__ import annotations

import threading
from collections.abc import Awaitable, Callable
from typing import TypeVar

import anyio

Value = TypeVar("Value")

#: how often a waiting request asks whether its client is still there, s
POLL_S = 0.1


class Cancelled(Exception):
    """The work stopped at a checkpoint: the one it was for has gone."""


class CancelToken:
    """A flag set from the request's side and checked by the work in its thread."""

    def __init__(self) -> None:
        self._set = threading.Event()
        #: checkpoints passed before the work stopped (or finished)
        self.checkpoints = 0

    def cancel(self) -> None:
        self._set.set()

    @property
    def cancelled(self) -> bool:
        return self._set.is_set()

    def checkpoint(self) -> None:
        """Raise :class:`Cancelled` once :meth:`cancel` was called; else count and go on."""
        if self._set.is_set():
            raise Cancelled(f"stopped after {self.checkpoints} checkpoint(s): the client has gone")
        self.checkpoints += 1


async def run_while_wanted(
    work: Callable[[CancelToken], Value], gone: Callable[[], Awaitable[bool]]
) -> Value:
    """``work(token)`` in a worker thread, ``token`` cancelled as soon as ``gone()`` (asked
    every :data:`POLL_S`) says the client has gone; what ``work`` returns or raises
    (:class:`Cancelled` from a checkpoint after that)."""
    token = CancelToken()

    async def watch() -> None:
        while not await gone():
            await anyio.sleep(POLL_S)
        token.cancel()

    outcome: list[Value] = []
    failure: list[BaseException] = []
    async with anyio.create_task_group() as group:
        group.start_soon(watch)
        try:
            outcome.append(await anyio.to_thread.run_sync(work, token))
        except Exception as e:  # raised below, outside the group (not as an ExceptionGroup)
            failure.append(e)
        group.cancel_scope.cancel()
    if failure:
        raise failure[0]
    return outcome[0]
