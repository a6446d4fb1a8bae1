"""The service end to end on the embedded default: ``helixlab serve`` (SQLite, SQLite queue,
local blobs) in a subprocess on a free port, synthetic runs posted over HTTP, values checked
against the renderer's truth."""

from __future__ import annotations

import hashlib
import io
import json
import sqlite3

import cv2
import httpx
import numpy as np
import pytest
import trimesh
from mcap.reader import make_reader

from api.schemas import FitOut, ReconstructionOut, TrackOut
from pipeline.figures import FIGURE_NAMES, FIGURE_SIZES_PX
from pipeline.stages import (
    ANIMATION_NAME,
    EXPORT_DEFERRED,
    EXPORT_OUTPUTS,
    FIGURE_FILES,
    RECORD_NAME,
)
from pipeline.synthetic import PAPER_ACTUATORS
from tests.service import helixlab, serve, synth, truth

RUNS = ((8.5, 1.5), (10.5, 1.5), (17.0, 1.5), (17.0, 1.0))


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("service")
    folders = {
        run: synth(root / f"{run[0]:g}mm-{run[1]:g}V", *run, "--duration-s", "5", "--noise", "2")
        for run in RUNS
    }
    with serve(root / "data") as server:
        posted = {}
        for run, folder in folders.items():
            response = server.post_experiment(folder, key=f"{run}")
            assert response.status_code == 202, response.text
            assert response.headers["Location"].endswith(response.json()["job_id"])
            posted[run] = response.json()
        jobs = {run: server.wait(p["job_id"]) for run, p in posted.items()}
        yield server, folders, posted, jobs


def test_every_job_succeeds_through_every_stage(service):
    _, _, _, jobs = service
    for job in jobs.values():
        assert job["status"] == "succeeded", job
        assert [s["name"] for s in job["stages"]] == [
            "ingest",
            "track",
            "triangulate",
            "fit",
            "reconstruct",
            "export",
        ]
        assert all(s["status"] == "succeeded" and s["progress"] == 1.0 for s in job["stages"])


def test_the_animation_figures_and_record_are_made_on_first_request_then_kept(service):
    # the job leaves them to their first request (EXPORT_DEFERRED), which stores them by
    # digest: the export stage's outputs name them from then on, and later requests read them
    server, _, posted, _ = service
    experiment, job_id = posted[RUNS[3]]["experiment_id"], posted[RUNS[3]]["job_id"]

    def export_outputs() -> dict[str, str]:
        rows = server.client.get(f"/experiments/{experiment}/provenance").json()
        return next(r for r in rows if r["job_id"] == job_id and r["stage"] == "export")["outputs"]

    assert set(export_outputs()) == set(EXPORT_OUTPUTS) - set(EXPORT_DEFERRED)
    paths = {RECORD_NAME: "/record.mcap", ANIMATION_NAME: f"/meshes/{ANIMATION_NAME}"}
    paths |= {name: f"/figures/{name}" for name in FIGURE_FILES}
    first = {
        name: server.client.get(f"/experiments/{experiment}{path}") for name, path in paths.items()
    }
    assert all(response.status_code == 200 for response in first.values())
    outputs = export_outputs()
    assert set(outputs) == set(EXPORT_OUTPUTS)
    for name, path in paths.items():
        assert outputs[name] == hashlib.sha256(first[name].content).hexdigest(), name
        again = server.client.get(f"/experiments/{experiment}{path}")
        assert again.content == first[name].content, name


def test_track_matches_the_synthetic_truth(service):
    server, folders, posted, _ = service
    for run, folder in folders.items():
        track = server.client.get(f"/experiments/{posted[run]['experiment_id']}/track").json()
        TrackOut.model_validate(track)
        frames = truth(folder)["frames"]
        got = np.array([f["tip_mm"] for f in track["frames"]])
        want = np.array([f["tip_mm"] for f in frames])
        assert np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1))) <= 0.005 * run[0]
        assert track["quality"]["passed"]
        csv = server.client.get(
            f"/experiments/{posted[run]['experiment_id']}/track", params={"format": "csv"}
        )
        assert csv.headers["content-type"].startswith("text/csv")
        assert len(csv.text.splitlines()) == len(frames) + 1


def test_fit_and_reconstruction_match_the_truth(service):
    server, folders, posted, _ = service
    for run, folder in folders.items():
        experiment = posted[run]["experiment_id"]
        fit = server.client.get(f"/experiments/{experiment}/fit").json()
        FitOut.model_validate(fit)  # the documented shape is the stored one
        assert fit["degree"] == 5 and fit["voltage_v"] == run[1]
        assert fit["onset_s"] == pytest.approx(1.0, abs=1 / 30)
        rec = server.client.get(f"/experiments/{experiment}/reconstruction").json()
        ReconstructionOut.model_validate(rec)
        last = truth(folder)["frames"][-1]
        final = rec["frames"][-1]
        assert final["height_mm"] == pytest.approx(last["height_mm"], abs=0.01 * run[0])
        assert final["outer_radius_mm"] == pytest.approx(last["outer_radius_mm"], abs=0.01 * run[0])


def test_meshes_download_watertight_with_the_strips_volume(service):
    server, _, posted, _ = service
    for run in RUNS:
        actuator = PAPER_ACTUATORS[run[0]]
        response = server.client.get(
            f"/experiments/{posted[run]['experiment_id']}/meshes/final.stl"
        )
        assert response.status_code == 200
        mesh = trimesh.load(io.BytesIO(response.content), file_type="stl")
        assert mesh.is_watertight
        volume = actuator.width_mm * actuator.thickness_mm * actuator.rest_length_mm
        assert mesh.volume == pytest.approx(volume, rel=0.005)
    thick = server.client.get(
        f"/experiments/{posted[RUNS[0]]['experiment_id']}/meshes/final.stl",
        params={"thickness_scale": 3},
    )
    scaled = trimesh.load(io.BytesIO(thick.content), file_type="stl").volume
    small = PAPER_ACTUATORS[8.5]
    assert scaled == pytest.approx(
        3 * small.width_mm * small.thickness_mm * small.rest_length_mm, rel=0.005
    )


def layout_topics(layout: dict) -> set[str]:
    """Every topic a Foxglove layout's panels name (images, annotations, 3D topics, plots)."""
    topics = set()
    for config in layout["configById"].values():
        mode = config.get("imageMode", {})
        topics |= {mode[key] for key in ("imageTopic", "calibrationTopic") if key in mode}
        topics |= set(mode.get("annotations", {})) | set(config.get("topics", {}))
        topics |= {path["value"].split(".")[0] for path in config.get("paths", [])}
    return topics


def test_the_foxglove_layout_opens_a_record_with_its_panels(service):
    server, _, posted, _ = service
    response = server.client.get("/foxglove/layout.json")
    assert response.status_code == 200
    assert "attachment" in response.headers["content-disposition"]
    layout = response.json()
    assert set(layout) >= {"configById", "layout", "globalVariables", "playbackConfig"}
    panels = {name.split("!")[0] for name in layout["configById"]}
    assert panels == {"3D", "Image", "Plot"}

    record = server.client.get(f"/experiments/{posted[RUNS[2]]['experiment_id']}/record.mcap")
    reader = make_reader(io.BytesIO(record.content))
    channels = {c.topic for c in reader.get_summary().channels.values()}
    assert layout_topics(layout) <= channels, layout_topics(layout) - channels
    # each plotted path is a field of the /fit messages
    _, _, message = next(reader.iter_messages(topics=["/fit"]))
    sample = json.loads(message.data)
    for config in layout["configById"].values():
        for path in config.get("paths", []):
            value = sample
            for key in path["value"].split(".")[1:]:
                value = value[key]
            assert isinstance(value, float), path

    anonymous = httpx.get(f"{server.url}/api/v1/foxglove/layout.json")
    assert anonymous.status_code == 401


def test_record_and_figures_download_with_their_media_types(service):
    server, folders, posted, _ = service
    experiment = posted[RUNS[2]]["experiment_id"]
    record = server.client.get(f"/experiments/{experiment}/record.mcap")
    assert record.status_code == 200
    assert record.headers["content-type"] == "application/x-mcap"
    assert record.content.startswith(b"\x89MCAP0\r\n")
    reader = make_reader(io.BytesIO(record.content))
    counts = reader.get_summary().statistics.channel_message_counts
    topics = {c.id: c.topic for c in reader.get_summary().channels.values()}
    frames = len(truth(folders[RUNS[2]])["frames"])
    assert {topics[i]: n for i, n in counts.items()}["/side/image"] == frames
    links = server.client.get(f"/experiments/{experiment}").json()["links"]
    for name in FIGURE_NAMES:
        size = FIGURE_SIZES_PX["double"][name]
        png = server.client.get(links[f"figure {name}.png"].removeprefix("/api/v1"))
        assert png.headers["content-type"] == "image/png"
        image = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape[1::-1] == size and image.std() > 10, name
        svg = server.client.get(links[f"figure {name}.svg"].removeprefix("/api/v1"))
        assert svg.headers["content-type"].startswith("image/svg+xml")
        assert b"<svg" in svg.content[:2000]
        single = server.client.get(
            links[f"figure {name}.png"].removeprefix("/api/v1"), params={"width": "single"}
        )
        image = cv2.imdecode(np.frombuffer(single.content, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape[1::-1] == FIGURE_SIZES_PX["single"][name], name
    wrong = server.client.get(f"/experiments/{experiment}/figures/shape.svg?width=a4")
    assert wrong.status_code == 422 and "width" in wrong.text
    missing = server.client.get(f"/experiments/{experiment}/figures/nothing.png")
    assert missing.status_code == 404 and "trajectory.png" in missing.json()["detail"]
    both = server.client.get(
        "/comparisons/figure.png", params=[("outer_diameter_mm", 8.5), ("outer_diameter_mm", 17)]
    )
    assert both.status_code == 200 and both.headers["content-type"] == "image/png"
    image = cv2.imdecode(np.frombuffer(both.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[1::-1] == FIGURE_SIZES_PX["double"]["comparison"]
    single = server.client.get("/comparisons/figure.png", params={"width": "single"})
    image = cv2.imdecode(np.frombuffer(single.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[1::-1] == FIGURE_SIZES_PX["single"]["comparison"]
    one = server.client.get("/comparisons/figure.png", params={"outer_diameter_mm": 17})
    assert one.content != both.content
    unknown = server.client.get("/comparisons/figure.png", params={"outer_diameter_mm": 3})
    assert unknown.status_code == 404


def test_models_by_diameter_and_comparisons_in_diameter_order(service):
    server, _, _, _ = service
    listed = server.client.get("/models").json()
    assert [(d["outer_diameter_mm"], d["runs"]) for d in listed["diameters"]] == [
        (8.5, 1),
        (10.5, 1),
        (17.0, 2),
    ]
    models = server.client.get("/models", params={"outer_diameter_mm": 17}).json()["models"]
    assert sorted(m["voltage_v"] for m in models) == [1.0, 1.5]
    comparisons = server.client.get(
        "/comparisons", params=[("outer_diameter_mm", 17), ("outer_diameter_mm", 8.5)]
    ).json()
    # one group per diameter and voltage: the 17 mm runs at 1.0 and 1.5 V are not pooled
    groups = [(c["outer_diameter_mm"], c["voltage_v"], c["n"]) for c in comparisons["comparisons"]]
    assert groups == [(8.5, 1.5, 1), (17.0, 1.0, 1), (17.0, 1.5, 1)]
    csv = server.client.get("/comparisons", params={"format": "csv"})
    assert csv.text.splitlines()[0].startswith("outer_diameter_mm,voltage_v,n,")
    prediction = server.client.get(
        "/models/predict", params={"outer_diameter_mm": 17, "voltage_v": 1.25}
    ).json()
    assert prediction["extrapolated"] is False


def test_a_run_with_another_degree_reuses_the_tracking(service):
    server, _, posted, _ = service
    experiment = posted[RUNS[2]]["experiment_id"]
    before = server.client.get(f"/experiments/{experiment}/meshes/final.stl").content
    response = server.client.post(
        f"/experiments/{experiment}/runs", json={"params": {"fit": {"degree": 4}}}
    )
    assert response.status_code == 202, response.text
    job = server.wait(response.json()["job_id"])
    hits = {s["name"]: s["cache_hit"] for s in job["stages"]}
    # the fit's params changed; export draws the fit (figures, record), reconstruct does not
    assert hits == {
        "ingest": True,
        "track": True,
        "triangulate": True,
        "fit": False,
        "reconstruct": True,
        "export": False,
    }
    assert server.client.get(f"/experiments/{experiment}/fit").json()["degree"] == 4
    assert server.client.get(f"/experiments/{experiment}/meshes/final.stl").content == before


def test_reproduce_matches_every_digest(service):
    server, _, posted, _ = service
    experiment = posted[RUNS[0]]["experiment_id"]
    report = server.client.post(f"/experiments/{experiment}/reproduce").json()
    assert report["all_match"], report
    assert {a["name"] for a in report["artifacts"]} >= {"track.json", "fit.json", "final.stl"}


def test_provenance_names_versions_params_and_libraries(service):
    server, _, posted, _ = service
    rows = server.client.get(f"/experiments/{posted[RUNS[1]]['experiment_id']}/provenance").json()
    first = {r["stage"]: r for r in rows if r["job_id"] == posted[RUNS[1]]["job_id"]}
    assert set(first) == {"ingest", "track", "triangulate", "fit", "reconstruct", "export"}
    assert first["fit"]["params"]["degree"] == 5
    assert "numpy" in first["track"]["library_versions"]
    assert len(first["track"]["outputs"]["side_track.json"]) == 64


def test_idempotent_repost_returns_the_same_experiment(service):
    server, folders, posted, _ = service
    again = server.post_experiment(folders[RUNS[0]], key=f"{RUNS[0]}")
    assert again.status_code == 202
    assert again.json() == posted[RUNS[0]]
    other = server.post_experiment(folders[RUNS[1]], key=f"{RUNS[0]}")
    assert other.status_code == 409


def test_refusals_are_json_with_the_right_status_and_lose_nothing(service, tmp_path):
    server, folders, posted, _ = service
    folder = folders[RUNS[0]]
    read = helixlab("token", "create", "--scope", "read", env=server.env).stdout.strip()
    with (
        httpx.Client(base_url=server.url + "/api/v1", timeout=30) as anonymous,
        httpx.Client(
            base_url=server.url + "/api/v1", timeout=30, headers={"Authorization": f"Bearer {read}"}
        ) as reader,
        open(folder / "side.mp4", "rb") as side,
        open(folder / "iso.mp4", "rb") as iso,
    ):
        assert anonymous.get("/experiments").status_code == 401
        assert anonymous.get("/health").status_code == 200
        assert reader.get("/experiments").status_code == 200
        denied = reader.post(
            "/experiments",
            files={
                "side": side,
                "iso": iso,
                "metadata": (None, (folder / "metadata.json").read_text()),
            },
        )
    assert denied.status_code == 403
    assert server.client.get("/experiments/no-such-id").status_code == 404
    assert server.client.get("/jobs/no-such-id").status_code == 404

    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["actuator"]["width_mm"] = -1
    bad = server.post_experiment(folder, metadata=json.dumps(metadata))
    assert bad.status_code == 422 and "actuator.width_mm" in bad.json()["detail"]
    (tmp_path / "notes.mp4").write_text("not a video")
    assert server.post_experiment(folder, side=tmp_path / "notes.mp4").status_code == 415
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["cameras"]["side"]["image_size"] = [320, 240]
    wrong = server.post_experiment(folder, metadata=json.dumps(metadata))
    assert wrong.status_code == 422 and "320×240" in wrong.json()["detail"]
    for response in (bad, wrong):
        assert "Traceback" not in response.text

    assert server.client.get("/health").json()["status"] == "ok"
    for run in RUNS:
        assert (
            server.client.get(f"/experiments/{posted[run]['experiment_id']}/fit").status_code == 200
        )


def test_openapi_documents_the_routes_and_their_shapes(service):
    server, _, _, _ = service
    spec = server.client.get(server.url + "/openapi.json").json()
    for path in (
        "/api/v1/experiments",
        "/api/v1/jobs/{job_id}",
        "/api/v1/models",
        "/api/v1/comparisons",
        "/api/v1/experiments/{experiment_id}/fit",
    ):
        assert path in spec["paths"], path
    assert {"FitOut", "TrackOut", "ReconstructionOut", "JobOut"} <= set(
        spec["components"]["schemas"]
    )


def test_tokens_are_stored_hashed(service):
    server, _, _, _ = service
    database = server.env["HELIXLAB_DATA_DIR"] + "/helixlab.db"
    with sqlite3.connect(database) as connection:
        stored = [row[0] for row in connection.execute("SELECT secret_hash FROM tokens")]
    assert stored and server.token not in stored
    assert all(len(h) == 64 for h in stored)


def test_uploads_over_the_limit_are_413(tmp_path):
    folder = synth(tmp_path / "run", 8.5, 1.5, "--duration-s", "2")
    with serve(tmp_path / "data", worker=False, HELIXLAB_MAX_UPLOAD_BYTES="10000") as server:
        response = server.post_experiment(folder)
        assert response.status_code == 413
        assert server.client.get("/health").status_code == 200
