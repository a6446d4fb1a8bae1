"""The whole run as one MCAP file for Foxglove (docs/rest.md ``GET .../record.mcap``).

Every message is logged, and published, at its experiment time in nanoseconds on the side
camera's clock: ``round(t_s · 1e9)``, t = 0 at the side video's first frame; an iso frame at
its own ``t_s`` plus the track's ``iso_offset_s``. MCAP times are unsigned, so a message that
would come before t = 0 (iso frames recorded before the side camera started, with a negative
offset) is left out; nothing else is.

Channels, all protobuf with Foxglove's published schemas unless said:

``/side/image``, ``/iso/image`` : ``foxglove.CompressedImage``
    The frames as JPEG, ``frame_id`` ``side_camera`` / ``iso_camera``; only when given.
``/side/annotations``, ``/iso/annotations`` : ``foxglove.ImageAnnotations``
    One per frame of that camera's pixel track (its own frames, at the images' times): the
    tracked tip as a green point in a green circle (none where the frame was lost) and, with
    cameras, the reconstructed model's tip projected into that view as a magenta point
    (linearly interpolated between the reconstructed frames around the iso frame's time; none
    outside them or across a gap of lost frames).
``/tip`` : ``foxglove.PoseInFrame``
    The measured 3D tip of every frame that has one, frame ``base``, in metres (Foxglove's 3D
    panel is in metres; every 3D length here is mm / 1000). A pose, not a ``Point3InFrame``:
    the 3D panel draws pose topics, with a trail of past poses, and the Plot panel reads
    ``/tip.pose.position.x``. The orientation is the identity and carries no meaning.
``/helix`` : ``foxglove.SceneUpdate``
    Per reconstructed frame, the entity ``helix`` in frame ``base``: the strip as an indexed
    triangle list (``pipeline.mesh`` at the reconstruction's ``links`` stations, the paper's
    kinematic chain; the export's 2° mesh would be ten times larger for every frame).
``/tf`` : ``foxglove.FrameTransforms``
    ``world`` → ``base`` (identity) and ``base`` → each camera (its pose, Rᵀ and −Rᵀt), at
    t = 0 and every whole second after it up to the last message. All transforms go in one
    message rather than one ``FrameTransform`` message each: a player that seeks replays the
    last message of each topic, which must then hold every transform, not one of them.
``/side/calibration``, ``/iso/calibration`` : ``foxglove.CameraCalibration``
    K, D, R = I, P = [K | 0], image size, ``plumb_bob``; at the times of ``/tf``.
``/fit`` : JSON (schema encoding ``jsonschema``)
    Per frame with a 3D tip, ``measured`` and ``fitted`` ``{x, y, z}`` in mm, for the Plot
    panel (``/fit.measured.x``). Before the onset the fitted tip is the rest position (Eq. 18
    models the response to the step); past the fitted window ``fitted`` is left out, not
    extrapolated.

The file has a summary (schemas, channels, statistics, chunk indexes and message indexes), so a
reader can seek. It is deterministic: messages are written in time order (ties in the channel
order above), protobuf serialised deterministically, chunks zstd-compressed (the same bytes for
the same input with the same zstandard build), and the header names this module rather than
the writer library's version, so the digest does not change with the library's version string.

Size: the JPEG frames dominate. A 10 s run at 30 fps of two 640 × 480 views at quality 80 holds
600 frames of 15–20 kB for ``helixlab synth``'s clean renders (sensor noise makes them larger:
32 kB with σ = 4 grey levels), 10 MB in all, and 4 MB of everything else (the strip: 13 kB a
frame); zstd makes the file 6 MB, mostly because the renders' static background repeats from
frame to frame, which a real camera's noise does not. Without images it is 1.5 MB.
"""

from __future__ import annotations

import heapq
import io
import math
from collections.abc import Iterable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set
from scipy.spatial.transform import Rotation

from pipeline.actuator import Actuator
from pipeline.camera import CAMERA_NAMES, Camera, CameraPair
from pipeline.fit import TrajectoryFit
from pipeline.kinematics import Reconstruction, backbone, stations
from pipeline.lazy import lazy
from pipeline.mesh import strip_faces, strip_vertices
from pipeline.model import ReconstructionDocument
from pipeline.serialize import canonical_json
from pipeline.stereo import TrackDocument
from pipeline.tolerances import TOL

cv2 = lazy("cv2")

#: the MCAP header's library field; a fixed name, so that the bytes do not depend on versions
LIBRARY = "helixlab pipeline.record"
#: the channels, in the order messages of equal time are written
TOPICS = (
    "/tf",
    "/side/calibration",
    "/iso/calibration",
    "/side/image",
    "/iso/image",
    "/side/annotations",
    "/iso/annotations",
    "/tip",
    "/helix",
    "/fit",
)
WORLD_FRAME, BASE_FRAME = "world", "base"
CAMERA_FRAMES = {"side": "side_camera", "iso": "iso_camera"}
#: Foxglove's 3D panel is in metres, the product in millimetres
M_PER_MM = 1e-3
NS_PER_S = 1_000_000_000
#: interval at which the static transforms and calibrations are repeated, ns
STATIC_REPEAT_NS = NS_PER_S
#: a model tip is interpolated between reconstructed frames at most this many (median) frame
#: intervals apart; a wider gap is lost frames, across which there is no model to show
MAX_GAP_INTERVALS = 1.5
#: the annotations' colours (RGBA in [0, 1]) and sizes, px
TRACKED_RGBA = (0.1, 0.9, 0.2, 1.0)
MODEL_RGBA = (1.0, 0.2, 0.9, 1.0)
STRIP_RGBA = (0.85, 0.55, 0.2, 1.0)
POINT_SIZE_PX = 6.0
CIRCLE_DIAMETER_PX = 18.0
CIRCLE_LINE_PX = 2.0

FIT_SCHEMA = {
    "title": "helixlab.TipFit",
    "description": "The measured and the fitted (Eq. 18) tip of one frame, base frame, mm",
    "type": "object",
    "properties": {
        name: {
            "type": "object",
            "properties": {axis: {"type": "number"} for axis in "xyz"},
            "required": ["x", "y", "z"],
        }
        for name in ("measured", "fitted")
    },
    "required": ["measured"],
}

_Message = tuple[int, int, int, bytes]  # log time ns, topic order, sequence, data


def record_bytes(
    *,
    track: Mapping,
    side_track: Mapping,
    iso_track: Mapping,
    fit: Mapping,
    reconstruction: Mapping,
    cameras: CameraPair | Mapping | None,
    images: Mapping[str, Iterable[tuple[float, np.ndarray]]] | None = None,
    jpeg_quality: int = 80,
) -> bytes:
    """The run as an MCAP file for Foxglove (the module docstring lists the channels).

    Parameters
    ----------
    track : mapping
        The ``track.json`` document (docs/rest.md ``GET .../track``); its ``iso_offset_s`` puts the
        iso camera's frames on the side clock.
    side_track, iso_track : mapping
        Each camera's pixel track (:func:`pipeline.stereo.camera_track_document`): ``t_s``
        (N,) s on that camera's clock and ``px`` (N,) of [u, v] px or None where lost.
    fit : mapping
        The ``fit.json`` document (:meth:`pipeline.fit.TrajectoryFit.to_dict`).
    reconstruction : mapping
        The ``reconstruction.json`` document (:func:`pipeline.model.reconstruction_document`).
    cameras : CameraPair, mapping or None
        The run's cameras, or the metadata's ``cameras`` to parse; None leaves out the
        cameras' transforms and calibrations and the projected model tips.
    images : mapping of str to iterable of (float, (H, W, 3) uint8), optional
        Per camera (``side``, ``iso``), its frames in order: the time on that camera's own
        clock, s, and the BGR image. Consumed one frame at a time; a camera left out has no
        image channel.
    jpeg_quality : int
        JPEG quality of the images, 1 to 100.

    Returns
    -------
    bytes
        The MCAP file, with a summary and chunk indexes; the same inputs give the same bytes.

    Raises
    ------
    ValueError
        A document that lacks what is read from it, a camera or image that cannot be, or
        image times that do not increase; the message says which.
    """
    if isinstance(jpeg_quality, bool) or not isinstance(jpeg_quality, int):
        raise ValueError(f"jpeg_quality must be a whole number, got {jpeg_quality!r}")
    if not 1 <= jpeg_quality <= 100:
        raise ValueError(f"jpeg_quality must be 1 to 100, got {jpeg_quality}")
    images = dict(images or {})
    unknown = sorted(set(images) - set(CAMERA_NAMES))
    if unknown:
        raise ValueError(f"images: unknown camera(s) {', '.join(unknown)}; expected side, iso")
    cams = cameras
    if cameras is not None and not isinstance(cameras, CameraPair):
        cams = CameraPair.from_dict(cameras)
    offsets = {"side": 0.0, "iso": _number(track.get("iso_offset_s", 0.0), "iso_offset_s")}
    small: list[_Message] = []
    try:
        read = ReconstructionDocument.from_dict(reconstruction)
        rec, t_rec = read.reconstruction, read.t_s
        model_tip_mm = backbone(rec.helix, np.array([1.0]))[:, 0]
        actuator = Actuator.from_dict(reconstruction["actuator"])
        small += _tip_messages(track, fit)
        small += _helix_messages(rec, t_rec, actuator, int(reconstruction.get("links", 60)))
        for camera, document in (("side", side_track), ("iso", iso_track)):
            small += _annotation_messages(
                camera,
                document,
                offsets[camera],
                None if cams is None else cams[camera],
                t_rec,
                model_tip_mm,
            )
    except (KeyError, IndexError, TypeError) as e:
        raise ValueError(f"a document lacks what the record reads from it: {e!r}") from None
    end_ns = max((m[0] for m in small), default=0)
    small += _static_messages(cams, end_ns)
    small.sort(key=lambda m: m[:3])

    # a thread per camera: its frames are read (decoded, in services.jobs) and JPEG-encoded
    # there, both of which let go of the GIL; the encoded messages wait in memory, a few
    # percent of the frames' size
    cameras_with_images = [c for c in CAMERA_NAMES if images.get(c) is not None]
    with ThreadPoolExecutor(max(len(cameras_with_images), 1), "record-images") as pool:
        streams = list(
            pool.map(
                lambda camera: list(
                    _image_messages(camera, images[camera], offsets[camera], jpeg_quality)
                ),
                cameras_with_images,
            )
        )
    used = {m[1] for m in small} | {
        TOPICS.index(f"/{camera}/image")
        for camera in CAMERA_NAMES
        if images.get(camera) is not None
    }

    out = io.BytesIO()
    writer = Writer(out, compression=CompressionType.ZSTD)
    writer.start(profile="", library=LIBRARY)
    channels = _register_channels(writer, sorted(used))
    writer.add_metadata(
        "helixlab",
        {
            "units": "3D positions in metres in frame base; /fit in mm; annotations in px",
            "clock": "experiment time on the side camera's clock, t = 0 at its first frame",
            "iso_offset_s": repr(offsets["iso"]),
        },
    )
    for log_time, topic, sequence, data in heapq.merge(small, *streams, key=lambda m: m[:3]):
        writer.add_message(channels[topic], log_time, data, log_time, sequence)
    writer.finish()
    return out.getvalue()


# -- channels -------------------------------------------------------------------------------

_TYPES = {
    "/tf": FrameTransforms,
    "/side/calibration": CameraCalibration,
    "/iso/calibration": CameraCalibration,
    "/side/image": CompressedImage,
    "/iso/image": CompressedImage,
    "/side/annotations": ImageAnnotations,
    "/iso/annotations": ImageAnnotations,
    "/tip": PoseInFrame,
    "/helix": SceneUpdate,
}


def _register_channels(writer: Writer, topics: list[int]) -> dict[int, int]:
    """Schemas and channels of the topics (by their index in TOPICS); their channel ids."""
    schemas: dict[str, int] = {}
    channels = {}
    for index in topics:
        topic = TOPICS[index]
        if topic == "/fit":
            schema = writer.register_schema(
                "helixlab.TipFit", SchemaEncoding.JSONSchema, canonical_json(FIT_SCHEMA)
            )
            channels[index] = writer.register_channel(topic, MessageEncoding.JSON, schema)
            continue
        kind = _TYPES[topic]
        name = kind.DESCRIPTOR.full_name
        if name not in schemas:
            data = build_file_descriptor_set(kind).SerializeToString(deterministic=True)
            schemas[name] = writer.register_schema(name, SchemaEncoding.Protobuf, data)
        channels[index] = writer.register_channel(topic, MessageEncoding.Protobuf, schemas[name])
    return channels


# -- times and small helpers ----------------------------------------------------------------


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _ns(t_s: float) -> int | None:
    """Nanoseconds of a time in seconds; None before t = 0, which MCAP cannot hold."""
    ns = round(t_s * NS_PER_S)
    return ns if ns >= 0 else None


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // NS_PER_S, nanos=ns % NS_PER_S)


def _serialise(message: Any) -> bytes:
    return message.SerializeToString(deterministic=True)


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _point3_m(p_mm: np.ndarray) -> Point3:
    x, y, z = (float(v) * M_PER_MM for v in p_mm)
    return Point3(x=x, y=y, z=z)


def _xyz(p_mm: np.ndarray) -> dict[str, float]:
    return dict(zip("xyz", (float(v) for v in p_mm), strict=True))


def _resample(t_s: np.ndarray, values: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """``values (F, D)`` at times ``t_s (F,)`` linearly interpolated at ``at_s (M,)``.

    NaN outside [t_s[0], t_s[-1]] and between two frames more than ``MAX_GAP_INTERVALS``
    median intervals apart; exact at the frames themselves.

    >>> t = np.array([0.0, 1.0, 2.0, 4.0, 5.0])  # the frame at 3 s was lost
    >>> _resample(t, t[:, None] * 10, np.array([0.5, 2.0, 3.0, 4.5, 6.0])).ravel()
    array([ 5., 20., nan, 45., nan])
    """
    out = np.full((len(at_s), values.shape[1]), np.nan)
    if len(t_s) == 0:
        return out
    if len(t_s) == 1:
        out[np.abs(at_s - t_s[0]) <= TOL.same_time_s] = values[0]
        return out
    interval = float(np.median(np.diff(t_s)))
    after = np.clip(np.searchsorted(t_s, at_s), 1, len(t_s) - 1)
    span = t_s[after] - t_s[after - 1]
    weight = np.clip((at_s - t_s[after - 1]) / span, 0.0, 1.0)[:, None]
    inside = (at_s >= t_s[0] - TOL.same_time_s) & (at_s <= t_s[-1] + TOL.same_time_s)
    near = np.minimum(np.abs(at_s - t_s[after - 1]), np.abs(at_s - t_s[after])) <= TOL.same_time_s
    keep = inside & ((span <= MAX_GAP_INTERVALS * interval) | near)
    mixed = (1.0 - weight) * values[after - 1] + weight * values[after]
    # at a frame itself, its own value, not a blend that float rounding made of it
    own = np.where(np.abs(at_s - t_s[after - 1]) <= TOL.same_time_s, after - 1, after)
    mixed[near] = values[own[near]]
    out[keep] = mixed[keep]
    return out


# -- messages -------------------------------------------------------------------------------


def _tip_messages(track: Mapping, fit: Mapping) -> list[_Message]:
    """``/tip`` and ``/fit``: one each per frame with a 3D tip."""
    t, measured = TrackDocument.from_dict(track).tips(whole=True)
    model = TrajectoryFit.from_dict(fit)
    fitted = model.evaluate(t) if len(t) else np.zeros((0, 3))
    tau = t - model.onset_s
    fitted[tau < 0] = model.rest_mm
    past = tau > model.window_s
    tip_topic, fit_topic = TOPICS.index("/tip"), TOPICS.index("/fit")
    messages = []
    for k, t_s in enumerate(t):
        ns = _ns(t_s)
        if ns is None:
            continue
        position = _point3_m(measured[k])
        pose = PoseInFrame(
            timestamp=_stamp(ns),
            frame_id=BASE_FRAME,
            pose=Pose(
                position=Vector3(x=position.x, y=position.y, z=position.z),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            ),
        )
        messages.append((ns, tip_topic, k, _serialise(pose)))
        sample = {"measured": _xyz(measured[k])}
        if not past[k]:
            sample["fitted"] = _xyz(fitted[k])
        messages.append((ns, fit_topic, k, canonical_json(sample)))
    return messages


def _helix_messages(
    rec: Reconstruction, t_rec: np.ndarray, actuator: Actuator, links: int
) -> list[_Message]:
    """``/helix``: the strip of every reconstructed frame as a triangle list, metres."""
    s = stations(links)
    vertices_m = strip_vertices(rec.helix, s, actuator.width_mm, actuator.thickness_mm) * M_PER_MM
    indices = strip_faces(len(s)).ravel().tolist()
    topic = TOPICS.index("/helix")
    colour = _color(STRIP_RGBA)
    identity = Pose(
        position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    )
    messages = []
    for k, t_s in enumerate(t_rec):
        ns = _ns(float(t_s))
        if ns is None:
            continue
        points = [Point3(x=x, y=y, z=z) for x, y, z in vertices_m[k].tolist()]
        entity = SceneEntity(
            timestamp=_stamp(ns),
            frame_id=BASE_FRAME,
            id="helix",
            triangles=[
                TriangleListPrimitive(pose=identity, points=points, color=colour, indices=indices)
            ],
        )
        messages.append((ns, topic, k, _serialise(SceneUpdate(entities=[entity]))))
    return messages


def _camera_track(camera: str, document: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) s and pixels (N, 2) px, NaN where lost, of one camera's pixel track."""
    try:
        t = np.asarray(document["t_s"], dtype=np.float64).reshape(-1)
        px = np.array(
            [p if p is not None else [math.nan, math.nan] for p in document["px"]],
            dtype=np.float64,
        ).reshape(-1, 2)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{camera}_track: t_s and px must be lists of times and pixels") from None
    if len(t) != len(px):
        raise ValueError(f"{camera}_track: {len(t)} times but {len(px)} pixels")
    return t, px


def _annotation_messages(
    camera: str,
    document: Mapping,
    offset_s: float,
    model_camera: Camera | None,
    t_rec: np.ndarray,
    model_tip_mm: np.ndarray,
) -> list[_Message]:
    """``/{camera}/annotations``: per frame of the camera's track, tracked and model tips."""
    t, px = _camera_track(camera, document)
    on_side = t + offset_s
    model_px = np.full((len(t), 2), np.nan)
    if model_camera is not None and len(t):
        tips = _resample(t_rec, model_tip_mm, on_side)
        seen = np.isfinite(tips).all(axis=1)
        model_px[seen] = model_camera.project(tips[seen])
    topic = TOPICS.index(f"/{camera}/annotations")
    tracked, model = _color(TRACKED_RGBA), _color(MODEL_RGBA)
    messages = []
    for k, t_s in enumerate(on_side):
        ns = _ns(float(t_s))
        if ns is None:
            continue
        stamp = _stamp(ns)
        annotations = ImageAnnotations()
        for colour, pixel in ((tracked, px[k]), (model, model_px[k])):
            if not np.isfinite(pixel).all():
                continue
            u, v = float(pixel[0]), float(pixel[1])
            annotations.points.append(
                PointsAnnotation(
                    timestamp=stamp,
                    type=PointsAnnotation.Type.POINTS,
                    points=[Point2(x=u, y=v)],
                    outline_color=colour,
                    fill_color=colour,
                    thickness=POINT_SIZE_PX,
                )
            )
            if colour is tracked:
                annotations.circles.append(
                    CircleAnnotation(
                        timestamp=stamp,
                        position=Point2(x=u, y=v),
                        diameter=CIRCLE_DIAMETER_PX,
                        thickness=CIRCLE_LINE_PX,
                        outline_color=colour,
                        fill_color=Color(r=0.0, g=0.0, b=0.0, a=0.0),
                    )
                )
        messages.append((ns, topic, k, _serialise(annotations)))
    return messages


def _camera_pose(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The camera's position (3,) m and orientation quaternion (x, y, z, w) in the base frame.

    x = R·X + t maps base to camera coordinates, so the camera's axes in the base frame are
    the columns of Rᵀ and its centre is −Rᵀt.
    """
    quaternion = Rotation.from_matrix(camera.R.T).as_quat()
    if quaternion[3] < 0:  # q and −q are one rotation: always give the one with w ≥ 0
        quaternion = -quaternion
    return camera.centre_mm * M_PER_MM, quaternion + 0.0  # + 0.0: no "-0" components


def _static_messages(cameras: Mapping[str, Camera] | None, end_ns: int) -> list[_Message]:
    """``/tf`` and the calibrations at t = 0 and every ``STATIC_REPEAT_NS`` up to ``end_ns``."""
    messages = []
    tf_topic = TOPICS.index("/tf")
    for sequence, ns in enumerate(range(0, max(end_ns, 0) + 1, STATIC_REPEAT_NS)):
        stamp = _stamp(ns)
        transforms = [
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=BASE_FRAME,
                translation=Vector3(x=0.0, y=0.0, z=0.0),
                rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            )
        ]
        for name, camera in (cameras or {}).items():
            (x, y, z), (qx, qy, qz, qw) = _camera_pose(camera)
            transforms.append(
                FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=BASE_FRAME,
                    child_frame_id=CAMERA_FRAMES[name],
                    translation=Vector3(x=float(x), y=float(y), z=float(z)),
                    rotation=Quaternion(x=float(qx), y=float(qy), z=float(qz), w=float(qw)),
                )
            )
            messages.append(
                (
                    ns,
                    TOPICS.index(f"/{name}/calibration"),
                    sequence,
                    _serialise(_calibration(name, camera, stamp)),
                )
            )
        messages.append(
            (ns, tf_topic, sequence, _serialise(FrameTransforms(transforms=transforms)))
        )
    return messages


def _calibration(name: str, camera: Camera, stamp: Timestamp) -> CameraCalibration:
    K = camera.K
    width, height = camera.image_size
    return CameraCalibration(
        timestamp=stamp,
        frame_id=CAMERA_FRAMES[name],
        width=width,
        height=height,
        distortion_model="plumb_bob",
        D=camera.dist.tolist(),
        K=K.ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=np.hstack([K, np.zeros((3, 1))]).ravel().tolist(),
    )


def _image_messages(
    camera: str, frames: Iterable[tuple[float, np.ndarray]], offset_s: float, quality: int
) -> Iterator[_Message]:
    """``/{camera}/image``: the frames as JPEG, encoded one at a time as they are needed."""
    topic = TOPICS.index(f"/{camera}/image")
    frame_id = CAMERA_FRAMES[camera]
    last = -1
    for k, (t_s, image) in enumerate(frames):
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"images.{camera}[{k}] must be (H, W, 3) uint8 BGR, got {image.shape} {image.dtype}"
            )
        ns = _ns(_number(t_s, f"images.{camera}[{k}] time") + offset_s)
        if ns is None:
            continue
        if ns <= last:
            raise ValueError(
                f"images.{camera}: frame {k}'s time does not come after frame {k - 1}'s"
            )
        last = ns
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise ValueError(f"images.{camera}[{k}] cannot be encoded as JPEG")
        message = CompressedImage(
            timestamp=_stamp(ns), frame_id=frame_id, data=jpeg.tobytes(), format="jpeg"
        )
        yield ns, topic, k, _serialise(message)
