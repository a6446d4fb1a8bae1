"""The routes' dependencies: the process's services, a session per request, the token."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from api.limits import JobSlot, Limits
from services.context import Services
from services.errors import Forbidden, Unauthorized
from services.storage.db import session_scope
from services.tokens import Bearer

bearer = HTTPBearer(auto_error=False, description="a token made by `helixlab token create`")


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(services: ServicesDep) -> Iterator[Session]:
    """The request's session: committed when the route returns, rolled back if it raises."""
    with session_scope(services.sessions) as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


def get_limits(request: Request) -> Limits:
    return request.app.state.limits


LimitsDep = Annotated[Limits, Depends(get_limits)]


def _token(
    services: Services, credentials: HTTPAuthorizationCredentials | None, limits: Limits
) -> Bearer:
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise Unauthorized("missing bearer token (Authorization: Bearer <token>)")
    # a session of its own, closed at once, if any: the request's would hold a pooled
    # connection for as long as the request runs (an upload streaming for minutes, a
    # reproduction waiting)
    token = services.tokens.find(lambda: session_scope(services.sessions), credentials.credentials)
    if token is None:
        raise Unauthorized("unknown token")
    limits.check_rate(token.id)
    return token


def read_token(
    services: ServicesDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    limits: LimitsDep,
) -> Bearer:
    return _token(services, credentials, limits)


def write_token(
    services: ServicesDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    limits: LimitsDep,
) -> Bearer:
    token = _token(services, credentials, limits)
    if token.scope != "write":
        raise Forbidden("this token may only read; writing needs a write token")
    return token


ReadToken = Annotated[Bearer, Depends(read_token)]
WriteToken = Annotated[Bearer, Depends(write_token)]


def job_slot(limits: LimitsDep, token: WriteToken) -> Iterator[JobSlot]:
    """A place for one more job of the token (429 at its limit) while the request runs."""
    with limits.jobs.slot(token.id) as slot:
        yield slot


JobSlotDep = Annotated[JobSlot, Depends(job_slot)]
