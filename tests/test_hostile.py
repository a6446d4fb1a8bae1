"""Hostile input through a real ``helixlab serve``: each is a clear 4xx (or a failed job that
says why), quickly, and the server answers the next request as before.

Upload filenames that climb out of folders or carry NUL, bidi or 10 000 characters; URLs
that do; videos whose headers claim frames of hundreds of megapixels (an MP4 with a patched
sample entry, a Y4M header, an AVI of real 25-megapixel MJPEG frames whose headers say
640 × 480); a video of 10 000 frames of 1 × 1 px; more reproductions waiting at once than
the API has threads and database connections; 10 MB of metadata; NaN, ±Infinity, 1e999 and
400-digit integers in every number of the metadata, in query parameters and in a run's params;
cameras with the actuator behind them; an Origin header (CORS stays off); an internal error
forced by corrupting a row, whose answer carries no stack trace; odd tokens.
"""

from __future__ import annotations

import http.client
import json
import re
import sqlite3
import struct
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipeline.camera import look_at
from services.metadata import parse_metadata
from services.storage.blobs import BlobStore, InvalidDigest
from services.storage.uploads import display_filename
from tests.pipeline.test_calibration import anipose_toml
from tests.service import API, broken_metadata, metadata_of, serve, served_run, start_worker

BOUNDARY = b"helixlab-hostile-boundary"
ROOT = Path(__file__).resolve().parents[1]
HOSTILE_FILENAMES = (
    b"../../etc/passwd",
    b"..\\..\\..\\windows\\win.ini",
    b"/etc/shadow",
    b"a/b/../../../../hostile-escape.mp4",
    b"side\x00.mp4",
    "\u202egpm.exe".encode(),  # a right-to-left override: shows as "exe.mpg"
    "ñandú 視頻 🎥.mp4".encode(),
    b"\xff\xfe\xfd.mp4",  # not UTF-8
    b"x" * 4_000,  # over MAX_FILENAME_CHARS, under the parser's header limit
    b"..",
)
# a part's headers past python-multipart's limit (4224 bytes) are a malformed body
NUMBERS = ("NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1" + "0" * 400)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with served_run(tmp_path_factory.mktemp("hostile")) as served:
        yield served


def multipart(parts: list[tuple[bytes, bytes]]) -> tuple[bytes, dict[str, str]]:
    """A multipart/form-data body from (Content-Disposition parameters, content) pairs, byte for
    byte as given: no client library cleans a filename on the way."""
    body = b"".join(
        b"--"
        + BOUNDARY
        + b"\r\nContent-Disposition: form-data; "
        + params
        + b"\r\n\r\n"
        + data
        + b"\r\n"
        for params, data in parts
    )
    body += b"--" + BOUNDARY + b"--\r\n"
    return body, {"Content-Type": f"multipart/form-data; boundary={BOUNDARY.decode()}"}


def post_videos(server, side: bytes, iso: bytes, metadata: dict | str, side_name=b"side.mp4"):
    text = metadata if isinstance(metadata, str) else json.dumps(metadata)
    body, headers = multipart(
        [
            (b'name="side"; filename="' + side_name + b'"', side),
            (b'name="iso"; filename="iso.mp4"', iso),
            (b'name="metadata"', text.encode()),
        ]
    )
    return server.client.post("/experiments", content=body, headers=headers)


def assert_refused(response: httpx.Response, status: int, *words: str) -> str:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/json"
    detail = response.json()["detail"]
    for word in words:
        assert word in detail, detail
    assert "Traceback" not in detail and 'File "' not in detail
    return detail


def assert_healthy(server) -> None:
    assert server.process.poll() is None, "the server exited"
    assert server.client.get("/health").json()["status"] == "ok"
    assert server.client.get("/experiments").status_code == 200


# -- names and paths ------------------------------------------------------------------------


@given(st.text(max_size=300) | st.binary(max_size=300).map(lambda b: b.decode("latin-1")))
def test_a_display_filename_shows_nothing_but_printable_characters(text):
    # line and paragraph separators, no-break and other odd spaces too (tests/test_uploads.py
    # has the byte-level properties)
    name = display_filename(text.encode("utf-8", errors="surrogatepass"))
    if name is not None:
        assert name.isprintable() and "/" not in name and "\\" not in name, repr(name)


def test_blob_paths_come_from_digests_only(tmp_path):
    store = BlobStore(tmp_path)
    for text in ("../../etc/passwd", "/etc/passwd", "A" * 64, "0" * 63, "0" * 64 + "/..", ""):
        with pytest.raises(InvalidDigest):
            store.path(text)
    digest = store.put_bytes(b"side").digest
    assert store.path(digest) == tmp_path / "sha256" / digest[:2] / digest[2:]


def test_hostile_upload_filenames_are_never_paths(service):
    server, run, _, root = service
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    metadata = metadata_of(run)
    for name in HOSTILE_FILENAMES:
        # refused after the upload is stored (voltage_v), so each name went through the store
        refused = post_videos(server, side, iso, {**metadata, "voltage_v": -1}, side_name=name)
        assert_refused(refused, 422, "voltage_v")
    too_long = post_videos(server, side, iso, metadata, side_name=b"x" * 10_000)
    assert_refused(too_long, 400, "header")
    accepted = post_videos(server, side, iso, {**metadata, "label": "hostile names"}, b"../..")
    assert accepted.status_code == 202, accepted.text
    assert server.wait(accepted.json()["job_id"])["status"] == "succeeded"

    blobs = root / "data" / "blobs"
    stored = [p.relative_to(blobs).as_posix() for p in blobs.rglob("*") if p.is_file()]
    assert stored, "nothing was stored"
    for path in stored:  # content-addressed, or a writer's temporary file
        assert re.fullmatch(r"sha256/[0-9a-f]{2}/[0-9a-f]{62}|tmp/[^/]+\.part", path), path
    # nothing under the test's folder (data, blobs) nor beside the server's working directory
    for bad in ("passwd", "shadow", "win.ini", "hostile-escape.mp4"):
        assert not list(root.rglob(bad)) and not (ROOT / bad).exists(), bad
    assert_healthy(server)


def raw_get(server, path: str) -> tuple[int, bytes]:
    """GET a path sent exactly as written (httpx would resolve its dot segments first)."""
    host, port = server.url.removeprefix("http://").split(":")
    connection = http.client.HTTPConnection(host, int(port), timeout=30)
    try:
        connection.request("GET", path, headers={"Authorization": f"Bearer {server.token}"})
        response = connection.getresponse()
        return response.status, response.read()
    finally:
        connection.close()


def test_paths_that_climb_out_find_nothing(service):
    server, _, experiment_id, _ = service
    for path in (
        f"{API}/experiments/..%2F..%2F..%2Fetc%2Fpasswd",
        f"{API}/experiments/{experiment_id}/meshes/..%2F..%2F..%2Fetc%2Fpasswd",
        f"{API}/experiments/{experiment_id}/meshes/../../../../etc/passwd",
        f"{API}/experiments/{experiment_id}/figures/..%2F..%2Fpyproject.toml",
        f"{API}/calibrations/..%2F..%2Fetc%2Fpasswd",
        f"{API}/jobs/%00",
        "/static/../../pyproject.toml",
        "/static/..%2F..%2Fpyproject.toml",
        "/static/%2Fetc%2Fpasswd",
    ):
        status, body = raw_get(server, path)
        assert 400 <= status < 500, (path, status, body[:200])
        assert b"root:" not in body and b"[build-system]" not in body, (path, body[:200])


# -- videos that would cost too much ----------------------------------------------------------


def peak_rss_reset(pid: int) -> None:
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # resets VmHWM to the current RSS


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise KeyError("VmHWM")


def patched_mp4(mp4: bytes, width: int, height: int) -> bytes:
    """The MP4 with its video sample entry claiming ``width`` × ``height`` px."""
    data = bytearray(mp4)
    stsd = data.find(b"stsd")
    # the type, version and flags, entry count, the entry's own header, 24 bytes before width
    at = stsd + 4 + 4 + 4 + 8 + 24
    data[at : at + 4] = struct.pack(">HH", width, height)
    return bytes(data)


def mjpeg_avi(path: Path, frames: int, width: int, height: int) -> bytes:
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (width, height)
    )
    assert writer.isOpened()
    image = np.zeros((height, width, 3), np.uint8)
    for k in range(frames):
        image[:] = k % 256
        writer.write(image)
    writer.release()
    return path.read_bytes()


def lying_avi(avi: bytes, width: int, height: int) -> bytes:
    """The AVI with its main and stream headers (not its frames) saying ``width`` × ``height``."""
    data = bytearray(avi)
    avih = data.find(b"avih") + 8
    data[avih + 32 : avih + 40] = struct.pack("<II", width, height)
    strf = data.find(b"strf") + 8
    data[strf + 4 : strf + 12] = struct.pack("<ii", width, height)
    return bytes(data)


def test_videos_claiming_huge_frames_are_refused_before_decoding(service, tmp_path):
    server, run, _, _ = service
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    metadata = metadata_of(run)
    # 5000 × 5000 frames of one grey compress to a few hundred kB; decoded they cost 260 MB
    big_avi = lying_avi(mjpeg_avi(tmp_path / "big.avi", 3, 5000, 5000), 640, 480)
    bombs = {
        "an MP4 whose sample entry says 30000×30000": patched_mp4(side, 30_000, 30_000),
        "a Y4M header saying 15000×15000": (
            b"YUV4MPEG2 W15000 H15000 F30:1 Ip A1:1 C420jpeg\nFRAME\n" + bytes(4096)
        ),
        "an AVI saying 640×480 of 5000×5000 MJPEG frames": big_avi,
    }
    peak_rss_reset(server.process.pid)
    before = peak_rss_mb(server.process.pid)
    for what, video in bombs.items():
        start = time.monotonic()
        refused = post_videos(server, video, iso, metadata)
        detail = assert_refused(refused, 422, "side", "HELIXLAB_MAX_FRAME_PIXELS")
        assert "headers declare" in detail, (what, detail)
        assert time.monotonic() - start < 10, what
    assert peak_rss_mb(server.process.pid) - before < 100  # nothing near 260 MB was decoded
    assert_healthy(server)


def test_ten_thousand_frames_of_one_pixel(service, tmp_path):
    server, run, _, _ = service
    tiny = mjpeg_avi(tmp_path / "tiny.avi", 10_000, 1, 1)
    metadata = metadata_of(run)
    assert_refused(post_videos(server, tiny, tiny, metadata), 422, "1×1 px", "640×480")
    for camera in metadata["cameras"].values():  # cameras that claim to see one pixel
        camera["image_size"] = [1, 1]
        camera["K"] = [[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]]
    posted = post_videos(server, tiny, tiny, metadata)
    assert posted.status_code == 202, posted.text
    job = server.wait(posted.json()["job_id"], timeout=120)
    if job["status"] == "failed":  # nothing to track in one pixel: it must say so
        failed = [s for s in job["stages"] if s["status"] == "failed"]
        assert job["error"] and failed and failed[0]["error"], job
    assert_healthy(server)


def test_waiting_reproductions_hold_nothing_the_api_needs(service, tmp_path):
    _, run, _, _ = service
    data = tmp_path / "data"
    with serve(data, worker=False) as server:
        posted = server.post_experiment(run).json()
        worker = start_worker(server.env, data)
        try:
            assert server.wait(posted["job_id"])["status"] == "succeeded"
        finally:
            worker.terminate()
            worker.wait(30)
        # no worker now: every reproduction stays queued and its request waits all of wait_s;
        # more of them than the 40 threads the synchronous routes share, and than the 15
        # pooled database connections, yet the next request is answered at once

        def reproduce(_: int) -> int:
            with httpx.Client(base_url=server.url + API, headers=server.client.headers) as c:
                url = f"/experiments/{posted['experiment_id']}/reproduce"
                return c.post(url, params={"wait_s": 4}, timeout=60).status_code

        with ThreadPoolExecutor(48) as pool:
            waiting = pool.map(reproduce, range(48))
            time.sleep(1.5)
            start = time.monotonic()
            assert server.client.get("/experiments").status_code == 200
            assert time.monotonic() - start < 1.5
            assert list(waiting) == [202] * 48


# -- metadata and numbers -------------------------------------------------------------------


def test_ten_megabytes_of_metadata_are_413(service):
    server, run, _, _ = service
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    huge = {**metadata_of(run), "label": "x" * (10 * 1000**2)}
    start = time.monotonic()
    assert_refused(post_videos(server, side, iso, huge), 413, "metadata", "limit")
    assert time.monotonic() - start < 20
    nested = "[" * 400_000 + "]" * 400_000  # under the limit, deeper than any parser recurses
    assert_refused(post_videos(server, side, iso, nested), 422, "metadata")
    assert_healthy(server)


def numeric_leaves(document, where=()):
    if isinstance(document, bool):
        return
    if isinstance(document, int | float):
        yield where
    elif isinstance(document, dict):
        for key, value in document.items():
            yield from numeric_leaves(value, (*where, key))
    elif isinstance(document, list):
        for i, value in enumerate(document):
            yield from numeric_leaves(value, (*where, i))


def with_token(document: dict, where: tuple, token: str) -> str:
    """The document as JSON with the number at ``where`` written as ``token``, raw."""
    copy = json.loads(json.dumps(document))
    node = copy
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = "@@number@@"
    return json.dumps(copy).replace('"@@number@@"', token)


def test_non_finite_numbers_anywhere_in_metadata_are_refused_by_name(service):
    _, run, _, _ = service
    metadata = metadata_of(run)
    metadata["onset_s"] = 0.5
    metadata["tracking"].update(initial_tip_px={"side": [1.0, 2.0], "iso": [3.0, 4.0]})
    metadata["tracking"]["interpolate_max_gap"] = 2
    leaves = list(numeric_leaves(metadata))
    assert len(leaves) > 60, leaves  # K, dist, R, t, sizes, actuator, voltage, hsv, …
    for where in leaves:
        field = ".".join(map(str, where))
        for token in NUMBERS:
            with pytest.raises(ValueError) as refused:
                parse_metadata(with_token(metadata, where, token))
            assert field in str(refused.value), (field, token, str(refused.value))


def test_non_finite_numbers_over_http_are_422(service):
    server, run, experiment_id, _ = service
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    metadata = metadata_of(run)
    for where, token in ((("voltage_v",), "NaN"), (("cameras", "side", "t", 2), "Infinity")):
        refused = post_videos(server, side, iso, with_token(metadata, where, token))
        assert_refused(refused, 422, ".".join(map(str, where)))

    base = f"/experiments/{experiment_id}"
    queries = (
        ("/experiments", "outer_diameter_mm", {}),
        ("/experiments", "voltage_v", {}),
        ("/models", "outer_diameter_mm", {}),
        ("/models/predict", "voltage_v", {"outer_diameter_mm": 17}),
        ("/models/predict", "outer_diameter_mm", {"voltage_v": 1.5}),
        ("/comparisons", "outer_diameter_mm", {}),
        ("/comparisons/figure.png", "outer_diameter_mm", {}),
        (f"{base}/meshes/final.stl", "time_s", {}),
        (f"{base}/meshes/final.stl", "thickness_scale", {}),
        (f"{base}/meshes/final.stl", "min_thickness_mm", {}),
        (f"{base}/reproduce", "wait_s", {}),
    )
    for path, name, others in queries:
        for value in ("nan", "NaN", "inf", "-inf", "Infinity", "1e999"):
            method = "POST" if path.endswith("reproduce") else "GET"
            response = server.client.request(method, path, params={**others, name: value})
            assert_refused(response, 422, name)

    for params in (
        '{"fit": {"onset_s": NaN}}',
        '{"fit": {"window_s": Infinity}}',
        '{"reconstruct": {"torsion_factor": -1e999}}',
        '{"triangulate": {"max_rms_px": 1' + "0" * 400 + "}}",
        '{"fit": {"degree": 1' + "0" * 400 + "}}",
    ):
        response = server.client.post(
            f"{base}/runs",
            content='{"params": ' + params + "}",
            headers={"Content-Type": "application/json"},
        )
        stage, field = re.match(r'\{"(\w+)": \{"(\w+)"', params).groups()
        assert_refused(response, 422, f"params.{stage}.{field}")
    assert_healthy(server)


# -- cameras --------------------------------------------------------------------------------


def test_cameras_with_the_actuator_behind_them_are_422_naming_the_camera(service):
    server, run, _, _ = service
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    metadata = metadata_of(run)
    behind = json.loads(json.dumps(metadata))
    behind["cameras"]["side"]["t"][2] = -150.0
    assert_refused(post_videos(server, side, iso, behind), 422, "cameras.side", "behind")
    level = json.loads(json.dumps(metadata))
    level["cameras"]["iso"]["t"][2] = 0.0
    assert_refused(post_videos(server, side, iso, level), 422, "cameras.iso", "plane")

    # a calibration file with its world origin behind one camera is no better
    facing_away = look_at(
        [0, -150, 0], [0, -300, 0], [0, 0, 1], focal_px=900, image_size=(640, 480)
    )
    toward = look_at([0, -150, 0], [0, 0, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    response = server.client.post(
        "/calibrations/anipose",
        json={"anipose_toml": anipose_toml({"cam_0": toward, "cam_1": facing_away})},
    )
    assert_refused(response, 422, "anipose_toml", "cameras.iso", "behind")


# -- CORS, errors, tokens -------------------------------------------------------------------


def test_cors_is_off(service):
    server, _, experiment_id, _ = service
    origin = {"Origin": "https://evil.example"}
    for path in ("/health", "/experiments", f"/experiments/{experiment_id}"):
        response = server.client.get(path, headers=origin)
        assert response.status_code == 200
        assert not [h for h in response.headers if h.lower().startswith("access-control-")]
    preflight = server.client.options(
        "/experiments",
        headers={**origin, "Access-Control-Request-Method": "POST"},
    )
    assert preflight.status_code == 405, preflight.text  # a preflight is not honoured
    assert not [h for h in preflight.headers if h.lower().startswith("access-control-")]
    assert set(preflight.headers["allow"].split(", ")) == {"GET", "HEAD", "POST"}


def test_an_internal_error_says_internal_error_and_nothing_more(service):
    server, _, experiment_id, root = service
    with (
        broken_metadata(root, experiment_id),
        httpx.Client(base_url=server.url + API, timeout=60) as client,
    ):
        response = client.get(
            f"/experiments/{experiment_id}",
            headers={"Authorization": f"Bearer {server.token}"},
        )
    assert response.status_code == 500
    assert response.json() == {"detail": "internal error"}
    assert b"Traceback" not in response.content and b".py" not in response.content
    log = next(root.glob("serve-*.log"))
    deadline = time.monotonic() + 10  # uvicorn logs it after the answer has gone
    while "KeyError" not in log.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "Traceback" in log.read_text() and "KeyError" in log.read_text()
    assert server.client.get(f"/experiments/{experiment_id}").status_code == 200


def test_tokens_are_stored_as_hashes_and_odd_ones_are_401(service):
    server, _, _, root = service
    assert server.token.encode() not in (root / "data" / "helixlab.db").read_bytes()
    with sqlite3.connect(root / "data" / "helixlab.db") as connection:
        hashes = [row[0] for row in connection.execute("SELECT secret_hash FROM tokens")]
    assert hashes and all(re.fullmatch(r"[0-9a-f]{64}", h) for h in hashes)
    with httpx.Client(base_url=server.url + API, timeout=60) as client:
        for value in (
            f"Bearer {server.token[:-1]}",
            f"Bearer {server.token}x",
            f"Bearer {server.token.upper()}",
            f"Token {server.token}",
            "Bearer " + "A" * 8000,
            "Bearer \u00e9t\u00e9".encode(),  # not ASCII
        ):
            response = client.get("/experiments", headers={"Authorization": value})
            assert response.status_code == 401, (value[:40], response.text)
        too_long = client.get("/experiments", headers={"Authorization": "Bearer " + "A" * 100_000})
        assert 400 <= too_long.status_code < 500
    assert_healthy(server)
