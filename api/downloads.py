"""Result files as HTTP downloads (SPEC §6): streamed from the blob store, ``HEAD`` like
``GET``, the content digest as ``ETag`` (``If-None-Match`` → 304), ``Range`` → 206 (416 when
it asks for nothing the file has), and a file name that says which run it is."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from fastapi import APIRouter
from sqlalchemy.orm import Session
from starlette.datastructures import Headers
from starlette.responses import (
    FileResponse,
    JSONResponse,
    MalformedRangeHeader,
    RangeNotSatisfiable,
    Response,
)
from starlette.types import Receive, Scope, Send

from pipeline.stages import media_type
from services import experiments as ex
from services.context import Services

#: the headers every result answer says its run and its bytes' digest in (docs/rest.md)
RUN_HEADER, STAGE_HEADER, DIGEST_HEADER = "Helixlab-Run", "Helixlab-Stage", "Helixlab-Digest"
Endpoint = TypeVar("Endpoint", bound=Callable[..., Any])

#: what a URL naming its run (``?run=``) answers never changes: a cache keeps it for a year
IMMUTABLE = "private, max-age=31536000, immutable"
#: without ``?run=`` the answer follows the newest run: a cache asks again every time (a
#: 304 when the digest is unchanged)
REVALIDATE = "private, no-cache"
#: the headers a 304 repeats from the 200 it stands for (RFC 9110 §15.4.5), and ours
NOT_MODIFIED_HEADERS = (
    "etag",
    "cache-control",
    "helixlab-run",
    "helixlab-stage",
    "helixlab-digest",
)


def _matches(if_none_match: str, etag: str) -> bool:
    """Whether ``If-None-Match`` names ``etag`` (weakly compared, as RFC 9110 §13.1.2 asks)."""
    tags = (t.strip() for t in if_none_match.split(","))
    return any(t == "*" or t.removeprefix("W/") == etag for t in tags)


class Download(FileResponse):
    """A stored file, named ``filename`` for the client, its ETag the sha256 ``digest``.

    Parameters
    ----------
    path : Path
        The file (a blob, so it never changes while it exists).
    digest : str
        The sha256 of its bytes, hex.
    media_type : str
        Its ``Content-Type``.
    filename : str
        What ``Content-Disposition`` names it.
    immutable : bool
        Whether the URL names the run (``IMMUTABLE``) or follows the newest (``REVALIDATE``).
    headers : Mapping[str, str]
        More headers (the run, stage and digest of docs/rest.md).
    inline : bool
        ``inline`` rather than ``attachment``: a document or figure a browser shows.
    """

    def __init__(
        self,
        path: Path,
        digest: str,
        media_type: str,
        filename: str,
        *,
        immutable: bool,
        headers: Mapping[str, str],
        inline: bool = False,
    ) -> None:
        super().__init__(
            path,
            media_type=media_type,
            filename=filename,
            content_disposition_type="inline" if inline else "attachment",
            headers={
                **headers,
                "ETag": f'"{digest}"',
                "Cache-Control": IMMUTABLE if immutable else REVALIDATE,
            },
            # now, in the request's thread: a file gone since its row was read fails here
            stat_result=os.stat(path),
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Headers(scope=scope)
        if_none_match = request.get("if-none-match")
        if if_none_match is not None and _matches(if_none_match, self.headers["etag"]):
            # If-None-Match is evaluated before Range (RFC 9110 §13.2.2)
            kept = {k: v for k, v in self.headers.items() if k in NOT_MODIFIED_HEADERS}
            await Response(status_code=304, headers=kept)(scope, receive, send)
            return
        refused = self._refused_range(request)
        if refused is not None:
            await refused(scope, receive, send)
            return
        await super().__call__(scope, receive, send)

    def _refused_range(self, request: Headers) -> Response | None:
        """The JSON answer to a ``Range`` that cannot be served, before Starlette's plain
        text one: 416 when it asks for nothing the file has, 400 when it is malformed."""
        http_range, if_range = request.get("range"), request.get("if-range")
        if http_range is None or (if_range is not None and not self._should_use_range(if_range)):
            return None  # the whole file, 200
        size = self.stat_result.st_size
        try:
            self._parse_range_header(http_range, size)
        except MalformedRangeHeader as e:
            return JSONResponse({"detail": f"Range: {e.content}"}, status_code=400)
        except RangeNotSatisfiable:
            return JSONResponse(
                {"detail": f"Range {http_range!r} asks for none of the file's {size} bytes"},
                status_code=416,
                headers={"Content-Range": f"bytes */{size}"},
            )
        return None


def file_route(router: APIRouter, path: str, **kwargs: Any) -> Callable[[Endpoint], Endpoint]:
    """``router.get`` for a route that answers with a file, and the same endpoint for
    ``HEAD`` (FastAPI routes only the methods it is given); the OpenAPI document lists GET,
    which implies HEAD."""

    def register(endpoint: Endpoint) -> Endpoint:
        router.get(path, **kwargs)(endpoint)
        router.add_api_route(path, endpoint, methods=["HEAD"], include_in_schema=False, **kwargs)
        return endpoint

    return register


def result_file(
    session: Session,
    experiment_id: str,
    found: ex.Result,
    name: str,
    run: str | None,
    *,
    inline: bool = False,
) -> Download:
    """A result as a file named after its run, as ``helixlab get`` names it
    (``17mm-1.5V-LABEL-final.stl``); an older run's (``?run=``) names that run too. Only a
    URL that names its run answers the same bytes for ever: it alone is cached as immutable."""
    prefix = ex.download_prefix(session, experiment_id, found.job_id, run)
    return Download(
        found.path,
        found.digest,
        found.media_type,
        f"{prefix}-{name}",
        immutable=run is not None,
        headers={RUN_HEADER: found.job_id, STAGE_HEADER: found.stage, DIGEST_HEADER: found.digest},
        inline=inline,
    )


def drawn_file(services: Services, data: bytes, filename: str, *, inline: bool = False) -> Download:
    """Bytes drawn for this request from many runs (a comparison) as a download like the
    others: kept in the variant cache by their own digest, revalidated (the next run changes
    them)."""
    key = ex.variant_key("drawn", digest=hashlib.sha256(data).hexdigest())
    made = services.variants.get_or_make(key, lambda: {filename: data})[filename]
    return Download(
        services.variants.path(made),
        made.digest,
        media_type(filename),
        filename,
        immutable=False,
        headers={DIGEST_HEADER: made.digest},
        inline=inline,
    )
