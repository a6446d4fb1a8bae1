"""Per-token limits of the API process: how fast a token may ask, how many jobs it may queue.

The request rate is a token bucket per API token (``HELIXLAB_RATE_LIMIT_PER_S``,
``HELIXLAB_RATE_LIMIT_BURST``); over it a request is answered 429 with ``Retry-After``. It is
kept per API process: several API processes (scale-out) each give a token its own bucket, and a
restart refills them. The jobs a token may have queued or running at once
(``HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN``) are counted from the job rows, which name the token
that made them, so every process counts the same jobs; one more is answered 429.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from sqlalchemy.orm import Session, sessionmaker

from services.errors import TooManyRequests
from services.settings import Settings
from services.storage.db import session_scope
from services.tokens import active_jobs


class RateLimiter:
    """A token bucket per key: ``burst`` requests at once, refilled at ``rate_per_s``.

    Parameters
    ----------
    rate_per_s : float
        Requests per second a key may make for ever, 1/s.
    burst : int
        Requests a key may make at once after a pause; the bucket's size.
    clock : callable, optional
        Seconds, monotonic (``time.monotonic``).

    Examples
    --------
    >>> now = [0.0]
    >>> limiter = RateLimiter(rate_per_s=2.0, burst=2, clock=lambda: now[0])
    >>> [limiter.wait_s("a") for _ in range(3)]
    [0.0, 0.0, 0.5]
    >>> limiter.wait_s("b")  # every key has its own bucket
    0.0
    >>> now[0] = 0.5
    >>> limiter.wait_s("a")
    0.0
    """

    def __init__(
        self, rate_per_s: float, burst: int, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not (math.isfinite(rate_per_s) and rate_per_s > 0) or burst < 1:
            raise ValueError(f"rate_per_s must be > 0 and burst >= 1, got {rate_per_s}, {burst}")
        self.rate_per_s = rate_per_s
        self.burst = burst
        self._clock = clock
        self._lock = threading.Lock()
        # key -> (requests left in the bucket, when it was last filled)
        self._buckets: dict[object, tuple[float, float]] = {}

    def wait_s(self, key: object) -> float:
        """Take one request from ``key``'s bucket: 0 if there was one, else the seconds, > 0,
        until there is (nothing is taken then)."""
        with self._lock:
            now = self._clock()
            left, filled = self._buckets.get(key, (float(self.burst), now))
            left = min(float(self.burst), left + (now - filled) * self.rate_per_s)
            if left >= 1.0:
                self._buckets[key] = (left - 1.0, now)
                return 0.0
            self._buckets[key] = (left, now)
            return (1.0 - left) / self.rate_per_s


class JobQuota:
    """Jobs queued or running per token, at most ``max_active`` each.

    A request that may queue a job takes a :meth:`slot` first. The slot counts the token's
    jobs queued or running (the job rows carry the token that made them, so every API process
    counts the same jobs) plus the slots this process's other requests hold for it, and
    refuses with 429 at the limit. A request binds its slot to the job it makes before the
    job's row is committed (:meth:`JobSlot.bind`); the count leaves bound jobs' rows out, so a
    request counts once, before and after its commit, and two requests cannot both take the
    last place.

    Parameters
    ----------
    max_active : int
        Jobs a token may have queued or running (``HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN``).
    sessions : sessionmaker
        Where the jobs' rows are read, each count in a short session of its own.
    """

    def __init__(self, max_active: int, sessions: sessionmaker[Session]) -> None:
        if max_active < 1:
            raise ValueError(f"max_active must be >= 1, got {max_active}")
        self.max_active = max_active
        self._sessions = sessions
        self._lock = threading.Lock()
        self._slots: dict[int, list[JobSlot]] = {}  # token id -> slots of requests running

    def _active(self, token_id: int) -> int:
        """The token's jobs queued or running and its slots here, each request once."""
        slots = self._slots.get(token_id, [])
        bound = [slot.job_id for slot in slots if slot.job_id is not None]
        with session_scope(self._sessions) as session:
            stored = active_jobs(session, token_id, besides=bound)
        return stored + len(slots)

    @contextmanager
    def slot(self, token_id: int) -> Iterator[JobSlot]:
        """A place for one more job of the token, for as long as the request runs.

        Raises
        ------
        TooManyRequests
            429 when the token has ``max_active`` jobs queued or running already.
        """
        slot = JobSlot(self, token_id)
        with self._lock:  # counted and taken at once within this process
            active = self._active(token_id)
            if active >= self.max_active:
                jobs = "1 job" if active == 1 else f"{active} jobs"
                raise TooManyRequests(
                    f"this token has {jobs} queued or running, as many as it may "
                    f"(HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN={self.max_active}); wait for one "
                    "to finish",
                )
            self._slots.setdefault(token_id, []).append(slot)
        try:
            yield slot
        finally:
            slot.release()

    def _release(self, slot: JobSlot) -> None:
        with self._lock:
            slots = self._slots.get(slot.token_id, [])
            if slot in slots:
                slots.remove(slot)


class JobSlot:
    """One request's place for a job: the job it makes carries ``token_id``.

    The request calls :meth:`bind` with the job's id before the job's row is committed, and
    :meth:`release` once it is: from then on the row counts, not the slot. (The request's end
    releases it too; that can come well after the answer, when the job may have finished.)
    """

    def __init__(self, quota: JobQuota, token_id: int) -> None:
        self._quota = quota
        self.token_id = token_id
        self.job_id: str | None = None

    def bind(self, job_id: str) -> None:
        """This slot stands for job ``job_id`` (its row may be committed from now on)."""
        self.job_id = job_id

    def release(self) -> None:
        """Give the place back (the job's row, once committed, holds it); idempotent."""
        self._quota._release(self)


class Limits:
    """The API process's limiters: ``rate`` per token, ``jobs`` per token."""

    def __init__(self, rate: RateLimiter, jobs: JobQuota) -> None:
        self.rate = rate
        self.jobs = jobs

    @classmethod
    def from_settings(cls, settings: Settings, sessions: sessionmaker[Session]) -> Limits:
        return cls(
            RateLimiter(settings.rate_limit_per_s, settings.rate_limit_burst),
            JobQuota(settings.max_active_jobs_per_token, sessions),
        )

    def check_rate(self, token_id: int) -> None:
        """Take one request from the token's bucket, or refuse with 429 and ``Retry-After``."""
        wait_s = self.rate.wait_s(token_id)
        if wait_s > 0:
            retry = max(1, math.ceil(wait_s))
            raise TooManyRequests(
                f"too many requests with this token (HELIXLAB_RATE_LIMIT_PER_S="
                f"{self.rate.rate_per_s:g}, HELIXLAB_RATE_LIMIT_BURST={self.rate.burst}); "
                f"retry after {retry} s",
                headers={"Retry-After": str(retry)},
            )
