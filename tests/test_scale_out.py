"""Scale-out: PostgreSQL, a Redis-backed queue, the API alone and two ``helixlab worker``
processes, and a worker killed with SIGKILL in the middle of tracking.

These run wherever ``DATABASE_URL`` and ``REDIS_URL`` are set (CI sets both); each test gets
a database and a queue name of its own.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import psycopg
import pytest

from pipeline.stages import JOB_MESH_NAMES
from tests.service import synth, truth
from tests.test_soak import cluster as start_cluster

DATABASE_URL = os.environ.get("DATABASE_URL")
REDIS_URL = os.environ.get("REDIS_URL")
pytestmark = pytest.mark.skipif(
    not (DATABASE_URL and REDIS_URL), reason="DATABASE_URL and REDIS_URL name no services"
)


@pytest.fixture
def cluster(tmp_path):
    """The API (no worker in it) and two workers on PostgreSQL and Redis."""
    with start_cluster(tmp_path, workers=2) as running:
        yield running


def _sql(database: str, query: str, *args) -> list[tuple]:
    with psycopg.connect(database.replace("postgresql+psycopg://", "postgresql://")) as db:
        return db.execute(query, args).fetchall()


def test_runs_succeed_on_postgres_and_redis_with_two_workers(cluster, tmp_path):
    server, _, database = cluster
    posted = {}
    for diameter in (8.5, 10.5, 17.0):
        folder = synth(tmp_path / f"{diameter:g}", diameter, 1.5, "--duration-s", "4")
        response = server.post_experiment(folder)
        assert response.status_code == 202, response.text
        posted[diameter] = (folder, response.json())
    for diameter, (folder, ids) in posted.items():
        job = server.wait(ids["job_id"])
        assert job["status"] == "succeeded", job
        track = server.client.get(f"/experiments/{ids['experiment_id']}/track").json()
        got = np.array([f["tip_mm"] for f in track["frames"]])
        want = np.array([f["tip_mm"] for f in truth(folder)["frames"]])
        assert np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1))) <= 0.005 * diameter
    listed = server.client.get("/models").json()["diameters"]
    assert [d["outer_diameter_mm"] for d in listed] == [8.5, 10.5, 17.0]
    comparisons = server.client.get("/comparisons").json()["comparisons"]
    assert [c["outer_diameter_mm"] for c in comparisons] == [8.5, 10.5, 17.0]
    owners = {row[0].rsplit(":", 1)[0] for row in _sql(database, "SELECT lease_owner FROM jobs")}
    assert owners  # leases were taken by the worker processes, not the API
    assert server.client.get("/health").json()["queue"] == "ok"


def test_a_worker_killed_while_tracking_leaves_the_job_to_the_other(cluster, tmp_path):
    server, workers, database = cluster
    folder = synth(tmp_path / "long", 17.0, 1.5, "--duration-s", "16", "--size", "1280x720")
    ids = server.post_experiment(folder).json()
    deadline = time.monotonic() + 120
    owner = None
    while time.monotonic() < deadline and owner is None:
        job = server.client.get(f"/jobs/{ids['job_id']}").json()
        stages = {s["name"]: s for s in job["stages"]}
        if stages["track"]["status"] == "running" and stages["track"]["progress"] > 0:
            owner = _sql(database, "SELECT lease_owner FROM jobs WHERE id = %s", ids["job_id"])[0][
                0
            ]
        time.sleep(0.05)
    assert owner is not None, "the job never reached the tracking stage"
    pid = int(owner.split(":")[1])
    victim = next(w for w in workers if w.pid == pid)
    os.kill(pid, signal.SIGKILL)
    victim.wait(10)

    job = server.wait(ids["job_id"], timeout=300)
    assert job["status"] == "succeeded", job
    assert job["attempts"] == 2
    final_owner = _sql(database, "SELECT lease_owner FROM jobs WHERE id = %s", ids["job_id"])
    assert int(final_owner[0][0].split(":")[1]) != pid
    # once: one stage run per stage, one parameter set, one index row per mesh the job made
    # (the animation is indexed when its first request makes it)
    assert (
        _sql(database, "SELECT count(*) FROM stage_runs WHERE job_id = %s", ids["job_id"])[0][0]
        == 6
    )
    assert (
        _sql(
            database,
            "SELECT count(*) FROM parameter_sets WHERE experiment_id = %s",
            ids["experiment_id"],
        )[0][0]
        == 1
    )
    assert _sql(
        database, "SELECT count(*) FROM meshes WHERE experiment_id = %s", ids["experiment_id"]
    )[0][0] == len(JOB_MESH_NAMES)
    # resumed after its last succeeded stage: ingest ran once, on the first attempt
    ingest = _sql(
        database,
        "SELECT started_at FROM stage_runs WHERE job_id = %s AND name = 'ingest'",
        ids["job_id"],
    )
    assert len(ingest) == 1
