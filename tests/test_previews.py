"""``POST /api/v1/previews``: a video's first frame as PNG, against a real ``helixlab serve``.

The web page falls back to it for codecs a browser cannot decode (``helixlab synth``'s
MPEG-4 Part 2 among them), so it must answer the frame the pipeline sees, pixel for pixel,
refuse what is not a video with a 4xx that says so, and leave no file behind.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from services.media.video import read_frames
from tests.service import helixlab, serve, synth


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    # not the default size, so that nothing can pass by assuming 640 × 480
    return synth(
        tmp_path_factory.mktemp("run"), 17.0, 1.5, "--duration-s", "1.5", "--size", "480x320"
    )


@pytest.fixture(scope="module")
def service(tmp_path_factory, run):
    """A server whose upload limit the test's video fits in twice, and whose temporary
    folder is the test's, to see that previews leave nothing there."""
    root = tmp_path_factory.mktemp("previews")
    scratch = root / "tmp"
    scratch.mkdir()
    limit = 2 * (run / "side.mp4").stat().st_size
    with serve(
        root / "data", worker=False, TMPDIR=str(scratch), HELIXLAB_MAX_UPLOAD_BYTES=str(limit)
    ) as server:
        yield server, scratch, limit


def preview(server, data: bytes, name: str = "video", filename: str = "v.mp4") -> httpx.Response:
    return server.client.post("/previews", files={name: (filename, data, "video/mp4")})


@pytest.mark.parametrize("camera", ["side", "iso"])
def test_the_preview_is_the_first_frame_the_pipeline_decodes(service, run, camera):
    server, scratch, _ = service
    path = run / f"{camera}.mp4"
    response = preview(server, path.read_bytes())
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    assert response.headers["cache-control"] == "no-store"
    image = cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)
    frames = read_frames(path)
    first = next(frames).image
    second = next(frames).image
    frames.close()
    assert image.shape == (320, 480, 3)
    assert np.array_equal(image, first)
    assert not np.array_equal(image, second) or camera == "iso"  # noise differs frame to frame
    assert list(scratch.iterdir()) == []


def test_a_file_that_is_no_video_is_415_naming_the_field(service, tmp_path):
    server, scratch, _ = service
    for data in (b"", b"hello, this is text\n" * 50, bytes(range(256)) * 40):
        response = preview(server, data)
        assert response.status_code == 415, response.text
        assert response.headers["content-type"] == "application/json"
        assert response.json()["detail"].startswith("video: not a video"), response.text
    assert list(scratch.iterdir()) == []


def test_a_video_that_cannot_serve_is_422_with_the_reason(service, tmp_path):
    server, _, _ = service
    # one image decodes as a one-frame video, which the upload would refuse too
    _, png = cv2.imencode(".png", np.full((48, 64, 3), 128, np.uint8))
    response = preview(server, png.tobytes(), filename="still.png")
    assert response.status_code == 422, response.text
    assert "only 1 frame decodes" in response.json()["detail"]


def test_junk_is_never_a_5xx(service, run):
    server, scratch, limit = service
    video = (run / "side.mp4").read_bytes()
    cases = [
        video[: len(video) // 2],  # cut off before its index
        video[len(video) // 2 :],
        video[:64],
        b"\x00\x00\x01\xb3" + bytes(500),  # an MPEG start code, then nothing
        b"\x1a\x45\xdf\xa3" + bytes(1000),  # an EBML (WebM) header, then nothing
        b"\x89PNG\r\n\x1a\n" + bytes(100),
    ]
    for data in cases:
        response = preview(server, data)
        # FFmpeg may find frames in a fragment (the second half of an MPEG-4 Part 2 stream
        # decodes): then it is a preview like any other
        if response.status_code == 200:
            assert response.content.startswith(b"\x89PNG\r\n\x1a\n")
        else:
            assert 400 <= response.status_code < 500, (data[:16], response.status_code)
            assert response.json()["detail"].startswith("video: "), response.text
    # the multipart itself: another field, none, not multipart, over the limit
    assert preview(server, video, name="side").status_code == 400
    assert server.client.post("/previews", files={"x": (None, "")}).status_code == 400
    missing = server.client.post(
        "/previews",
        content=b"--b--\r\n",
        headers={"content-type": "multipart/form-data; boundary=b"},
    )
    assert missing.status_code == 422 and "video" in missing.json()["detail"]
    assert server.client.post("/previews", content=video).status_code == 415
    over = preview(server, video + bytes(limit))
    assert over.status_code == 413 and "limit" in over.json()["detail"]
    assert list(scratch.iterdir()) == []


def test_a_preview_needs_a_write_token(service, run):
    server, _, _ = service
    reader = helixlab("token", "create", "--scope", "read", env=server.env).stdout.strip()
    files = {"video": ("v.mp4", (run / "side.mp4").read_bytes(), "video/mp4")}
    response = httpx.post(
        server.url + "/api/v1/previews", files=files, headers={"Authorization": f"Bearer {reader}"}
    )
    assert response.status_code == 403 and "write token" in response.json()["detail"]
    assert httpx.post(server.url + "/api/v1/previews", files=files).status_code == 401


def test_the_route_is_documented_with_its_media_type_and_refusals(service):
    server, _, _ = service
    operation = httpx.get(server.url + "/openapi.json").json()["paths"]["/api/v1/previews"]["post"]
    assert set(operation["responses"]["200"]["content"]) == {"image/png"}
    assert "first frame" in operation["responses"]["200"]["description"]
    assert {"400", "401", "403", "413", "415", "422", "429"} <= set(operation["responses"])
    body = operation["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert body["required"] == ["video"] and body["properties"]["video"]["format"] == "binary"
