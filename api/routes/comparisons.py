"""Comparisons across runs: the groups by diameter and voltage, as JSON, CSV or a figure."""

from __future__ import annotations

import csv
import io
from typing import Annotated

from fastapi import APIRouter, Path, Query
from fastapi.responses import Response

from api.deps import ReadToken, ServicesDep, SessionDep
from api.downloads import drawn_file, file_route
from api.params import FIGURE_WIDTH, V1, FigureWidth, Finite, Format, IncludeFailed
from api.schemas import READ_ONE, ComparisonsOut, json_bytes
from services import experiments as ex
from services.figures import comparison_figure_bytes

router = APIRouter(prefix=V1)

Diameters = Annotated[list[Finite], Query(description="repeat for each diameter, mm; absent: all")]
Voltages = Annotated[list[Finite], Query(description="repeat for each voltage, V; absent: all")]


@file_route(
    router,
    "/comparisons",
    tags=["models"],
    responses={
        200: {"model": ComparisonsOut, "content": {"application/json": {}, "text/csv": {}}},
        **READ_ONE,
    },
)
def get_comparisons(
    session: SessionDep,
    services: ServicesDep,
    _token: ReadToken,
    outer_diameter_mm: Diameters = [],  # noqa: B006 (FastAPI's idiom)
    voltage_v: Voltages = [],  # noqa: B006
    format: Format = "json",
    include_failed: IncludeFailed = False,
) -> Response:
    """One group per (diameter, voltage): n, and the mean, sd and 95 % interval of final
    displacement, height, rotation, t90 and fit RMSE, those normalised by the diameter, mean
    coefficients over runs of one degree; per diameter its voltage response; the runs left
    out with their reasons."""

    def make() -> bytes:
        found = ex.comparisons(session, outer_diameter_mm, include_failed, voltage_v)
        if format == "csv":
            out = io.StringIO()
            csv.writer(out).writerows(ex.comparison_csv_rows(found))
            return out.getvalue().encode("utf-8")
        return json_bytes(found)

    asked = ("comparisons", tuple(outer_diameter_mm), tuple(voltage_v), include_failed, format)
    body = ex.per_version(session, asked, make)
    if format == "csv":
        return drawn_file(services, body, "comparisons.csv")
    return Response(body, media_type="application/json")


@file_route(
    router,
    "/comparisons/figure.{fmt}",
    tags=["models"],
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "image/svg+xml": {}}}, **READ_ONE},
)
def get_comparison_figure(
    session: SessionDep,
    services: ServicesDep,
    _token: ReadToken,
    fmt: Annotated[str, Path(pattern="^(png|svg)$", description="png or svg")],
    outer_diameter_mm: Diameters = [],  # noqa: B006 (FastAPI's idiom)
    voltage_v: Voltages = [],  # noqa: B006
    include_failed: IncludeFailed = False,
    width: FigureWidth = FIGURE_WIDTH,
) -> Response:
    """The groups side by side: tip displacement against time (diameters by colour, voltages
    by line style), final displacement against voltage with 95 % intervals, the final shapes;
    the runs left out named under them."""
    data = comparison_figure_bytes(
        session, outer_diameter_mm, fmt, include_failed, width, voltage_v
    )
    return drawn_file(services, data, f"comparisons-{width}.{fmt}", inline=True)
