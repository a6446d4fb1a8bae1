"""Every run kept and the science agreeing with it (SPEC §6): re-fits, failed re-runs and
export params against a real ``helixlab serve``; ``/models``, ``/models/predict`` and
``/comparisons`` use exactly the run ``/fit`` serves, and every result says which run it is."""

from __future__ import annotations

import io
import json

import pytest
import trimesh

from tests.service import serve, synth


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    folder = synth(root / "8.5mm", 8.5, 1.5, "--duration-s", "3")
    with serve(root / "data") as server:
        posted = server.post_experiment(folder).json()
        assert server.wait(posted["job_id"])["status"] == "succeeded"
        yield server, folder, posted


def rerun(server, experiment: str, params: dict) -> dict:
    response = server.client.post(f"/experiments/{experiment}/runs", json={"params": params})
    assert response.status_code == 202, response.text
    return server.wait(response.json()["job_id"])


def agree(server, experiment: str) -> dict:
    """/fit, /models, /models/predict, /comparisons (+csv, figure) answer 200 and use the run
    /fit serves; that run's /models entry."""
    fit = server.client.get(f"/experiments/{experiment}/fit")
    assert fit.status_code == 200, fit.text
    run, digest = fit.headers["Helixlab-Run"], fit.headers["Helixlab-Digest"]
    assert fit.headers["Helixlab-Stage"] == "fit"
    models = server.client.get("/models", params={"outer_diameter_mm": 8.5})
    assert models.status_code == 200, models.text
    (mine,) = [m for m in models.json()["models"] if m["experiment_id"] == experiment]
    assert (mine["job_id"], mine["fit_digest"]) == (run, digest)
    assert mine["degree"] == fit.json()["degree"] and "fit" not in mine
    assert mine["coefficients_u"] == fit.json()["coefficients_u"]
    comparisons = server.client.get("/comparisons")
    assert comparisons.status_code == 200, comparisons.text
    members = [r for g in comparisons.json()["comparisons"] for r in g["runs"]]
    assert {
        (r["job_id"], r["fit_digest"]) for r in members if r["experiment_id"] == experiment
    } == {(run, digest)}
    for path in ("/comparisons/figure.png", "/comparisons/figure.svg"):
        assert server.client.get(path).status_code == 200, path
    assert server.client.get("/comparisons", params={"format": "csv"}).status_code == 200
    prediction = server.client.get(
        "/models/predict", params={"outer_diameter_mm": 8.5, "voltage_v": 1.5}
    )
    assert prediction.status_code == 200, prediction.text
    assert run in prediction.json()["job_ids"] or any(
        e["job_id"] == run for e in prediction.json()["excluded"]
    )
    return mine


def test_refits_at_other_degrees_and_back_keep_every_answer_in_agreement(service):
    server, _, posted = service
    experiment = posted["experiment_id"]
    agree(server, experiment)
    jobs = {}
    for degree in (4, 3, 7, 5):
        job = rerun(server, experiment, {"fit": {"degree": degree}})
        assert job["status"] == "succeeded", job
        jobs[degree] = job["job_id"]
        mine = agree(server, experiment)
        assert (mine["degree"], mine["job_id"]) == (degree, job["job_id"])
    # back at 5 with the first run's very fit: the newest run's row, not the first's
    assert jobs[5] != posted["job_id"]
    assert (
        agree(server, experiment)["fit_digest"]
        == server.client.get(
            f"/experiments/{experiment}/fit", params={"run": posted["job_id"]}
        ).headers["Helixlab-Digest"]
    )
    # every run stays readable
    for degree, job_id in jobs.items():
        fit = server.client.get(f"/experiments/{experiment}/fit", params={"run": job_id})
        assert fit.json()["degree"] == degree and fit.headers["Helixlab-Run"] == job_id
    runs = server.client.get(f"/experiments/{experiment}/runs").json()
    assert [r["job_id"] for r in runs] == [posted["job_id"], *jobs.values()]
    assert [r["current"] for r in runs] == [False] * 4 + [True]
    assert all(r["status"] == "succeeded" and len(r["outputs"]["fit.json"]) == 64 for r in runs)


def test_a_failed_rerun_leaves_the_results_of_the_run_before_and_says_so(service):
    server, _, posted = service
    experiment = posted["experiment_id"]
    before = server.client.get(f"/experiments/{experiment}/fit").headers["Helixlab-Run"]
    failed = rerun(server, experiment, {"fit": {"onset_s": 1000.0}})
    assert failed["status"] == "failed", failed
    shown = server.client.get(f"/experiments/{experiment}").json()
    assert shown["status"] == "failed" and shown["latest_job_id"] == failed["job_id"]
    assert shown["results_job_id"] == before
    assert agree(server, experiment)["job_id"] == before
    refused = server.client.get(f"/experiments/{experiment}/fit", params={"run": failed["job_id"]})
    assert refused.status_code == 404 and "failed" in refused.json()["detail"]
    provenance = server.client.get(
        f"/experiments/{experiment}/provenance", params={"run": failed["job_id"]}
    ).json()
    assert {r["job_id"] for r in provenance} == {failed["job_id"]}


def test_run_of_another_experiment_is_404_on_every_result_route(service):
    server, folder, posted = service
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["label"] = "another"
    other = server.post_experiment(folder, metadata=json.dumps(metadata)).json()
    assert server.wait(other["job_id"])["status"] == "succeeded"
    experiment = posted["experiment_id"]
    for path in (
        "track",
        "fit",
        "reconstruction",
        "meshes/final.stl",
        "record.mcap",
        "figures/shape.png",
        "provenance",
    ):
        url = f"/experiments/{experiment}/{path}"
        response = server.client.get(url, params={"run": other["job_id"]})
        assert response.status_code == 404, (path, response.text)
        assert other["job_id"] in response.json()["detail"]
        assert server.client.get(url, params={"run": posted["job_id"]}).status_code == 200, path


def test_mesh_options_start_from_the_runs_export_params(service):
    server, _, posted = service
    experiment = posted["experiment_id"]
    url = f"/experiments/{experiment}/meshes/final.stl"
    thin = trimesh.load(io.BytesIO(server.client.get(url).content), file_type="stl").volume
    job = rerun(server, experiment, {"export": {"thickness_scale": 4}})
    assert job["status"] == "succeeded", job
    served = server.client.get(url)
    assert served.headers["Helixlab-Run"] == job["job_id"]
    thick = trimesh.load(io.BytesIO(served.content), file_type="stl").volume
    assert thick == pytest.approx(4 * thin, rel=0.01)
    noop = server.client.get(url, params={"min_thickness_mm": 0})
    assert trimesh.load(io.BytesIO(noop.content), file_type="stl").volume == pytest.approx(
        thick, rel=1e-6
    )
    # the earlier run's mesh, with the same no-op option, is as thin as it was
    older = server.client.get(url, params={"min_thickness_mm": 0, "run": posted["job_id"]})
    assert trimesh.load(io.BytesIO(older.content), file_type="stl").volume == pytest.approx(
        thin, rel=1e-6
    )


def test_a_no_op_mesh_option_serves_the_runs_own_mesh_past_the_request_budget(service):
    server, _, posted = service
    experiment = posted["experiment_id"]
    # stations fine enough that the meshes pass a request's vertex budget, not a job's
    job = rerun(server, experiment, {"export": {"links": 9000}})
    assert job["status"] == "succeeded", job
    url = f"/experiments/{experiment}/meshes/rest.stl"
    served = server.client.get(url)
    assert served.status_code == 200 and served.headers["Helixlab-Run"] == job["job_id"]
    noop = server.client.get(url, params={"min_thickness_mm": 0})
    assert noop.status_code == 200, noop.text
    assert noop.content == served.content
    refused = server.client.get(url, params={"min_thickness_mm": 0.5})
    assert refused.status_code == 422 and "vertices" in refused.json()["detail"]
