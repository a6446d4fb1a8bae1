"""What an error answer may say, and the answer to an error nothing else handled: 500
``{"detail": "internal error"}``, on a connection that stays open.

A ``detail`` quotes what the client sent (field names, ZIP member names, topics); it is
answered with every character that is not printable escaped (control characters, and the
bidirectional overrides that would show ``exe.mpg`` for ``gpm.exe``) and at most
:data:`MAX_DETAIL_CHARS` long, so that 659 kB of unknown fields do not come back as a
1.6 MB refusal.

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

#: characters of an error's detail, after escaping
MAX_DETAIL_CHARS = 2000


def shown_detail(detail: object) -> object:
    r"""``detail`` as an answer carries it: a text escaped and bounded (module docstring).

    Examples
    --------
    >>> shown_detail("images: member '\u202egpm.exe\x00' is not an image")
    "images: member '\\u202egpm.exe\\x00' is not an image"
    >>> shown_detail("x" * 2100)[-30:]
    'xxxxxxx… (100 more characters)'
    """
    if not isinstance(detail, str):
        return detail
    escaped = "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in detail)
    if len(escaped) <= MAX_DETAIL_CHARS:
        return escaped
    return f"{escaped[:MAX_DETAIL_CHARS]}… ({len(escaped) - MAX_DETAIL_CHARS} more characters)"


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
