"""Real helixlab processes for the tests: ``helixlab serve`` / ``worker`` on free loopback ports.

Nothing is mocked: a server is the installed console script in a subprocess, with its own
data folder (SQLite file, SQLite queue, blobs) or the PostgreSQL and Redis that
``DATABASE_URL`` and ``REDIS_URL`` name (a database and a queue name of its own per test).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

HELIXLAB = Path(sys.executable).with_name("helixlab")
API = "/api/v1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def helixlab(*args, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(HELIXLAB), *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env
    )


class Server:
    """A running ``helixlab serve`` (or API-only) process and a client with its token."""

    def __init__(self, process: subprocess.Popen, url: str, token: str, env: dict) -> None:
        self.process, self.url, self.token, self.env = process, url, token, env
        self.client = httpx.Client(
            base_url=url + API, timeout=120, headers={"Authorization": f"Bearer {token}"}
        )

    def post_experiment(
        self,
        folder: Path,
        key: str | None = None,
        client: httpx.Client | None = None,
        **files,
    ) -> httpx.Response:
        """POST a run's folder (its videos streamed from the files), with ``client`` if given
        (one per thread) or this server's own; ``files`` replace side, iso or metadata."""
        headers = {"Idempotency-Key": key} if key else {}
        side = files.get("side", folder / "side.mp4")
        iso = files.get("iso", folder / "iso.mp4")
        metadata = files.get("metadata", (folder / "metadata.json").read_text())
        with open(side, "rb") as s, open(iso, "rb") as i:
            return (client or self.client).post(
                "/experiments",
                files={
                    "side": ("side.mp4", s, "video/mp4"),
                    "iso": ("iso.mp4", i, "video/mp4"),
                    "metadata": (None, metadata),
                },
                headers=headers,
            )

    def wait(self, job_id: str, timeout: float = 300, poll_s: float = 0.3) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            job = self.client.get(f"/jobs/{job_id}").json()
            if job["status"] in ("succeeded", "failed"):
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout} s: {job}")
            time.sleep(poll_s)

    def stop(self) -> None:
        self.client.close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self.process.stdout is not None:
            self.process.stdout.close()


def environment(data_dir: Path, **extra: str) -> dict[str, str]:
    """The process environment of a test's service: its own data folder, no scale-out
    settings unless given."""
    env = {k: v for k, v in os.environ.items() if k not in ("DATABASE_URL", "REDIS_URL")}
    env.update({"HELIXLAB_DATA_DIR": str(data_dir), **extra})
    return env


def wait_healthy(url: str, process: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited with {process.returncode}")
        try:
            if httpx.get(url + API + "/health", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{url} not healthy after {timeout} s")


@contextmanager
def serve(data_dir: Path, *, worker: bool = True, **settings: str) -> Iterator[Server]:
    """``helixlab serve`` on a free port; its first write token from what it printed."""
    env = environment(data_dir, **settings)
    port = free_port()
    args = [str(HELIXLAB), "serve", "--port", str(port)] + ([] if worker else ["--no-worker"])
    log = open(data_dir.parent / f"serve-{port}.log", "w+")
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=log, text=True, env=env)
    url = f"http://127.0.0.1:{port}"
    token = ""
    for _ in range(2):
        line = process.stdout.readline()
        if line.startswith("write token:"):
            token = line.split(":", 1)[1].strip()
            break
    if not token:
        token = helixlab("token", "create", "--scope", "write", env=env).stdout.strip()
    wait_healthy(url, process)
    server = Server(process, url, token, env)
    try:
        yield server
    finally:
        server.stop()
        log.close()


def start_worker(env: dict, data_dir: Path) -> subprocess.Popen:
    # the child keeps its own descriptor of the log; this process needs none
    with open(data_dir.parent / f"worker-{uuid.uuid4().hex[:6]}.log", "w") as log:
        return subprocess.Popen(
            [str(HELIXLAB), "worker"], stdout=log, stderr=subprocess.STDOUT, env=env
        )


def synth(folder: Path, diameter: float, voltage: float = 1.5, *extra: str) -> Path:
    result = helixlab(
        "synth", "--outer-diameter-mm", diameter, "--voltage-v", voltage, "--out", folder, *extra
    )
    assert result.returncode == 0, result.stderr
    return folder


@contextmanager
def served_run(root: Path, **settings: str) -> Iterator[tuple[Server, Path, str, Path]]:
    """A server (with ``settings``, environment variables) with one finished 2 s run of the
    17 mm actuator at 1.5 V in it: (the server, the run's folder, its experiment id,
    ``root``)."""
    run = synth(root / "run", 17.0, 1.5, "--duration-s", "2")
    with serve(root / "data", **settings) as server:
        posted = server.post_experiment(run)
        assert posted.status_code == 202, posted.text
        assert server.wait(posted.json()["job_id"])["status"] == "succeeded"
        yield server, run, posted.json()["experiment_id"], root


@contextmanager
def broken_metadata(root: Path, experiment_id: str) -> Iterator[Callable[[], None]]:
    """The experiment of a :func:`served_run` (under ``root``) with metadata no request could
    have made, an empty document, so that reading it is an internal error; put back on leaving,
    or before by calling what this yields."""
    database = root / "data" / "helixlab.db"
    with sqlite3.connect(database) as connection:
        (original,) = connection.execute(
            "SELECT metadata FROM experiments WHERE id = ?", (experiment_id,)
        ).fetchone()
        connection.execute("UPDATE experiments SET metadata = '{}' WHERE id = ?", (experiment_id,))

    def restore() -> None:
        with sqlite3.connect(database) as connection:
            connection.execute(
                "UPDATE experiments SET metadata = ? WHERE id = ?", (original, experiment_id)
            )

    try:
        yield restore
    finally:
        restore()


def metadata_of(run: Path) -> dict:
    """A rendered run's metadata.json."""
    return json.loads((run / "metadata.json").read_text())


def truth(folder: Path) -> dict:
    return json.loads((folder / "truth.json").read_text())


@contextmanager
def postgres_database(url: str) -> Iterator[str]:
    """A fresh database on the server of ``url`` for one test, dropped afterwards."""
    import psycopg

    name = f"helixlab_{uuid.uuid4().hex[:12]}"
    admin = url.replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(admin, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    base, _ = url.rsplit("/", 1)
    try:
        yield f"{base}/{name}"
    finally:
        with psycopg.connect(admin, autocommit=True) as connection:
            connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
