"""The service itself: whether it is ready, and the upload metadata's JSON Schema."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from api.deps import ServicesDep
from api.params import V1
from api.schemas import HealthOut
from services.health import readiness
from services.metadata import json_schema as metadata_json_schema

METADATA_SCHEMA_TYPE = "application/schema+json"

router = APIRouter(prefix=V1)


@router.get(
    "/health", tags=["service"], responses={200: {"model": HealthOut}, 503: {"model": HealthOut}}
)
def health(services: ServicesDep) -> JSONResponse:
    """Liveness and readiness: the database, the queue and the blob store."""
    checks = readiness(services)
    ready = all(v == "ok" for v in checks.values())
    return JSONResponse(
        {"status": "ok" if ready else "degraded", **checks}, status_code=200 if ready else 503
    )


@router.get(
    "/schemas/metadata.json",
    tags=["service"],
    response_class=Response,
    responses={200: {"content": {METADATA_SCHEMA_TYPE: {"schema": {"type": "object"}}}}},
)
def get_metadata_schema() -> Response:
    """The upload's ``metadata`` as a JSON Schema (draft 2020-12) with two examples; no token
    needed (like ``/openapi.json``), so an editor can fetch it by its URL."""
    return JSONResponse(metadata_json_schema(), media_type=METADATA_SCHEMA_TYPE)
