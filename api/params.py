"""What the routes take: the path and query parameters more than one resource shares, and the
page of a paged list."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path, Query, Request
from fastapi.responses import Response
from pydantic import Field

# the prefix's one home is api.schemas (its links carry it); the routes take it from here
from api.schemas import V1 as V1
from services.experiments import MAX_PAGE

Finite = Annotated[float, Field(allow_inf_nan=False)]
ExperimentId = Annotated[str, Path(description="the experiment's id (from POST /experiments)")]
JobId = Annotated[str, Path(description="the job's id (from a post, its Location header)")]
Format = Annotated[str, Query(pattern="^(json|csv)$", description="json, or csv for a table")]
Run = Annotated[
    str | None,
    Query(
        max_length=36,
        description="the run (a job id of GET .../runs) whose result to serve; default: the "
        "newest succeeded run",
    ),
]
#: the width of the figures a run stores; another is drawn on request
FIGURE_WIDTH = "double"
FigureWidth = Annotated[
    str,
    Query(
        pattern="^(single|double)$",
        description="a journal's single column (3.5 in) or double column (7.16 in), at 300 dpi",
    ),
]
#: docs/rig-and-metadata.md: runs whose track failed the quality gates enter the science only when
#: asked for
IncludeFailed = Annotated[
    bool,
    Query(
        description="use the runs whose track failed the quality gates too; without it they "
        "are left out and listed under excluded"
    ),
]
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE, description="most items on a page")]
Cursor = Annotated[
    str | None,
    Query(
        max_length=500,
        description="where the page starts: the cursor of the Link header's next page (opaque)",
    ),
]


def paged(request: Request, body: bytes, next_cursor: str | None) -> Response:
    """``body`` (JSON) with the next page's URL in a ``Link: <…>; rel="next"`` header."""
    headers = {}
    if next_cursor is not None:
        url = request.url.include_query_params(cursor=next_cursor)
        headers["Link"] = f'<{url.path}?{url.query}>; rel="next"'
    return Response(body, media_type="application/json", headers=headers)
