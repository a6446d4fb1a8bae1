"""Placing the rig through the real service (SPEC §5): one synthetic run, its true cameras
given in the base frame, then in other worlds — anipose's (the side camera's frame) with the
calibration's ``base_frame``, an arbitrary one with the metadata's ``base_frame``, the same
with the clamp and rest tip clicked (``base_points_px``) — must give the same tips. Bad base
frames and points are refused, naming the field, and store nothing."""

from __future__ import annotations

import dataclasses
import json
import sqlite3

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.actuator import Actuator
from pipeline.calibration import cameras_from_metadata, rebase_cameras
from pipeline.rig import BaseFrame, rest_tip_mm
from tests.pipeline.test_calibration import anipose_toml
from tests.service import serve, synth

DIAMETER_MM = 17.0
#: the tips of the same videos on the same cameras, moved into another world and back by
#: float arithmetic: they agree to rounding, far below this
SAME_MM = 1e-6
#: clicks within ±0.5 px of the true clamp and rest tip place the rig to a fraction of a
#: pixel's worth of millimetres (tests/pipeline/test_rig.py: at most 0.37 % of the diameter
#: over 2000 random poses): the tips then agree to this share of the diameter, RMS
CLICKED_SHARE_OF_OD = 0.005

SOMEWHERE = BaseFrame(
    R=Rotation.from_euler("zyx", [35, -20, 110], degrees=True).as_matrix(),
    t_mm=[12.0, -40.0, 230.0],
)


def in_world(frame: BaseFrame, cameras: dict) -> dict:
    """Base-frame cameras moved to a world where the base frame stands at ``frame``."""
    return rebase_cameras(cameras, frame.R.T, -frame.R.T @ frame.t_mm)


def as_metadata(cameras: dict, given: dict) -> dict:
    """SPEC §5 cameras of ``cameras``, with the other fields (offset_s) as ``given``."""
    return {
        name: {**given[name], "R": camera.R.tolist(), "t": camera.t.tolist()}
        for name, camera in cameras.items()
    }


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("rig")
    folder = synth(root / "run", DIAMETER_MM, 1.5, "--duration-s", "3")
    with serve(root / "data") as server:
        yield server, folder, root / "data" / "helixlab.db"


@pytest.fixture(scope="module")
def metadata(service) -> dict:
    _, folder, _ = service
    return json.loads((folder / "metadata.json").read_text())


def run(server, folder, metadata: dict) -> tuple[np.ndarray, dict]:
    """Post the run with ``metadata``; its track's tips (frames, 3) mm and the experiment."""
    posted = server.post_experiment(folder, metadata=json.dumps(metadata))
    assert posted.status_code == 202, posted.text
    job = server.wait(posted.json()["job_id"])
    assert job["status"] == "succeeded", job
    experiment_id = posted.json()["experiment_id"]
    track = server.client.get(f"/experiments/{experiment_id}/track").json()
    tips = np.array([f["tip_mm"] or [np.nan] * 3 for f in track["frames"]], dtype=float)
    return tips, server.client.get(f"/experiments/{experiment_id}").json()


@pytest.fixture(scope="module")
def in_base(service, metadata) -> np.ndarray:
    """The tips of the run with its true cameras, given in the base frame."""
    server, folder, _ = service
    tips, experiment = run(server, folder, metadata)
    assert experiment["base_frame"] is None
    assert np.isfinite(tips).all()
    return tips


def counts(database) -> tuple[int, int]:
    with sqlite3.connect(database) as connection:
        return tuple(
            connection.execute(f"SELECT count(*) FROM {table}").fetchone()[0]
            for table in ("experiments", "calibrations")
        )


@pytest.fixture(scope="module")
def anipose(metadata) -> tuple[str, BaseFrame]:
    """The run's true cameras as an anipose calibration.toml, in anipose's world (its first
    camera's, the side camera's frame), and the base frame's pose in that world."""
    cameras = cameras_from_metadata(metadata["cameras"])
    side = cameras["side"]
    base_frame = BaseFrame(R=side.R, t_mm=side.t)
    return anipose_toml(in_world(base_frame, cameras)), base_frame


def on(calibration: dict, metadata: dict) -> dict:
    """The metadata with the calibration in place of its cameras (and their offset kept)."""
    return {k: v for k, v in metadata.items() if k != "cameras"} | {
        "calibration_id": calibration["calibration_id"],
        "iso_offset_s": metadata["cameras"]["iso"]["offset_s"],
    }


def test_an_anipose_calibration_in_the_side_cameras_frame_with_its_base_frame(
    service, metadata, in_base, anipose
):
    server, folder, _ = service
    toml, base_frame = anipose
    imported = server.client.post(
        "/calibrations/anipose",
        json={"anipose_toml": toml, "base_frame": base_frame.to_dict()},
    )
    assert imported.status_code == 201, imported.text
    body = imported.json()
    np.testing.assert_allclose(body["base_frame"]["R"], base_frame.R, atol=1e-12)
    np.testing.assert_allclose(body["cameras"]["side"]["t"], [0, 0, 0], atol=1e-12)
    assert server.client.get(imported.headers["Location"].removeprefix("/api/v1")).json() == body

    tips, experiment = run(server, folder, on(body, metadata))
    assert experiment["base_frame"]["source"] == "calibration"
    np.testing.assert_allclose(tips, in_base, rtol=0, atol=SAME_MM)

    # the run's own base frame wins over the calibration's: here the calibration's is wrong
    wrong = BaseFrame(R=base_frame.R, t_mm=base_frame.t_mm + np.array([0.0, 0.0, 5.0]))
    misplaced = server.client.post(
        "/calibrations/anipose", json={"anipose_toml": toml, "base_frame": wrong.to_dict()}
    ).json()
    tips, experiment = run(
        server, folder, on(misplaced, metadata) | {"base_frame": base_frame.to_dict()}
    )
    assert experiment["base_frame"]["source"] == "base_frame"
    np.testing.assert_allclose(tips, in_base, rtol=0, atol=SAME_MM)


def test_an_anipose_calibration_and_the_clamp_and_rest_tip_clicked_in_both_views(
    service, metadata, in_base, anipose
):
    server, folder, database = service
    toml, _ = anipose
    # without a base frame the file is taken as it is: its runs say where the actuator is
    imported = server.client.post("/calibrations/anipose", json={"anipose_toml": toml})
    assert imported.status_code == 201, imported.text
    assert imported.json()["base_frame"] is None
    unplaced = on(imported.json(), metadata)
    before = counts(database)
    refused = server.post_experiment(folder, metadata=json.dumps(unplaced))
    assert refused.status_code == 422
    detail = refused.json()["detail"]
    assert detail.startswith("calibration_id: its cameras.side: the base frame's origin is at")
    assert "need base_frame or base_points_px" in detail
    assert counts(database) == before

    cameras = cameras_from_metadata(metadata["cameras"])
    actuator = Actuator.from_dict(metadata["actuator"])
    rng = np.random.default_rng(10)
    points = np.array([np.zeros(3), rest_tip_mm(actuator)])
    clicks = {}
    for view, camera in cameras.items():
        clamp, tip = camera.project(points) + rng.uniform(-0.5, 0.5, (2, 2))
        clicks[view] = {"clamp": clamp.tolist(), "tip": tip.tolist()}
    tips, experiment = run(server, folder, unplaced | {"base_points_px": clicks | {"up": "side"}})
    placed = experiment["base_frame"]
    assert placed["source"] == "base_points_px"
    side = cameras["side"]
    assert np.linalg.norm(np.subtract(placed["t_mm"], side.t)) < 0.005 * DIAMETER_MM
    rms = np.sqrt(np.mean(np.sum((tips - in_base) ** 2, axis=1)))
    assert rms <= CLICKED_SHARE_OF_OD * DIAMETER_MM, rms


def test_cameras_in_any_world_with_the_metadatas_base_frame(service, metadata, in_base):
    server, folder, _ = service
    cameras = cameras_from_metadata(metadata["cameras"])
    moved = metadata | {
        "cameras": as_metadata(in_world(SOMEWHERE, cameras), metadata["cameras"]),
        "base_frame": SOMEWHERE.to_dict(),
    }
    tips, experiment = run(server, folder, moved)
    assert experiment["base_frame"] == {"source": "base_frame", **SOMEWHERE.to_dict()}
    np.testing.assert_allclose(tips, in_base, rtol=0, atol=SAME_MM)


def test_bad_base_frames_and_points_are_422_naming_the_field_and_store_nothing(service, metadata):
    server, folder, database = service
    cameras = cameras_from_metadata(metadata["cameras"])
    elsewhere = as_metadata(in_world(SOMEWHERE, cameras), metadata["cameras"])
    before = counts(database)
    reflection = {"R": np.diag([1.0, 1.0, -1.0]).tolist(), "t_mm": [0, 0, 0]}
    # the clamp put 300 mm behind the side camera
    behind = BaseFrame(
        R=SOMEWHERE.R, t_mm=SOMEWHERE.t_mm - 300 * in_world(SOMEWHERE, cameras)["side"].R[2]
    )
    outside = {
        "side": {"clamp": [320, 240], "tip": [400, 240]},
        "iso": {"clamp": [320, 240], "tip": [700, 20]},
    }
    cases = [
        ({"base_frame": reflection}, "metadata: base_frame: R must be a rotation"),
        ({"base_frame": {"R": reflection["R"]}}, "metadata: base_frame.t_mm: Field required"),
        (
            {"cameras": elsewhere, "base_frame": behind.to_dict()},
            "metadata: base_frame: placed by it, cameras.side: the base frame's origin is at "
            "depth -",
        ),
        (
            {"cameras": elsewhere, "base_points_px": outside},
            "metadata: base_points_px.iso.tip: [700, 20] px is outside the iso image",
        ),
        (
            {"base_frame": SOMEWHERE.to_dict(), "base_points_px": outside},
            "give base_frame or base_points_px, not both",
        ),
        ({"cameras": elsewhere}, "metadata: cameras.side: the base frame's origin is at depth"),
    ]
    for change, message in cases:
        response = server.post_experiment(folder, metadata=json.dumps(metadata | change))
        assert response.status_code == 422, (change, response.text)
        assert message in response.json()["detail"], response.json()["detail"]

    toml = anipose_toml(in_world(SOMEWHERE, cameras))
    facing_away = {
        "side": cameras["side"],
        "iso": dataclasses.replace(
            cameras["iso"],
            R=np.diag([-1.0, 1.0, -1.0]) @ cameras["iso"].R,
            t=np.diag([-1.0, 1.0, -1.0]) @ cameras["iso"].t,
        ),
    }
    response = server.client.post(
        "/calibrations/anipose", json={"anipose_toml": anipose_toml(facing_away)}
    )
    assert response.status_code == 422
    assert response.json()["detail"].startswith(
        "anipose_toml: cameras.iso: what cameras.side sees is behind it"
    )
    imports = [
        ({"base_frame": reflection}, "base_frame: Value error, R must be a rotation"),
        ({"base_frame": {"R": [[1, 0, 0]], "t_mm": [0, 0, 0]}}, "base_frame.R"),
        ({"base_frame": behind.to_dict()}, "base_frame: placed by it, cameras.side"),
        ({"base_points_px": outside}, "base_points_px: give it in the experiment's metadata"),
    ]
    for change, message in imports:
        response = server.client.post("/calibrations/anipose", json={"anipose_toml": toml} | change)
        assert response.status_code == 422, (change, response.text)
        assert message in response.json()["detail"], response.json()["detail"]
    assert counts(database) == before
