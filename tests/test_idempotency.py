"""Idempotent posts racing each other through a real server: retries of one request arriving
at once all answer with one experiment and its job, and the same key on another request is a
conflict, never a 500 (an insert that meets the key's unique constraint returns the row that
won).

On the embedded SQLite and, where ``DATABASE_URL`` and ``REDIS_URL`` are set, on PostgreSQL and
Redis.
"""

from __future__ import annotations

import json
import os
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import httpx
import pytest

from tests.service import API, postgres_database, serve, synth

DATABASE_URL = os.environ.get("DATABASE_URL")
REDIS_URL = os.environ.get("REDIS_URL")
RACERS = 6


@contextmanager
def _sqlite(folder):
    with serve(folder / "data", worker=False) as server:
        yield server


@contextmanager
def _postgres(folder):
    if not (DATABASE_URL and REDIS_URL):
        pytest.skip("DATABASE_URL and REDIS_URL name no services")
    with postgres_database(DATABASE_URL) as database:
        settings = {
            "DATABASE_URL": database,
            "REDIS_URL": REDIS_URL,
            "HELIXLAB_QUEUE_NAME": f"helixlab-test-{os.urandom(4).hex()}",
        }
        with serve(folder / "data", worker=False, **settings) as server:
            yield server


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return synth(tmp_path_factory.mktemp("run") / "run", 10.5, 1.5, "--duration-s", "2")


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def server(request, run, tmp_path_factory):
    folder = tmp_path_factory.mktemp(f"idempotency-{request.param}")
    with (_sqlite if request.param == "sqlite" else _postgres)(folder) as running:
        yield running, run


def _race(server, posts) -> list[httpx.Response]:
    """Each of ``posts`` (keyword arguments of ``post_experiment``) at once, a client each."""
    start = threading.Barrier(len(posts))

    def post(kwargs):
        with httpx.Client(
            base_url=server.url + API,
            timeout=120,
            headers={"Authorization": f"Bearer {server.token}"},
        ) as client:
            start.wait()
            return server.post_experiment(client=client, **kwargs)

    with ThreadPoolExecutor(len(posts)) as pool:
        return list(pool.map(post, posts))


def test_racing_retries_of_one_request_answer_with_one_experiment(server):
    server, run = server
    metadata = json.loads((run / "metadata.json").read_text())
    for trial in range(3):
        # another label each: the same videos and metadata again would be a duplicate
        post = {
            "folder": run,
            "key": f"retry-{trial}",
            "metadata": json.dumps({**metadata, "label": f"trial {trial}"}),
        }
        answers = _race(server, [post] * RACERS)
        assert [a.status_code for a in answers] == [202] * RACERS, [a.text for a in answers]
        bodies = {json.dumps(a.json(), sort_keys=True) for a in answers}
        assert len(bodies) == 1, bodies
        assert len({a.headers["location"] for a in answers}) == 1
    experiments = server.client.get("/experiments").json()
    assert len(experiments) == 3


def test_racing_posts_of_other_requests_with_one_key_are_one_202_and_409s(server):
    server, run = server
    metadata = json.loads((run / "metadata.json").read_text())
    posts = [
        {"folder": run, "key": "shared", "metadata": json.dumps({**metadata, "label": f"run {i}"})}
        for i in range(RACERS)
    ]
    answers = _race(server, posts)
    statuses = Counter(a.status_code for a in answers)
    assert statuses == {202: 1, 409: RACERS - 1}, [a.text for a in answers]
    conflicts = [a.json()["detail"] for a in answers if a.status_code == 409]
    assert all("Idempotency-Key" in detail for detail in conflicts)
    won = next(i for i, a in enumerate(answers) if a.status_code == 202)
    again = server.post_experiment(run, key="shared", metadata=posts[won]["metadata"])
    assert again.status_code == 202 and again.json() == answers[won].json()
