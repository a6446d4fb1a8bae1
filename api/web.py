"""The web page: ``/`` and its static files under ``/static/``, none of them API operations.

The page itself needs no token (it asks for one and sends it with each API call); the files
are read only from ``api/static/``. The 3D library under ``static/vendor/`` is build output
(``tools/web/build.py``); while it is missing, ``/`` says how to build it instead of serving a
page that cannot start.
"""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse, Response

from services.experiments import NotFound

STATIC = Path(__file__).resolve().parent / "static"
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
<p>The page's 3D viewer (three.js) is copied from the npm registry's package into
<code>api/static/vendor/</code> by a build step, and that has not run here{reason}.</p>
<p>From the repository's root, either set up as usual (it builds the page):</p>
<pre>python3 tasks.py run</pre>
<p>or build only the page:</p>
<pre>npm ci --prefix tools/web
python3 tools/web/build.py</pre>
<p>then reload. The REST API works without it: <a href="/docs">/docs</a>.</p>
</body></html>
"""

router = APIRouter(include_in_schema=False)


def vendor_missing() -> str | None:
    """Why the vendored 3D library cannot be served, or None when every file it lists is there."""
    try:
        manifest = json.loads(VENDOR_MANIFEST.read_text())
        files = manifest["files"]
    except FileNotFoundError:
        return "no vendor/manifest.json"
    except (ValueError, KeyError, TypeError):
        return "vendor/manifest.json is unreadable"
    absent = [name for name in files if not (VENDOR_MANIFEST.parent / name).is_file()]
    return f"missing {', '.join(absent)}" if absent else None


@router.get("/")
def index() -> Response:
    """The single-page app, or how to build it."""
    reason = vendor_missing()
    if reason is not None:
        return HTMLResponse(BUILD_HINT.format(reason=f" ({reason})"), status_code=503)
    return FileResponse(STATIC / "index.html", media_type=MEDIA_TYPES[".html"])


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
