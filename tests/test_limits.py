"""The service's limits, each set small: upload size, frames per video, pixels per frame, jobs
in flight per token and requests per token; their settings and validators; the token bucket.

Each limit is shown through a real ``helixlab serve`` (the frames limit both ways: from an
MP4's frame count at the upload, and while a raw MJPEG stream, which lists none, is decoded by
the job), the settings and the bucket in-process.
"""

from __future__ import annotations

import json
import math
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from api.limits import RateLimiter
from services.media.video import VideoError, VideoLimits, probe_video, read_frames
from services.settings import Settings
from tests.service import API, helixlab, serve, start_worker, synth

LIMIT_VARIABLES = (
    "HELIXLAB_MAX_UPLOAD_BYTES",
    "HELIXLAB_MAX_VIDEO_FRAMES",
    "HELIXLAB_MAX_FRAME_PIXELS",
    "HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN",
    "HELIXLAB_RATE_LIMIT_PER_S",
    "HELIXLAB_RATE_LIMIT_BURST",
)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A 2 s synthetic run: 60 frames of 640 × 480 per camera."""
    return synth(tmp_path_factory.mktemp("limits") / "run", 17.0, 1.5, "--duration-s", "2")


def raw_y4m(video: Path) -> bytes:
    """The video's frames as a raw Y4M stream: a header with the size and rate, then the
    frames back to back, no frame count anywhere."""
    capture = cv2.VideoCapture(str(video))
    width, height = (
        int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
        int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
    )
    stream = [f"YUV4MPEG2 W{width} H{height} F30:1 Ip A1:1 C420jpeg\n".encode()]
    while True:
        ok, image = capture.read()
        if not ok:
            break
        stream.append(b"FRAME\n" + cv2.cvtColor(image, cv2.COLOR_BGR2YUV_I420).tobytes())
    capture.release()
    return b"".join(stream)


def post(server, side: bytes, iso: bytes, metadata: str, token: str | None = None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return server.client.post(
        "/experiments",
        files={"side": ("side", side), "iso": ("iso", iso), "metadata": (None, metadata)},
        headers=headers,
    )


def refused(response: httpx.Response, status: int, *words: str) -> str:
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    for word in words:
        assert word in detail, detail
    return detail


# -- settings -------------------------------------------------------------------------------


@pytest.fixture
def no_limit_variables(monkeypatch):
    for name in LIMIT_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_the_default_limits_let_real_experiments_through(no_limit_variables):
    settings = Settings()
    assert settings.max_upload_bytes >= 1024**3  # an hour of phone video
    assert settings.max_frame_pixels >= 3840 * 2160  # a 4K UHD phone
    assert settings.max_video_frames >= 30 * 60 * 10  # ten minutes at 30 fps
    # helixlab demo posts six runs at once, the soak test forty
    assert settings.max_active_jobs_per_token >= 40
    # a page or a script polling a few jobs a second, a burst of downloads
    assert settings.rate_limit_per_s >= 10 and settings.rate_limit_burst >= 100


@pytest.mark.parametrize(
    ("variable", "value"),
    [
        ("HELIXLAB_MAX_UPLOAD_BYTES", "0"),
        ("HELIXLAB_MAX_VIDEO_FRAMES", "1"),
        ("HELIXLAB_MAX_FRAME_PIXELS", "0"),
        ("HELIXLAB_MAX_FRAME_PIXELS", "many"),
        ("HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN", "0"),
        ("HELIXLAB_RATE_LIMIT_PER_S", "0"),
        ("HELIXLAB_RATE_LIMIT_PER_S", "nan"),
        ("HELIXLAB_RATE_LIMIT_PER_S", "inf"),
        ("HELIXLAB_RATE_LIMIT_BURST", "0"),
    ],
)
def test_a_limit_that_cannot_be_is_refused_by_name(no_limit_variables, variable, value):
    no_limit_variables.setenv(variable, value)
    with pytest.raises(ValidationError) as error:
        Settings()
    assert variable.removeprefix("HELIXLAB_").lower() in str(error.value)


def test_the_limits_come_from_the_environment(no_limit_variables):
    for name, value in zip(LIMIT_VARIABLES, ("7", "8", "9", "10", "0.5", "11"), strict=True):
        no_limit_variables.setenv(name, value)
    settings = Settings()
    assert (
        settings.max_upload_bytes,
        settings.max_video_frames,
        settings.max_frame_pixels,
        settings.max_active_jobs_per_token,
        settings.rate_limit_per_s,
        settings.rate_limit_burst,
    ) == (7, 8, 9, 10, 0.5, 11)


# -- the token bucket -----------------------------------------------------------------------


def test_the_bucket_gives_a_burst_then_its_rate():
    now = [100.0]
    limiter = RateLimiter(rate_per_s=4.0, burst=3, clock=lambda: now[0])
    assert [limiter.wait_s(1) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert limiter.wait_s(1) == pytest.approx(0.25)  # empty: one request refills in 1/4 s
    assert limiter.wait_s(2) == 0.0  # another token's bucket is full
    now[0] += 0.25
    assert limiter.wait_s(1) == 0.0
    assert limiter.wait_s(1) == pytest.approx(0.25)
    now[0] += 3600.0  # a long pause fills the bucket, no more
    assert [limiter.wait_s(1) for _ in range(4)][-1] > 0


@given(
    rate=st.floats(0.5, 50.0),
    burst=st.integers(1, 20),
    gaps=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=200),
)
def test_no_window_lets_more_than_burst_plus_rate_times_its_length(rate, burst, gaps):
    now = [0.0]
    limiter = RateLimiter(rate, burst, clock=lambda: now[0])
    granted = []
    for gap in gaps:
        now[0] += gap
        if limiter.wait_s("token") == 0.0:
            granted.append(now[0])
        else:
            assert limiter.wait_s("token") > 0  # a refusal takes nothing from the bucket
    for i, start in enumerate(granted):
        for j in range(i, len(granted)):
            assert j - i + 1 <= burst + rate * (granted[j] - start) + 1e-9


def test_a_bucket_needs_a_rate_and_a_size():
    for rate, burst in ((0.0, 1), (math.nan, 1), (math.inf, 1), (1.0, 0)):
        with pytest.raises(ValueError):
            RateLimiter(rate, burst)


# -- videos, in-process ---------------------------------------------------------------------


def test_frames_past_the_limit_are_refused_from_the_count_or_as_they_decode(run, tmp_path):
    thirty = VideoLimits(max_frames=30)
    with pytest.raises(VideoError, match="the container lists 60 frames, more than the 30"):
        probe_video(run / "side.mp4", limits=thirty)
    stream = tmp_path / "side.y4m"
    stream.write_bytes(raw_y4m(run / "side.mp4"))
    read = []
    with pytest.raises(VideoError, match="frame 31 decodes, more than the 30 frames"):
        for frame in read_frames(stream, limits=thirty):
            read.append(frame.index)
    assert read == list(range(30))
    assert probe_video(stream, limits=VideoLimits(max_frames=60)).frame_count == 60


def test_pixels_past_the_limit_are_refused_before_a_frame_decodes(run):
    frames = read_frames(run / "side.mp4", limits=VideoLimits(max_frame_pixels=640 * 480 - 1))
    with pytest.raises(VideoError, match=r"640×480 px \(as the container's headers declare\)"):
        next(frames)
    limits = VideoLimits(max_frame_pixels=640 * 480)
    assert probe_video(run / "side.mp4", limits=limits).frame_count == 60


def test_the_limits_are_the_settings_and_their_defaults_the_settings_defaults(no_limit_variables):
    from services.settings import Settings

    assert VideoLimits() == VideoLimits.of(Settings())
    settings = Settings(max_video_frames=30, max_frame_pixels=100)
    assert VideoLimits.of(settings) == VideoLimits(30, 100)


# -- through the service --------------------------------------------------------------------


def test_upload_size_and_pixels_per_frame(run, tmp_path):
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    assert len(side) < 150_000 < len(iso), (len(side), len(iso))
    metadata = (run / "metadata.json").read_text()
    with serve(
        tmp_path / "data",
        worker=False,
        HELIXLAB_MAX_UPLOAD_BYTES="150000",
        HELIXLAB_MAX_FRAME_PIXELS=str(640 * 480 - 1),
    ) as server:
        refused(post(server, side, iso, metadata), 413, "'iso'", "150000 bytes")
        detail = refused(
            post(server, side, side, metadata), 422, "side", "HELIXLAB_MAX_FRAME_PIXELS"
        )
        assert "640×480 px" in detail and str(640 * 480 - 1) in detail
        assert server.client.get("/experiments").json() == []


def test_frames_per_video(run, tmp_path):
    metadata = (run / "metadata.json").read_text()
    with serve(tmp_path / "data", HELIXLAB_MAX_VIDEO_FRAMES="30") as server:
        side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
        detail = refused(post(server, side, iso, metadata), 422, "HELIXLAB_MAX_VIDEO_FRAMES")
        assert "the container lists 60 frames" in detail
        # a raw Y4M stream lists no count: the upload's two frames pass, the job fails
        streams = [raw_y4m(run / f"{camera}.mp4") for camera in ("side", "iso")]
        posted = post(server, *streams, metadata)
        assert posted.status_code == 202, posted.text
        job = server.wait(posted.json()["job_id"], timeout=120)
        assert job["status"] == "failed", job
        ingest = job["stages"][0]
        assert ingest["name"] == "ingest" and ingest["status"] == "failed"
        # the ingest counts the frames from their packets; the track stage decodes them
        assert "frame 31 is read, more than the 30 frames" in ingest["error"], ingest


def test_jobs_in_flight_per_token(run, tmp_path):
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    metadata = json.loads((run / "metadata.json").read_text())
    data = tmp_path / "data"
    # no worker at first: a posted job stays queued
    with serve(data, worker=False, HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN="1") as server:
        first = post(server, side, iso, json.dumps({**metadata, "label": "first"}))
        assert first.status_code == 202, first.text
        mine = {"Authorization": f"Bearer {server.token}"}
        experiment_id = first.json()["experiment_id"]
        for response in (
            post(server, side, iso, json.dumps({**metadata, "label": "second"})),
            server.client.post(f"/experiments/{experiment_id}/runs", json={}),
            server.client.post(f"/experiments/{experiment_id}/reproduce", params={"wait_s": 0}),
        ):
            refused(response, 429, "1 job queued or running", "ACTIVE_JOBS_PER_TOKEN=1")
        token = server.token
    # the count is the job rows': a restarted (or another) API process keeps the limit
    with serve(data, worker=False, HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN="1") as server:
        again = post(server, side, iso, json.dumps({**metadata, "label": "second"}), token)
        refused(again, 429, "1 job queued or running")
        # another token has jobs of its own to spend
        other = helixlab("token", "create", "--scope", "write", env=server.env).stdout.strip()
        theirs = post(server, side, iso, json.dumps({**metadata, "label": "theirs"}), other)
        assert theirs.status_code == 202, theirs.text
        labels = {e["label"] for e in server.client.get("/experiments").json()}
        assert labels == {"first", "theirs"}
        # once the job has run, the token may queue another
        worker = start_worker(server.env, data)
        try:
            assert server.wait(first.json()["job_id"], timeout=120)["status"] == "succeeded"
            again = server.client.post(f"/experiments/{experiment_id}/runs", json={}, headers=mine)
            assert again.status_code == 202, again.text
            assert server.wait(again.json()["job_id"], timeout=120)["status"] == "succeeded"
        finally:
            worker.terminate()
            worker.wait(30)


def test_concurrent_posts_fill_the_job_limit_exactly(run, tmp_path):
    """Each request counts once, before and after its job's row is committed: as many
    concurrent posts as the limit all get through, and the next one does not."""
    side, iso = (run / "side.mp4").read_bytes(), (run / "iso.mp4").read_bytes()
    metadata = json.loads((run / "metadata.json").read_text())
    clients, each = 8, 2
    with serve(
        tmp_path / "data", worker=False, HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN=str(clients * each)
    ) as server:

        def posts(k: int) -> list[int]:
            labels = [json.dumps({**metadata, "label": f"{k}-{j}"}) for j in range(each)]
            return [post(server, side, iso, label).status_code for label in labels]

        with ThreadPoolExecutor(clients) as pool:
            codes = [code for part in pool.map(posts, range(clients)) for code in part]
        assert codes == [202] * clients * each
        over = post(server, side, iso, json.dumps({**metadata, "label": "one more"}))
        refused(over, 429, f"{clients * each} jobs queued or running")


def test_requests_per_token(tmp_path):
    with serve(
        tmp_path / "data",
        worker=False,
        HELIXLAB_RATE_LIMIT_PER_S="0.5",
        HELIXLAB_RATE_LIMIT_BURST="3",
    ) as server:
        other = helixlab("token", "create", "--scope", "read", env=server.env).stdout.strip()
        answers = [server.client.get("/experiments") for _ in range(4)]
        assert [r.status_code for r in answers[:3]] == [200, 200, 200]
        detail = refused(answers[3], 429, "HELIXLAB_RATE_LIMIT_PER_S", "retry after")
        retry_s = int(answers[3].headers["Retry-After"])
        assert 1 <= retry_s <= 2, (retry_s, detail)
        # the health check needs no token and counts against none
        assert all(server.client.get("/health").status_code == 200 for _ in range(10))
        # another token's bucket is its own
        with httpx.Client(
            base_url=server.url + API, headers={"Authorization": f"Bearer {other}"}
        ) as client:
            assert client.get("/experiments").status_code == 200
        time.sleep(retry_s)
        assert server.client.get("/experiments").status_code == 200
        # and then it is empty again: a few more at once, and one is refused
        assert 429 in [server.client.get("/experiments").status_code for _ in range(3)]
