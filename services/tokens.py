"""API tokens: made by the command line, stored as the sha256 of their secret."""

from __future__ import annotations

import hashlib
import hmac
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from services.models import Token

SCOPES = ("read", "write")
PREFIX = "hlx_"


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(session: Session, scope: str, name: str = "") -> str:
    """A new token's secret; only its hash is stored, so this is the one time it is seen."""
    if scope not in SCOPES:
        raise ValueError(f"scope must be read or write, got {scope!r}")
    secret = PREFIX + secrets.token_urlsafe(32)
    session.add(Token(name=name or f"{scope} token", scope=scope, secret_hash=_hash(secret)))
    session.flush()
    return secret


def find_token(session: Session, secret: str) -> Token | None:
    """The token whose secret this is, or None.

    Looked up by hash, then compared in constant time, so neither the lookup nor the
    comparison tells how much of a guess was right.
    """
    digest = _hash(secret)
    token = session.scalar(select(Token).where(Token.secret_hash == digest))
    if token is None or not hmac.compare_digest(token.secret_hash, digest):
        return None
    return token


def has_tokens(session: Session) -> bool:
    return session.scalar(select(Token.id).limit(1)) is not None
