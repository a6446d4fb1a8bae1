"""The experiment metadata of SPEC §5, validated field by field, and the stage params it sets.

The same models serve the command line and the REST API (where they document every field in
``/openapi.json``); a bad field is refused with its path, e.g. ``actuator.width_mm``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.actuator import Actuator, GeometryError
from pipeline.calibration import cameras_from_metadata
from pipeline.camera import CalibrationError, Camera

Finite = Annotated[float, Field(allow_inf_nan=False)]
Channel = Annotated[int, Field(ge=0, le=255)]
Hsv = tuple[Channel, Channel, Channel]
# a frame's width or height: 16 bits, as JPEG and the video containers store them
Side = Annotated[int, Field(gt=0, le=65_535)]
Pixel = tuple[Finite, Finite]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ActuatorModel(Strict):
    outer_diameter_mm: Finite = Field(gt=0, description="outer diameter of the cut spiral, mm")
    width_mm: Finite = Field(gt=0, description="strip width in the spiral's plane, mm")
    inner_radius_mm: Finite = Field(1.5, gt=0, description="backbone radius at the clamp, r1")
    coils: Finite = Field(3.0, gt=0, description="spiral turns at rest, l")
    thickness_mm: Finite = Field(0.17, gt=0, description="strip thickness, mm")
    handedness: Literal["left", "right"] = "left"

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
        tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite]
    ] = Field(description="intrinsics, px")
    dist: tuple[Finite, Finite, Finite, Finite, Finite] = Field(
        description="distortion [k1, k2, p1, p2, k3]"
    )
    R: tuple[
        tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite], tuple[Finite, Finite, Finite]
    ] = Field(description="rotation world → camera")
    t: tuple[Finite, Finite, Finite] = Field(description="translation world → camera, mm")
    image_size: tuple[Side, Side] = Field(description="[width, height], px")
    offset_s: Finite | None = Field(
        None, description="when this camera's first frame happened on the side camera's clock"
    )


class CamerasModel(Strict):
    side: CameraModel
    iso: CameraModel

    @model_validator(mode="after")
    def _valid(self) -> CamerasModel:
        try:
            check_in_front(cameras_from_metadata(self.model_dump()))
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
    hsv_low: Hsv = (0, 120, 80)
    hsv_high: Hsv = (10, 255, 255)


class InitialTipModel(Strict):
    side: Pixel
    iso: Pixel


class TrackingModel(Strict):
    method: Literal["marker", "markerless"] = "marker"
    marker: MarkerModel = MarkerModel()
    initial_tip_px: InitialTipModel | None = None
    interpolate_max_gap: int = Field(0, ge=0, le=30, description="frames; 0 leaves gaps lost")

    @model_validator(mode="after")
    def _start(self) -> TrackingModel:
        if self.method == "markerless" and self.initial_tip_px is None:
            raise ValueError("markerless tracking needs initial_tip_px for side and iso")
        return self


class ReconstructModel(Strict):
    model: Literal["fixed-length", "fixed-radii"] = "fixed-length"
    links: int = Field(60, ge=1, le=10_000)
    torsion_factor: Finite = 0.0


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


class ExperimentMetadata(Strict):
    """The ``metadata`` part of an upload (SPEC §5)."""

    label: str = Field("", max_length=500)
    actuator: ActuatorModel
    voltage_v: Finite = Field(gt=0, le=100, description="the step voltage, V")
    onset_s: Finite | None = Field(None, ge=0, description="time of the voltage step, s")
    cameras: CamerasModel | None = None
    calibration_id: str | None = Field(None, max_length=36)
    iso_offset_s: Finite | None = Field(
        None,
        description="with calibration_id: when the iso video's first frame happened on the "
        "side video's clock; estimated from the motion when null (with cameras, their "
        "iso.offset_s says it)",
    )
    tracking: TrackingModel = TrackingModel()
    reconstruct: ReconstructModel = ReconstructModel()
    recording: RecordingModel | None = Field(
        None,
        description="with a recording upload (one MCAP file instead of the side and iso "
        "videos; required then, refused with videos): the cameras' image topics",
    )

    @field_validator("label")
    @classmethod
    def _printable(cls, value: str) -> str:
        return "".join(c for c in value if c.isprintable())

    @model_validator(mode="after")
    def _one_calibration(self) -> ExperimentMetadata:
        if (self.cameras is None) == (self.calibration_id is None):
            raise ValueError("give either cameras or calibration_id")
        return self


def validation_message(error: ValidationError) -> str:
    """One line naming each bad field: ``actuator.width_mm: Input should be greater than 0``."""
    parts = []
    for item in error.errors():
        where = ".".join(str(p) for p in item["loc"]) or "metadata"
        message = item["msg"].removeprefix("Value error, ")
        parts.append(f"{where}: {message}")
    return "; ".join(parts)


def parse_metadata(raw: str | bytes) -> ExperimentMetadata:
    """Validate SPEC §5 metadata from JSON text; ValueError with the fields' paths."""
    try:
        return ExperimentMetadata.model_validate_json(raw)
    except ValidationError as e:
        raise ValueError(validation_message(e)) from None


def stage_defaults(metadata: ExperimentMetadata, cameras: dict[str, Any]) -> dict[str, dict]:
    """Each stage's params as the metadata sets them (a run's overrides go on top).

    ``cameras`` are the SPEC §5 cameras, from the metadata or from its calibration.
    """
    actuator = metadata.actuator.model_dump()
    tracking = metadata.tracking
    initial = tracking.initial_tip_px
    # a calibration knows the cameras, not when this run's iso video started
    iso_offset = (
        cameras["iso"].get("offset_s") if metadata.cameras is not None else metadata.iso_offset_s
    )
    if iso_offset is None and metadata.recording is not None:
        iso_offset = 0.0  # a recording's frame times are all on its one clock (services.recording)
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
        },
        "triangulate": {
            "cameras": cameras,
            "actuator": actuator,
            "method": tracking.method,
            "iso_offset_s": None if iso_offset is None else float(iso_offset),
        },
        "fit": {"voltage_v": metadata.voltage_v, "onset_s": metadata.onset_s},
        "reconstruct": {"actuator": actuator, **metadata.reconstruct.model_dump()},
        "export": {"actuator": actuator, "cameras": cameras},
    }
