"""The calibration routes: ``calibration_id`` (docs/rig-and-metadata.md), ``/calibrations``."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Request, Response
from pydantic import BaseModel, ConfigDict, Field, model_validator
from starlette.concurrency import run_in_threadpool

from api.deps import ReadToken, ServicesDep, SessionDep, WriteToken
from api.params import V1
from api.schemas import multipart_body
from services import calibrations as cal
from services.metadata import BaseFrameModel, CamerasModel
from services.storage.db import session_scope
from services.storage.models import Calibration
from services.storage.uploads import read_multipart

router = APIRouter(prefix=V1, tags=["calibrations"])


BASE_FRAME = (
    "where the actuator stands in the calibration's world (docs/rig-and-metadata.md): "
    "X_world = R·X_base + t_mm; runs on the calibration inherit it unless their metadata "
    "gives base_frame or base_points_px; without it a checkerboard's world is the base "
    "frame, and the runs on an anipose file give base_frame or base_points_px unless its "
    "world is the base frame"
)
#: why a calibration takes no clicked points (services.calibrations' docstring)
NO_POINTS = (
    "base_points_px: give it in the experiment's metadata, with the run's videos; a "
    "calibration has no frame of the actuator at rest to click on (it takes base_frame)"
)


class AniposeImport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    anipose_toml: str = Field(
        max_length=1_000_000,
        description="an aniposelib calibration.toml, translations in mm, in its own world "
        "(anipose's is the first camera's frame)",
    )
    side: str = Field("cam_0", max_length=200, description="the side camera's table or name")
    iso: str = Field("cam_1", max_length=200, description="the iso camera's table or name")
    base_frame: BaseFrameModel | None = Field(None, description=BASE_FRAME)

    @model_validator(mode="before")
    @classmethod
    def _no_points(cls, data: Any) -> Any:
        if isinstance(data, dict) and "base_points_px" in data:
            raise ValueError(NO_POINTS)
        return data


class CalibrationOut(BaseModel):
    calibration_id: str = Field(description="for the metadata's calibration_id (docs/rest.md)")
    source: Literal["checkerboard", "anipose"] = Field(
        description="made from checkerboard images, or imported from an anipose file"
    )
    rms_px: dict[str, float] | None = Field(
        description="RMS reprojection error of the side and iso cameras and of the stereo "
        "fit, px; null when imported"
    )
    cameras: CamerasModel = Field(
        description="the cameras object (docs/rig-and-metadata.md), in the calibration's own world"
    )
    base_frame: BaseFrameModel | None = Field(description=BASE_FRAME)
    report: dict[str, Any] = Field(
        description="how it was made: per-image RMS, pairs used, boards not found, the board, "
        "the image names in pair order; or what was imported"
    )
    created_at: datetime = Field(description="RFC 3339, UTC")
    links: dict[str, str] = Field(description="name → path")


def calibration_out(calibration: Calibration) -> dict[str, Any]:
    created = calibration.created_at
    # SQLite hands back naive datetimes for what was stored as UTC
    created = created.replace(tzinfo=UTC) if created.tzinfo is None else created
    return CalibrationOut(
        calibration_id=calibration.id,
        source=calibration.report["source"],
        rms_px=calibration.report.get("rms_px"),
        cameras=calibration.cameras,
        base_frame=calibration.base_frame,
        report=calibration.report,
        created_at=created,
        links={"self": f"{V1}/calibrations/{calibration.id}"},
    ).model_dump(mode="json")


_MULTIPART = multipart_body(
    ["board", "images"],
    {
        "base_frame": {
            "type": "string",
            "description": "JSON, optional: {R: 3×3, t_mm: [x, y, z]}, " + BASE_FRAME,
        },
        "board": {
            "type": "string",
            "description": "JSON: "
            + ", ".join(
                f"{name} ({field.description})" for name, field in cal.Board.model_fields.items()
            ),
        },
        "images": {
            "type": "string",
            "format": "binary",
            "description": "a ZIP of side/ and iso/ folders of PNG or JPEG checkerboard "
            "images, paired by sorted name",
        },
    },
)


@router.post(
    "/calibrations", status_code=201, response_model=CalibrationOut, openapi_extra=_MULTIPART
)
async def post_calibration(
    request: Request, response: Response, services: ServicesDep, _token: WriteToken
) -> dict[str, Any]:
    """Calibrate both cameras from checkerboard image pairs (multipart ``board``, ``images``,
    optional ``base_frame``)."""
    upload = await read_multipart(
        request,
        services.blobs,
        file_fields={"images"},
        json_fields={"board", "base_frame"},
        max_file_bytes=services.settings.max_upload_bytes,
        max_json_bytes=services.settings.max_metadata_bytes,
        optional_fields={"base_frame"},
    )

    def create() -> dict[str, Any]:
        with session_scope(services.sessions) as session:
            calibration = cal.create_calibration(
                session,
                services.blobs,
                upload.fields["board"],
                upload.files["images"],
                upload.fields.get("base_frame"),
            )
            return calibration_out(calibration)

    out = await run_in_threadpool(create)
    response.headers["Location"] = out["links"]["self"]
    return out


@router.post("/calibrations/anipose", status_code=201, response_model=CalibrationOut)
def post_anipose(
    body: AniposeImport, response: Response, services: ServicesDep, _token: WriteToken
) -> dict[str, Any]:
    """Import the side and iso cameras of an anipose ``calibration.toml``, and where the
    actuator stands among them (``base_frame``)."""
    base_frame = None if body.base_frame is None else body.base_frame.model_dump()
    with session_scope(services.sessions) as session:
        calibration = cal.import_anipose(
            session, body.anipose_toml, body.side, body.iso, base_frame
        )
        out = calibration_out(calibration)
    response.headers["Location"] = out["links"]["self"]
    return out


@router.get("/calibrations/{calibration_id}", response_model=CalibrationOut)
def get_calibration(
    calibration_id: Annotated[str, Path(description="the calibration's id")],
    session: SessionDep,
    _token: ReadToken,
) -> dict:
    """A calibration: its cameras (docs/rig-and-metadata.md) and how it was made."""
    return calibration_out(cal.get_calibration(session, calibration_id))
