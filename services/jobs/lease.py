"""A job's lease: who runs it, until when, and what becomes of it when its runner stops.

The job's row is the truth. A worker claims a job by an atomic update (queued, or running with
a lapsed lease), renews the lease while it works (:class:`Heartbeat`) and gives it up when the
job ends. A job whose worker died keeps a lapsed lease until the sweep (:func:`sweep`) hands
it to the queue again; a job that faulted is queued again by its own worker. Both go by one
policy, :meth:`Lease.fail_spent`: a job that has had ``max_attempts`` attempts fails, saying
how many and why.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from services.storage import lists
from services.storage.db import session_scope, utcnow
from services.storage.models import Job

#: why a job whose lease lapsed is failed when it is out of attempts
LAPSED = "the worker running it stopped answering (its lease lapsed)"


class LeaseLost(RuntimeError):
    """Another worker holds the job now; this one stops without recording anything more."""


@dataclass(frozen=True)
class Lease:
    """One worker's terms: its id, how long a lease lasts and is renewed, and how often a job
    may be attempted."""

    worker_id: str
    #: how long a claim holds without a heartbeat, s (HELIXLAB_LEASE_S)
    lease_s: float
    #: how often a running job's lease is renewed, s (HELIXLAB_HEARTBEAT_S)
    heartbeat_s: float
    #: attempts of one job before it fails (HELIXLAB_MAX_ATTEMPTS)
    max_attempts: int

    def spent(self, job: Job) -> bool:
        """Whether ``job`` has had every attempt it may."""
        return job.attempts >= self.max_attempts

    def fail_spent(self, job: Job, reason: str) -> bool:
        """Fail ``job`` for ``reason`` if it has had every attempt; True when it did.

        The one retry-or-fail policy: a job that may run again is left to the caller to hand
        back (the runner queues it, the sweep enqueues it).
        """
        if not self.spent(job):
            return False
        job.status, job.finished_at = "failed", utcnow()
        job.error = f"failed after {job.attempts} attempts: {reason}"
        job.lease_expires_at = None
        return True


def claim(sessions: sessionmaker[Session], lease: Lease, job_id: str) -> bool:
    """Take the job's lease if it is free; False when another worker has it or it is done."""
    now = utcnow()
    with session_scope(sessions) as session:
        lists.changed(session, lists.EXPERIMENTS)  # first: see services.storage.lists
        result = session.execute(
            update(Job)
            .where(
                Job.id == job_id,
                Job.attempts < lease.max_attempts,
                (Job.status == "queued")
                | ((Job.status == "running") & (Job.lease_expires_at < now)),
            )
            .values(
                status="running",
                lease_owner=lease.worker_id,
                lease_expires_at=now + timedelta(seconds=lease.lease_s),
                attempts=Job.attempts + 1,
                started_at=now,
            )
        )
        return result.rowcount == 1


class Heartbeat:
    """Renews the lease every ``heartbeat_s`` until stopped; notices when it was lost."""

    def __init__(self, sessions: sessionmaker[Session], lease: Lease, job_id: str) -> None:
        self.sessions, self.lease, self.job_id = sessions, lease, job_id
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"lease {job_id}", daemon=True)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join()

    def check(self) -> None:
        """Raise :class:`LeaseLost` once a beat found the lease taken over."""
        if self.lost.is_set():
            raise LeaseLost("the job's lease was taken over")

    def _beat(self) -> None:
        while not self._stop.wait(self.lease.heartbeat_s):
            try:
                with session_scope(self.sessions) as session:
                    renewed = session.execute(
                        update(Job)
                        .where(
                            Job.id == self.job_id,
                            Job.lease_owner == self.lease.worker_id,
                            Job.status == "running",
                        )
                        .values(lease_expires_at=utcnow() + timedelta(seconds=self.lease.lease_s))
                    ).rowcount
            except Exception:  # the database is away for a moment: try again next beat
                continue
            if renewed != 1:
                self.lost.set()
                return


def finish(
    sessions: sessionmaker[Session], lease: Lease, job_id: str, status: str, error: str | None
) -> None:
    """End the job with ``status`` and give up its lease, if this worker still holds it."""
    with session_scope(sessions) as session:
        lists.changed(session, lists.EXPERIMENTS)
        session.execute(
            update(Job)
            .where(Job.id == job_id, Job.lease_owner == lease.worker_id)
            .values(status=status, error=error, finished_at=utcnow(), lease_expires_at=None)
        )


def retry_or_fail(sessions: sessionmaker[Session], lease: Lease, job_id: str, reason: str) -> None:
    """After a fault (not the data's): queue the job again, or fail it when it is spent."""
    with session_scope(sessions) as session:
        job = session.get(Job, job_id)
        if job is None or job.lease_owner != lease.worker_id:
            return
        lists.changed(session, lists.EXPERIMENTS)
        if not lease.fail_spent(job, reason):
            # queued again; the sweep hands it to the queue
            job.status, job.error = "queued", reason
            job.queued_at = utcnow() - timedelta(days=1)
            job.lease_expires_at = None


def sweep(
    sessions: sessionmaker[Session],
    lease: Lease,
    enqueue: Callable[[str], bool],
    requeue_s: float,
) -> int:
    """Hand ``enqueue`` again the jobs the queue may have lost; fail those out of attempts.

    They are the running jobs whose lease lapsed (their worker died) and the queued jobs that
    waited longer than ``requeue_s`` (the queue lost them, say when Redis restarted). Handing
    a job twice is harmless: a worker claims it by an atomic update. The count handed.
    """
    now = utcnow()
    with session_scope(sessions) as session:
        lapsed = session.scalars(
            select(Job).where(Job.status == "running", Job.lease_expires_at < now)
        ).all()
        if any(lease.spent(job) for job in lapsed):
            # before the jobs' rows: services.storage.lists
            lists.changed(session, lists.EXPERIMENTS)
        again = [job.id for job in lapsed if not lease.fail_spent(job, LAPSED)]
        waiting = session.scalars(
            select(Job).where(
                Job.status == "queued", Job.queued_at < now - timedelta(seconds=requeue_s)
            )
        ).all()
        if waiting:
            session.execute(
                update(Job).where(Job.id.in_([j.id for j in waiting])).values(queued_at=now)
            )
    return sum(enqueue(job_id) for job_id in again + [job.id for job in waiting])
