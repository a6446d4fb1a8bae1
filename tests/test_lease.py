"""The lease of ``services.jobs.lease`` on a migrated database (SQLite, and PostgreSQL when
``DATABASE_URL`` names one): claims, the sweep, and the one retry-or-fail policy that the
runner and the sweep both follow."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from datetime import timedelta

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from services.jobs.lease import LAPSED, Lease, claim, retry_or_fail, sweep
from services.storage.blobs import BlobStore
from services.storage.db import insert_unless_present, make_engine, migrate, session_factory, utcnow
from services.storage.models import Actuator, Experiment, Job
from tests.service import postgres_database

LEASE = Lease(worker_id="this worker", lease_s=30.0, heartbeat_s=5.0, max_attempts=3)
needs_postgres = pytest.mark.skipif(
    not os.environ.get("DATABASE_URL"), reason="DATABASE_URL is unset: no PostgreSQL"
)


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=needs_postgres)])
def sessions(request: pytest.FixtureRequest, tmp_path) -> Iterator[sessionmaker[Session]]:
    def on(url: str) -> Iterator[sessionmaker[Session]]:
        migrate(url, tmp_path / "blobs")
        engine = make_engine(url)
        try:
            yield session_factory(engine, BlobStore(tmp_path / "blobs"))
        finally:
            engine.dispose()

    if request.param == "sqlite":
        yield from on(f"sqlite:///{tmp_path / 'helixlab.db'}")
    else:
        with postgres_database(os.environ["DATABASE_URL"]) as url:
            yield from on(url)


def job(sessions: sessionmaker[Session], **values) -> str:
    """A job of a new experiment (of no videos: the lease reads none), with ``values``."""
    with sessions.begin() as session:
        actuator = Actuator(  # a geometry of its own: the actuators' geometries are unique
            outer_diameter_mm=1.0 + uuid.uuid4().int % 10**6 / 1e3,
            width_mm=2.0,
            inner_radius_mm=0.5,
            coils=2.0,
            thickness_mm=0.3,
            handedness="right",
        )
        session.add(actuator)
        session.flush()
        experiment = Experiment(
            id=str(uuid.uuid4()),
            label="lease",
            actuator_id=actuator.id,
            voltage_v=1.5,
            metadata_doc={},
            stage_defaults={},
            request_digest="0" * 64,
        )
        session.add(experiment)
        session.flush()
        row = Job(
            id=str(uuid.uuid4()),
            experiment_id=experiment.id,
            kind="run",
            params={},
            **{"status": "queued", "attempts": 0, **values},
        )
        session.add(row)
    return row.id


def read(sessions: sessionmaker[Session], job_id: str) -> Job:
    with sessions() as session:
        return session.get(Job, job_id)


def lapsed(attempts: int) -> dict:
    """A running job whose worker stopped renewing its lease a minute ago."""
    return {
        "status": "running",
        "attempts": attempts,
        "lease_owner": "a dead worker",
        "lease_expires_at": utcnow() - timedelta(minutes=1),
    }


def test_a_claim_takes_a_queued_job_or_a_lapsed_lease_once(sessions):
    queued, dead, held = job(sessions), job(sessions, **lapsed(1)), job(sessions)
    assert claim(sessions, LEASE, queued) and not claim(sessions, LEASE, queued)
    assert claim(sessions, LEASE, dead)
    other = Lease("another worker", 30.0, 5.0, 3)
    assert claim(sessions, other, held) and not claim(sessions, LEASE, held)
    taken = read(sessions, dead)
    assert (taken.status, taken.lease_owner, taken.attempts) == ("running", "this worker", 2)
    spent = job(sessions, attempts=3)
    assert not claim(sessions, LEASE, spent)  # out of attempts: no worker takes it again


def test_the_sweep_hands_lapsed_and_lost_jobs_again_and_fails_the_spent(sessions):
    again = job(sessions, **lapsed(2))
    spent = job(sessions, **lapsed(3))
    lost = job(sessions, queued_at=utcnow() - timedelta(hours=1))
    fresh = job(sessions)
    handed: list[str] = []

    def enqueue(job_id: str) -> bool:
        handed.append(job_id)
        return True

    assert sweep(sessions, LEASE, enqueue, requeue_s=60.0) == 2
    assert sorted(handed) == sorted([again, lost])
    assert read(sessions, again).status == "running"  # a worker claims its lapsed lease
    failed = read(sessions, spent)
    assert failed.status == "failed" and failed.lease_expires_at is None
    assert failed.error == f"failed after 3 attempts: {LAPSED}"
    assert read(sessions, fresh).status == "queued"


def test_the_runner_and_the_sweep_fail_a_spent_job_alike(sessions):
    """One policy: the same attempts, the same words, whichever of the two gives up."""
    mine = {"status": "running", "lease_owner": LEASE.worker_id}
    faulted = job(sessions, attempts=3, **mine)
    retried = job(sessions, attempts=1, **mine)
    retry_or_fail(sessions, LEASE, faulted, "OSError: disk full")
    retry_or_fail(sessions, LEASE, retried, "OSError: disk full")
    failed = read(sessions, faulted)
    assert failed.status == "failed" and failed.lease_expires_at is None
    assert failed.error == "failed after 3 attempts: OSError: disk full"
    queued = read(sessions, retried)
    assert (queued.status, queued.error) == ("queued", "OSError: disk full")
    # queued a day back: the next sweep hands it to the queue at once
    assert sweep(sessions, LEASE, lambda job_id: job_id == retried, requeue_s=60.0) == 1

    swept = job(sessions, **lapsed(3))
    sweep(sessions, LEASE, lambda job_id: True, requeue_s=60.0)
    assert read(sessions, swept).error.startswith("failed after 3 attempts: ")


def test_another_workers_job_is_left_alone(sessions):
    theirs = job(sessions, status="running", attempts=3, lease_owner="another worker")
    retry_or_fail(sessions, LEASE, theirs, "OSError: disk full")
    assert read(sessions, theirs).status == "running"


def test_an_insert_of_a_present_row_leaves_the_one_row(sessions):
    with sessions.begin() as session:
        for _ in range(2):
            insert_unless_present(
                session,
                Actuator,
                outer_diameter_mm=8.5,
                width_mm=2.0,
                inner_radius_mm=0.5,
                coils=2.0,
                thickness_mm=0.3,
                handedness="left",
            )
    with sessions() as session:
        rows = session.scalars(select(Actuator).where(Actuator.handedness == "left")).all()
        assert len(rows) == 1
