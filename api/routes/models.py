"""Fitted models: a diameter's parameter sets by voltage, and the prediction at a voltage."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from api.deps import ReadToken, SessionDep
from api.params import V1, Cursor, IncludeFailed, Limit, paged
from api.schemas import READ_ONE, ModelsOut, PredictionOut, errors, json_bytes
from services import experiments as ex

router = APIRouter(prefix=V1)


@router.get(
    "/models", tags=["models"], responses={200: {"model": ModelsOut}, **errors(401, 422, 429)}
)
def get_models(
    request: Request,
    session: SessionDep,
    _token: ReadToken,
    outer_diameter_mm: Annotated[
        float | None,
        Query(gt=0, allow_inf_nan=False, description="the outer diameter, mm; absent: list them"),
    ] = None,
    voltage_v: Annotated[
        float | None, Query(gt=0, allow_inf_nan=False, description="only this voltage, V")
    ] = None,
    include_failed: IncludeFailed = False,
    detail: Annotated[
        str,
        Query(
            pattern="^(compact|full)$",
            description="compact: degree, coefficients, fit RMSE, quality; full: the whole fit",
        ),
    ] = "compact",
    limit: Limit = 100,
    cursor: Cursor = None,
) -> Response:
    """Fitted parameter sets of a diameter, one per experiment (its newest succeeded run's),
    by voltage and paged; without ``outer_diameter_mm``, the diameters."""

    def make() -> tuple[bytes, str | None]:
        body, following = ex.models(
            session, outer_diameter_mm, voltage_v, include_failed, detail, limit, cursor
        )
        return json_bytes(body), following

    asked = ("models", outer_diameter_mm, voltage_v, include_failed, detail, limit, cursor)
    return paged(request, *ex.per_version(session, asked, make))


@router.get(
    "/models/predict", tags=["models"], responses={200: {"model": PredictionOut}, **READ_ONE}
)
def get_prediction(
    session: SessionDep,
    _token: ReadToken,
    outer_diameter_mm: Annotated[
        float,
        Query(
            gt=0,
            allow_inf_nan=False,
            examples=[8.5, 10.5, 17.0],
            description="a diameter with fitted runs, mm",
        ),
    ],
    voltage_v: Annotated[
        float,
        Query(
            gt=0,
            le=100,
            allow_inf_nan=False,
            examples=[1.5],
            description="the voltage to predict, V",
        ),
    ],
    include_failed: IncludeFailed = False,
) -> dict:
    """Predicted tip trajectory and final helix at a voltage, from a diameter's runs
    (docs/model.md)."""
    return ex.predict(session, outer_diameter_mm, voltage_v, include_failed)
