"""The answer to an error nothing else handled: 500 ``{"detail": "internal error"}``, on a
connection that stays open.

Starlette's outermost middleware renders the application's ``Exception`` handler and then
raises the error again, for the server to log; uvicorn then closes the connection, so a
keep-alive client's next request on it fails (a ``POST`` among them, which the client cannot
tell was lost). This middleware sits inside it and answers instead: the error is logged here,
and nothing is raised on.
"""

from __future__ import annotations

import logging

from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("helixlab.api")


class InternalErrors:
    """ASGI middleware: an exception before the answer has started is a logged 500."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def sending(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, sending)
        except Exception:
            if started:  # half an answer has gone: only closing the connection says it failed
                raise
            # never a stack trace to a client; the server's log has it
            log.exception("internal error answering %s %s", scope["method"], scope["path"])
            await JSONResponse({"detail": "internal error"}, status_code=500)(scope, receive, send)
