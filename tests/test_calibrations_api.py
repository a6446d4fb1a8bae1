"""Calibrations through the real service: checkerboards rendered from a synthetic run's true
cameras, calibrated by ``POST /calibrations``, then that run tracked on the calibration alone
and checked against the renderer's truth; the refusals; anipose import."""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile

import cv2
import httpx
import numpy as np
import pytest

from pipeline.calibration import cameras_from_metadata
from tests.pipeline.test_calibration import (
    COLS,
    ROWS,
    SIDE,
    SQUARE_MM,
    anipose_toml,
    poses,
    render_board,
)
from tests.service import helixlab, serve, synth, truth

DIAMETER_MM = 8.5
PAIRS = 8
BOARD = {"inner_corners": [COLS, ROWS]}


def zip_of(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return out.getvalue()


def png(image: np.ndarray) -> bytes:
    return cv2.imencode(".png", image)[1].tobytes()


def jpeg(image: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibrations")
    folder = synth(root / "run", DIAMETER_MM, 1.5, "--duration-s", "3")
    with serve(root / "data") as server:
        yield server, folder


@pytest.fixture(scope="module")
def rig(service):
    """The run's true cameras and checkerboard pairs they see: the unit tests' poses and board,
    scaled by how much closer these cameras stand than the unit tests' side camera."""
    _, folder = service
    cameras = cameras_from_metadata(json.loads((folder / "metadata.json").read_text())["cameras"])
    scale = np.linalg.norm(cameras["side"].centre_mm) / np.linalg.norm(SIDE.centre_mm)
    square_mm = round(SQUARE_MM * scale, 3)
    chosen = [(R, t * square_mm / SQUARE_MM) for R, t in poses(PAIRS)]
    images = {
        name: [render_board(cameras[name], R, t, square_mm=square_mm) for R, t in chosen]
        for name in ("side", "iso")
    }
    return cameras, square_mm, images


def post(
    client: httpx.Client, board, archive: bytes, base_frame: str | None = None
) -> httpx.Response:
    text = board if isinstance(board, str) else json.dumps(board)
    files = {"board": (None, text), "images": ("boards.zip", archive, "application/zip")}
    if base_frame is not None:
        files["base_frame"] = (None, base_frame)
    return client.post("/calibrations", files=files)


@pytest.fixture(scope="module")
def archive(rig) -> bytes:
    _, _, images = rig
    # side PNG, iso JPEG: both decoders; pairs by name, whatever the extension
    members = {f"side/{i:02d}.png": png(image) for i, image in enumerate(images["side"])}
    members |= {f"iso/{i:02d}.jpg": jpeg(image) for i, image in enumerate(images["iso"])}
    members["__MACOSX/side/._00.png"] = b"resource fork"
    return zip_of(members)


@pytest.fixture(scope="module")
def calibration(service, rig, archive):
    server, _ = service
    _, square_mm, _ = rig
    response = post(server.client, BOARD | {"square_mm": square_mm}, archive)
    assert response.status_code == 201, response.text
    assert response.json()["base_frame"] is None
    return response


def test_a_calibration_from_checkerboards_reproduces_the_true_cameras(service, rig, calibration):
    server, folder = service
    cameras, square_mm, _ = rig
    body = calibration.json()
    assert calibration.headers["Location"] == f"/api/v1/calibrations/{body['calibration_id']}"
    assert body["source"] == "checkerboard"
    assert set(body["rms_px"]) == {"side", "iso", "stereo"} and max(body["rms_px"].values()) < 0.5
    report = body["report"]
    assert report["pairs_used"] == list(range(PAIRS))
    assert report["images"]["iso"][0] == "iso/00.jpg"
    assert report["board"] == {
        "inner_corners": [COLS, ROWS],
        "square_mm": square_mm,
        "plane": "xz",
        "origin_mm": [0.0, 0.0, 0.0],
    }
    made = cameras_from_metadata(body["cameras"])
    tips = np.array([f["tip_mm"] for f in truth(folder)["frames"]])
    for name in ("side", "iso"):
        error = np.linalg.norm(made[name].project(tips) - cameras[name].project(tips), axis=1)
        assert error.max() < 0.5, name

    fetched = server.client.get(server.url + calibration.headers["Location"])
    assert fetched.status_code == 200 and fetched.json() == body


def test_a_run_on_the_calibration_alone_matches_the_truth(service, calibration):
    server, folder = service
    metadata = json.loads((folder / "metadata.json").read_text())
    del metadata["cameras"]
    metadata["calibration_id"] = calibration.json()["calibration_id"]
    posted = server.post_experiment(folder, metadata=json.dumps(metadata))
    assert posted.status_code == 202, posted.text
    job = server.wait(posted.json()["job_id"])
    assert job["status"] == "succeeded", job
    track = server.client.get(f"/experiments/{posted.json()['experiment_id']}/track").json()
    got = np.array([f["tip_mm"] for f in track["frames"]])
    want = np.array([f["tip_mm"] for f in truth(folder)["frames"]])
    assert np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1))) <= 0.005 * DIAMETER_MM
    assert track["quality"]["passed"]

    metadata["calibration_id"] = "no-such-calibration"
    unknown = server.post_experiment(folder, metadata=json.dumps(metadata))
    assert unknown.status_code == 422 and "calibration_id" in unknown.json()["detail"]


def test_a_checkerboard_calibration_carries_its_base_frame_to_its_runs(
    service, rig, archive, calibration
):
    """The same boards, their origin declared at (−2, 0, −3) mm: a world in which the clamp
    stands there, as the calibration's base_frame says; its runs track as the first's."""
    server, folder = service
    _, square_mm, _ = rig
    board = BOARD | {"square_mm": square_mm, "board_origin_mm": [-2.0, 0.0, -3.0]}
    base_frame = {"R": np.eye(3).tolist(), "t_mm": [-2.0, 0.0, -3.0]}
    for bad, field in (
        ('{"R": [[1, 0, 0]], "t_mm": [0, 0, 0]}', "base_frame.R"),
        ("{not json", "base_frame: Invalid JSON"),
        # the clamp half a metre behind the side camera
        (json.dumps(base_frame | {"t_mm": [-2.0, -500.0, -3.0]}), "base_frame: placed by it"),
    ):
        refused = post(server.client, board, archive, bad)
        assert refused.status_code == 422 and field in refused.json()["detail"], refused.text
    response = post(server.client, board, archive, json.dumps(base_frame))
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["base_frame"] == base_frame
    assert server.client.get(server.url + response.headers["Location"]).json() == body

    metadata = json.loads((folder / "metadata.json").read_text())
    del metadata["cameras"]
    tips, placed = [], []
    for i, made in enumerate((response, calibration)):
        # a label of its own: the same videos and metadata as another test's run would be a
        # duplicate of it
        ids = {"calibration_id": made.json()["calibration_id"], "label": f"placed {i}"}
        posted = server.post_experiment(folder, metadata=json.dumps(metadata | ids))
        assert posted.status_code == 202, posted.text
        assert server.wait(posted.json()["job_id"])["status"] == "succeeded"
        experiment = f"/experiments/{posted.json()['experiment_id']}"
        track = server.client.get(f"{experiment}/track").json()
        tips.append(np.array([f["tip_mm"] for f in track["frames"]]))
        placed.append(server.client.get(experiment).json()["base_frame"])
    assert placed == [{"source": "calibration", **base_frame}, None]
    np.testing.assert_allclose(tips[0], tips[1], rtol=0, atol=1e-6)


def test_too_few_boards_found_is_422_with_the_reason(service, rig):
    server, _ = service
    _, square_mm, images = rig
    blank = np.full_like(images["side"][0], 128)
    side, iso = list(images["side"][:4]), list(images["iso"][:4])
    side[1], iso[2] = blank, blank
    members = {f"side/{i}.png": png(image) for i, image in enumerate(side)}
    members |= {f"iso/{i}.png": png(image) for i, image in enumerate(iso)}
    response = post(server.client, BOARD | {"square_mm": square_mm}, zip_of(members))
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert "found in both views of 2 image pair(s), at least 3 are needed" in detail
    assert detail.endswith("not found in side/1.png; not found in iso/2.png")


@pytest.mark.parametrize(
    ("board", "field"),
    [
        ({"inner_corners": [9, 6], "square_mm": -1}, "board.square_mm"),
        ({"inner_corners": [8, 6], "square_mm": 1}, "board.inner_corners"),
        ({"inner_corners": [9], "square_mm": 1}, "board.inner_corners"),
        ({"square_mm": 1}, "board.inner_corners"),
        ({"inner_corners": [9, 6], "square_mm": 1, "board_plane": "yz"}, "board.board_plane"),
        ({"inner_corners": [9, 6], "square_mm": 1, "board_origin_mm": [0]}, "board.board_origin"),
        ({"inner_corners": [9, 6], "square_mm": 1, "base_pair": 5}, "board.base_pair"),
        ({"inner_corners": [9, 6], "square_mm": 1, "colour": "red"}, "board.colour"),
        ("{not json", "board: Invalid JSON"),
    ],
)
def test_a_bad_board_is_422_naming_the_field(service, rig, board, field):
    server, _ = service
    _, _, images = rig
    pair = {"side/0.png": png(images["side"][0]), "iso/0.png": png(images["iso"][0])}
    response = post(server.client, board, zip_of(pair))
    assert response.status_code == 422, response.text
    assert field in response.json()["detail"]


@pytest.mark.parametrize(
    ("members", "message"),
    [
        ({"side/../../etc/passwd.png": b"x"}, "unsafe path"),
        ({"/side/0.png": b"x"}, "unsafe path"),
        ({"side/notes.txt": b"x"}, "is not a PNG or JPEG image"),
        ({"side/0.png": b"not a png", "iso/0.png": b"not a png"}, "is not a PNG or JPEG image"),
        ({"calib/side/0.png": b"x"}, "is not in side/ or iso/"),
        ({f"side/{i:03d}.png": b"" for i in range(201)}, "201 members, more than 200"),
        ({"side/0.png": bytes(50 * 1024**2 + 1)}, "bytes uncompressed, more than 52428800"),
        ({"side/0.png": bytes(10 * 1024**2)}, "more than 100 times (a zip bomb?)"),
        ({"side/0.png": b"x"}, "1 image(s) in side/ and 0 in iso/"),
    ],
)
def test_a_refused_zip_is_422_naming_the_member(service, members, message):
    server, _ = service
    response = post(server.client, BOARD | {"square_mm": 1}, zip_of(members))
    assert response.status_code == 422, response.text
    assert message in response.json()["detail"]


def test_not_a_zip_is_415(service):
    server, _ = service
    response = post(server.client, BOARD | {"square_mm": 1}, b"PK but not a zip")
    assert response.status_code == 415 and "not a ZIP" in response.json()["detail"]


def test_unknown_ids_are_404_and_read_tokens_may_not_write(service, calibration):
    server, _ = service
    missing = server.client.get("/calibrations/no-such-id")
    assert missing.status_code == 404 and "no calibration" in missing.json()["detail"]
    read = helixlab("token", "create", "--scope", "read", env=server.env).stdout.strip()
    headers = {"Authorization": f"Bearer {read}"}
    with httpx.Client(base_url=server.url + "/api/v1", timeout=30, headers=headers) as reader:
        assert reader.get(server.url + calibration.headers["Location"]).status_code == 200
        assert post(reader, BOARD | {"square_mm": 1}, zip_of({})).status_code == 403
        toml = {"anipose_toml": anipose_toml({"a": SIDE, "b": SIDE})}
        assert reader.post("/calibrations/anipose", json=toml).status_code == 403
    with httpx.Client(base_url=server.url + "/api/v1", timeout=30) as anonymous:
        assert anonymous.get(server.url + calibration.headers["Location"]).status_code == 401


def test_anipose_import_round_trip(service, rig):
    server, _ = service
    cameras, _, _ = rig
    text = anipose_toml({"front": cameras["side"], "corner": cameras["iso"]})
    response = server.client.post(
        "/calibrations/anipose", json={"anipose_toml": text, "side": "front", "iso": "cam_1"}
    )
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["source"] == "anipose" and body["rms_px"] is None
    assert body["report"] == {"source": "anipose", "side": "front", "iso": "cam_1"}
    fetched = server.client.get(server.url + response.headers["Location"]).json()
    assert fetched == body
    imported = cameras_from_metadata(fetched["cameras"])
    for name in ("side", "iso"):
        np.testing.assert_allclose(imported[name].K, cameras[name].K)
        np.testing.assert_allclose(imported[name].R, cameras[name].R, atol=1e-9)
        np.testing.assert_allclose(imported[name].t, cameras[name].t, atol=1e-9)

    bad = server.client.post("/calibrations/anipose", json={"anipose_toml": "[cam_0\n"})
    assert bad.status_code == 422 and bad.json()["detail"].startswith("anipose_toml: ")
    unnamed = server.client.post("/calibrations/anipose", json={"side": "cam_0"})
    assert unnamed.status_code == 422 and "anipose_toml" in unnamed.json()["detail"]


def test_an_anipose_file_in_metres_is_refused_once_placed(service, rig):
    server, folder = service
    cameras, _, _ = rig
    # the run's cameras in metres: some hundredths of a "mm" from the actuator
    in_metres = {
        name: dataclasses.replace(camera, t=camera.t / 1000) for name, camera in cameras.items()
    }
    text = anipose_toml(in_metres)
    identity = {"R": np.eye(3).tolist(), "t_mm": [0.0, 0.0, 0.0]}
    placed = server.client.post(
        "/calibrations/anipose", json={"anipose_toml": text, "base_frame": identity}
    )
    assert placed.status_code == 422, placed.text
    detail = placed.json()["detail"]
    assert detail.startswith("base_frame: placed by it, cameras.side: ") and "millimetres" in detail

    # without a base frame the file's world is its own: the run that places it is refused
    imported = server.client.post("/calibrations/anipose", json={"anipose_toml": text})
    assert imported.status_code == 201, imported.text
    metadata = json.loads((folder / "metadata.json").read_text())
    del metadata["cameras"]
    metadata["calibration_id"] = imported.json()["calibration_id"]
    metadata["base_frame"] = identity
    run = server.post_experiment(folder, metadata=json.dumps(metadata))
    assert run.status_code == 422, run.text
    assert "cameras.side: " in run.json()["detail"] and "millimetres" in run.json()["detail"]


def test_openapi_documents_the_calibration_routes(service):
    server, _ = service
    document = httpx.get(server.url + "/openapi.json").json()
    paths = document["paths"]
    assert {"/api/v1/calibrations", "/api/v1/calibrations/anipose"} <= set(paths)
    post_ = paths["/api/v1/calibrations"]["post"]
    assert "multipart/form-data" in post_["requestBody"]["content"]
    assert "CalibrationOut" in document["components"]["schemas"]
