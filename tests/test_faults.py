"""Faults while the service works: a worker or the API killed, PostgreSQL or Redis restarted,
the blob store full or read-only.

After each fault every earlier result still downloads with the same bytes, no half-written
blob is stored or referenced, and the job in flight finishes (or fails with its reason): once
the fault is over, none is left ``running``. The restarts use this machine's own service
commands and affect everything using PostgreSQL or Redis here, so each outage is kept to a
few seconds and the service is always brought back, even when the test fails.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import psycopg
import pytest
import redis
from huey import RedisHuey

from services.cli import synth as synth_command
from services.experiments import MESH_NAMES
from services.media.video import read_frames, write_video
from tests.service import API, Server, serve, start_worker
from tests.test_soak import (
    DATABASE_URL,
    FAST_LEASES,
    REDIS_URL,
    STAGES,
    cluster,
    needs_scale_out,
    render_runs,
    sql,
    wait_for_workers,
)
from tests.test_uploads import BOUNDARY, body, part

#: every result route of an experiment (SPEC §6)
RESULTS = (
    "/track",
    "/track?format=csv",
    "/fit",
    "/reconstruction",
    *(f"/meshes/{name}" for name in MESH_NAMES),
    "/record.mcap",
    "/figures/trajectory.png",
    "/figures/shape.png",
)
#: how long the actuator holds its final shape in the long run: its stages take seconds
HOLD_S = 60.0


# -- inputs -----------------------------------------------------------------------------------


def hold_final_shape(folder: Path, seconds: float) -> Path:
    """Lengthen both videos of a synthetic run by holding their last frame ``seconds`` longer.

    The actuator settles and stays: the frames are as real as the rendered ones, but cost
    only their encoding, so a run whose stages take seconds is quick to make.
    """
    for camera in ("side", "iso"):
        video = folder / f"{camera}.mp4"
        frames = [frame.image for frame in read_frames(video)]
        extra = itertools.repeat(frames[-1], round(seconds * 30))
        held = folder / f"{camera}.held.mp4"
        write_video(held, itertools.chain(frames, extra), 30.0)
        held.replace(video)
    return folder


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    """Small distinct runs: the earlier results, and the experiments posted around a fault."""
    return render_runs(tmp_path_factory.mktemp("runs"), 4)


@pytest.fixture(scope="module")
def long_run(tmp_path_factory) -> Path:
    """A 17 mm run of 4 s rendered at 640×480, then held for a minute: some 6 MB of video
    whose tracking and export take a second or more each."""
    folder = tmp_path_factory.mktemp("long") / "run"
    args = ["--outer-diameter-mm", "17", "--voltage-v", "1.5", "--out", str(folder)]
    args += ["--duration-s", "4", "--noise", "2", "--seed", "99"]
    synth_command.run(synth_command.parse(args))
    return hold_final_shape(folder, HOLD_S)


# -- observing the service --------------------------------------------------------------------


def results(server: Server, experiment_id: str) -> dict[str, str]:
    """The sha256 of every result of an experiment, as downloaded."""
    digests = {}
    for route in RESULTS:
        response = server.client.get(f"/experiments/{experiment_id}{route}")
        assert response.status_code == 200, (route, response.status_code, response.text)
        digests[route] = hashlib.sha256(response.content).hexdigest()
    return digests


def stored_blobs(root: Path) -> set[str]:
    """The digests stored under a blob store's ``root``, each checked against its bytes."""
    found = set()
    for path in (root / "sha256").glob("*/*"):
        digest = path.parent.name + path.name
        assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, f"{path} is corrupt"
        found.add(digest)
    return found


def referenced_blobs(database_url: str) -> set[str]:
    """The digests the database refers to: the uploads' and the results' (artifacts)."""
    rows = sql(database_url, "SELECT digest FROM uploads UNION SELECT digest FROM artifacts")
    return {row[0] for row in rows}


def temporary_files(root: Path) -> list[Path]:
    return sorted((root / "tmp").glob("*")) if (root / "tmp").exists() else []


def settled(server: Server, job_id: str, timeout: float = 120) -> dict:
    """The job once succeeded or failed; answers other than 200 (an outage) are waited out."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            response = server.client.get(f"/jobs/{job_id}")
        except httpx.TransportError as e:
            last = repr(e)
        else:
            last = response.text
            if response.status_code == 200 and response.json()["status"] in (
                "succeeded",
                "failed",
            ):
                return response.json()
        time.sleep(0.2)
    raise TimeoutError(f"job {job_id} not finished in {timeout} s: {last}")


def succeeded(server: Server, folder: Path, key: str | None = None) -> dict:
    """Post a run and wait for its job; it must succeed."""
    response = server.post_experiment(folder, key=key)
    assert response.status_code == 202, response.text
    job = settled(server, response.json()["job_id"])
    assert job["status"] == "succeeded", job
    return response.json()


def stage_running(
    database_url: str, job_id: str, stages: tuple[str, ...], timeout: float = 120
) -> tuple[str, str]:
    """Once one of ``stages`` of the job runs: (stage, the lease owner) from the database."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = sql(
            database_url,
            "SELECT s.name, j.lease_owner FROM stage_runs s JOIN jobs j ON j.id = s.job_id "
            "WHERE s.job_id = :job AND s.status = 'running'",
            job=job_id,
        )
        running = [row for row in rows if row[0] in stages]
        if running:
            return running[0]
        time.sleep(0.02)
    raise TimeoutError(f"no stage of {stages} of job {job_id} ran within {timeout} s")


def worker_pid(lease_owner: str) -> int:
    """The process id in a lease owner ``host:pid:nonce``."""
    return int(lease_owner.split(":")[1])


def kill_mid_stage(
    database_url: str, job_id: str, stage: str, workers: list[subprocess.Popen]
) -> int:
    """SIGKILL the worker that runs ``stage`` of the job, while it runs; its process id."""
    _, owner = stage_running(database_url, job_id, (stage,))
    pid = worker_pid(owner)
    victim = next(w for w in workers if w.pid == pid)
    os.kill(pid, signal.SIGKILL)
    victim.wait(10)
    return pid


@contextmanager
def workers(env: dict, data_dir: Path, count: int) -> Iterator[list[subprocess.Popen]]:
    """``count`` ``helixlab worker`` processes beside a server, stopped at the end."""
    started = [start_worker(env, data_dir) for _ in range(count)]
    try:
        wait_for_workers(data_dir.parent, count)
        yield started
    finally:
        for worker in started:
            if worker.poll() is None:
                worker.terminate()
                worker.wait(20)


def sqlite_url(data_dir: Path) -> str:
    return f"sqlite:///{data_dir / 'helixlab.db'}"


# -- a worker killed on the embedded backend --------------------------------------------------


def test_a_worker_killed_mid_stage_on_sqlite_leaves_the_job_to_the_other(tmp_path, runs, long_run):
    data = tmp_path / "data"
    with (
        serve(data, worker=False, **FAST_LEASES) as server,
        workers(server.env, data, 2) as started,
    ):
        earlier = succeeded(server, runs[0])
        before = results(server, earlier["experiment_id"])
        ids = server.post_experiment(long_run).json()
        # killed while it refines the calibration over a minute of frames: the ingest and
        # the tracking, finished, must not run again (the export, the last stage, makes its
        # three meshes in a few tens of milliseconds, too short to be caught reliably)
        pid = kill_mid_stage(sqlite_url(data), ids["job_id"], "triangulate", started)
        first = dict(
            sql(
                sqlite_url(data),
                "SELECT name, started_at FROM stage_runs WHERE job_id = :job",
                job=ids["job_id"],
            )
        )

        job = settled(server, ids["job_id"])
        assert job["status"] == "succeeded", job
        assert job["attempts"] == 2
        (owner,) = sql(
            sqlite_url(data), "SELECT lease_owner FROM jobs WHERE id = :job", job=ids["job_id"]
        )[0]
        assert worker_pid(owner) != pid
        again = dict(
            sql(
                sqlite_url(data),
                "SELECT name, started_at FROM stage_runs WHERE job_id = :job",
                job=ids["job_id"],
            )
        )
        assert sorted(again) == sorted(STAGES)
        done = STAGES[: STAGES.index("triangulate")]
        assert {s: again[s] for s in done} == {s: first[s] for s in done}
        assert again["triangulate"] > first["triangulate"]
        assert results(server, earlier["experiment_id"]) == before
        results(server, ids["experiment_id"])  # the deferred outputs, the animation among them
        for table, count in (("parameter_sets", 1), ("meshes", len(MESH_NAMES))):
            rows = sql(
                sqlite_url(data),
                f"SELECT count(*) FROM {table} WHERE experiment_id = :e",
                e=ids["experiment_id"],
            )
            assert rows == [(count,)], table
        assert sum(w.poll() is None for w in started) == 1


# -- the API killed in the middle of an upload ------------------------------------------------


def multipart(folder: Path) -> bytes:
    """The body of ``POST /experiments`` for a run, as the raw socket sends it."""
    return body(
        part("metadata", (folder / "metadata.json").read_bytes()),
        part("side", (folder / "side.mp4").read_bytes(), "side.mp4", "video/mp4"),
        part("iso", (folder / "iso.mp4").read_bytes(), "iso.mp4", "video/mp4"),
    )


def open_upload(server: Server, content: bytes, key: str) -> socket.socket:
    """A connection that has sent the headers of ``POST /experiments`` for ``content`` (with
    its Content-Length) and none of the body yet."""
    url = urlsplit(server.url)
    connection = socket.create_connection((url.hostname, url.port), timeout=30)
    head = (
        f"POST {API}/experiments HTTP/1.1\r\nHost: {url.netloc}\r\n"
        f"Authorization: Bearer {server.token}\r\nIdempotency-Key: {key}\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {len(content)}\r\n\r\n"
    )
    connection.sendall(head.encode())
    return connection


def test_the_api_killed_mid_upload_stores_no_partial_blob_and_the_retry_succeeds(
    tmp_path, runs, long_run
):
    data = tmp_path / "data"
    blobs = data / "blobs"
    key = "fault-upload-1"
    content = multipart(long_run)
    with serve(data) as first:
        earlier = succeeded(first, runs[0])
        before = results(first, earlier["experiment_id"])
        stored = stored_blobs(blobs)
        connection = open_upload(first, content, key)
        sent = 0
        # slowly, until the store writes the side video: then its temporary file is there
        for chunk in range(0, len(content) // 2, 64 * 1024):
            connection.sendall(content[chunk : chunk + 64 * 1024])
            sent = chunk + 64 * 1024
            if any(p.stat().st_size > 0 for p in temporary_files(blobs)):
                break
            time.sleep(0.005)
        assert 0 < sent < len(content)
        assert any(p.stat().st_size > 0 for p in temporary_files(blobs))
        first.process.send_signal(signal.SIGKILL)
        first.process.wait(10)
        connection.close()

    # nothing of the cut upload is a blob or referenced; what it wrote is under tmp/ only
    assert stored_blobs(blobs) == stored
    leftovers = temporary_files(blobs)
    assert leftovers and all(p.name.endswith(".part") for p in leftovers)
    uploads = {row[0] for row in sql(sqlite_url(data), "SELECT digest FROM uploads")}
    assert uploads <= stored
    keyed = sql(sqlite_url(data), "SELECT id FROM experiments WHERE idempotency_key = :k", k=key)
    assert keyed == []

    with serve(data) as second:
        retried = succeeded(second, long_run, key=key)
        again = second.post_experiment(long_run, key=key)
        assert again.status_code == 202 and again.json() == retried
        assert results(second, earlier["experiment_id"]) == before
        # the killed writer's file is swept once it is old: age it instead of waiting an hour
        old = time.time() - 2 * 3600
        for path in leftovers:
            os.utime(path, (old, old))
        deadline = time.monotonic() + 20
        while any(p.exists() for p in leftovers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(p.exists() for p in leftovers), "a dead upload's file was not swept"
    assert stored_blobs(blobs) >= stored | {
        hashlib.sha256((long_run / f"{c}.mp4").read_bytes()).hexdigest() for c in ("side", "iso")
    }


# -- PostgreSQL and Redis restarted -----------------------------------------------------------


def can_restart(url: str, *commands: str) -> None:
    """Skip unless ``url`` names a service of this machine and this process may run its
    service ``commands`` (root); in CI, where it must be possible, fail instead."""
    host = urlsplit(url).hostname
    if host not in ("127.0.0.1", "localhost", "::1"):
        pytest.skip(f"{host} is not this machine: its service cannot be restarted from here")
    missing = [c for c in commands if shutil.which(c) is None]
    if os.geteuid() == 0 and not missing:
        return
    reason = f"restarting needs root and {', '.join(commands)} (missing: {missing or 'root'})"
    if os.environ.get("CI"):
        pytest.fail(reason)
    pytest.skip(reason)


def wait_until(ready, what: str, timeout: float = 60) -> None:
    """Until ``ready()`` is true; an exception from it counts as not yet."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if ready():
                return
        except Exception:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"{what} not ready after {timeout} s")


def postgres_answers() -> bool:
    url = DATABASE_URL.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(url, connect_timeout=2) as db:
        return db.execute("SELECT 1").fetchone() == (1,)


def restart_postgres() -> None:
    """``pg_ctlcluster … main restart``, then until PostgreSQL answers again; started again
    if the restart left it stopped."""
    (version,) = os.listdir("/etc/postgresql")
    cluster_command = ["pg_ctlcluster", "--skip-systemctl-redirect", version, "main"]
    try:
        subprocess.run([*cluster_command, "restart"], check=True, capture_output=True, timeout=60)
    finally:
        try:
            postgres_answers()
        except psycopg.Error:
            subprocess.run([*cluster_command, "start"], capture_output=True, timeout=60)
        wait_until(postgres_answers, "PostgreSQL")


class Watcher(threading.Thread):
    """Polls a job and the health route every 0.1 s; keeps each answer's status code."""

    def __init__(self, server: Server, job_id: str) -> None:
        super().__init__(daemon=True)
        self.server, self.job_id = server, job_id
        self.answers: list[tuple[str, int, str]] = []
        self.done = threading.Event()

    def run(self) -> None:
        with httpx.Client(
            base_url=self.server.url + API,
            headers={"Authorization": f"Bearer {self.server.token}"},
            timeout=10,
        ) as client:
            while not self.done.wait(0.1):
                for route in (f"/jobs/{self.job_id}", "/health"):
                    try:
                        response = client.get(route)
                    except httpx.TransportError:
                        continue
                    self.answers.append((route, response.status_code, response.text))

    def stop(self) -> list[tuple[str, int, str]]:
        self.done.set()
        self.join()
        return self.answers


@needs_scale_out
def test_postgres_restarted_while_a_job_runs(tmp_path, runs, long_run):
    can_restart(DATABASE_URL, "pg_ctlcluster")
    with cluster(tmp_path, workers=2) as (server, started, database):
        earlier = succeeded(server, runs[0])
        before = results(server, earlier["experiment_id"])
        ids = server.post_experiment(long_run).json()
        stage_running(database, ids["job_id"], ("track",))
        watcher = Watcher(server, ids["job_id"])
        watcher.start()
        try:
            restart_postgres()
            time.sleep(1.0)  # a second of answers after it is back
        finally:
            answers = watcher.stop()

        job = settled(server, ids["job_id"])
        if job["status"] == "failed":
            assert job["error"], job
            rerun = server.client.post(f"/experiments/{ids['experiment_id']}/runs")
            assert rerun.status_code == 202, rerun.text
            job = settled(server, rerun.json()["job_id"])
        assert job["status"] == "succeeded", job
        assert all(w.poll() is None for w in started), "a worker died with the database"
        # an outage is a 503 with its reason, never a 500 or a stack trace
        assert {code for _, code, _ in answers} <= {200, 503}, answers
        for _, code, text in answers:
            assert code == 200 or "detail" in text or '"database":"unavailable' in text, text
        # the workers take new work afterwards, and nothing earlier changed
        succeeded(server, runs[1])
        assert results(server, earlier["experiment_id"]) == before
        results(server, ids["experiment_id"])


def redis_port() -> int:
    return urlsplit(REDIS_URL).port or 6379


#: how this machine starts Redis (the port goes after the bind addresses): nothing on disk
REDIS_SERVER = (
    *("redis-server", "--daemonize", "yes", "--bind", "127.0.0.1", "-::1"),
    *("--save", "", "--appendonly", "no", "--dir", "/var/lib/redis"),
    *("--logfile", "/var/log/redis/ci.log"),
)


def redis_answers(port: int) -> bool:
    client = redis.Redis(host="127.0.0.1", port=port, socket_connect_timeout=1)
    try:
        return client.ping()
    except redis.RedisError:
        return False
    finally:
        client.close()


@contextmanager
def redis_down(port: int) -> Iterator[None]:
    """Redis shut down without saving (every queued message is lost) for the block; started
    again as this machine starts it, and answering, however the block ends."""
    subprocess.run(
        ["redis-cli", "-p", str(port), "shutdown", "nosave"], capture_output=True, timeout=30
    )
    try:
        wait_until(lambda: not redis_answers(port), "Redis shutdown", timeout=20)
        yield
    finally:
        if not redis_answers(port):
            subprocess.run(
                [*REDIS_SERVER[:6], "--port", str(port), *REDIS_SERVER[6:]],
                check=True,
                capture_output=True,
                timeout=30,
            )
        wait_until(lambda: redis_answers(port), "Redis")


@needs_scale_out
def test_redis_restarted_while_jobs_are_queued(tmp_path, runs, long_run):
    can_restart(REDIS_URL, "redis-cli", "redis-server")
    port = redis_port()
    # one worker, busy with the long run, so that the others wait in Redis; a queued job
    # that waited 2 s is handed to the queue again
    with cluster(tmp_path, workers=1, HELIXLAB_REQUEUE_S="2") as (server, started, database):
        earlier = succeeded(server, runs[0])
        before = results(server, earlier["experiment_id"])
        long_ids = server.post_experiment(long_run).json()
        stage_running(database, long_ids["job_id"], STAGES)
        queued = [server.post_experiment(folder).json() for folder in runs[1:3]]
        states = sql(database, "SELECT id, status FROM jobs WHERE status = 'queued'")
        assert {q["job_id"] for q in queued} <= {row[0] for row in states}
        # their messages are in Redis, and only there, when it goes down
        assert len(RedisHuey(server.env["HELIXLAB_QUEUE_NAME"], url=REDIS_URL)) >= len(queued)
        with redis_down(port):
            # posted while the queue is away: the rows are the truth, the sweeper queues it
            during = server.post_experiment(runs[3])
        assert during.status_code == 202, during.text

        for ids in [long_ids, *queued, during.json()]:
            job = settled(server, ids["job_id"])
            assert job["status"] == "succeeded", job
        assert all(w.poll() is None for w in started), "the worker died with the queue"
        assert results(server, earlier["experiment_id"]) == before
        assert server.client.get("/health").json()["queue"] == "ok"


# -- the blob store full, then read-only ------------------------------------------------------


def fill(folder: Path) -> Path:
    """Write a file into ``folder`` until its filesystem is full."""
    filler = folder / "filler"
    with filler.open("wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
    return filler


def test_a_full_then_read_only_blob_store_refuses_uploads_and_loses_nothing(
    tmp_path, tiny_disk, runs, long_run
):
    # room for the runs' videos and results once the filler is gone
    subprocess.run(["mount", "-o", "remount,size=64m", str(tiny_disk)], check=True)
    blobs = tiny_disk / "blobs"
    data = tmp_path / "data"
    with serve(data, HELIXLAB_BLOB_DIR=str(blobs), **FAST_LEASES) as server:
        earlier = succeeded(server, runs[0])
        before = results(server, earlier["experiment_id"])
        ids = server.post_experiment(long_run).json()
        stage_running(sqlite_url(data), ids["job_id"], STAGES)
        filler = fill(tiny_disk)

        refused = server.post_experiment(runs[1])
        assert refused.status_code == 507, refused.text
        assert refused.json() == {"detail": "blob store is full (No space left on device)"}
        health = server.client.get("/health")
        assert health.status_code == 503
        assert "blob store is full" in health.json()["blob_store"]
        # the job in flight writes its results to the store: it fails, saying why
        job = settled(server, ids["job_id"])
        assert job["status"] == "failed", job
        assert "blob store is full" in job["error"], job

        subprocess.run(["mount", "-o", "remount,ro", str(tiny_disk)], check=True)
        refused = server.post_experiment(runs[1])
        assert refused.status_code == 503, refused.text
        assert refused.json() == {"detail": "blob store is read-only (Read-only file system)"}
        assert "read-only" in server.client.get("/health").json()["blob_store"]
        assert results(server, earlier["experiment_id"]) == before
        assert temporary_files(blobs) == []
        assert referenced_blobs(sqlite_url(data)) <= stored_blobs(blobs)

        # and once there is room again, uploads and the failed job's re-run work
        subprocess.run(["mount", "-o", "remount,rw", str(tiny_disk)], check=True)
        filler.unlink()
        succeeded(server, runs[1])
        assert server.client.get("/health").status_code == 200
        rerun = server.client.post(f"/experiments/{ids['experiment_id']}/runs")
        assert rerun.status_code == 202, rerun.text
        assert settled(server, rerun.json()["job_id"])["status"] == "succeeded"
        results(server, ids["experiment_id"])
        assert results(server, earlier["experiment_id"]) == before


def test_a_full_data_disk_fails_or_holds_the_job_with_its_reason_and_loses_nothing(
    tmp_path, tiny_disk, runs, long_run
):
    # the embedded default: the SQLite database, the queue and the blobs on one disk, with
    # room for the long run's artifacts once the filler is gone
    subprocess.run(["mount", "-o", "remount,size=64m", str(tiny_disk)], check=True)
    data = tiny_disk
    with serve(data, **FAST_LEASES) as server:
        log = next(tmp_path.glob("serve-*.log"))
        earlier = succeeded(server, runs[0])
        before = results(server, earlier["experiment_id"])
        ids = server.post_experiment(long_run).json()
        stage_running(sqlite_url(data), ids["job_id"], STAGES)
        filler = fill(data)

        refused = server.post_experiment(runs[1])
        assert refused.status_code == 507, refused.text
        assert refused.json() == {"detail": "blob store is full (No space left on device)"}
        assert "blob store is full" in server.client.get("/health").json()["blob_store"]
        # the job's next write to the database fails; whether the database can still record
        # that depends on the room left in its write-ahead log, the log always has it
        deadline = time.monotonic() + 60
        while "database or disk is full" not in log.read_text():
            assert time.monotonic() < deadline, "the job never met the full disk"
            time.sleep(0.2)
        job = server.client.get(f"/jobs/{ids['job_id']}").json()
        assert job["status"] != "succeeded", job
        assert results(server, earlier["experiment_id"]) == before

        filler.unlink()
        job = settled(server, ids["job_id"])
        if job["status"] == "failed":  # its attempts ran out while the disk was full
            assert "database or disk is full" in job["error"], job
            rerun = server.client.post(f"/experiments/{ids['experiment_id']}/runs")
            assert rerun.status_code == 202, rerun.text
            job = settled(server, rerun.json()["job_id"])
        assert job["status"] == "succeeded", job
        results(server, ids["experiment_id"])
        succeeded(server, runs[1])
        assert results(server, earlier["experiment_id"]) == before
        assert referenced_blobs(sqlite_url(data)) <= stored_blobs(data / "blobs")
        assert temporary_files(data / "blobs") == []
