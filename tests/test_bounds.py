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

import contextlib
import http.client
import json
import socket
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.calibration import cameras_from_metadata
from tests.pipeline.test_calibration import anipose_toml
from tests.service import API, broken_metadata, helixlab, metadata_of, serve, served_run


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with served_run(tmp_path_factory.mktemp("bounds")) as served:
        yield served


def test_an_internal_error_leaves_the_keep_alive_connection_usable(service):
    server, _, experiment_id, root = service
    host, port = server.url.removeprefix("http://").split(":")
    client = http.client.HTTPConnection(host, int(port), timeout=60)
    auth = {"Authorization": f"Bearer {server.token}"}
    with broken_metadata(root, experiment_id) as restore, contextlib.closing(client):
        client.request("GET", f"{API}/experiments/{experiment_id}", headers=auth)
        failed = client.getresponse()
        assert failed.status == 500
        assert json.loads(failed.read()) == {"detail": "internal error"}
        assert (failed.getheader("connection") or "").lower() != "close"
        sock = client.sock
        restore()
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
    assert server.wait(job)["status"] == "succeeded"


# -- parsed documents -----------------------------------------------------------------------


def _post_boards(server, images_zip: bytes):
    """``POST /calibrations`` of a 9×6 board of 10 mm squares in these images."""
    return server.client.post(
        "/calibrations",
        files={
            "board": (None, json.dumps({"inner_corners": [9, 6], "square_mm": 10})),
            "images": ("boards.zip", images_zip, "application/zip"),
        },
    )


def _rig_toml(run: Path, **replace: str) -> str:
    """The run's cameras as an anipose calibration.toml, lines starting ``key =`` replaced."""
    text = anipose_toml(cameras_from_metadata(metadata_of(run)["cameras"]))
    lines = text.splitlines()
    for key, value in replace.items():
        lines = [f"{key} = {value}" if line.startswith(f"{key} =") else line for line in lines]
    return "\n".join(lines)


def test_toml_nested_thousands_deep_is_422_naming_the_nesting(service):
    server, run, _, _ = service
    deep = _rig_toml(run) + "\n[metadata.x]\nextra = " + "[" * 5000 + "]" * 5000 + "\n"
    response = server.client.post("/calibrations/anipose", json={"anipose_toml": deep})
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        "anipose_toml: calibration.toml is nested 5000 deep, more than the 32 levels any "
        "document here needs"
    )
    # brackets in strings and comments are not nesting
    quoted = _rig_toml(run) + '\n[metadata.x]\nnote = "' + "[" * 5000 + '"  # ' + "{" * 99 + "\n"
    response = server.client.post("/calibrations/anipose", json={"anipose_toml": quoted})
    assert response.status_code == 201, response.text


def test_an_anipose_image_size_past_16_bits_is_422_naming_it(service):
    server, run, _, _ = service
    response = server.client.post(
        "/calibrations/anipose", json={"anipose_toml": _rig_toml(run, size="[ 1e11, 1 ]")}
    )
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert "cameras.side.image_size must be at most 65535 px" in detail, detail


def test_metadata_and_bodies_nested_thousands_deep_are_refused_naming_the_nesting(service):
    server, run, experiment_id, _ = service
    deep = json.dumps(metadata_of(run))[:-1] + ', "extra": ' + "[" * 5000 + "]" * 5000 + "}"
    response = server.post_experiment(run, metadata=deep)
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith("metadata: the document is nested 5001 deep")
    body = '{"params": {"fit": ' + "[" * 100_000 + "]" * 100_000 + "}}"
    response = server.client.post(
        f"/experiments/{experiment_id}/runs",
        content=body,
        headers={"Content-Type": "application/json"},
    )
    assert response.status_code == 400, response.text
    assert "nests too deeply" in response.json()["detail"]


def test_the_command_line_refuses_a_deep_json_file_in_one_line(tmp_path):
    deep = tmp_path / "actuator.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    tip = tmp_path / "tip.csv"
    tip.write_text("t_s,x_mm,y_mm,z_mm\n0,8,0,0\n1,8,0,1\n")
    result = helixlab("model", "--actuator", deep, "--tip", tip, "--out", tmp_path / "out")
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "is nested 100000 deep" in result.stderr


# -- physical bounds ------------------------------------------------------------------------


def _with(metadata: dict, path: tuple, value) -> dict:
    changed = json.loads(json.dumps(metadata))
    target = changed
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return changed


ABSURD = (
    (("actuator", "outer_diameter_mm"), 1e9, "less than or equal to 500"),
    (("actuator", "outer_diameter_mm"), 1e300, "less than or equal to 500"),
    (("actuator", "outer_diameter_mm"), 0.1, "greater than or equal to 0.5"),
    (("actuator", "thickness_mm"), 1e6, "less than or equal to 10"),
    (("actuator", "thickness_mm"), 1e-6, "greater than or equal to 0.001"),
    (("actuator", "width_mm"), 1e-9, "greater than or equal to 0.01"),
    (("actuator", "coils"), 0.001, "greater than or equal to 0.5"),
    (("actuator", "coils"), 1e4, "less than or equal to 50"),
    (("voltage_v",), 1e-300, "greater than or equal to 0.001"),
    (("onset_s",), 1e6, "less than or equal to 3600"),
    (("cameras", "iso", "offset_s"), 1e6, "less than or equal to 3600"),
    (("cameras", "iso", "offset_s"), -1e6, "greater than or equal to -3600"),
    (("cameras", "side", "t", 2), 1e300, "less than or equal to 1000000"),
    (("cameras", "side", "K", 0, 0), 1e300, "less than or equal to 1000000"),
    (("cameras", "iso", "dist", 0), -1e9, "greater than or equal to -1000"),
    (("reconstruct", "torsion_factor"), -1e6, "greater than or equal to -10"),
    (("reconstruct", "torsion_factor"), 1e300, "less than or equal to 10"),
)


@pytest.mark.parametrize(("path", "value", "bound"), ABSURD, ids=lambda v: str(v))
def test_absurd_numbers_in_the_metadata_are_422_naming_the_field_and_bound(
    service, path, value, bound
):
    server, run, _, _ = service
    response = server.post_experiment(
        run, metadata=json.dumps(_with(metadata_of(run), path, value))
    )
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert f"{'.'.join(map(str, path))}: Input should be {bound}" in detail, detail


def test_the_same_camera_twice_is_422(service):
    server, run, _, _ = service
    metadata = metadata_of(run)
    twice = _with(metadata, ("cameras", "iso"), {**metadata["cameras"]["side"], "offset_s": 0.0})
    response = server.post_experiment(run, metadata=json.dumps(twice))
    assert response.status_code == 422, response.text
    assert "cameras.side and cameras.iso are the same camera" in response.json()["detail"]


def test_a_camera_at_the_actuator_or_kilometres_away_is_422(service):
    server, run, _, _ = service
    metadata = metadata_of(run)
    for t in ([0, 0, 1], [0, 0, 50_000]):
        response = server.post_experiment(
            run, metadata=json.dumps(_with(metadata, ("cameras", "side", "t"), t))
        )
        assert response.status_code == 422, response.text
        assert "cameras.side" in response.json()["detail"]
        assert "outside 10 mm – 10 m" in response.json()["detail"]


def test_the_schema_documents_the_bounds(service):
    server, _, _, _ = service
    schema = server.client.get("/schemas/metadata.json").json()
    actuator = schema["$defs"]["ActuatorModel"]["properties"]
    assert (actuator["outer_diameter_mm"]["minimum"], actuator["outer_diameter_mm"]["maximum"]) == (
        0.5,
        500,
    )
    assert (actuator["coils"]["minimum"], actuator["coils"]["maximum"]) == (0.5, 50)
    assert (actuator["thickness_mm"]["minimum"], actuator["thickness_mm"]["maximum"]) == (
        0.001,
        10,
    )
    torsion = schema["$defs"]["ReconstructModel"]["properties"]["torsion_factor"]
    assert (torsion["minimum"], torsion["maximum"]) == (-10, 10)
    assert schema["properties"]["voltage_v"]["minimum"] == 0.001


@pytest.mark.parametrize(
    ("params", "detail"),
    (
        ({"reconstruct": {"actuator": {"outer_diameter_mm": 1e9, "width_mm": 1}}}, "actuator is"),
        ({"triangulate": {"cameras": {}}}, "cameras is the upload's"),
        ({"export": {"actuator": {}, "cameras": {}}}, "actuator, cameras are the upload's"),
        ({"fit": {"voltage_v": 1e-300}}, "voltage_v is the upload's"),
        ({"reconstruct": {"torsion_factor": -1e6}}, "reconstruct.torsion_factor: Input should be"),
        ({"fit": {"onset_s": 1e6}}, "fit.onset_s: Input should be less than or equal to 3600"),
        ({"triangulate": {"iso_offset_s": 1e6}}, "iso_offset_s: Input should be less than"),
    ),
    ids=lambda v: json.dumps(v)[:40],
)
def test_run_params_follow_the_uploads_rules(service, params, detail):
    server, _, experiment_id, _ = service
    response = server.client.post(f"/experiments/{experiment_id}/runs", json={"params": params})
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith("params."), response.text
    assert detail in response.json()["detail"], response.text


# -- work budgets ---------------------------------------------------------------------------


def test_a_mesh_request_past_its_vertex_budget_is_422_before_any_work(service):
    server, _, experiment_id, _ = service
    base = f"/experiments/{experiment_id}/meshes"
    # 10 001 stations × 4 corners × every frame of the animation: millions of vertices
    response = server.client.get(f"{base}/animated.glb", params={"links": 10_000})
    assert response.status_code == 422, response.status_code
    detail = response.json()["detail"]
    assert detail.startswith("query: the meshes would have ") and "fewer links" in detail
    assert "2000000" in detail
    assert server.client.get(f"{base}/final.stl", params={"links": 200}).status_code == 200


def test_a_mesh_request_whose_client_has_gone_stops_building_and_stores_nothing(service):
    from services.experiments import REQUEST_MESH_VERTICES

    server, _, experiment_id, root = service
    frames = len(server.client.get(f"/experiments/{experiment_id}/reconstruction").json()["frames"])
    # the most stations the request budget allows: seconds of work in the API's process
    links = REQUEST_MESH_VERTICES // (4 * (frames + 3)) - 1
    path = f"{API}/experiments/{experiment_id}/meshes/animated.glb?links={links}"
    host, port = server.url.removeprefix("http://").split(":")
    log = root / f"serve-{port}.log"
    database = root / "data" / "helixlab.db"
    with sqlite3.connect(database) as connection:
        (meshes,) = connection.execute("SELECT count(*) FROM meshes").fetchone()
    request = f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {server.token}\r\n\r\n"
    with socket.create_connection((host, int(port))) as client:
        client.sendall(request.encode())
        # gone at once: the build (about a second here) is under way or about to start when
        # the server notices (within 0.1 s), and stops at its next checkpoint, saying so in
        # the server's log (the pipeline's tests stop it block by block)
        time.sleep(0.05)
    deadline = time.monotonic() + 120
    while f"GET {path.split('?')[0]} stopped after" not in log.read_text():
        assert time.monotonic() < deadline, log.read_text()[-2000:]
        time.sleep(0.2)
    with sqlite3.connect(database) as connection:
        assert connection.execute("SELECT count(*) FROM meshes").fetchone() == (meshes,)
    assert server.client.get(f"/experiments/{experiment_id}/meshes/final.stl").status_code == 200


def test_an_export_past_the_jobs_vertex_budget_fails_before_building(tmp_path):
    from pipeline.actuator import Actuator
    from pipeline.mesh import MAX_MESH_VERTICES, MeshBudgetError, MeshOptions
    from pipeline.model import export_meshes, reconstruct
    from pipeline.rig import rest_tip_mm

    actuator = Actuator(outer_diameter_mm=17.0, width_mm=1.0)
    frames = MAX_MESH_VERTICES // (4 * 10_001) + 1  # one frame too many at 10 000 links
    tip = np.repeat(np.asarray(rest_tip_mm(actuator))[None], frames, axis=0)
    tip[:, 2] = np.linspace(0, -2, frames)
    rec = reconstruct(tip, actuator)
    t_s = np.linspace(0, 10, frames)
    with pytest.raises(MeshBudgetError, match=f"more than the {MAX_MESH_VERTICES} one export"):
        export_meshes(rec, t_s, actuator, MeshOptions(links=10_000))


def test_a_stage_past_its_time_budget_fails_saying_so(service, tmp_path):
    _, run, _, _ = service
    with serve(tmp_path / "data", HELIXLAB_MAX_STAGE_S="0.001") as server:
        posted = server.post_experiment(run)
        assert posted.status_code == 202, posted.text
        job = server.wait(posted.json()["job_id"], timeout=120)
    assert job["status"] == "failed", job
    (stage,) = [s for s in job["stages"] if s["status"] == "failed"]
    assert stage["name"] == "ingest"
    assert "ran longer than its budget of 0.001 s (HELIXLAB_MAX_STAGE_S)" in stage["error"]


def _blank_png(width: int, height: int) -> bytes:
    """A grey PNG of one colour: a few hundred bytes a megapixel, however large."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    packer = zlib.compressobj(9)
    row = b"\x00" * (width + 1)  # filter byte 0, then the row
    idat = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def test_calibration_images_are_counted_from_their_headers_before_decoding(service):
    import io
    import zipfile

    server, _, _, _ = service
    huge = _blank_png(10_000, 10_000)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as archive:  # the PNGs are compressed
        for i in range(5):
            archive.writestr(f"side/{i}.png", huge)
            archive.writestr(f"iso/{i}.png", huge)
    assert len(out.getvalue()) < 2_000_000
    response = _post_boards(server, out.getvalue())
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        "images: member 'side/0.png' is 10000×10000 px, more than the 16777216 pixels an image "
        "may have"
    )


# -- duplicates -----------------------------------------------------------------------------


def test_the_same_upload_again_answers_with_the_experiment_it_duplicates(service):
    server, run, experiment_id, _ = service
    before = len(server.client.get("/experiments").json())
    again = server.post_experiment(run)
    assert again.status_code == 200, again.text
    body = again.json()
    assert body["experiment_id"] == body["duplicate_of"] == experiment_id
    assert again.headers["location"] == f"{API}/experiments/{experiment_id}"
    assert server.client.get(f"/jobs/{body['job_id']}").json()["experiment_id"] == experiment_id
    assert len(server.client.get("/experiments").json()) == before
    # asked for, the same bytes are another experiment: a replicate
    replicate = server.post_experiment(
        run, metadata=json.dumps({**metadata_of(run), "replicate": True})
    )
    assert replicate.status_code == 202, replicate.text
    assert replicate.json()["experiment_id"] != experiment_id
    assert "duplicate_of" not in replicate.json()
    assert len(server.client.get("/experiments").json()) == before + 1
    # other metadata with the same videos is another experiment too
    other = server.post_experiment(run, metadata=json.dumps({**metadata_of(run), "label": "b"}))
    assert other.status_code == 202, other.text


# -- error details --------------------------------------------------------------------------


def test_a_refusal_of_thousands_of_unknown_fields_is_a_short_answer(service):
    server, run, _, _ = service
    metadata = metadata_of(run)
    metadata.update({f"unknown_field_{i:05d}": i for i in range(20_000)})
    text = json.dumps(metadata)
    assert len(text) > 500_000
    response = server.post_experiment(run, metadata=text)
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert len(response.content) < 3_000, len(response.content)
    assert detail.startswith("metadata: unknown_field_00000: Extra inputs are not permitted")
    assert detail.endswith("and 19990 more problem(s)")


def _printable(text: str) -> bool:
    return all(c.isprintable() for c in text)


def test_control_characters_and_bidi_overrides_are_escaped_in_details(service):
    import io
    import zipfile

    import cv2

    server, run, _, _ = service
    evil = "\u202eevil\x07\x1b[31m"
    response = server.post_experiment(run, metadata=json.dumps({**metadata_of(run), evil: 1}))
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert _printable(detail) and "\\u202eevil\\x07\\x1b[31m" in detail, detail

    blank = cv2.imencode(".png", np.full((120, 160), 128, np.uint8))[1].tobytes()
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive:
        for camera in ("side", "iso"):
            for i in range(3):
                archive.writestr(f"{camera}/{i}\u202egnp.\x01x.png", blank)
    response = _post_boards(server, out.getvalue())
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert _printable(detail) and "\\u202e" in detail, detail
