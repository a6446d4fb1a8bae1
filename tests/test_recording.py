"""MCAP uploads: one recording of both cameras instead of two videos, through a real server.

A synthetic run's two videos are decoded and written as JPEG ``CompressedImage`` messages on
two topics of one MCAP file (ROS 2 messages in one test, Foxglove protobuf in the other), at
the log times a recorder would give them: the iso camera's frames at their true times on the
shared clock, which starts after (or before) the side camera's. The metadata gives no iso
offset, so the track is right only if the service puts both cameras on the recording's clock.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from services.media.recording import RecordingError, read_images, split_recording
from services.storage.blobs import BlobStore
from tests.service import serve, synth, truth

#: the recording's clock at the side camera's first frame: a Unix time, as a recorder logs
START_NS = 1_700_000_000_000_000_000
COMPRESSED_IMAGE = """std_msgs/Header header
string format
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
TOPICS = {"side": "/cameras/side/compressed", "iso": "/cameras/iso/compressed"}


def video_frames(path: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    capture.release()
    return frames


def messages(folder: Path, corrupt: int | None = None) -> list[tuple[int, str, bytes]]:
    """(log time ns, topic, JPEG) of both videos' frames, in the order a recorder logs them.

    Frame ``corrupt`` of the iso camera, if given, holds bytes that are not an image.
    """
    run = truth(folder)
    out = []
    for camera, frames in (("side", run["frames"]), ("iso", run["iso_frames"])):
        images = video_frames(folder / f"{camera}.mp4")
        assert len(images) == len(frames)
        for k, (frame, image) in enumerate(zip(frames, images, strict=True)):
            jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
            if camera == "iso" and k == corrupt:
                jpeg = b"\xff\xd8 not a JPEG after all"
            # the true time of the frame on the side camera's clock, as the recorder saw it
            out.append((START_NS + round(frame["t_s"] * 1e9), TOPICS[camera], jpeg))
    return sorted(out)


def ros2_recording(path: Path, logged: list[tuple[int, str, bytes]]) -> Path:
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        image = writer.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE)
        note = writer.register_msgdef("std_msgs/msg/String", "string data\n")
        writer.write_message("/notes", note, {"data": "run starts"}, START_NS, START_NS)
        for ns, topic, jpeg in logged:
            stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
            message = {
                "header": {"stamp": stamp, "frame_id": topic},
                "format": "jpeg",
                "data": jpeg,
            }
            writer.write_message(topic, image, message, ns, ns)
        writer.finish()
    return path


def protobuf_recording(path: Path, logged: list[tuple[int, str, bytes]]) -> Path:
    with open(path, "wb") as f:
        writer = ProtobufWriter(f)
        writer.write_message("/tf", FrameTransform(parent_frame_id="world"), START_NS, START_NS)
        for ns, topic, jpeg in logged:
            stamp = Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)
            image = CompressedImage(timestamp=stamp, frame_id=topic, format="jpeg", data=jpeg)
            writer.write_message(topic, image, ns, ns)
        writer.finish()
    return path


def recording_metadata(folder: Path, **recording) -> str:
    """The run's metadata for a recording: its topics, and no iso offset (the clock is one)."""
    metadata = json.loads((folder / "metadata.json").read_text())
    del metadata["cameras"]["iso"]["offset_s"]
    metadata["recording"] = {"side_topic": TOPICS["side"], "iso_topic": TOPICS["iso"]} | recording
    return json.dumps(metadata)


def post(server, recording: Path | bytes, metadata: str, **videos: Path):
    data = recording if isinstance(recording, bytes) else recording.read_bytes()
    files = {"recording": ("run.mcap", data, "application/octet-stream")} if data else {}
    for name, path in videos.items():
        files[name] = (path.name, path.read_bytes(), "video/mp4")
    return server.client.post("/experiments", files={**files, "metadata": (None, metadata)})


@pytest.fixture(scope="module")
def late_iso(tmp_path_factory):
    root = tmp_path_factory.mktemp("late")
    return synth(root / "run", 17.0, 1.5, "--duration-s", "3.5", "--iso-offset-s", "0.05")


@pytest.fixture(scope="module")
def early_iso(tmp_path_factory):
    root = tmp_path_factory.mktemp("early")
    return synth(root / "run", 17.0, 1.5, "--duration-s", "3.5", "--iso-offset-s", "-0.05")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serve(tmp_path_factory.mktemp("service") / "data") as server:
        yield server


def check_track_is_the_truth(server, folder: Path, experiment_id: str) -> None:
    track = server.client.get(f"/experiments/{experiment_id}/track").json()
    assert track["iso_offset_s"] == 0.0 and not track["iso_offset_estimated"]
    assert track["quality"]["passed"], track["quality"]
    frames = truth(folder)["frames"]
    got = np.array([f["tip_mm"] for f in track["frames"]], dtype=float)
    want = np.array([f["tip_mm"] for f in frames])
    assert len(got) == len(want)
    # as the videos' own test holds them (tests/test_service.py)
    assert np.sqrt(np.nanmean(np.sum((got - want) ** 2, axis=1))) <= 0.005 * 17.0


@pytest.mark.parametrize(
    ("folder", "write"),
    [("late_iso", ros2_recording), ("early_iso", protobuf_recording)],
    ids=["ros2-iso-starts-later", "protobuf-iso-starts-earlier"],
)
def test_a_recording_runs_like_the_two_videos(request, server, tmp_path, folder, write):
    folder = request.getfixturevalue(folder)
    recording = write(tmp_path / "run.mcap", messages(folder))
    response = post(server, recording, recording_metadata(folder))
    assert response.status_code == 202, response.text
    job = server.wait(response.json()["job_id"])
    assert job["status"] == "succeeded", job
    experiment_id = response.json()["experiment_id"]
    check_track_is_the_truth(server, folder, experiment_id)

    # record.mcap shows the recording's images on the side clock: an iso frame from before
    # the side camera's first is left out
    record = server.client.get(f"/experiments/{experiment_id}/record.mcap")
    assert record.status_code == 200, record.text
    summary = make_reader(io.BytesIO(record.content)).get_summary()
    counts = {
        summary.channels[channel].topic: count
        for channel, count in summary.statistics.channel_message_counts.items()
    }
    run = truth(folder)
    assert counts["/side/image"] == len(run["frames"])
    assert counts["/iso/image"] == sum(f["t_s"] >= 0 for f in run["iso_frames"])


def test_each_camera_is_split_to_its_own_file_on_the_shared_clock(early_iso, tmp_path):
    recording = protobuf_recording(tmp_path / "run.mcap", messages(early_iso))
    store = BlobStore(tmp_path / "blobs")
    stored = split_recording(recording, TOPICS, store)
    assert split_recording(recording, TOPICS, store) == stored  # the same bytes again
    run = truth(early_iso)
    for camera, frames in (("side", run["frames"]), ("iso", run["iso_frames"])):
        times = [frame.t_s for frame in read_images(store.path(stored[camera].digest))]
        # both on the side camera's clock: the iso camera's first frame came 50 ms before
        np.testing.assert_allclose(times, [f["t_s"] for f in frames], atol=1e-9)
    assert times[0] == pytest.approx(-0.05)


def test_a_bad_image_past_the_first_frames_fails_the_job_with_the_reason(
    server, late_iso, tmp_path
):
    recording = ros2_recording(tmp_path / "run.mcap", messages(late_iso, corrupt=10))
    response = post(server, recording, recording_metadata(late_iso))
    assert response.status_code == 202, response.text  # the upload decodes two frames only
    job = server.wait(response.json()["job_id"])
    assert job["status"] == "failed"
    (ingest,) = [s for s in job["stages"] if s["name"] == "ingest"]
    assert "iso video" in ingest["error"], job
    assert "frame 10 does not decode as an image (format 'jpeg'" in ingest["error"], job


@pytest.fixture(scope="module")
def small(tmp_path_factory, late_iso):
    """A recording of the run's first five frames of each camera, for the refusals."""
    logged = messages(late_iso)
    kept = [m for m in logged if m[0] < START_NS + 0.17e9]
    path = ros2_recording(tmp_path_factory.mktemp("small") / "run.mcap", kept)
    return path, kept


def refusal(response, status: int, *parts: str) -> None:
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    for part in parts:
        assert part in detail, detail


def test_uploads_that_are_not_a_usable_recording_are_refused(server, late_iso, small, tmp_path):
    path, kept = small
    metadata = recording_metadata(late_iso)

    refusal(post(server, late_iso / "side.mp4", metadata), 415, "recording: not an MCAP file")
    data = path.read_bytes()
    cut = data[: len(data) // 2]
    refusal(post(server, cut, metadata), 422, "recording: not a readable MCAP file")

    missing = recording_metadata(late_iso, iso_topic="/iso/image_raw")
    refusal(
        post(server, path, missing),
        422,
        "recording: iso_topic: no topic /iso/image_raw",
        f"{TOPICS['iso']} (sensor_msgs/msg/CompressedImage)",
        "/notes (std_msgs/msg/String)",
    )
    not_images = recording_metadata(late_iso, iso_topic="/notes")
    refusal(
        post(server, path, not_images),
        422,
        "topic /notes is std_msgs/msg/String",
        "not a compressed image topic",
    )

    bad_first = [(ns, t, b"\x00" * 10 if t == TOPICS["side"] else j) for ns, t, j in kept]
    bad = ros2_recording(tmp_path / "bad.mcap", bad_first)
    refusal(post(server, bad, metadata), 422, "side: ", "does not decode as an image")

    one_frame = [m for m in kept if m[1] != TOPICS["iso"]] + [
        next(m for m in kept if m[1] == TOPICS["iso"])
    ]
    single = ros2_recording(tmp_path / "single.mcap", sorted(one_frame))
    refusal(post(server, single, metadata), 422, f"topic {TOPICS['iso']} has 1 frame(s)")


def unreadable_schema_recording(path: Path, kept: list[tuple[int, str, bytes]]) -> Path:
    """The recording's messages behind an image schema whose definition is not ROS 2's."""
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start()
        schema = writer.register_schema(
            "sensor_msgs/msg/CompressedImage", "ros2msg", b"\xff\xfe not [a] msgdef\n"
        )
        channels = {
            topic: writer.register_channel(topic, "cdr", schema) for topic in TOPICS.values()
        }
        for ns, topic, jpeg in kept:
            writer.add_message(channels[topic], ns, jpeg, ns)
        writer.finish()
    return path


def test_a_recording_whose_schema_cannot_be_read_is_refused_naming_the_schema(
    server, late_iso, small, tmp_path
):
    _, kept = small
    path = unreadable_schema_recording(tmp_path / "schema.mcap", kept)
    response = post(server, path, recording_metadata(late_iso))
    refusal(
        response,
        422,
        f"recording: side_topic: topic {TOPICS['side']}: its schema "
        "sensor_msgs/msg/CompressedImage (ros2msg) cannot be read",
    )
    assert "corrupt or truncated" not in response.json()["detail"]
    with pytest.raises(RecordingError, match=r"iso_topic: .* cannot be read"):
        split_recording(path, {"iso": TOPICS["iso"]}, BlobStore(tmp_path / "blobs"))


def test_a_recording_needs_its_topics_and_no_videos_beside_it(server, late_iso, small):
    path, _ = small
    with_topics = recording_metadata(late_iso)
    without = (late_iso / "metadata.json").read_text()
    videos = {"side": late_iso / "side.mp4", "iso": late_iso / "iso.mp4"}

    refusal(post(server, path, without), 422, "metadata.recording: required with a recording")
    refusal(post(server, b"", with_topics, **videos), 422, "metadata.recording: only with a")
    refusal(post(server, path, with_topics, **videos), 422, "either side and iso videos or one")
    refusal(post(server, b"", without, side=videos["side"]), 422, "missing field(s): iso")
    same = recording_metadata(late_iso, iso_topic=TOPICS["side"])
    refusal(post(server, path, same), 422, "side_topic and iso_topic are both")


def test_read_images_refuses_what_is_not_one_camera(small, tmp_path):
    path, _ = small
    with pytest.raises(RecordingError, match="has 3 topics, not the one camera's"):
        next(read_images(path))
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        next(read_images(tmp_path / "empty.mcap"))


def test_videos_still_upload_and_a_recording_repost_is_idempotent(server, late_iso, tmp_path):
    videos = server.post_experiment(late_iso)
    assert videos.status_code == 202, videos.text
    assert server.wait(videos.json()["job_id"])["status"] == "succeeded"

    recording = ros2_recording(tmp_path / "run.mcap", messages(late_iso))
    # another run of what an earlier test posted: without replicate it would be its duplicate
    metadata = json.dumps({**json.loads(recording_metadata(late_iso)), "replicate": True})
    headers = {"Idempotency-Key": "recording-1"}
    files = {"recording": ("run.mcap", recording.read_bytes()), "metadata": (None, metadata)}
    first = server.client.post("/experiments", files=files, headers=headers)
    assert first.status_code == 202, first.text
    again = server.client.post("/experiments", files=files, headers=headers)
    assert again.status_code == 202 and again.json() == first.json()
    other = {**files, "metadata": (None, recording_metadata(late_iso, iso_topic="/notes"))}
    assert server.client.post("/experiments", files=other, headers=headers).status_code == 409
    assert server.wait(first.json()["job_id"])["status"] == "succeeded"
