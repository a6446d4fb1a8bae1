"""The experiment metadata (docs/rig-and-metadata.md), validated field by field, and its params.

The same models serve the command line and the REST API (where they document every field in
``/openapi.json``); a bad field is refused with its path, e.g. ``actuator.width_mm``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.actuator import Actuator, GeometryError
from pipeline.calibration import cameras_from_metadata
from pipeline.camera import CalibrationError, Camera, check_distances
from pipeline.nesting import check_nesting
from pipeline.rig import (
    BaseFrame,
    base_frame_from_points,
    rest_body_px,
    rest_tip_mm,
    rest_tip_px,
)
from pipeline.tolerances import TOL

Finite = Annotated[float, Field(allow_inf_nan=False)]

# -- physical bounds (docs/rig-and-metadata.md "Bounds"): what a bench can hold, by a wide
# margin; a number past them is a typo or a unit mistake, and asks the pipeline for absurd work
# (a 1e9 mm spiral allocates gigabytes, a torsion factor of 1e6 twists a mesh into millions of
# vertices)

#: an hour on the side video's clock, s: onsets, offsets and windows
MAX_TIME_S = 3600.0
#: a focal length or principal point, px: 16-bit images, and a focal length of 15 images' width
MAX_INTRINSIC_PX = 1e6
#: a distortion coefficient; OpenCV's pinhole fits of real lenses stay within some tens
MAX_DISTORTION = 1000.0
#: a camera's or base frame's translation in a world of its own, mm (1 km); in the base
#: frame the cameras must be TOL.camera_min_distance_mm – TOL.camera_max_distance_mm away
MAX_WORLD_MM = 1e6
#: |k| of φ = kγ: ten turns of the cross-section per turn of the backbone
MAX_TORSION_FACTOR = 10.0

Seconds = Annotated[float, Field(ge=0, le=MAX_TIME_S, allow_inf_nan=False)]
Offset = Annotated[float, Field(ge=-MAX_TIME_S, le=MAX_TIME_S, allow_inf_nan=False)]
Intrinsic = Annotated[float, Field(ge=-MAX_INTRINSIC_PX, le=MAX_INTRINSIC_PX, allow_inf_nan=False)]
Distortion = Annotated[float, Field(ge=-MAX_DISTORTION, le=MAX_DISTORTION, allow_inf_nan=False)]
WorldMm = Annotated[float, Field(ge=-MAX_WORLD_MM, le=MAX_WORLD_MM, allow_inf_nan=False)]
Torsion = Annotated[
    float, Field(ge=-MAX_TORSION_FACTOR, le=MAX_TORSION_FACTOR, allow_inf_nan=False)
]
Channel = Annotated[int, Field(ge=0, le=255)]
Hsv = tuple[Channel, Channel, Channel]
# a frame's width or height: 16 bits, as JPEG and the video containers store them
Side = Annotated[int, Field(gt=0, le=65_535)]
Pixel = tuple[Finite, Finite]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ActuatorModel(Strict):
    outer_diameter_mm: Finite = Field(
        ge=0.5, le=500, description="outer diameter of the cut spiral, mm (0.5–500)"
    )
    width_mm: Finite = Field(
        ge=0.01, le=100, description="strip width in the spiral's plane, mm (0.01–100)"
    )
    inner_radius_mm: Finite = Field(
        1.5, ge=0.01, le=250, description="backbone radius at the clamp, r1, mm (0.01–250)"
    )
    coils: Finite = Field(3.0, ge=0.5, le=50, description="spiral turns at rest, l (0.5–50)")
    thickness_mm: Finite = Field(
        0.17, ge=0.001, le=10, description="strip thickness, mm (1 µm – 10 mm)"
    )
    handedness: Literal["left", "right"] = Field(
        "left", description="the spiral's turn seen from above: left (q = −1, the paper's)"
    )

    @model_validator(mode="after")
    def _possible(self) -> ActuatorModel:
        try:
            Actuator.from_dict(self.model_dump())
        except GeometryError as e:
            raise ValueError(str(e)) from None
        return self

    def actuator(self) -> Actuator:
        return Actuator.from_dict(self.model_dump())


class CameraModel(Strict):
    K: tuple[
        tuple[Intrinsic, Intrinsic, Intrinsic],
        tuple[Intrinsic, Intrinsic, Intrinsic],
        tuple[Intrinsic, Intrinsic, Intrinsic],
    ] = Field(description=f"intrinsics, px (each within ±{MAX_INTRINSIC_PX:g})")
    dist: tuple[Distortion, Distortion, Distortion, Distortion, Distortion] = Field(
        description=f"distortion [k1, k2, p1, p2, k3] (each within ±{MAX_DISTORTION:g})"
    )
    R: tuple[
        tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite]
    ] = Field(description="rotation world → camera")
    t: tuple[WorldMm, WorldMm, WorldMm] = Field(
        description=f"translation world → camera, mm (each within ±{MAX_WORLD_MM:g}); in the "
        "base frame the camera must be 10 mm – 10 m from the actuator"
    )
    image_size: tuple[Side, Side] = Field(description="[width, height], px")
    offset_s: Offset | None = Field(
        None,
        description="when this camera's first frame happened on the side camera's clock, s "
        f"(within ±{MAX_TIME_S:g})",
    )


class CamerasModel(Strict):
    side: CameraModel = Field(description="the camera perpendicular to the bending plane")
    iso: CameraModel = Field(description="the camera at an oblique angle")

    @model_validator(mode="after")
    def _valid(self) -> CamerasModel:
        # whether the clamp is in front of them is asked in the base frame, once it is
        # placed (:func:`cameras_in_base_frame`): in their own world it may be anywhere
        try:
            cameras_from_metadata(self.model_dump())
        except CalibrationError as e:
            raise ValueError(str(e)) from None
        return self


def check_in_front(cameras: Mapping[str, Camera]) -> None:
    """Refuse cameras that do not have the base frame's origin (the clamp) in front of them.

    The origin's camera coordinates are R·0 + t = t, so its depth is ``t[2]``, mm; a camera
    with it behind or in its own plane cannot see the actuator, and triangulating through it
    gives points behind it.

    Raises
    ------
    CalibrationError
        Naming the camera and the depth.

    Examples
    --------
    >>> from pipeline.camera import look_at
    >>> check_in_front({"side": look_at([0, -150, 0], [0, 0, 0], [0, 0, 1], focal_px=900,
    ...                                 image_size=(640, 480))})
    >>> away = look_at([0, -150, 0], [0, -300, 0], [0, 0, 1], focal_px=900, image_size=(640, 480))
    >>> check_in_front({"iso": away})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    pipeline.camera.CalibrationError: cameras.iso: the base frame's origin is at depth -150 mm, ...
    """
    for name, camera in cameras.items():
        depth = float(camera.t[2])
        if not depth > 0:
            where = "behind the camera" if depth < 0 else "in the camera's plane"
            raise CalibrationError(
                f"cameras.{name}: the base frame's origin is at depth {depth:g} mm, {where} "
                "(t[2] must be > 0 mm)"
            )


class MarkerModel(Strict):
    hsv_low: Hsv = Field(
        (0, 120, 80), description="the marker's lowest [H, S, V], OpenCV 0–180/255"
    )
    hsv_high: Hsv = Field((10, 255, 255), description="the marker's highest [H, S, V]")


class InitialTipModel(Strict):
    side: Pixel = Field(description="the tip in the side video's first frame, [u, v] px")
    iso: Pixel = Field(description="the tip in the iso video's first frame, [u, v] px")


class TrackingModel(Strict):
    method: Literal["marker", "markerless"] = Field(
        "marker", description="marker (a coloured dot on the tip) or markerless"
    )
    marker: MarkerModel = Field(MarkerModel(), description="the marker's colour range")
    initial_tip_px: InitialTipModel | None = Field(
        None, description="markerless: where the tip starts in each view"
    )
    interpolate_max_gap: int = Field(0, ge=0, le=30, description="frames; 0 leaves gaps lost")

    @model_validator(mode="after")
    def _start(self) -> TrackingModel:
        if self.method == "markerless" and self.initial_tip_px is None:
            raise ValueError("markerless tracking needs initial_tip_px for side and iso")
        return self


class ReconstructModel(Strict):
    model: Literal["fixed-length", "fixed-radii"] = Field(
        "fixed-length", description="fixed-length (inextensible strip) or fixed-radii"
    )
    links: int = Field(60, ge=1, le=10_000, description="N, the kinematic chain's links")
    torsion_factor: Torsion = Field(
        0.0, description=f"k of φ = kγ, dimensionless (within ±{MAX_TORSION_FACTOR:g})"
    )


Matrix3 = tuple[
    tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite]
]


class BaseFrameModel(Strict):
    """Where the actuator's base frame (docs/rig-and-metadata.md) stands in the cameras' world."""

    R: Matrix3 = Field(
        description="the base frame's axes in the cameras' world: X_world = R·X_base + t_mm"
    )
    t_mm: tuple[WorldMm, WorldMm, WorldMm] = Field(
        description="the base frame's origin (the clamp centre) in the cameras' world, mm"
    )

    @model_validator(mode="after")
    def _rotation(self) -> BaseFrameModel:
        R = np.asarray(self.R, dtype=np.float64)
        if np.abs(R.T @ R - np.eye(3)).max() > TOL.rotation_atol or np.linalg.det(R) < 0:
            raise ValueError("R must be a rotation: orthonormal (RᵀR = I) with det +1")
        return self


class ViewPointsModel(Strict):
    """Pixels clicked on one view's rest frame."""

    clamp: Pixel = Field(description="the clamp centre (spiral centre), [u, v] px")
    tip: Pixel = Field(description="the tip at rest, [u, v] px")
    plane: Pixel | None = Field(
        None, description="a third point on the rest spiral, [u, v] px (with up = plane)"
    )


class BasePointsModel(Strict):
    """The base frame from pixels clicked in both views at rest (docs/rig-and-metadata.md)."""

    side: ViewPointsModel = Field(description="the points in the side view")
    iso: ViewPointsModel = Field(description="the same points in the iso view")
    up: Literal["side", "plane"] = Field(
        "side",
        description="z from the side camera's image-up made orthogonal to x (side), or normal "
        "to the plane of clamp, tip and the clicked plane point (plane)",
    )

    @model_validator(mode="after")
    def _plane(self) -> BasePointsModel:
        if self.up == "plane" and (self.side.plane is None or self.iso.plane is None):
            raise ValueError("up = plane needs a plane point in both side and iso")
        for name in ("side", "iso"):
            view = getattr(self, name)
            if view.clamp == view.tip:
                raise ValueError(f"{name}: the clamp and the tip are the same pixel")
        return self


Box = tuple[Finite, Finite, Finite, Finite]


class RoiModel(Strict):
    """Where the actuator moves in each view; the trackers look nowhere else."""

    side: Box | None = Field(None, description="[u0, v0, u1, v1] px of the side view")
    iso: Box | None = Field(None, description="[u0, v0, u1, v1] px of the iso view")

    @model_validator(mode="after")
    def _boxes(self) -> RoiModel:
        for name in ("side", "iso"):
            box = getattr(self, name)
            if box is not None and not (0 <= box[0] < box[2] and 0 <= box[1] < box[3]):
                raise ValueError(f"{name} must be [u0, v0, u1, v1] with 0 <= u0 < u1, 0 <= v0 < v1")
        return self


Topic = Annotated[str, Field(min_length=1, max_length=500, pattern=r"^[^\x00-\x1f\x7f]+$")]


class RecordingModel(Strict):
    side_topic: Topic = Field(
        description="the side camera's topic of compressed images "
        "(sensor_msgs/msg/CompressedImage or foxglove.CompressedImage)"
    )
    iso_topic: Topic = Field(description="the iso camera's topic of compressed images")

    @model_validator(mode="after")
    def _two_cameras(self) -> RecordingModel:
        if self.side_topic == self.iso_topic:
            raise ValueError(f"side_topic and iso_topic are both {self.side_topic}")
        return self


class TrackImportModel(Strict):
    bodypart: str | None = Field(
        None,
        min_length=1,
        max_length=200,
        description="an anipose pose-3d CSV's body part that is the tip (its <bodypart>_x, _y, "
        "_z columns); null for a t_s,x_mm,y_mm,z_mm CSV",
    )
    fps: Finite | None = Field(
        None, gt=0, le=1e6, description="with bodypart: the frame rate of anipose's videos, 1/s"
    )


class ExperimentMetadata(Strict):
    """The ``metadata`` part of an upload (docs/rig-and-metadata.md)."""

    label: str = Field("", max_length=500, description="a name for people, e.g. 17mm run 3")
    actuator: ActuatorModel = Field(description="the strip's geometry")
    voltage_v: Finite = Field(ge=0.001, le=100, description="the step voltage, V (0.001–100)")
    onset_s: Seconds | None = Field(
        None,
        description=f"time of the voltage step on the side video's clock, s (0–{MAX_TIME_S:g})",
    )
    cameras: CamerasModel | None = Field(
        None, description="both cameras' calibration (or give calibration_id)"
    )
    calibration_id: str | None = Field(
        None, max_length=36, description="a calibration made by POST /calibrations (or cameras)"
    )
    iso_offset_s: Offset | None = Field(
        None,
        description="with calibration_id: when the iso video's first frame happened on the "
        "side video's clock; estimated from the motion when null (with cameras, their "
        "iso.offset_s says it)",
    )
    tracking: TrackingModel = Field(TrackingModel(), description="how the tip is found")
    reconstruct: ReconstructModel = Field(
        ReconstructModel(), description="the reconstruct stage's defaults"
    )
    recording: RecordingModel | None = Field(
        None,
        description="with a recording upload (one MCAP file instead of the side and iso "
        "videos; required then, refused with videos): the cameras' image topics",
    )
    base_frame: BaseFrameModel | None = Field(
        None,
        description="where the actuator stands in the cameras' world; without it (and without "
        "base_points_px) the cameras are taken to be in the base frame already",
    )
    base_points_px: BasePointsModel | None = Field(
        None, description="the base frame from pixels clicked on a rest frame of both views"
    )
    roi_px: RoiModel | None = Field(None, description="where the actuator moves in each view")
    replicate: bool = Field(
        False,
        description="post videos and metadata equal to an existing experiment's as another "
        "experiment all the same; without it such an upload answers 200 with the existing one "
        "(duplicate_of): the same bytes again are not an independent trial",
    )
    track_import: TrackImportModel | None = Field(
        None,
        description="with a track upload (tip positions a lab already has; required then, "
        "{} for a t_s,x_mm,y_mm,z_mm CSV): how to read it; cameras are not needed",
    )

    @field_validator("label")
    @classmethod
    def _printable(cls, value: str) -> str:
        return "".join(c for c in value if c.isprintable())

    @model_validator(mode="after")
    def _one_calibration(self) -> ExperimentMetadata:
        if self.cameras is not None and self.calibration_id is not None:
            raise ValueError("give either cameras or calibration_id")
        if self.cameras is None and self.calibration_id is None and self.track_import is None:
            raise ValueError("give either cameras or calibration_id")
        if self.base_frame is not None and self.base_points_px is not None:
            raise ValueError("give base_frame or base_points_px, not both")
        return self


# -- a run's params (POST /experiments/{id}/runs) ---------------------------------------------

#: what each stage's params hold from the upload itself: a run may not replace it (another
#: actuator or other cameras are another experiment, whose upload is checked as a whole)
UPLOAD_FIXED = {
    "ingest": ("side_size", "iso_size"),
    "track": ("side_size", "iso_size", "rest_tip_px_side", "rest_tip_px_iso"),
    "triangulate": ("cameras", "actuator", "base_points_px"),
    "fit": ("voltage_v",),
    "reconstruct": ("actuator",),
    "export": ("actuator", "cameras"),
}


class _StageOverrides(Strict):
    """A stage's params a run may change, each bounded like the metadata field it mirrors."""

    stage: ClassVar[str] = ""

    @model_validator(mode="before")
    @classmethod
    def _not_the_uploads(cls, data: Any) -> Any:
        fixed = UPLOAD_FIXED.get(cls.stage, ())
        taken = sorted(k for k in data if k in fixed) if isinstance(data, Mapping) else []
        if taken:
            one = len(taken) == 1
            raise ValueError(
                f"{', '.join(taken)} {'is' if one else 'are'} the upload's (from its metadata): "
                f"a run may not change {'it' if one else 'them'}; post another experiment instead"
            )
        return data


class IngestOverrides(_StageOverrides):
    stage: ClassVar[str] = "ingest"


class TrackOverrides(_StageOverrides):
    stage: ClassVar[str] = "track"
    method: Literal["marker", "markerless"] = Field("marker", description="tracking.method")
    hsv_low: Hsv = Field((0, 120, 80), description="tracking.marker.hsv_low")
    hsv_high: Hsv = Field((10, 255, 255), description="tracking.marker.hsv_high")
    initial_tip_px_side: Pixel | None = Field(None, description="tracking.initial_tip_px.side")
    initial_tip_px_iso: Pixel | None = Field(None, description="tracking.initial_tip_px.iso")
    interpolate_max_gap: int = Field(0, ge=0, le=30, description="frames")
    roi_px_side: Box | None = Field(None, description="roi_px.side")
    roi_px_iso: Box | None = Field(None, description="roi_px.iso")


class TriangulateOverrides(_StageOverrides):
    stage: ClassVar[str] = "triangulate"
    method: Literal["marker", "markerless"] = Field("marker", description="tracking.method")
    iso_offset_s: Offset | None = Field(None, description="iso_offset_s, s")
    refine: bool = Field(True, description="refine the cameras from the run itself")
    max_rms_px: Finite | None = Field(None, gt=0, le=10_000, description="reprojection gate, px")
    max_lost_fraction: Finite = Field(0.1, ge=0, le=1, description="lost frames gate")
    max_rest_fraction: Finite = Field(0.25, gt=0, le=100, description="rest tip gate")


class FitOverrides(_StageOverrides):
    stage: ClassVar[str] = "fit"
    degree: int = Field(5, ge=1, le=9, description="the polynomial's degree")
    anchored: bool = Field(False, description="constant term fixed at 0")
    robust: bool = Field(False, description="soft-L1 loss")
    onset_s: Seconds | None = Field(None, description="onset_s, s")
    window_s: Finite | None = Field(None, gt=0, le=MAX_TIME_S, description="the window T, s")


class ReconstructOverrides(_StageOverrides):
    stage: ClassVar[str] = "reconstruct"
    model: Literal["fixed-length", "fixed-radii"] = Field("fixed-length", description="model")
    links: int = Field(60, ge=1, le=10_000, description="N")
    torsion_factor: Torsion = Field(0.0, description="k of φ = kγ")


class ExportOverrides(_StageOverrides):
    stage: ClassVar[str] = "export"
    links: int | None = Field(None, ge=1, le=10_000, description="mesh stations")
    thickness_scale: Finite = Field(1.0, gt=0, le=100, description="thickness factor")
    min_thickness_mm: Finite = Field(0.0, ge=0, le=100, description="thickest floor, mm")
    time_s: Finite | None = Field(None, description="which frame, s")
    record_images: bool = Field(True, description="camera images in record.mcap")
    jpeg_quality: int = Field(80, ge=1, le=100, description="record.mcap's JPEG quality")


class RunParams(Strict):
    """``params`` of a run: per stage, what to change."""

    ingest: IngestOverrides | None = None
    track: TrackOverrides | None = None
    triangulate: TriangulateOverrides | None = None
    fit: FitOverrides | None = None
    reconstruct: ReconstructOverrides | None = None
    export: ExportOverrides | None = None


def check_run_params(params: Mapping[str, Any]) -> None:
    """Refuse a run's params by the metadata's rules: each within the bounds of the metadata
    field it mirrors, none replacing what the upload fixed (:data:`UPLOAD_FIXED`); ValueError
    naming each (``params.reconstruct.torsion_factor: …``)."""
    try:
        RunParams.model_validate(params)
    except ValidationError as e:
        raise ValueError(validation_message(e, "params")) from None


#: problems one refusal lists (a document of ten thousand unknown fields is refused for them
#: all, by the first of them)
MAX_PROBLEMS = 10


def validation_message(error: ValidationError, root: str = "") -> str:
    """One line naming each bad field: ``actuator.width_mm: Input should be greater than 0``
    (under ``root``, if given: ``params.fit.degree: …``)."""
    parts = []
    errors = error.errors()
    for item in errors[:MAX_PROBLEMS]:
        where = ".".join([*([root] if root else []), *(str(p) for p in item["loc"])]) or "metadata"
        message = item["msg"].removeprefix("Value error, ")
        parts.append(f"{where}: {message}")
    if len(errors) > MAX_PROBLEMS:
        parts.append(f"and {len(errors) - MAX_PROBLEMS} more problem(s)")
    return "; ".join(parts)


def parse_metadata(raw: str | bytes) -> ExperimentMetadata:
    """Validate metadata (docs/rig-and-metadata.md) from JSON text; ValueError naming the fields."""
    text = raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else raw
    check_nesting(text, "the document")
    try:
        return ExperimentMetadata.model_validate_json(raw)
    except ValidationError as e:
        raise ValueError(validation_message(e)) from None


def another_world(fields: str) -> str:
    """The likeliest cause of cameras without the clamp in front of them, when no base frame
    moved them; ``fields`` says what would have."""
    return (
        f"cameras in a world of their own (anipose's is camera 1's frame) need {fields} to say "
        "where the actuator stands in it"
    )


def cameras_in_base_frame(
    metadata: ExperimentMetadata,
    cameras: Mapping[str, Any],
    calibration_base_frame: Mapping[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """A run's cameras moved into the base frame, and the base frame that moved them.

    The base frame is the metadata's ``base_points_px`` (triangulated with ``cameras``) or
    ``base_frame``, else the calibration's ``base_frame``, else none: the cameras are in the
    base frame already (docs/rig-and-metadata.md). Then the clamp, the base frame's origin, must be
    in front of
    both cameras (:func:`check_in_front`), at a distance that says they are in millimetres
    (:func:`pipeline.camera.check_distances`).

    Parameters
    ----------
    metadata : ExperimentMetadata
    cameras : mapping
        the ``cameras`` object (docs/rig-and-metadata.md), in the cameras' world: the metadata's or
        its
        calibration's.
    calibration_base_frame : mapping, optional
        The calibration's ``base_frame`` (``{"R", "t_mm"}``), which the metadata's own
        overrides.

    Returns
    -------
    cameras : dict
        the ``cameras`` (docs/rig-and-metadata.md) in the base frame (only R and t differ from the
        input's); the
        input itself when no base frame applies.
    placement : dict or None
        ``{"source": "base_points_px" | "base_frame" | "calibration", "R", "t_mm"}``: which
        base frame was applied, for the record; None when none was.

    Raises
    ------
    ValueError
        Naming the field: a clicked point that cannot be (``base_points_px.iso.tip: …``,
        :func:`pipeline.rig.base_frame_from_points`), or a base frame that puts the clamp
        behind a camera (``base_frame: …``, ``calibration_id: …``); cameras without a base
        frame with the clamp behind them (``cameras.side: …``).
    """
    world = cameras_from_metadata(cameras)
    if metadata.base_points_px is not None:
        source, field = "base_points_px", "base_points_px"
        clicks = metadata.base_points_px.model_dump()
        frame = base_frame_from_points(
            world, clicks, rest_tip_mm(metadata.actuator.actuator()), up=clicks["up"]
        )
    elif metadata.base_frame is not None:
        source, field = "base_frame", "base_frame"
        frame = BaseFrame.from_dict(metadata.base_frame.model_dump())
    elif calibration_base_frame is not None:
        source, field = "calibration", "calibration_id"
        frame = BaseFrame.from_dict(calibration_base_frame)
    else:
        try:
            check_in_front(world)
        except CalibrationError as e:
            raise ValueError(f"{e}; {another_world('base_frame or base_points_px')}") from None
        try:
            check_distances(world)
        except CalibrationError as e:
            raise ValueError(str(e)) from None
        return dict(cameras), None
    placed = frame.place(world)
    try:
        check_in_front(placed)
        check_distances(placed)
    except CalibrationError as e:
        raise ValueError(f"{field}: placed by it, {e}") from None
    moved = {
        name: {**cameras[name], "R": placed[name].R.tolist(), "t": placed[name].t.tolist()}
        for name in ("side", "iso")
    }
    return moved, {"source": source, **frame.to_dict()}


#: two metadata documents the JSON Schema shows as examples (the tests validate both): a marker
#: run with its cameras, and a markerless run on a calibration of the service, its base frame
#: clicked on a rest frame
EXAMPLES: tuple[dict[str, Any], ...] = (
    {
        "label": "17mm run 3",
        "actuator": {
            "outer_diameter_mm": 17.0,
            "inner_radius_mm": 1.5,
            "coils": 3,
            "width_mm": 1.0,
            "thickness_mm": 0.17,
            "handedness": "left",
        },
        "voltage_v": 1.5,
        "onset_s": None,
        "cameras": {
            "side": {
                "K": [[900, 0, 320], [0, 900, 240], [0, 0, 1]],
                "dist": [0, 0, 0, 0, 0],
                "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
                "t": [0, 0, 150],
                "image_size": [640, 480],
            },
            "iso": {
                "K": [[900, 0, 320], [0, 900, 240], [0, 0, 1]],
                "dist": [-0.05, 0, 0, 0, 0],
                "R": [
                    [0.707106781, 0.707106781, 0.0],
                    [0.405579788, -0.405579788, -0.819152044],
                    [-0.579227965, 0.579227965, -0.573576436],
                ],
                "t": [0, 0, 150],
                "image_size": [640, 480],
                "offset_s": 0.0,
            },
        },
        "tracking": {
            "method": "marker",
            "marker": {"hsv_low": [0, 120, 80], "hsv_high": [10, 255, 255]},
        },
        "reconstruct": {"model": "fixed-length", "links": 60, "torsion_factor": 0.0},
    },
    {
        "label": "10.5mm markerless, rig B",
        "actuator": {"outer_diameter_mm": 10.5, "width_mm": 0.8},
        "voltage_v": 1.0,
        "calibration_id": "3f2c9d4e-8a1b-4c6d-9e0f-1a2b3c4d5e6f",
        "iso_offset_s": 0.04,
        "tracking": {
            "method": "markerless",
            "initial_tip_px": {"side": [402.5, 251.0], "iso": [377.0, 268.5]},
        },
        "base_points_px": {
            "side": {"clamp": [320.0, 250.0], "tip": [402.5, 251.0]},
            "iso": {"clamp": [318.0, 262.0], "tip": [377.0, 268.5]},
            "up": "side",
        },
        "roi_px": {"side": [200, 120, 520, 400], "iso": [180, 110, 500, 420]},
    },
)


def json_schema() -> dict[str, Any]:
    """The metadata as a JSON Schema (draft 2020-12), with :data:`EXAMPLES`.

    It says each field's type, range and meaning; the rules across fields (``cameras`` or
    ``calibration_id``, a rotation's orthonormality, a spiral that does not overlap itself)
    are the service's, which answers 422 naming the field.
    """
    schema = ExperimentMetadata.model_json_schema()
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        **schema,
        "examples": [dict(example) for example in EXAMPLES],
    }


def stage_defaults(metadata: ExperimentMetadata, cameras: dict[str, Any]) -> dict[str, dict]:
    """Each stage's params as the metadata sets them (a run's overrides go on top).

    ``cameras`` are the docs/rig-and-metadata.md cameras, from the metadata or from its
    calibration, in the
    base frame (:func:`cameras_in_base_frame`).
    """
    actuator = metadata.actuator.model_dump()
    tracking = metadata.tracking
    initial = tracking.initial_tip_px
    # a calibration knows the cameras, not when this run's iso video started
    iso_offset = (
        cameras["iso"].get("offset_s") if metadata.cameras is not None else metadata.iso_offset_s
    )
    if iso_offset is None and metadata.recording is not None:
        # a recording's frame times are all on its one clock (services.media.recording)
        iso_offset = 0.0
    roi = metadata.roi_px
    # where the tip rests in each view: the marker tracker's first search (None when the
    # camera has it behind itself)
    placed = cameras_from_metadata(cameras)
    rest = {
        name: [float(px[0]), float(px[1])] if np.isfinite(px).all() else None
        for name, px in rest_tip_px(metadata.actuator.actuator(), placed).items()
    }
    # the strip just behind the resting tip: markerless tracking reads its colour there
    body = {
        name: px.tolist() if np.isfinite(px).all() else None
        for name, px in rest_body_px(metadata.actuator.actuator(), placed).items()
    }
    return {
        "ingest": {
            "side_size": list(cameras["side"]["image_size"]),
            "iso_size": list(cameras["iso"]["image_size"]),
        },
        "track": {
            "method": tracking.method,
            "hsv_low": list(tracking.marker.hsv_low),
            "hsv_high": list(tracking.marker.hsv_high),
            "initial_tip_px_side": list(initial.side) if initial else None,
            "initial_tip_px_iso": list(initial.iso) if initial else None,
            "interpolate_max_gap": tracking.interpolate_max_gap,
            "side_size": list(cameras["side"]["image_size"]),
            "iso_size": list(cameras["iso"]["image_size"]),
            "roi_px_side": list(roi.side) if roi and roi.side else None,
            "roi_px_iso": list(roi.iso) if roi and roi.iso else None,
            "rest_tip_px_side": rest["side"],
            "rest_tip_px_iso": rest["iso"],
            "rest_body_px_side": body["side"],
            "rest_body_px_iso": body["iso"],
        },
        "triangulate": {
            "cameras": cameras,
            "actuator": actuator,
            "method": tracking.method,
            "iso_offset_s": None if iso_offset is None else float(iso_offset),
            # the clicked clamp pins the refinement's placement (pixels are the same in any
            # world frame, so the clicks hold for the cameras moved into the base frame)
            "base_points_px": (
                None
                if metadata.base_points_px is None
                else metadata.base_points_px.model_dump(mode="json")
            ),
        },
        "fit": {"voltage_v": metadata.voltage_v, "onset_s": metadata.onset_s},
        "reconstruct": {"actuator": actuator, **metadata.reconstruct.model_dump()},
        "export": {"actuator": actuator, "cameras": cameras},
    }
