"""The calibration routes: ``calibration_id`` (docs/rig-and-metadata.md), ``/calibrations``."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Request, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from api.deps import ReadToken, ServicesDep, SessionDep, WriteToken
from api.schemas import multipart_body
from services import calibrations as cal
from services.db import session_scope
from services.metadata import CamerasModel
from services.models import Calibration
from services.uploads import read_multipart

V1 = "/api/v1"

router = APIRouter(prefix=V1, tags=["calibrations"])


class AniposeImport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    anipose_toml: str = Field(
        max_length=1_000_000,
        description="an aniposelib calibration.toml, translations in mm, its world frame the "
        "base frame",
    )
    side: str = Field("cam_0", max_length=200, description="the side camera's table or name")
    iso: str = Field("cam_1", max_length=200, description="the iso camera's table or name")


class CalibrationOut(BaseModel):
    calibration_id: str = Field(description="for the metadata's calibration_id (docs/rest.md)")
    source: Literal["checkerboard", "anipose"] = Field(
        description="made from checkerboard images, or imported from an anipose file"
    )
    rms_px: dict[str, float] | None = Field(
        description="RMS reprojection error of the side and iso cameras and of the stereo "
        "fit, px; null when imported"
    )
    cameras: CamerasModel = Field(description="the cameras object (docs/rig-and-metadata.md)")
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
        report=calibration.report,
        created_at=created,
        links={"self": f"{V1}/calibrations/{calibration.id}"},
    ).model_dump(mode="json")


_MULTIPART = multipart_body(
    ["board", "images"],
    {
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
    """Calibrate both cameras from checkerboard image pairs (multipart ``board``, ``images``)."""
    upload = await read_multipart(
        request,
        services.blobs,
        file_fields={"images"},
        json_fields={"board"},
        max_file_bytes=services.settings.max_upload_bytes,
        max_json_bytes=services.settings.max_metadata_bytes,
    )

    def create() -> dict[str, Any]:
        with session_scope(services.sessions) as session:
            calibration = cal.create_calibration(
                session, services.blobs, upload.fields["board"], upload.files["images"]
            )
            return calibration_out(calibration)

    out = await run_in_threadpool(create)
    response.headers["Location"] = out["links"]["self"]
    return out


@router.post("/calibrations/anipose", status_code=201, response_model=CalibrationOut)
def post_anipose(
    body: AniposeImport, response: Response, services: ServicesDep, _token: WriteToken
) -> dict[str, Any]:
    """Import the side and iso cameras of an anipose ``calibration.toml``."""
    with session_scope(services.sessions) as session:
        out = calibration_out(cal.import_anipose(session, body.anipose_toml, body.side, body.iso))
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
