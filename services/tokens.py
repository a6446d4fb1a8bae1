"""API tokens: made by the command line, stored as the sha256 of their secret."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections.abc import Callable, Collection
from contextlib import AbstractContextManager
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.storage.models import Job, Token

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


@dataclass(frozen=True)
class Bearer:
    """What a request's token lets it do: the token's id (its rate and job limits) and
    scope."""

    id: int
    scope: str


class KnownTokens:
    """The tokens this process has found, by the hash of their secret, for ``ttl_s``.

    A token's row is never changed once made (there is no command to change one), so what was
    found stays true; the time to live only bounds how long a row removed by hand in the
    database is still honoured. Unknown secrets are never kept: a token made a moment ago by
    ``helixlab token create`` in another process is found at once.
    """

    def __init__(self, ttl_s: float = 60.0, max_entries: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_entries = max_entries
        self._found: dict[str, tuple[Bearer, float]] = {}
        self._lock = threading.Lock()

    def find(
        self, session_for: Callable[[], AbstractContextManager[Session]], secret: str
    ) -> Bearer | None:
        """The :class:`Bearer` of ``secret``, or None; a database session (from
        ``session_for()``) is opened only when this process has not found it lately."""
        digest = _hash(secret)
        now = time.monotonic()
        with self._lock:
            known = self._found.get(digest)
        if known is not None and known[1] > now:
            return known[0]
        with session_for() as session:
            token = find_token(session, secret)
            if token is None:
                return None
            bearer = Bearer(token.id, token.scope)
        with self._lock:
            if len(self._found) >= self.max_entries:
                self._found.clear()  # more live tokens than this is not a lab's use
            self._found[digest] = (bearer, now + self.ttl_s)
        return bearer


def has_tokens(session: Session) -> bool:
    return session.scalar(select(Token.id).limit(1)) is not None


#: the job statuses that count against a token's limit of active jobs
ACTIVE = ("queued", "running")


def active_jobs(session: Session, token_id: int, besides: Collection[str] = ()) -> int:
    """The token's jobs queued or running, but for those of ids ``besides``."""
    query = (
        select(func.count())
        .select_from(Job)
        .where(Job.token_id == token_id, Job.status.in_(ACTIVE))
    )
    if besides:
        query = query.where(Job.id.not_in(list(besides)))
    return session.scalar(query)
