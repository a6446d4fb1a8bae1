"""The Foxglove layout that opens a run's ``record.mcap`` with the README's panels."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from api.deps import ReadToken
from api.params import V1

#: in the repository too, for Foxglove's *Import layout…* without a running service
LAYOUT = Path(__file__).resolve().parents[1] / "static" / "foxglove" / "layout.json"

router = APIRouter(prefix=V1, tags=["experiments"])


@router.get(
    "/foxglove/layout.json",
    response_class=FileResponse,
    responses={
        200: {
            "description": "a Foxglove layout: a 3D panel of /helix and /tip in the base frame, "
            "an Image panel per camera with its annotations, and a Plot of /fit (measured "
            "and fitted tip); import it in Foxglove, then open a record.mcap",
            "content": {"application/json": {}},
        }
    },
)
def foxglove_layout(_token: ReadToken) -> FileResponse:
    """The Foxglove layout for record.mcap."""
    return FileResponse(
        LAYOUT,
        media_type="application/json",
        filename="helixlab-foxglove-layout.json",
        content_disposition_type="attachment",
    )
