"""``DELETE /experiments/{id}`` (SPEC §6): 204, then 404 everywhere and gone from every list,
model and comparison; a running job cancelled first; the blobs and artifacts nothing refers
to any more collected (a refused upload's too), the ones another experiment shares kept. On
the embedded default (SQLite) and on PostgreSQL + Redis with a separate worker."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from tests.service import Server, helixlab, serve, synth

DATABASE_URL = os.environ.get("DATABASE_URL")
REDIS_URL = os.environ.get("REDIS_URL")
#: blobs no upload refers to are collected at once, not after the default hour
NO_GRACE = {"HELIXLAB_BLOB_GRACE_S": "0"}


@contextmanager
def backend(name: str, folder: Path, **settings: str) -> Iterator[tuple[Server, Path]]:
    """A server on ``name``'s database and queue (with ``settings`` besides), and its blob
    store's directory."""
    if name == "sqlite":
        with serve(folder / "data", **NO_GRACE, **settings) as server:
            yield server, folder / "data" / "blobs"
        return
    from tests.test_soak import cluster

    with cluster(folder, workers=1, **NO_GRACE, **settings) as (server, _, _):
        yield server, folder / "shared-blobs"


BACKENDS = [
    "sqlite",
    pytest.param(
        "postgresql",
        marks=pytest.mark.skipif(
            not (DATABASE_URL and REDIS_URL), reason="DATABASE_URL and REDIS_URL name no services"
        ),
    ),
]


def stored(store: Path, digest: str) -> Path:
    return store / "sha256" / digest[:2] / digest[2:]


def blob(store: Path, data: bytes) -> Path:
    return stored(store, hashlib.sha256(data).hexdigest())


def relabelled(folder: Path, label: str) -> str:
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["label"] = label
    return json.dumps(metadata)


@pytest.mark.parametrize("name", BACKENDS)
def test_delete_removes_an_experiment_everywhere_and_collects_what_only_it_used(name, tmp_path):
    folder = synth(tmp_path / "run", 8.5, 1.5, "--duration-s", "2")
    videos = [(folder / f"{camera}.mp4").read_bytes() for camera in ("side", "iso")]
    with backend(name, tmp_path) as (server, store):
        a = server.post_experiment(folder, metadata=relabelled(folder, "a")).json()
        b = server.post_experiment(folder, metadata=relabelled(folder, "b")).json()
        for posted in (a, b):
            assert server.wait(posted["job_id"])["status"] == "succeeded"
        # a refused upload leaves its (unique) video in the store
        refused_bytes = os.urandom(4096)
        (tmp_path / "notes.mp4").write_bytes(refused_bytes)
        refused = server.post_experiment(folder, side=tmp_path / "notes.mp4")
        assert refused.status_code == 415
        assert blob(store, refused_bytes).is_file()

        read = helixlab("token", "create", "--scope", "read", env=server.env).stdout.strip()
        with httpx.Client(
            base_url=server.url + "/api/v1", headers={"Authorization": f"Bearer {read}"}
        ) as reader:
            assert reader.delete(f"/experiments/{a['experiment_id']}").status_code == 403
        assert server.client.delete("/experiments/no-such-id").status_code == 404

        # a re-run of a, queued or running when a goes: cancelled, then gone with it
        running = server.client.post(
            f"/experiments/{a['experiment_id']}/runs",
            json={"params": {"triangulate": {"max_rms_px": 7}}},
        ).json()
        deleted = server.client.delete(f"/experiments/{a['experiment_id']}")
        assert deleted.status_code == 204 and deleted.content == b""
        for path in (
            f"/experiments/{a['experiment_id']}",
            f"/experiments/{a['experiment_id']}/fit",
            f"/experiments/{a['experiment_id']}/runs",
            f"/experiments/{a['experiment_id']}/meshes/final.stl",
            f"/jobs/{a['job_id']}",
            f"/jobs/{running['job_id']}",
        ):
            assert server.client.get(path).status_code == 404, path
        assert server.client.delete(f"/experiments/{a['experiment_id']}").status_code == 404
        listed = [e["experiment_id"] for e in server.client.get("/experiments").json()]
        assert listed == [b["experiment_id"]]
        models = server.client.get("/models", params={"outer_diameter_mm": 8.5}).json()
        assert [m["experiment_id"] for m in models["models"]] == [b["experiment_id"]]
        (group,) = server.client.get("/comparisons").json()["comparisons"]
        assert group["n"] == 1 and group["runs"][0]["experiment_id"] == b["experiment_id"]
        prediction = server.client.get(
            "/models/predict", params={"outer_diameter_mm": 8.5, "voltage_v": 1.5}
        ).json()
        assert prediction["job_ids"] == [b["job_id"]]
        # b shares a's videos and (cache hits) its artifacts: they survive, whole
        assert all(blob(store, v).is_file() for v in videos)
        assert not blob(store, refused_bytes).exists()
        for path in ("fit", "track", "reconstruction", "meshes/final.glb", "record.mcap"):
            response = server.client.get(f"/experiments/{b['experiment_id']}/{path}")
            assert response.status_code == 200, path

        # its results are blobs too (the record and figures made by the GETs above among them)
        runs = server.client.get(f"/experiments/{b['experiment_id']}/runs").json()
        results = {d for run in runs for d in run["outputs"].values()}
        assert len(results) > 10
        assert all(stored(store, d).is_file() for d in results)

        assert server.client.delete(f"/experiments/{b['experiment_id']}").status_code == 204
        assert not any(blob(store, v).exists() for v in videos)
        # collected with their rows (no grace here), not left behind for ever
        assert not any(stored(store, d).exists() for d in results)
        assert server.client.get("/experiments").json() == []
        assert server.client.get("/comparisons").json()["comparisons"] == []
        assert server.client.get("/comparisons/figure.png").status_code == 404
        assert server.client.get("/models").json()["diameters"] == []
        # the worker that held the cancelled run carries on with the next job
        c = server.post_experiment(folder, metadata=relabelled(folder, "c")).json()
        assert server.wait(c["job_id"])["status"] == "succeeded"
