"""Failed runs stay out of the science (SPEC §5 "Quality in the science"), end to end on
``helixlab serve``: runs whose track fails the quality gates succeed and keep their outputs,
but ``/models``, ``/models/predict``, ``/comparisons`` (JSON and CSV) and the comparison
figure leave them out unless ``include_failed=true``, and list them under ``excluded``.

Two good 17 mm runs at 1.5 V; a third of the same videos whose iso camera is 4 mm off, so the
rays miss each other (the reprojection gate); an 8.5 mm run whose marker is hidden in a
quarter of the frames (the lost-frames gate), the only run of its diameter; and one more 17 mm
run with the misplaced camera, run again with the reprojection gate relaxed until it passes.
"""

from __future__ import annotations

import csv
import io
import json
import os

import cv2
import numpy as np
import pytest

from api.schemas import ComparisonsOut, ExperimentOut, ModelsOut, PredictionOut
from tests.service import postgres_database, serve, synth

DATABASE_URL = os.environ.get("DATABASE_URL")

#: the misplaced iso camera's offset along its own y axis, mm: the reprojection RMS it gives is
#: tens of pixels, far over any gate, and past what the triangulate stage's refinement may
#: change (4 mm it corrects); the rig's sanity check fails with it too
CAMERA_OFF_MM = 6.0
#: the rerun's gates, wide enough to admit the misplaced run: its reprojection and its rig
#: check (its iso view loses no frame: the still tip the misplaced camera puts elsewhere is the
#: still blob that moves)
RELAXED = {"triangulate": {"max_rms_px": 1000, "max_rest_fraction": 100}}
EXCLUDED_KEYS = {
    "experiment_id",
    "job_id",
    "label",
    "imported",
    "outer_diameter_mm",
    "voltage_v",
    "reasons",
}


def misplaced(folder, label: str) -> str:
    """The run's metadata with the iso camera moved and another label."""
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["cameras"]["iso"]["t"][1] += CAMERA_OFF_MM
    metadata["label"] = label
    return json.dumps(metadata)


def relabelled(folder, label: str) -> str:
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["label"] = label
    return json.dumps(metadata)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("quality")
    short = ("--duration-s", "2", "--noise", "2")
    good = [synth(root / f"good{seed}", 17.0, 1.5, *short, "--seed", str(seed)) for seed in (1, 2)]
    lossy = synth(root / "lossy", 8.5, 1.5, *short, "--hide-marker-frames", "20-34")
    with serve(root / "data") as server:
        posted = {}
        for name, folder, metadata in (
            ("good1", good[0], relabelled(good[0], "good 1")),
            ("good2", good[1], relabelled(good[1], "good 2")),
            ("misplaced", good[0], misplaced(good[0], "misplaced iso")),
            ("lossy", lossy, relabelled(lossy, "lossy 8.5")),
            ("relaxed", good[1], misplaced(good[1], "relaxed gate")),
        ):
            response = server.post_experiment(folder, metadata=metadata)
            assert response.status_code == 202, response.text
            posted[name] = response.json()
        jobs = {name: server.wait(p["job_id"]) for name, p in posted.items()}
        # the same track, admitted by a gate wide enough for it
        rerun = server.client.post(
            f"/experiments/{posted['relaxed']['experiment_id']}/runs",
            json={"params": RELAXED},
        )
        assert rerun.status_code == 202, rerun.text
        jobs["relaxed again"] = server.wait(rerun.json()["job_id"])
        yield server, posted, jobs


def experiment(lab, name: str) -> dict:
    server, posted, _ = lab
    return server.client.get(f"/experiments/{posted[name]['experiment_id']}").json()


def ids(entries) -> set[str]:
    return {e["experiment_id"] for e in entries}


def test_failed_runs_succeed_and_keep_their_outputs(lab):
    server, posted, jobs = lab
    assert {name: job["status"] for name, job in jobs.items()} == dict.fromkeys(jobs, "succeeded")
    for name, gate in (("misplaced", "reprojection RMS"), ("lossy", "of frames lost")):
        base = f"/experiments/{posted[name]['experiment_id']}"
        quality = server.client.get(f"{base}/track").json()["quality"]
        assert quality["passed"] is False and gate in " ".join(quality["reasons"]), quality
        for result in ("/fit", "/reconstruction", "/meshes/final.stl"):
            assert server.client.get(base + result).status_code == 200, result
    # the misplaced camera is told by its rays and the rig check, not by frames lost
    base = f"/experiments/{posted['misplaced']['experiment_id']}"
    quality = server.client.get(f"{base}/track").json()["quality"]
    failed = {gate["name"] for gate in quality["gates"] if not gate["passed"]}
    assert failed == {"reprojection_rms_px", "rest_tip_iso_px"}, quality


def test_experiments_carry_their_newest_runs_quality(lab):
    server, posted, _ = lab
    listed = {e["experiment_id"]: e for e in server.client.get("/experiments").json()}
    for name in posted:
        ExperimentOut.model_validate(listed[posted[name]["experiment_id"]])
    by_name = {name: listed[p["experiment_id"]]["quality"] for name, p in posted.items()}
    assert by_name["good1"] == {"passed": True, "reasons": []}
    assert by_name["misplaced"]["passed"] is False
    assert by_name["misplaced"]["reasons"][0].startswith("reprojection RMS")
    assert by_name["lossy"]["passed"] is False
    # the newest succeeded run's verdict, here the relaxed rerun's
    assert by_name["relaxed"] == {"passed": True, "reasons": []}
    assert experiment(lab, "misplaced")["quality"] == by_name["misplaced"]


def test_models_leave_failed_runs_out_and_list_them(lab):
    server, posted, jobs = lab
    answer = server.client.get("/models", params={"outer_diameter_mm": 17}).json()
    ModelsOut.model_validate(answer)
    good = {posted[n]["experiment_id"] for n in ("good1", "good2", "relaxed")}
    assert ids(answer["models"]) == good
    assert all(m["quality"]["passed"] for m in answer["models"])
    [left_out] = answer["excluded"]
    assert set(left_out) == EXCLUDED_KEYS
    assert left_out["experiment_id"] == posted["misplaced"]["experiment_id"]
    assert left_out["job_id"] == posted["misplaced"]["job_id"]
    assert (left_out["label"], left_out["outer_diameter_mm"], left_out["voltage_v"]) == (
        "misplaced iso",
        17.0,
        1.5,
    )
    assert left_out["reasons"] == experiment(lab, "misplaced")["quality"]["reasons"]
    # the relaxed rerun made the same fit as the failed first run; the parameter set is the
    # rerun's now, and passed
    relaxed = next(m for m in answer["models"] if m["experiment_id"] in ids([posted["relaxed"]]))
    assert relaxed["job_id"] == jobs["relaxed again"]["job_id"]
    runs = server.client.get(f"/experiments/{relaxed['experiment_id']}/provenance").json()
    fits = {r["job_id"]: r["outputs"]["fit.json"] for r in runs if r["stage"] == "fit"}
    assert fits[posted["relaxed"]["job_id"]] == fits[jobs["relaxed again"]["job_id"]]

    both = server.client.get(
        "/models", params={"outer_diameter_mm": 17, "include_failed": "true"}
    ).json()
    assert ids(both["models"]) == good | {posted["misplaced"]["experiment_id"]}
    assert both["excluded"] == []
    failed = [m for m in both["models"] if not m["quality"]["passed"]]
    assert ids(failed) == {posted["misplaced"]["experiment_id"]}

    diameters = server.client.get("/models").json()
    assert diameters["diameters"] == [{"outer_diameter_mm": 17.0, "runs": 3}]
    assert ids(diameters["excluded"]) == ids([posted["misplaced"], posted["lossy"]])
    every = server.client.get("/models", params={"include_failed": True}).json()
    assert [(d["outer_diameter_mm"], d["runs"]) for d in every["diameters"]] == [(8.5, 1), (17, 4)]


def test_predictions_leave_failed_runs_out(lab):
    server, posted, _ = lab
    asked = {"outer_diameter_mm": 17, "voltage_v": 1.5}
    prediction = server.client.get("/models/predict", params=asked).json()
    PredictionOut.model_validate(prediction)
    assert prediction["runs"] == 3
    assert ids(prediction["excluded"]) == ids([posted["misplaced"]])
    with_failed = server.client.get("/models/predict", params={**asked, "include_failed": True})
    assert with_failed.json()["runs"] == 4 and with_failed.json()["excluded"] == []
    # the misplaced camera's track moves the prediction
    assert with_failed.json()["trajectory"]["tip_mm"] != prediction["trajectory"]["tip_mm"]

    only_failed = {"outer_diameter_mm": 8.5, "voltage_v": 1.5}
    refused = server.client.get("/models/predict", params=only_failed)
    assert refused.status_code == 404, refused.text
    detail = refused.json()["detail"]
    assert "failed the quality gates" in detail and "include_failed" in detail
    assert "of frames lost" in detail
    admitted = server.client.get("/models/predict", params={**only_failed, "include_failed": 1})
    assert admitted.status_code == 200, admitted.text
    assert admitted.json()["runs"] == 1


def test_comparisons_leave_failed_runs_out_and_list_them(lab):
    server, posted, _ = lab
    answer = server.client.get("/comparisons").json()
    ComparisonsOut.model_validate(answer)
    assert [(c["outer_diameter_mm"], c["n"]) for c in answer["comparisons"]] == [(17.0, 3)]
    assert ids(answer["excluded"]) == ids([posted["misplaced"], posted["lossy"]])
    assert all(set(e) == EXCLUDED_KEYS and e["reasons"] for e in answer["excluded"])

    every = server.client.get("/comparisons", params={"include_failed": True}).json()
    assert [(c["outer_diameter_mm"], c["n"]) for c in every["comparisons"]] == [
        (8.5, 1),
        (17.0, 4),
    ]
    assert every["excluded"] == []
    mean = {c["outer_diameter_mm"]: c["final_height_mm"]["mean"] for c in every["comparisons"]}
    assert mean[17.0] != answer["comparisons"][0]["final_height_mm"]["mean"]

    asked = [("outer_diameter_mm", 17), ("outer_diameter_mm", 8.5)]
    refused = server.client.get("/comparisons", params=asked)
    assert refused.status_code == 404
    assert "8.5 mm" in refused.json()["detail"] and "include_failed" in refused.json()["detail"]
    one = server.client.get("/comparisons", params={"outer_diameter_mm": 17}).json()
    assert ids(one["excluded"]) == ids([posted["misplaced"]])  # of what was asked for only


def test_comparison_csv_counts_and_names_the_runs_left_out(lab):
    server, posted, _ = lab
    text = server.client.get("/comparisons", params={"format": "csv"}).text
    rows = {float(r["outer_diameter_mm"]): r for r in csv.DictReader(io.StringIO(text))}
    assert set(rows) == {8.5, 17.0}
    assert (rows[17.0]["n"], rows[17.0]["excluded_runs"]) == ("3", "1")
    assert (
        "misplaced iso" in rows[17.0]["excluded"] and "reprojection RMS" in rows[17.0]["excluded"]
    )
    assert posted["misplaced"]["experiment_id"] in rows[17.0]["excluded"]
    # a diameter whose runs all failed: counted and named, no figures
    assert (rows[8.5]["n"], rows[8.5]["excluded_runs"]) == ("0", "1")
    assert rows[8.5]["t90_s_mean"] == "" and "lossy 8.5" in rows[8.5]["excluded"]

    every = server.client.get("/comparisons", params={"format": "csv", "include_failed": True})
    rows = {float(r["outer_diameter_mm"]): r for r in csv.DictReader(io.StringIO(every.text))}
    assert [(rows[d]["n"], rows[d]["excluded_runs"]) for d in (8.5, 17.0)] == [
        ("1", "0"),
        ("4", "0"),
    ]


def test_the_comparison_figure_leaves_failed_runs_out_and_names_them(lab):
    server, _, _ = lab
    svg = server.client.get("/comparisons/figure.svg").text
    assert "Left out, failed the quality gates" in svg
    assert "misplaced iso" in svg and "lossy 8.5" in svg
    every = server.client.get("/comparisons/figure.svg", params={"include_failed": True}).text
    assert "Left out" not in every and "misplaced iso" not in every
    assert every.count("8.5 mm") > svg.count("8.5 mm")  # the 8.5 mm run is drawn

    png = server.client.get("/comparisons/figure.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    image = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.std() > 10
    with_failed = server.client.get("/comparisons/figure.png", params={"include_failed": True})
    assert with_failed.content != png.content

    refused = server.client.get("/comparisons/figure.png", params={"outer_diameter_mm": 8.5})
    assert refused.status_code == 404 and "include_failed" in refused.json()["detail"]
    admitted = server.client.get(
        "/comparisons/figure.png", params={"outer_diameter_mm": 8.5, "include_failed": True}
    )
    assert admitted.status_code == 200


def test_include_failed_is_documented_and_validated(lab):
    server, _, _ = lab
    spec = server.client.get(server.url + "/openapi.json").json()
    for path in ("/models", "/models/predict", "/comparisons", "/comparisons/figure.{fmt}"):
        names = [p["name"] for p in spec["paths"][f"/api/v1{path}"]["get"]["parameters"]]
        assert "include_failed" in names, path
    bad = server.client.get("/models", params={"include_failed": "perhaps"})
    assert bad.status_code == 422 and "include_failed" in bad.json()["detail"]
    schemas = spec["components"]["schemas"]
    assert schemas["ExperimentOut"]["properties"]["quality"]["description"]
    assert schemas["ExcludedRun"]["properties"]["reasons"]["description"]


@pytest.mark.skipif(not DATABASE_URL, reason="DATABASE_URL names no PostgreSQL")
def test_a_rerun_with_a_wider_gate_admits_its_run_on_postgres(tmp_path):
    """The parameter set a rerun makes again becomes the rerun's, on PostgreSQL's upsert too."""
    folder = synth(tmp_path / "run", 17.0, 1.5, "--duration-s", "2", "--noise", "2")
    with (
        postgres_database(DATABASE_URL) as database,
        serve(tmp_path / "data", DATABASE_URL=database) as server,
    ):
        created = server.post_experiment(folder, metadata=misplaced(folder, "misplaced")).json()
        assert server.wait(created["job_id"])["status"] == "succeeded"
        models = server.client.get("/models", params={"outer_diameter_mm": 17}).json()
        assert models["models"] == [] and ids(models["excluded"]) == ids([created])
        rerun = server.client.post(
            f"/experiments/{created['experiment_id']}/runs",
            json={"params": RELAXED},
        ).json()
        assert server.wait(rerun["job_id"])["status"] == "succeeded"
        models = server.client.get("/models", params={"outer_diameter_mm": 17}).json()
        assert [m["job_id"] for m in models["models"]] == [rerun["job_id"]]
        assert models["excluded"] == []
