"""The routes' dependencies: the process's services, a session per request, the token."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from services.context import Services
from services.db import session_scope
from services.experiments import ServiceError
from services.models import Token
from services.tokens import find_token

bearer = HTTPBearer(auto_error=False, description="a token made by `helixlab token create`")


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(services: ServicesDep) -> Iterator[Session]:
    """The request's session: committed when the route returns, rolled back if it raises."""
    with session_scope(services.sessions) as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


def _token(session: Session, credentials: HTTPAuthorizationCredentials | None) -> Token:
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise ServiceError("missing bearer token (Authorization: Bearer <token>)", 401)
    token = find_token(session, credentials.credentials)
    if token is None:
        raise ServiceError("unknown token", 401)
    return token


def read_token(
    session: SessionDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> Token:
    return _token(session, credentials)


def write_token(
    session: SessionDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> Token:
    token = _token(session, credentials)
    if token.scope != "write":
        raise ServiceError("this token may only read; writing needs a write token", 403)
    return token


ReadToken = Annotated[Token, Depends(read_token)]
WriteToken = Annotated[Token, Depends(write_token)]
