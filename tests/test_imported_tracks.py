"""Tip tracks a lab already has, imported with ``POST /experiments`` and ``track`` (SPEC §6):
a ``t_s,x_mm,y_mm,z_mm`` CSV or an anipose pose-3d CSV; only fit, reconstruct and export run,
the runs are marked imported in lists and comparisons, and a bad CSV is a 422 naming the row
and the column."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import trimesh

from pipeline.synthetic import PAPER_ACTUATORS, StepResponse, tip_track
from services.media.files import format_tip_csv
from tests.service import serve

FPS = 30.0
#: long enough for the step's rise to flatten; short enough that a run's export takes seconds
DURATION_S = 5.0


def track_of(diameter: float, voltage_v: float, seed: int = 0, noise_mm: float = 0.01):
    """A synthetic run's tip track, base frame: (t_s, tip_mm)."""
    actuator = PAPER_ACTUATORS[diameter]
    t, tip, _ = tip_track(
        actuator,
        StepResponse(voltage_v=voltage_v),
        duration_s=DURATION_S,
        fps=FPS,
        noise_mm=noise_mm,
        seed=seed,
    )
    return t, tip


def metadata(diameter: float, voltage_v: float, label: str, **track_import) -> str:
    actuator = PAPER_ACTUATORS[diameter]
    return json.dumps(
        {
            "label": label,
            "actuator": {
                "outer_diameter_mm": actuator.outer_diameter_mm,
                "inner_radius_mm": actuator.inner_radius_mm,
                "coils": actuator.coils,
                "width_mm": actuator.width_mm,
                "thickness_mm": actuator.thickness_mm,
                "handedness": actuator.handedness,
            },
            "voltage_v": voltage_v,
            "onset_s": StepResponse(voltage_v=voltage_v).onset_s,
            "track_import": track_import,
        }
    )


def post_track(server, csv: bytes, meta: str, key: str | None = None):
    headers = {"Idempotency-Key": key} if key else {}
    return server.client.post(
        "/experiments",
        files={"track": ("track.csv", csv, "text/csv"), "metadata": (None, meta)},
        headers=headers,
    )


def anipose_csv(t: np.ndarray, tip: np.ndarray, bodypart: str = "tip") -> bytes:
    """The columns anipose's triangulate writes for one body part (and another beside it)."""
    out = io.StringIO()
    columns = [f"{p}_{s}" for p in ("base", bodypart) for s in ("x", "y", "z", "error", "ncams")]
    columns += [f"{p}_score" for p in ("base", bodypart)]
    out.write(",".join([*columns, "fnum"]) + "\n")
    for k, (x, y, z) in enumerate(tip):
        lost = k == 5  # anipose writes NaN where too few cameras saw the point
        tip_cells = ["nan"] * 3 if lost else [f"{x:.6f}", f"{y:.6f}", f"{z:.6f}"]
        row = ["0", "0", "0", "0.5", "2", *tip_cells, "0.8", "2", "0.9", "0.95", str(k)]
        out.write(",".join(row) + "\n")
    return out.getvalue().encode()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serve(tmp_path_factory.mktemp("imported") / "data") as running:
        yield running


def test_a_plain_track_runs_fit_reconstruct_export_only_and_is_marked_imported(server):
    t, tip = track_of(17.0, 1.5)
    created = post_track(server, format_tip_csv(t, tip), metadata(17.0, 1.5, "tracker 17"))
    assert created.status_code == 202, created.text
    job = server.wait(created.json()["job_id"])
    assert job["status"] == "succeeded", job
    assert [s["name"] for s in job["stages"]] == ["import", "fit", "reconstruct", "export"]
    experiment = created.json()["experiment_id"]
    shown = server.client.get(f"/experiments/{experiment}").json()
    assert shown["imported"] is True and shown["results_job_id"] == job["job_id"]
    track = server.client.get(f"/experiments/{experiment}/track").json()
    got = np.array([f["tip_mm"] for f in track["frames"]])
    np.testing.assert_allclose(got, tip, atol=1e-6)
    fit = server.client.get(f"/experiments/{experiment}/fit").json()
    assert fit["degree"] == 5 and fit["voltage_v"] == 1.5
    stl = server.client.get(f"/experiments/{experiment}/meshes/final.stl")
    assert trimesh.load(io.BytesIO(stl.content), file_type="stl").is_watertight
    assert server.client.get(f"/experiments/{experiment}/figures/trajectory.png").status_code == 200
    runs = server.client.get(f"/experiments/{experiment}/runs").json()
    assert [r["imported"] for r in runs] == [True]
    models = server.client.get("/models", params={"outer_diameter_mm": 17}).json()["models"]
    assert [m["imported"] for m in models if m["experiment_id"] == experiment] == [True]
    (group,) = [
        g for g in server.client.get("/comparisons").json()["comparisons"] if g["voltage_v"] == 1.5
    ]
    assert group["imported_runs"] >= 1 and any(r["imported"] for r in group["runs"])
    # a re-fit and a reproduction of an imported track
    again = server.client.post(
        f"/experiments/{experiment}/runs", json={"params": {"fit": {"degree": 4}}}
    ).json()
    assert server.wait(again["job_id"])["status"] == "succeeded"
    assert server.client.get(f"/experiments/{experiment}/fit").json()["degree"] == 4
    report = server.client.post(f"/experiments/{experiment}/reproduce").json()
    assert report["all_match"], report
    refused = server.client.post(
        f"/experiments/{experiment}/runs", json={"params": {"track": {"method": "marker"}}}
    )
    assert refused.status_code == 422 and "track" in refused.json()["detail"]


def test_an_anipose_pose_3d_track_imports_by_its_body_part_and_frame_rate(server):
    t, tip = track_of(10.5, 1.0, seed=3)
    csv = anipose_csv(t, tip)
    meta = metadata(10.5, 1.0, "anipose 10.5", bodypart="tip", fps=FPS)
    created = post_track(server, csv, meta)
    assert created.status_code == 202, created.text
    assert server.wait(created.json()["job_id"])["status"] == "succeeded"
    track = server.client.get(f"/experiments/{created.json()['experiment_id']}/track").json()
    frames = track["frames"]
    assert frames[5]["lost"] and frames[5]["tip_mm"] is None
    assert frames[6]["t_s"] == pytest.approx(6 / FPS)
    assert frames[7]["tip_mm"] == pytest.approx(tip[7].tolist(), abs=1e-6)
    assert frames[7]["reprojection_error_px"] == pytest.approx(0.8)
    wrong = post_track(server, csv, metadata(10.5, 1.0, "x", bodypart="nose", fps=FPS))
    assert wrong.status_code == 422
    assert "nose_x" in wrong.json()["detail"] and "tip" in wrong.json()["detail"]
    no_fps = post_track(server, csv, metadata(10.5, 1.0, "x", bodypart="tip"))
    assert no_fps.status_code == 422 and "fps" in no_fps.json()["detail"]


@pytest.mark.parametrize(
    ("csv", "named"),
    [
        (b"t_s,x_mm,y_mm\n0,1,2\n", "row 1: missing column(s) z_mm"),
        (b"t_s,x_mm,y_mm,z_mm\n0,1,2,3\n0.1,1,abc,3\n", "row 3, column y_mm: not a number"),
        (b"t_s,x_mm,y_mm,z_mm\n0,1,2,3\n,1,2,3\n", "row 3, column t_s: empty"),
        (b"t_s,x_mm,y_mm,z_mm\n0,1,2,3\n0.2,1,2,3\n0.1,1,2,3\n", "row 4, column t_s"),
        (b"t_s,x_mm,y_mm,z_mm\n0,1,2,inf\n0.1,1,2,3\n", "row 2, column z_mm: not finite"),
        (b"t_s,x_mm,y_mm,z_mm\n0,1,2,3\n", "1 row(s) with a tip"),
        (b"\xff\xfe", "not UTF-8"),
    ],
)
def test_a_bad_track_is_422_naming_the_row_and_the_column(server, csv, named):
    response = post_track(server, csv, metadata(8.5, 1.5, "bad"))
    assert response.status_code == 422, response.text
    assert named in response.json()["detail"]


def test_a_track_needs_track_import_and_no_videos(server):
    t, tip = track_of(8.5, 1.5)
    meta = json.loads(metadata(8.5, 1.5, "x"))
    del meta["track_import"]
    refused = post_track(server, format_tip_csv(t, tip), json.dumps(meta))
    assert refused.status_code == 422 and "cameras" in refused.json()["detail"]
    both = server.client.post(
        "/experiments",
        files={
            "track": ("track.csv", format_tip_csv(t, tip), "text/csv"),
            "side": ("side.mp4", b"0" * 10, "video/mp4"),
            "metadata": (None, metadata(8.5, 1.5, "x")),
        },
    )
    assert both.status_code == 422 and "not both" in both.json()["detail"]
    key = "import-once"
    first = post_track(server, format_tip_csv(t, tip), metadata(8.5, 1.5, "k"), key=key)
    again = post_track(server, format_tip_csv(t, tip), metadata(8.5, 1.5, "k"), key=key)
    assert first.status_code == again.status_code == 202 and first.json() == again.json()
    other = post_track(server, format_tip_csv(t, tip[::-1]), metadata(8.5, 1.5, "k"), key=key)
    assert other.status_code == 409


def test_lists_page_newest_first_with_a_link_to_the_next_page(server):
    for seed in (11, 12, 13):
        t, tip = track_of(8.5, 1.5, seed=seed)
        created = post_track(server, format_tip_csv(t, tip), metadata(8.5, 1.5, f"page {seed}"))
        assert server.wait(created.json()["job_id"])["status"] == "succeeded"
    everything = server.client.get("/experiments", params={"limit": 500}).json()
    made = [e["created_at"] for e in everything]
    assert (
        made == sorted(made, reverse=True)
        and "link" not in server.client.get("/experiments", params={"limit": 500}).headers
    )
    seen, url = [], "/experiments?limit=2&outer_diameter_mm=8.5"
    while url:
        page = server.client.get(url)
        assert page.status_code == 200 and len(page.json()) <= 2
        seen += [e["experiment_id"] for e in page.json()]
        link = page.headers.get("link")
        assert link is None or link.endswith('>; rel="next"')
        url = link.split(">")[0].removeprefix("</api/v1") if link else None
    assert seen == [e["experiment_id"] for e in everything if e["outer_diameter_mm"] == 8.5]

    models, url = [], "/models?outer_diameter_mm=8.5&limit=1"
    while url:
        page = server.client.get(url)
        assert page.status_code == 200 and len(page.json()["models"]) <= 1
        models += page.json()["models"]
        link = page.headers.get("link")
        url = link.split(">")[0].removeprefix("</api/v1") if link else None
    assert len({m["experiment_id"] for m in models}) == len(models) >= 3
    assert all("fit" not in m and "coefficients_u" in m for m in models)
    full = server.client.get("/models", params={"outer_diameter_mm": 8.5, "detail": "full"})
    assert all(m["fit"]["degree"] == m["degree"] for m in full.json()["models"])
    for path, params in (("/experiments", {}), ("/models", {"outer_diameter_mm": 8.5})):
        for cursor in ("not-a-cursor", "WyJ4Il0"):  # the second is base64 of ["x"]
            bad = server.client.get(path, params={**params, "cursor": cursor})
            assert bad.status_code == 422 and "cursor" in bad.json()["detail"], (path, cursor)


def test_the_list_of_experiments_follows_every_job_as_it_runs(server):
    # /experiments is kept by the version of its rows: each state a job passes through must
    # reach it, whichever process wrote it (the worker here), as /experiments/{id} shows it
    def listed(experiment_id: str) -> dict:
        page = server.client.get("/experiments", params={"limit": 500}).json()
        return next(e for e in page if e["experiment_id"] == experiment_id)

    def agree(experiment_id: str) -> dict:
        one = server.client.get(f"/experiments/{experiment_id}").json()
        entry = listed(experiment_id)
        fields = ("status", "latest_job_id", "results_job_id", "quality")
        assert {f: entry[f] for f in fields} == {f: one[f] for f in fields}
        return entry

    t, tip = track_of(10.5, 1.0, seed=21)
    created = post_track(server, format_tip_csv(t, tip), metadata(10.5, 1.0, "followed")).json()
    experiment = created["experiment_id"]
    order = ["queued", "running", "succeeded"]
    status = listed(experiment)["status"]
    while status != "succeeded":
        # the list, read first, is never behind what the experiment says a moment later
        after = server.client.get(f"/experiments/{experiment}").json()["status"]
        assert order.index(status) <= order.index(after), (status, after)
        status = listed(experiment)["status"]
    assert agree(experiment)["results_job_id"] == created["job_id"]
    rerun = server.client.post(f"/experiments/{experiment}/runs", json={"params": {}}).json()
    assert listed(experiment)["latest_job_id"] == rerun["job_id"]  # at once
    assert server.wait(rerun["job_id"])["status"] == "succeeded"
    assert agree(experiment)["results_job_id"] == rerun["job_id"]
    assert server.client.delete(f"/experiments/{experiment}").status_code == 204
    page = server.client.get("/experiments", params={"limit": 500}).json()
    assert experiment not in [e["experiment_id"] for e in page]
