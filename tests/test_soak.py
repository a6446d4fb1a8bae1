"""Soak: many small, distinct experiments posted at once by several clients to PostgreSQL,
Redis, the API alone and two ``helixlab worker`` processes; each job runs exactly once.

``HELIXLAB_SOAK_COUNT`` sets how many experiments (default 40); ``bench/bench_soak.py`` runs
the same soak with one and with two workers and prints the throughput of each. The helpers
here (``render_runs``, ``cluster``, ``submit``, ``finish``, ``sql``) are shared with
``tests/test_faults.py`` and the benchmark.
"""

from __future__ import annotations

import os
import statistics
import time
import uuid
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest
import redis
import sqlalchemy
from sqlalchemy.pool import NullPool

from pipeline.stages import JOB_MESH_NAMES
from services.cli import synth as synth_command
from services.jobs.catalogue import PIPELINE
from tests.service import API, Server, postgres_database, serve, start_worker

DATABASE_URL = os.environ.get("DATABASE_URL")
REDIS_URL = os.environ.get("REDIS_URL")
SOAK_COUNT = int(os.environ.get("HELIXLAB_SOAK_COUNT", "40"))
CLIENTS = 8
#: the paper's diameters and two voltages, so that the runs differ in shape as well as noise
RUNS = ((8.5, 1.0), (10.5, 1.5), (17.0, 1.0), (8.5, 1.5), (10.5, 1.0), (17.0, 1.5))
STAGES = tuple(stage.name for stage in PIPELINE)
# lease and sweep timing short enough that a lost worker or message shows within seconds
FAST_LEASES = {
    "HELIXLAB_LEASE_S": "4",
    "HELIXLAB_HEARTBEAT_S": "1",
    "HELIXLAB_SWEEP_S": "1",
    "HELIXLAB_REQUEUE_S": "20",
}

needs_scale_out = pytest.mark.skipif(
    not (DATABASE_URL and REDIS_URL), reason="DATABASE_URL and REDIS_URL name no services"
)


def render_runs(folder: Path, count: int, *, duration_s: float = 2.0) -> list[Path]:
    """``count`` distinct small synthetic experiments (320×240, 15 fps, noise 2, seed i).

    Rendered in this process with the code ``helixlab synth`` runs: a subprocess per run
    would spend most of its time importing.
    """
    folders = []
    for i in range(count):
        diameter, voltage = RUNS[i % len(RUNS)]
        out = folder / f"run-{i:03d}"
        args = ["--outer-diameter-mm", str(diameter), "--voltage-v", str(voltage)]
        args += ["--out", str(out), "--duration-s", str(duration_s), "--size", "320x240"]
        args += ["--fps", "15", "--noise", "2", "--seed", str(i)]
        synth_command.run(synth_command.parse(args))
        folders.append(out)
    return folders


def sql(database_url: str, query: str, **params) -> list[tuple]:
    """Rows of ``query`` (named ``:params``) on a database of its own connection."""
    engine = sqlalchemy.create_engine(database_url, poolclass=NullPool)
    try:
        with engine.connect() as connection:
            return [tuple(row) for row in connection.execute(sqlalchemy.text(query), params)]
    finally:
        engine.dispose()


@contextmanager
def cluster(folder: Path, workers: int = 2, **settings: str) -> Iterator[tuple]:
    """The API (no worker in it) and ``workers`` workers on PostgreSQL and Redis: a database
    and a queue name of their own, blobs under ``folder``; yields (server, workers, database).
    """
    queue = f"helixlab-test-{uuid.uuid4().hex[:8]}"
    with postgres_database(DATABASE_URL) as database:
        env = {
            "DATABASE_URL": database,
            "REDIS_URL": REDIS_URL,
            "HELIXLAB_QUEUE_NAME": queue,
            "HELIXLAB_BLOB_DIR": str(folder / "shared-blobs"),
            **FAST_LEASES,
            **settings,
        }
        (folder / "api").mkdir(parents=True)
        with serve(folder / "api", worker=False, **env) as server:
            started = [start_worker(server.env, folder / "api") for _ in range(workers)]
            try:
                wait_for_workers(folder, workers)
                yield server, started, database
            finally:
                for worker in started:
                    if worker.poll() is None:
                        worker.terminate()
                        worker.wait(20)
                client = redis.Redis.from_url(REDIS_URL)
                try:
                    for key in client.scan_iter(f"*{queue}*"):
                        client.delete(key)
                finally:
                    client.close()


def wait_for_workers(folder: Path, count: int, timeout: float = 60) -> None:
    """Until ``count`` worker logs beside ``folder/api`` say they take jobs."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready = [p for p in folder.glob("worker-*.log") if "taking jobs" in p.read_text()]
        if len(ready) >= count:
            return
        time.sleep(0.1)
    raise TimeoutError(f"fewer than {count} workers started within {timeout} s")


def submit(server: Server, folders: Sequence[Path], clients: int = CLIENTS) -> list[dict]:
    """Post every run from ``clients`` threads, each with a client of its own, all at once.

    Returns per run ``experiment_id``, ``job_id`` and ``submitted`` (UTC, before the POST).
    """

    def post(k: int) -> list[dict]:
        posted = []
        headers = {"Authorization": f"Bearer {server.token}"}
        with httpx.Client(base_url=server.url + API, headers=headers, timeout=120) as client:
            for folder in folders[k::clients]:
                submitted = datetime.now(UTC)
                response = server.post_experiment(folder, client=client)
                assert response.status_code == 202, response.text
                posted.append({**response.json(), "submitted": submitted})
        return posted

    with ThreadPoolExecutor(clients) as pool:
        return [run for part in pool.map(post, range(clients)) for run in part]


def finish(database: str, job_ids: Sequence[str], timeout: float) -> None:
    """Until every job is succeeded or failed, read from the database (the truth)."""
    deadline = time.monotonic() + timeout
    wanted = set(job_ids)
    while True:
        pending = sql(
            database,
            "SELECT id, status FROM jobs WHERE status NOT IN ('succeeded', 'failed')",
        )
        pending = [row for row in pending if row[0] in wanted]
        if not pending:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"{len(pending)} jobs unfinished after {timeout} s: {pending[:5]}")
        time.sleep(0.2)


def aware(value: datetime) -> datetime:
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def latencies_s(database: str, posted: Sequence[dict]) -> list[float]:
    """Per job, seconds from its POST being sent to the worker marking it succeeded."""
    finished = dict(sql(database, "SELECT id, finished_at FROM jobs"))
    return sorted(
        (aware(finished[run["job_id"]]) - run["submitted"]).total_seconds() for run in posted
    )


def stage_seconds(database: str) -> dict[str, float]:
    """Mean ``duration_s`` of each stage over every stage run in the database."""
    rows = sql(database, "SELECT name, avg(duration_s) FROM stage_runs GROUP BY name")
    means = dict(rows)
    return {name: float(means[name]) for name in STAGES if name in means}


def percentiles(values: Sequence[float]) -> dict[str, float]:
    """p50, p90 and the maximum."""
    if len(values) < 2:  # quantiles needs two; one value is every percentile
        return dict.fromkeys(("p50", "p90", "max"), max(values))
    deciles = statistics.quantiles(values, n=10, method="inclusive")
    return {"p50": statistics.median(values), "p90": deciles[8], "max": max(values)}


@needs_scale_out
def test_a_soak_of_concurrent_experiments_runs_each_job_once(tmp_path, capsys):
    folders = render_runs(tmp_path / "inputs", SOAK_COUNT)
    # one token posts them all: its limit of active jobs must not refuse any (that the limit
    # is exact under concurrent posts is test_limits.py's to show)
    limit = {"HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN": str(2 * SOAK_COUNT)}
    with cluster(tmp_path, workers=2, **limit) as (server, workers, database):
        started = time.monotonic()
        posted = submit(server, folders)
        finish(database, [run["job_id"] for run in posted], timeout=60 + 5 * SOAK_COUNT)
        wall_s = time.monotonic() - started
        worker_pids = {w.pid for w in workers}
        assert all(w.poll() is None for w in workers)

        jobs = sql(database, "SELECT id, experiment_id, status, attempts, error FROM jobs")
        assert len(jobs) == SOAK_COUNT
        assert {j[0] for j in jobs} == {run["job_id"] for run in posted}
        failed = [j for j in jobs if j[2] != "succeeded"]
        assert not failed, failed
        assert {j[3] for j in jobs} == {1}, "a job was claimed more than once"

        # exactly once: one run of each stage per job, none of them a cache hit (the inputs
        # all differ), all succeeded
        runs = sql(database, "SELECT job_id, name, status, cache_hit FROM stage_runs")
        assert len(runs) == SOAK_COUNT * len(STAGES)
        per_job = {}
        for job_id, name, status, cache_hit in runs:
            per_job.setdefault(job_id, []).append(name)
            assert status == "succeeded" and not cache_hit, (job_id, name, status, cache_hit)
        assert all(sorted(names) == sorted(STAGES) for names in per_job.values())

        # no duplicates: one parameter set per experiment, each its own fit; one index row per
        # mesh the job made (the animation is made on its first request); every artifact row
        # is an output of some stage run, each stored once
        sets = sql(database, "SELECT experiment_id, fit_digest FROM parameter_sets")
        assert len(sets) == SOAK_COUNT
        assert len({s[0] for s in sets}) == SOAK_COUNT
        assert len({s[1] for s in sets}) == SOAK_COUNT
        meshes = sql(database, "SELECT experiment_id, name, options_key FROM meshes")
        assert len(meshes) == len(JOB_MESH_NAMES) * SOAK_COUNT == len(set(meshes))
        artifacts = [row[0] for row in sql(database, "SELECT digest FROM artifacts")]
        assert len(artifacts) == len(set(artifacts))
        outputs = sql(database, "SELECT outputs FROM stage_runs")
        referenced = {d for (out,) in outputs for d in (out or {}).values()}
        assert set(artifacts) == referenced
        uploads = sql(database, "SELECT digest FROM uploads")
        assert len(uploads) == 2 * SOAK_COUNT == len(set(uploads))
        # one file each of the uploads and the results, and nothing else
        blobs = tmp_path / "shared-blobs"
        stored = {p.parent.name + p.name for p in (blobs / "sha256").glob("*/*") if p.is_file()}
        assert stored == {d for (d,) in uploads} | set(artifacts)
        assert list((blobs / "tmp").iterdir()) == []

        # the workers, not the API, ran the jobs, and with a few jobs each both took some
        owners = {int(o.split(":")[1]) for (o,) in sql(database, "SELECT lease_owner FROM jobs")}
        assert owners == worker_pids if SOAK_COUNT >= 8 else owners <= worker_pids

        latency = percentiles(latencies_s(database, posted))
        stages = stage_seconds(database)
    with capsys.disabled():
        print(
            f"\nsoak: {SOAK_COUNT} experiments from {CLIENTS} clients, 2 workers: "
            f"{SOAK_COUNT / wall_s * 60:.1f} experiments/min ({wall_s:.1f} s); latency from "
            "POST to succeeded "
            + ", ".join(f"{k} {v:.2f} s" for k, v in latency.items())
            + "; mean stage s: "
            + ", ".join(f"{k} {v:.3f}" for k, v in stages.items())
        )
