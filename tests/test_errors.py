"""The one error family (``services.errors``) and its one rendering (``api.errors.answer``)."""

import subprocess
import sys
from pathlib import Path

import anyio
import httpx
import pytest
from fastapi import FastAPI

from api.errors import install
from api.schemas import ERROR_DESCRIPTIONS
from services import errors

ROOT = Path(__file__).resolve().parents[1]
KINDS = [
    kind
    for kind in vars(errors).values()
    if isinstance(kind, type) and issubclass(kind, errors.ServiceError)
]


def test_every_kind_answers_with_a_status_the_api_documents():
    assert len(KINDS) >= 12
    for kind in KINDS:
        assert kind.status in ERROR_DESCRIPTIONS, kind.__name__
        assert kind("x").status == kind.status


def test_the_store_full_is_a_store_error_with_its_own_status():
    full = errors.BlobStoreFull("blob store is full (No space left on device)")
    assert isinstance(full, errors.BlobStoreError)
    assert (full.status, errors.BlobStoreError("read-only").status) == (507, 503)
    assert str(full) == full.detail


@pytest.fixture(scope="module")
def client():
    app = FastAPI()
    install(app)

    @app.get("/refuse/{kind}")
    def refuse(kind: str, detail: str = "no such thing") -> None:
        raise getattr(errors, kind)(detail)

    @app.get("/busy")
    def busy() -> None:
        raise errors.TooManyRequests("too many requests", headers={"Retry-After": "3"})

    @app.get("/status/{status}")
    def with_status(status: int) -> None:
        raise errors.ServiceError("decided where raised", status)

    def get(path: str, **params: str) -> httpx.Response:
        async def asking() -> httpx.Response:
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
                return await c.get(path, params=params)

        return anyio.run(asking)

    return get


@pytest.mark.parametrize("kind", [k.__name__ for k in KINDS])
def test_one_handler_answers_each_kind_with_its_status_and_detail(client, kind):
    response = client(f"/refuse/{kind}")
    assert response.status_code == getattr(errors, kind).status
    assert response.json() == {"detail": "no such thing"}


def test_the_detail_is_escaped_and_the_headers_are_sent(client):
    response = client("/refuse/Invalid", detail="name '\u202egpm.exe'")
    assert response.json() == {"detail": "name '\\u202egpm.exe'"}
    busy = client("/busy")
    assert (busy.status_code, busy.headers["retry-after"]) == (429, "3")
    assert client("/status/415").status_code == 415


def test_what_the_framework_raises_is_answered_the_same_way(client):
    unknown = client("/no/such/route")
    assert (unknown.status_code, unknown.json()) == (404, {"detail": "Not Found"})
    invalid = client("/status/many")
    assert invalid.status_code == 422
    assert invalid.json()["detail"].startswith("path.status: ")


def test_the_served_application_holds_none_of_the_heavy_libraries(tmp_path):
    """Building the application ``helixlab serve`` runs, with its embedded worker, imports
    neither OpenCV, SciPy, Matplotlib, trimesh nor the MCAP libraries: a job or a drawing
    request imports them when it first needs them (issue 14: an idle API under 150 MB)."""
    code = (
        "import sys, api.main, services.settings; "
        "api.main.create(services.settings.Settings()); "
        "print(sorted(m for m in ('cv2', 'scipy', 'matplotlib', 'trimesh', 'mcap', "
        "'google.protobuf') if m in sys.modules))"
    )
    env = {
        "PATH": "/usr/bin:/bin",
        "PYTHONPATH": str(ROOT),
        "HELIXLAB_DATA_DIR": str(tmp_path),
        "HELIXLAB_EMBEDDED_WORKER": "1",
    }
    result = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout
