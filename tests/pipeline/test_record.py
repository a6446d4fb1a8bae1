"""record.mcap: a synthetic run through the pipeline's own stages, written and read back.

The inputs are what the stages make of a rendered 17 mm run: each camera's pixel track is the
projected true tip (one side frame lost), triangulated, fitted and reconstructed by the same
functions the stages call; the images are ``pipeline.render``'s frames of that run.
"""

from __future__ import annotations

import io
import itertools
import json
from collections import defaultdict

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from pipeline.fit import fit_trajectory
from pipeline.kinematics import backbone
from pipeline.model import reconstruct, reconstruction_document
from pipeline.record import record_bytes
from pipeline.render import Rig, Style, ViewRenderer, motion_cameras, render_stations
from pipeline.serialize import canonical_json
from pipeline.stereo import camera_track_document, track_document
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse
from pipeline.tracking import Track

FPS = 12.0
FRAMES = 30  # 2.5 s: the rest before the 1 s onset and 1.5 s of the response
SIZE = (320, 240)
LOST_SIDE_FRAME = 20
PROTOBUF_TOPICS = (
    "/tf",
    "/side/calibration",
    "/iso/calibration",
    "/side/image",
    "/iso/image",
    "/side/annotations",
    "/iso/annotations",
    "/tip",
    "/helix",
)


def _json(value) -> dict:
    """As the stages store it: canonical JSON, read back."""
    return json.loads(canonical_json(value))


class Run:
    """One rendered synthetic run and the documents the stages make of it."""

    def __init__(self, iso_offset_s: float) -> None:
        actuator = PAPER_ACTUATORS[17.0]
        response = StepResponse()
        self.t_s = np.arange(FRAMES) / FPS
        cameras = motion_cameras(actuator, response, Rig(image_size=SIZE), iso_offset_s)
        self.cameras = cameras
        self.helix = {
            "side": response.helix(actuator, self.t_s),
            "iso": response.helix(actuator, self.t_s + iso_offset_s),
        }
        tracks = {}
        for name, helix in self.helix.items():
            px = cameras[name].project(backbone(helix, np.array([1.0]))[:, 0])
            lost = np.zeros(FRAMES, dtype=bool)
            if name == "side":
                lost[LOST_SIDE_FRAME] = True
                px[lost] = np.nan
            track = Track(px, np.where(lost, 0.0, 1.0), lost, np.zeros(FRAMES, dtype=bool))
            tracks[name] = _json(camera_track_document(name, self.t_s, track, "container"))
        self.side_track, self.iso_track = tracks["side"], tracks["iso"]
        self.track = _json(
            track_document(
                self.side_track,
                self.iso_track,
                cameras,
                iso_offset_s=iso_offset_s,
                max_rms_px=1.0,
                max_lost_fraction=0.5,
            )
        )
        # the fit and the reconstruction take the frames with a whole 3D tip, not the lost
        # ones nor the side-only first frame, which comes before the iso camera's first
        frames = [f for f in self.track["frames"] if f["tip_mm"] and None not in f["tip_mm"]]
        self.tip_t_s = np.array([f["t_s"] for f in frames])
        self.tip_mm = np.array([f["tip_mm"] for f in frames])
        fit = fit_trajectory(self.tip_t_s, self.tip_mm, onset_s=response.onset_s, voltage_v=1.5)
        self.fit = _json(fit.to_dict())
        rec = reconstruct(self.tip_mm, actuator)
        self.reconstruction = _json(reconstruction_document(rec, self.tip_t_s, actuator))
        camera_docs = {name: camera.to_dict() for name, camera in cameras.items()}
        del camera_docs["side"]["offset_s"]
        self.camera_docs = camera_docs
        s = render_stations(
            response.helix(actuator, np.concatenate([self.t_s + iso_offset_s, self.t_s]))
        )
        self.images = {
            name: [
                ViewRenderer(cameras[name], actuator, s, Style()).frame(self.helix[name][k], k)
                for k in range(FRAMES)
            ]
            for name in ("side", "iso")
        }

    def record(self, *, images: bool = True, cameras: bool = True) -> bytes:
        return record_bytes(
            track=self.track,
            side_track=self.side_track,
            iso_track=self.iso_track,
            fit=self.fit,
            reconstruction=self.reconstruction,
            cameras=self.camera_docs if cameras else None,
            # fresh iterators each time: the images are consumed as they are written
            images={
                name: zip(self.t_s, frames, strict=True) for name, frames in self.images.items()
            }
            if images
            else None,
        )


class Read:
    """A record read back: its summary, and every message by topic in log-time order."""

    def __init__(self, data: bytes) -> None:
        reader = make_reader(io.BytesIO(data), decoder_factories=[DecoderFactory()])
        self.reader = reader
        self.header = reader.get_header()
        self.summary = reader.get_summary()
        self.messages = defaultdict(list)
        for schema, channel, message in reader.iter_messages():
            self.messages[channel.topic].append((schema, message))
        topics = [t for t in PROTOBUF_TOPICS if t in self.messages]
        self.decoded = defaultdict(list)
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=topics):
            self.decoded[channel.topic].append((message.log_time, decoded))

    def times(self, topic: str) -> list[int]:
        return [message.log_time for _, message in self.messages[topic]]


@pytest.fixture(scope="module")
def run() -> Run:
    return Run(iso_offset_s=0.04)


@pytest.fixture(scope="module")
def data(run) -> bytes:
    return run.record()


@pytest.fixture(scope="module")
def read(data) -> Read:
    return Read(data)


def ns(t_s: float) -> int:
    return round(t_s * 1e9)


def test_every_channel_has_a_schema_and_its_messages(run, read):
    channels = {c.topic: c for c in read.summary.channels.values()}
    assert set(channels) == {*PROTOBUF_TOPICS, "/fit"}
    for topic, channel in channels.items():
        schema = read.summary.schemas[channel.schema_id]
        assert schema.data, topic
        expected = ("jsonschema", "json") if topic == "/fit" else ("protobuf", "protobuf")
        assert (schema.encoding, channel.message_encoding) == expected, topic
    assert read.summary.schemas[channels["/tip"].schema_id].name == "foxglove.PoseInFrame"
    assert read.summary.schemas[channels["/helix"].schema_id].name == "foxglove.SceneUpdate"

    tracked = len(run.tip_t_s)
    assert tracked == FRAMES - 2  # the lost side frame and the side-only first frame
    counts = {topic: len(messages) for topic, messages in read.messages.items()}
    assert counts["/side/image"] == counts["/iso/image"] == FRAMES
    assert counts["/side/annotations"] == counts["/iso/annotations"] == FRAMES
    assert counts["/tip"] == counts["/fit"] == counts["/helix"] == tracked
    # static messages at 0, 1 and 2 s: the run is 2.5 s long
    assert counts["/tf"] == counts["/side/calibration"] == counts["/iso/calibration"] == 3
    stats = read.summary.statistics.channel_message_counts
    assert {channels[t].id: n for t, n in counts.items()} == dict(stats)


def test_log_times_are_the_experiment_times_and_increase_per_channel(run, read):
    for topic, messages in read.messages.items():
        times = read.times(topic)
        assert all(b > a for a, b in itertools.pairwise(times)), topic
        assert all(m.publish_time == m.log_time for _, m in messages), topic
    offset = run.track["iso_offset_s"]
    assert read.times("/side/image") == [ns(t) for t in run.t_s]
    assert read.times("/iso/image") == [ns(t + offset) for t in run.t_s]
    assert read.times("/iso/annotations") == read.times("/iso/image")
    assert read.times("/tip") == [ns(t) for t in run.tip_t_s]
    assert read.times("/tf") == [0, 1_000_000_000, 2_000_000_000]
    # the Image panel pairs annotations with images by their timestamps
    for camera in ("side", "iso"):
        images = [m.timestamp.ToNanoseconds() for _, m in read.decoded[f"/{camera}/image"]]
        assert images == read.times(f"/{camera}/image")


def test_the_summary_indexes_chunks_so_a_reader_can_seek(read, data):
    assert read.header.library == "helixlab pipeline.record"
    chunks = read.summary.chunk_indexes
    assert chunks and sum(c.uncompressed_size for c in chunks) > 0.5e6
    assert all(c.compression == "zstd" and c.message_index_offsets for c in chunks)
    assert chunks[0].message_start_time == 0
    start = ns(1.5)
    later = list(read.reader.iter_messages(topics=["/tip"], starting_at=start))
    assert [m.log_time for _, _, m in later] == [t for t in read.times("/tip") if t >= start]


def test_decoded_messages_hold_the_run(run, read):
    # /tip: the measured tip, in metres
    frames = [f for f in run.track["frames"] if f["tip_mm"] and None not in f["tip_mm"]]
    for (log_time, pose), frame in zip(read.decoded["/tip"], frames, strict=True):
        assert pose.frame_id == "base" and log_time == ns(frame["t_s"])
        p = pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], np.array(frame["tip_mm"]) / 1000, atol=1e-15)

    # calibrations: K, D, P = [K | 0], size
    for camera in ("side", "iso"):
        _, calibration = read.decoded[f"/{camera}/calibration"][0]
        K = np.array(run.camera_docs[camera]["K"])
        assert calibration.frame_id == f"{camera}_camera"
        np.testing.assert_array_equal(np.reshape(calibration.K, (3, 3)), K)
        np.testing.assert_array_equal(calibration.D, run.camera_docs[camera]["dist"])
        np.testing.assert_array_equal(np.reshape(calibration.P, (3, 4)), np.hstack([K, [[0]] * 3]))
        np.testing.assert_array_equal(calibration.R, np.eye(3).ravel())
        assert [calibration.width, calibration.height] == list(SIZE)
        assert calibration.distortion_model == "plumb_bob"

    # /tf: the camera frames' poses put the base origin where the camera sees it
    _, tf = read.decoded["/tf"][0]
    edges = {(t.parent_frame_id, t.child_frame_id): t for t in tf.transforms}
    assert set(edges) == {("world", "base"), ("base", "side_camera"), ("base", "iso_camera")}
    for camera in ("side", "iso"):
        t = edges[("base", f"{camera}_camera")]
        q = t.rotation
        rotation = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()  # camera → base
        centre_m = np.array([t.translation.x, t.translation.y, t.translation.z])
        origin_in_camera_mm = rotation.T @ (np.zeros(3) - centre_m) * 1000
        np.testing.assert_allclose(origin_in_camera_mm, run.cameras[camera].t, atol=1e-9)

    # annotations: the tracked tip (none in the lost frame) and the reprojected model tip,
    # which has no reconstructed frame to come from at the side frames without a 3D tip, at
    # the iso frames between the two side frames around the lost one, and at the first and
    # last iso frames, before the first and after the last reconstructed frame
    gap = {LOST_SIDE_FRAME - 1, LOST_SIDE_FRAME}
    without_model = {"side": {0, LOST_SIDE_FRAME}, "iso": {0, *gap, FRAMES - 1}}
    for camera, document in (("side", run.side_track), ("iso", run.iso_track)):
        for k, (_, overlay) in enumerate(read.decoded[f"/{camera}/annotations"]):
            points = [(p.points[0].x, p.points[0].y) for p in overlay.points]
            if document["px"][k] is None:
                assert k == LOST_SIDE_FRAME and camera == "side"
                assert not points and not overlay.circles
                continue
            tracked, *model = points
            assert tracked == tuple(document["px"][k])
            assert overlay.circles[0].position.x == tracked[0]
            assert len(model) == (k not in without_model[camera]), (camera, k)
            if not model:
                continue
            if camera == "side":
                # the fixed-length model reaches the triangulated tip exactly
                tip = [f["tip_mm"] for f in run.track["frames"]][k]
                expected = run.cameras["side"].project(np.array([tip]))[0]
                np.testing.assert_allclose(model[0], expected, atol=1e-6)
            # and that is the true tip, to the error of triangulating iso pixels interpolated
            # to the side clock (and, in the iso view, of interpolating between side frames):
            # a tenth of a pixel, up to 0.8 px where the interpolation cuts the onset's corner
            np.testing.assert_allclose(model[0], tracked, atol=1.0 if 11 <= k <= 12 else 0.15)

    # /fit: the measured tip and the fitted curve near it
    samples = [json.loads(m.data) for _, m in read.messages["/fit"]]
    measured = np.array([[s["measured"][a] for a in "xyz"] for s in samples])
    fitted = np.array([[s["fitted"][a] for a in "xyz"] for s in samples])
    np.testing.assert_array_equal(measured, run.tip_mm)
    assert np.abs(fitted - measured).max() < 0.05 * np.ptp(measured, axis=0).max()
    before = run.tip_t_s < 1.0
    assert before.sum() == 11
    np.testing.assert_array_equal(fitted[before], np.broadcast_to(run.fit["rest_mm"], (11, 3)))

    # /helix: the strip's tip end sits on the reconstructed tip
    _, update = read.decoded["/helix"][-1]
    (entity,) = update.entities
    assert entity.frame_id == "base" and entity.id == "helix"
    (triangles,) = entity.triangles
    points = np.array([[p.x, p.y, p.z] for p in triangles.points]) * 1000
    assert len(triangles.indices) % 3 == 0 and max(triangles.indices) == len(points) - 1
    np.testing.assert_allclose(points[-4:].mean(axis=0), run.tip_mm[-1], atol=1e-6)


def test_images_are_the_frames_as_jpeg(run, read):
    for camera in ("side", "iso"):
        for k in (0, FRAMES - 1):
            # Foxglove's own class reads what the schema's dynamic class decoded
            schema, raw = read.messages[f"/{camera}/image"][k]
            message = CompressedImage.FromString(raw.data)
            assert schema.name == type(message).DESCRIPTOR.full_name == "foxglove.CompressedImage"
            assert message == CompressedImage.FromString(
                read.decoded[f"/{camera}/image"][k][1].SerializeToString()
            )
            assert message.format == "jpeg"
            assert message.frame_id == f"{camera}_camera"
            image = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_COLOR)
            difference = np.abs(image.astype(float) - run.images[camera][k])
            assert image.shape == (*SIZE[::-1], 3) and difference.mean() < 2.0


def test_the_same_inputs_give_the_same_bytes(run, data):
    assert run.record() == data


def test_images_and_cameras_can_be_left_out(run, read):
    without_images = Read(run.record(images=False))
    assert "/side/image" not in without_images.messages
    assert "/iso/image" not in without_images.messages
    for topic in ("/tip", "/helix", "/side/annotations", "/tf", "/side/calibration"):
        assert without_images.times(topic) == read.times(topic)

    bare = Read(run.record(images=False, cameras=False))
    topics = {c.topic for c in bare.summary.channels.values()}
    assert topics == {"/tf", "/side/annotations", "/iso/annotations", "/tip", "/helix", "/fit"}
    _, tf = bare.decoded["/tf"][0]
    assert [(t.parent_frame_id, t.child_frame_id) for t in tf.transforms] == [("world", "base")]
    # no cameras, no reprojected model tip: only the tracked point, where there is one
    counts = [len(overlay.points) for _, overlay in bare.decoded["/side/annotations"]]
    assert counts == [0 if k == LOST_SIDE_FRAME else 1 for k in range(FRAMES)]


def test_frames_before_the_side_cameras_first_are_left_out():
    run = Run(iso_offset_s=-0.1)  # the iso camera's first frames come before t = 0
    read = Read(run.record())
    kept = [ns(t - 0.1) for t in run.t_s if t - 0.1 >= 0]
    assert len(kept) == FRAMES - 2
    assert read.times("/iso/image") == read.times("/iso/annotations") == kept
    assert read.times("/side/image") == [ns(t) for t in run.t_s]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"jpeg_quality": 0}, "jpeg_quality must be 1 to 100"),
        ({"images": {"top": []}}, "unknown camera(s) top"),
        ({"images": {"side": [(0.0, np.zeros((4, 4), np.uint8))]}}, "must be (H, W, 3) uint8"),
        (
            {"images": {"side": [(0.5, np.zeros((4, 4, 3), np.uint8))] * 2}},
            "frame 1's time does not come after frame 0's",
        ),
        ({"track": {"frames": None}}, "track document: frames must be a list"),
        ({"reconstruction": {"frames": []}}, "reconstruction document: frames must be a non-empty"),
    ],
)
def test_bad_input_is_a_value_error_that_says_what(run, change, message):
    inputs = {
        "track": run.track,
        "side_track": run.side_track,
        "iso_track": run.iso_track,
        "fit": run.fit,
        "reconstruction": run.reconstruction,
        "cameras": run.camera_docs,
    }
    with pytest.raises(ValueError) as raised:
        record_bytes(**(inputs | change))
    assert message in str(raised.value)
