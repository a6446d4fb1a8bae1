"""The web page: ``/``, the API docs ``/docs`` (Swagger UI) and ``/redoc``, and their static
files under ``/static/``, none of them API operations.

The pages need no token (the web page asks for one and sends it with each API call; in
``/docs`` it goes in *Authorize*); the files are read only from ``api/static/``. The 3D
library and the docs' bundles under ``static/vendor/`` are build output (``tools/web/build.py``,
which every wheel and sdist runs); while they are missing, each page says how to build them
instead of serving a page that cannot start. Nothing is loaded from another host: the API
docs work offline too.
"""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, Response

from services.errors import NotFound

STATIC = Path(__file__).resolve().parents[1] / "static"
VENDOR_MANIFEST = STATIC / "vendor" / "manifest.json"

# explicit, so a module script never depends on the host's /etc/mime.types (browsers refuse a
# module served as text/plain)
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".mjs": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
    ".txt": "text/plain; charset=utf-8",
}

BUILD_HINT = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>helixlab: web page not built</title></head>
<body style="font-family: sans-serif; max-width: 40rem; margin: 3rem auto; line-height: 1.5">
<h1>helixlab's web page is not built yet</h1>
<p>The page's 3D viewer (three.js) and the API docs (Swagger UI, Redoc) are copied from
the npm registry's packages into <code>api/static/vendor/</code> by a build step, and that
has not run here{reason}.</p>
<p>From the repository's root, either set up as usual (it builds the page):</p>
<pre>python3 tasks.py run</pre>
<p>or build only the page:</p>
<pre>npm ci --prefix tools/web
python3 tools/web/build.py</pre>
<p>then reload. The REST API works without it: <a href="/openapi.json">/openapi.json</a>.</p>
</body></html>
"""

router = APIRouter(include_in_schema=False)


def vendor_missing() -> str | None:
    """Why the vendored files (3D library, docs' bundles) cannot be served, or None when every
    file the manifest lists is there."""
    try:
        manifest = json.loads(VENDOR_MANIFEST.read_text())
        files = manifest["files"]
    except FileNotFoundError:
        return "no vendor/manifest.json"
    except (ValueError, KeyError, TypeError):
        return "vendor/manifest.json is unreadable"
    absent = [name for name in files if not (VENDOR_MANIFEST.parent / name).is_file()]
    return f"missing {', '.join(absent)}" if absent else None


def _build_hint() -> Response | None:
    """The 503 page that says how to build the vendor folder, or None when it is whole."""
    reason = vendor_missing()
    if reason is None:
        return None
    return HTMLResponse(BUILD_HINT.format(reason=f" ({reason})"), status_code=503)


@router.get("/")
def index() -> Response:
    """The single-page app, or how to build it."""
    return _build_hint() or FileResponse(STATIC / "index.html", media_type=MEDIA_TYPES[".html"])


VENDOR = "/static/vendor"
FAVICON = "/static/favicon.svg"
# the docs' pages may load nothing from another host: Redoc's sidebar shows an image from
# its CDN (no option turns it off; blocked, it hides itself), and neither page needs a font
# or a script from elsewhere. Inline scripts and styles are the pages' own (FastAPI's HTML),
# blob: Redoc's search worker.
DOCS_POLICY = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; worker-src 'self' blob:; connect-src 'self'; "
    "font-src 'self' data:"
)


def _docs_page(page: HTMLResponse) -> Response:
    page.headers["Content-Security-Policy"] = DOCS_POLICY
    return page


@router.get("/docs")
def swagger_ui(request: Request) -> Response:
    """Swagger UI on the API's OpenAPI document, from the service's own files."""
    return _build_hint() or _docs_page(
        get_swagger_ui_html(
            openapi_url=request.app.openapi_url,
            title=f"{request.app.title}: API",
            swagger_js_url=f"{VENDOR}/swagger-ui-dist/swagger-ui-bundle.js",
            swagger_css_url=f"{VENDOR}/swagger-ui-dist/swagger-ui.css",
            swagger_favicon_url=FAVICON,
            # no badge that sends the document to validator.swagger.io; the token pasted in
            # Authorize is kept in no storage (the web page keeps its own per tab)
            swagger_ui_parameters={"validatorUrl": None, "persistAuthorization": False},
        )
    )


@router.get("/redoc")
def redoc(request: Request) -> Response:
    """Redoc on the API's OpenAPI document, from the service's own files (no web fonts)."""
    return _build_hint() or _docs_page(
        get_redoc_html(
            openapi_url=request.app.openapi_url,
            title=f"{request.app.title}: API",
            redoc_js_url=f"{VENDOR}/redoc/bundles/redoc.standalone.js",
            redoc_favicon_url=FAVICON,
            with_google_fonts=False,
        )
    )


@router.get("/static/{path:path}")
def static_file(path: str) -> Response:
    """A file of ``api/static/``; anything else (outside it included) is a JSON 404."""
    root = STATIC.resolve()
    try:
        target = (root / path).resolve()
        found = target.is_relative_to(root) and target.is_file()
    except (ValueError, OSError):  # a NUL byte, a name too long: no such file either way
        found = False
    if not found:
        raise NotFound(f"no static file {path!r}")
    media_type = MEDIA_TYPES.get(target.suffix.lower(), "application/octet-stream")
    # the page is small and changes with the service: revalidate instead of caching stale code
    return FileResponse(target, media_type=media_type, headers={"Cache-Control": "no-cache"})
