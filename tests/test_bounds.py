"""Absurd but well-formed requests through a real ``helixlab serve``: each is a clear 4xx naming
the field and its bound (or a failed stage saying why), quickly, and the server answers the
next request on the same connection as before.

An internal error on a keep-alive connection; TOML nested thousands deep and a calibration
board of 10¹¹ squares; metadata whose numbers are legal JSON but no actuator, camera or
voltage a lab has (10⁹ mm diameters, 0.001 coils, a camera 1 µm or 1 km away, the same camera
twice, an onset after the video ends); run params that try to replace what the upload
checked; mesh options that ask for millions of vertices; calibration images of 10⁸ pixels in a
small ZIP; the same upload twice; error details that would echo a megabyte or carry control
characters.
"""

from __future__ import annotations

import http.client
import json
import sqlite3
from pathlib import Path

import pytest

from tests.service import API, serve, synth


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("bounds")
    run = synth(root / "run", 17.0, 1.5, "--duration-s", "2")
    with serve(root / "data") as server:
        posted = server.post_experiment(run)
        assert posted.status_code == 202, posted.text
        assert server.wait(posted.json()["job_id"])["status"] == "succeeded"
        yield server, run, posted.json()["experiment_id"], root


def metadata_of(run: Path) -> dict:
    return json.loads((run / "metadata.json").read_text())


def test_an_internal_error_leaves_the_keep_alive_connection_usable(service):
    server, _, experiment_id, root = service
    database = root / "data" / "helixlab.db"
    with sqlite3.connect(database) as connection:
        (original,) = connection.execute(
            "SELECT metadata FROM experiments WHERE id = ?", (experiment_id,)
        ).fetchone()
        # a row no request could have made: its metadata without an actuator
        connection.execute("UPDATE experiments SET metadata = '{}' WHERE id = ?", (experiment_id,))
    host, port = server.url.removeprefix("http://").split(":")
    client = http.client.HTTPConnection(host, int(port), timeout=60)
    auth = {"Authorization": f"Bearer {server.token}"}
    try:
        client.request("GET", f"{API}/experiments/{experiment_id}", headers=auth)
        failed = client.getresponse()
        assert failed.status == 500
        assert json.loads(failed.read()) == {"detail": "internal error"}
        assert (failed.getheader("connection") or "").lower() != "close"
        sock = client.sock
        with sqlite3.connect(database) as connection:
            connection.execute(
                "UPDATE experiments SET metadata = ? WHERE id = ?", (original, experiment_id)
            )
        # a request that would be lost with the connection: a write
        client.request(
            "POST",
            f"{API}/experiments/{experiment_id}/runs",
            body=json.dumps({"params": {"fit": {"degree": 4}}}),
            headers={**auth, "Content-Type": "application/json"},
        )
        queued = client.getresponse()
        assert queued.status == 202, queued.read()
        job = json.loads(queued.read())["job_id"]
        assert client.sock is sock  # the same connection, not a new one
    finally:
        client.close()
        with sqlite3.connect(database) as connection:
            connection.execute(
                "UPDATE experiments SET metadata = ? WHERE id = ?", (original, experiment_id)
            )
    assert server.wait(job)["status"] == "succeeded"
