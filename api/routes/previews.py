"""A video's first frame, for clicking the base points before an upload."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from api.deps import ServicesDep, WriteToken
from api.params import V1
from api.schemas import PREVIEW_UPLOAD, errors
from services.media.previews import first_frame_png

router = APIRouter(prefix=V1)


@router.post(
    "/previews",
    tags=["experiments"],
    response_class=Response,
    responses={
        200: {
            "content": {"image/png": {}},
            "description": "The video's first frame as the pipeline decodes it, at the "
            "video's own size (u = column, v = row: the pixels (docs/rig-and-metadata.md))",
        },
        **errors(400, 401, 403, 413, 415, 422, 429, 503, 507),
    },
    openapi_extra=PREVIEW_UPLOAD,
)
async def post_preview(request: Request, services: ServicesDep, _token: WriteToken) -> Response:
    """A video's first frame (multipart ``video``) as PNG, as the pipeline decodes it."""
    data = await first_frame_png(request, services.settings.max_upload_bytes, services.limits)
    return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})
