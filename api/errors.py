"""How every error is answered: ``{"detail": ...}`` with the status of its kind.

One handler renders the service's error family (:mod:`services.errors`); what FastAPI,
Starlette and SQLAlchemy raise (a request that fails validation, a path with no route, a
database that is away) is first said as one of that family, so every answer is made in
:func:`answer`. An error nothing else handled is a 500 ``{"detail": "internal error"}``, on a
connection that stays open.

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
import re

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from pipeline.nesting import MAX_NESTING
from services.cancel import Cancelled
from services.errors import Invalid, Malformed, ServiceError, Unavailable

log = logging.getLogger("helixlab.api")

#: characters of an error's detail, after escaping
MAX_DETAIL_CHARS = 2000
#: the status of an answer to a client that has gone (nginx's "client closed request")
CLIENT_GONE = 499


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


def answer(error: ServiceError) -> JSONResponse:
    """The one rendering of a refusal: its detail (shown), its kind's status, its headers."""
    return JSONResponse(
        {"detail": shown_detail(error.detail)},
        status_code=error.status,
        headers=error.headers or None,
    )


def _service_error(_request: Request, error: ServiceError) -> JSONResponse:
    return answer(error)


def _invalid(_request: Request, error: RequestValidationError) -> JSONResponse:
    parts = []
    for item in error.errors():
        where = ".".join(str(p) for p in item["loc"] if p not in ("body",))
        parts.append(f"{where}: {item['msg']}")
    return answer(Invalid("; ".join(parts)))


def _http(request: Request, error: StarletteHTTPException) -> JSONResponse:
    if error.status_code == 400 and isinstance(error.__cause__, RecursionError):
        # FastAPI's json.loads of the body recursed as deep as the body nests
        return answer(
            Malformed(
                "the JSON body nests too deeply to be parsed (no request here needs more than "
                f"{MAX_NESTING} levels)"
            )
        )
    # the headers carry Allow (405) and Retry-After (429)
    headers = dict(error.headers or {})
    if error.status_code == 405:
        allowed = _documented_methods(request.app, request.url.path)
        if allowed:
            headers["Allow"] = allowed
    return answer(ServiceError(error.detail, error.status_code, headers=headers))


def _cancelled(request: Request, error: Cancelled) -> Response:
    # nobody reads this answer; the log says the work stopped, and where
    log.warning("%s %s %s", request.method, request.url.path, error)
    return Response(status_code=CLIENT_GONE)


def _database_away(_request: Request, error: OperationalError) -> JSONResponse:
    # restarting, unreachable, locked or out of disk: the request may be tried again
    reason = str(error.orig).strip().splitlines()[0][:200] if error.orig else "unknown"
    return answer(
        Unavailable(
            f"the database is unavailable ({reason}); try again shortly",
            headers={"Retry-After": "5"},
        )
    )


def _unexpected(_request: Request, _error: Exception) -> JSONResponse:
    # never a stack trace to a client; the server's log has it
    return JSONResponse({"detail": "internal error"}, status_code=500)


def install(app: FastAPI) -> None:
    """Answer every error of ``app`` as this module says (the module docstring)."""
    # inside Starlette's outermost middleware, which would close the connection after a 500
    app.add_middleware(InternalErrors)
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(Cancelled, _cancelled)
    app.add_exception_handler(OperationalError, _database_away)
    app.add_exception_handler(Exception, _unexpected)


_PATH_PARAMETER = re.compile(r"\\\{[^/]+?\\\}")  # a {name} of a path template, re.escape'd


def _documented_methods(app: FastAPI, path: str) -> str:
    """The methods the API documents for ``path``, for a 405's ``Allow``: Starlette's names
    only those of the first route on the path (POST of ``/experiments``, not its GET).

    As OpenAPI matches paths, a template with fewer parameters wins (``/calibrations/anipose``
    over ``/calibrations/{calibration_id}``).
    """
    matches: dict[int, set[str]] = {}
    for template, operations in app.openapi()["paths"].items():
        # /experiments/{experiment_id} matches /experiments/ followed by one path segment
        pattern, parameters = _PATH_PARAMETER.subn("[^/]+", re.escape(template))
        if re.fullmatch(pattern, path):
            matches.setdefault(parameters, set()).update(m.upper() for m in operations)
    methods = matches[min(matches)] if matches else set()
    if "GET" in methods:
        methods.add("HEAD")  # Starlette answers HEAD wherever it answers GET
    return ", ".join(sorted(methods))
