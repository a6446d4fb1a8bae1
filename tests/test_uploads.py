"""Streaming uploads through a real uvicorn server on a loopback port, driven by httpx and raw
sockets; the server is a subprocess, so its memory is measured apart from the client's."""

from __future__ import annotations

import hashlib
import os
import resource
import socket
import subprocess
import sys
import time
import unicodedata
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from hypothesis import given
from hypothesis import strategies as st

from services.errors import ServiceError
from services.storage.blobs import BlobStore
from services.storage.uploads import MAX_FILENAME_CHARS, display_filename, read_multipart

ROOT = Path(__file__).resolve().parents[1]
MIB = 1 << 20
BOUNDARY = "helixlab-test-boundary"


def create_app(store: BlobStore) -> FastAPI:
    """The upload route as the API will have it: one call into ``read_multipart``."""
    app = FastAPI()

    @app.exception_handler(ServiceError)
    async def refused(request: Request, e: ServiceError) -> JSONResponse:
        return JSONResponse({"detail": e.detail}, status_code=e.status)

    @app.post("/upload")
    async def upload(
        request: Request, max_file_bytes: int = 64 * MIB, max_json_bytes: int = 64 * 1024
    ) -> dict:
        received = await read_multipart(
            request,
            store,
            file_fields={"side", "iso"},
            json_fields={"metadata"},
            max_file_bytes=max_file_bytes,
            max_json_bytes=max_json_bytes,
        )
        return {
            "files": {
                name: {
                    "digest": f.blob.digest,
                    "size": f.blob.size,
                    "filename": f.filename,
                    "content_type": f.content_type,
                }
                for name, f in received.files.items()
            },
            "fields": received.fields,
        }

    @app.post("/buffered")
    async def buffered(request: Request) -> int:
        return len(await request.body())

    @app.get("/peak-rss-kib")
    def peak_rss_kib() -> int:
        # VmHWM, the peak since the last reset (ru_maxrss cannot be reset: a peak left from
        # start-up would hide any later growth below it)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    @app.post("/reset-peak-rss")
    def reset_peak_rss() -> None:
        # "5" resets the peak resident set size to the current one (proc(5), clear_refs)
        Path("/proc/self/clear_refs").write_text("5")

    return app


def serve(root: str) -> None:
    """Run the test app on a free loopback port, printed on stdout once bound."""
    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    print(sock.getsockname()[1], flush=True)
    config = uvicorn.Config(create_app(BlobStore(Path(root))), log_level="warning")
    uvicorn.Server(config).run(sockets=[sock])


class Server:
    def __init__(self, root: Path, log: Path) -> None:
        self.root = root
        self.log = log
        self.store = BlobStore(root)
        with log.open("wb") as stderr:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "tests.test_uploads", str(root)],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=stderr,
            )
        self.port = int(self.process.stdout.readline())
        self.url = f"http://127.0.0.1:{self.port}"
        self.client = httpx.Client(base_url=self.url, timeout=30)
        deadline = time.monotonic() + 20
        while True:
            try:
                self.client.get("/peak-rss-kib").raise_for_status()
                break
            except httpx.TransportError:
                if time.monotonic() > deadline or self.process.poll() is not None:
                    raise RuntimeError(f"test server did not start:\n{log.read_text()}") from None
                time.sleep(0.05)

    def close(self) -> None:
        self.client.close()
        self.process.terminate()
        self.process.wait(timeout=10)
        self.process.stdout.close()

    def blobs(self) -> set[str]:
        blobs_dir = self.store.blobs_dir
        return (
            {p.parent.name + p.name for p in blobs_dir.glob("*/*")} if blobs_dir.exists() else set()
        )

    def temporary(self) -> list[Path]:
        return list(self.store.tmp_dir.iterdir()) if self.store.tmp_dir.exists() else []


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("uploads")
    server = Server(base / "blobs", base / "server.log")
    yield server
    server.close()


def part(name: str, content: bytes, filename: str | None = None, ctype: str | None = None) -> bytes:
    disposition = f'form-data; name="{name}"'
    if filename is not None:
        disposition += f'; filename="{filename}"'
    head = f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\n"
    if ctype is not None:
        head += f"Content-Type: {ctype}\r\n"
    return head.encode() + b"\r\n" + content + b"\r\n"


def body(*parts: bytes) -> bytes:
    return b"".join(parts) + f"--{BOUNDARY}--\r\n".encode()


METADATA = b'{"label": "17mm run 3", "voltage_v": 1.5}'
COMPLETE = (
    part("side", b"side video", "side.mp4", "video/mp4"),
    part("iso", b"iso video", "iso.mp4", "video/mp4"),
    part("metadata", METADATA, "metadata.json", "application/json"),
)


def post(server: Server, content: bytes, params: dict | None = None, **headers) -> httpx.Response:
    headers.setdefault("content-type", f"multipart/form-data; boundary={BOUNDARY}")
    return server.client.post("/upload", content=content, params=params, headers=headers)


def test_a_complete_upload(server):
    response = post(server, body(*COMPLETE))
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["fields"] == {"metadata": METADATA.decode()}
    assert result["files"]["side"] == {
        "digest": hashlib.sha256(b"side video").hexdigest(),
        "size": len(b"side video"),
        "filename": "side.mp4",
        "content_type": "video/mp4",
    }
    digest = result["files"]["iso"]["digest"]
    assert server.store.path(digest).read_bytes() == b"iso video"
    assert server.temporary() == []


@pytest.fixture(scope="module")
def video_50mb(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "side.mp4"
    digest = hashlib.sha256()
    with path.open("wb") as f:
        for _ in range(50):
            chunk = os.urandom(MIB)
            digest.update(chunk)
            f.write(chunk)
    return path, digest.hexdigest()


def upload_file(server: Server, path: Path) -> httpx.Response:
    with path.open("rb") as side:
        # httpx reads the file in 64 KiB chunks and sends a Content-Length
        return server.client.post(
            "/upload",
            files={
                "side": ("side.mp4", side, "video/mp4"),
                "iso": ("iso.mp4", b"small iso video", "video/mp4"),
            },
            data={"metadata": METADATA.decode()},
        )


def test_a_50mb_upload_streams_in_flat_memory_and_is_stored_once(server, video_50mb):
    path, digest = video_50mb
    # warm up: the first upload starts the worker thread and imports lazily
    warm = server.client.post(
        "/upload",
        files={"side": ("s", os.urandom(3 * MIB)), "iso": ("i", b"iso")},
        data={"metadata": "{}"},
    )
    assert warm.status_code == 200, warm.text
    server.client.post("/reset-peak-rss")
    before_kib = server.client.get("/peak-rss-kib").json()

    response = upload_file(server, path)

    growth_mib = (server.client.get("/peak-rss-kib").json() - before_kib) / 1024
    assert response.status_code == 200, response.text
    side = response.json()["files"]["side"]
    assert side["digest"] == digest
    assert side["size"] == 50 * MIB
    # holding the upload whole would add 50 MiB (a naive `await request.body()` adds ~95)
    assert growth_mib < 12, f"the server's peak RSS grew by {growth_mib:.1f} MiB"

    blobs = server.blobs()
    again = upload_file(server, path)
    assert again.status_code == 200, again.text
    assert again.json()["files"]["side"]["digest"] == digest
    assert server.blobs() == blobs
    assert server.temporary() == []

    # the control: the same measure sees a route that holds the body whole
    server.client.post("/reset-peak-rss")
    before_kib = server.client.get("/peak-rss-kib").json()
    with path.open("rb") as f:
        assert server.client.post("/buffered", content=f).json() == 50 * MIB
    buffered_mib = (server.client.get("/peak-rss-kib").json() - before_kib) / 1024
    assert buffered_mib > 45, f"holding 50 MiB grew the peak RSS by only {buffered_mib:.1f} MiB"


def test_a_file_over_the_limit_is_413_and_leaves_nothing(server):
    blobs = server.blobs()
    too_big = os.urandom(MIB + MIB // 2)
    response = post(
        server,
        body(part("side", too_big, "side.mp4"), *COMPLETE[1:]),
        params={"max_file_bytes": MIB},
    )
    assert response.status_code == 413
    assert response.json() == {"detail": f"file 'side' is larger than the limit of {MIB} bytes"}
    assert server.temporary() == []
    assert server.blobs() == blobs


def test_a_text_field_over_the_limit_is_413(server):
    response = post(
        server,
        body(*COMPLETE[:2], part("metadata", b"[" + b"0," * 600 + b"0]")),
        params={"max_json_bytes": 1000},
    )
    assert response.status_code == 413
    assert "'metadata'" in response.json()["detail"]
    assert server.temporary() == []


def raw_exchange(server: Server, head: str, content: bytes = b"") -> bytes:
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(head.encode("latin-1") + content)
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
            if b"\r\n\r\n" in answer and answer.endswith(b"}"):
                break
        return answer


def test_an_announced_length_over_the_limits_is_413_before_any_body(server):
    head = (
        "POST /upload HTTP/1.1\r\nHost: test\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {10**12}\r\n\r\n"
    )
    answer = raw_exchange(server, head)
    assert answer.startswith(b"HTTP/1.1 413 ")
    assert b"is larger than the" in answer
    assert server.temporary() == []


def test_a_client_that_disconnects_mid_upload_leaves_no_temporary_file_and_no_blob(server):
    blobs = server.blobs()
    head = (
        "POST /upload HTTP/1.1\r\nHost: test\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {20 * MIB}\r\n\r\n"
    )
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    try:
        sock.sendall(head.encode() + part("side", b"", "side.mp4")[:-2])
        for _ in range(4):
            sock.sendall(os.urandom(MIB))
        # proof the upload was under way: its temporary file holds bytes
        deadline = time.monotonic() + 10
        while not any(p.stat().st_size >= MIB for p in server.temporary()):
            assert time.monotonic() < deadline, "the upload never reached the store"
            time.sleep(0.01)
    finally:
        sock.close()
    deadline = time.monotonic() + 10
    while server.temporary():
        assert time.monotonic() < deadline, "the temporary file was left behind"
        time.sleep(0.01)
    assert server.blobs() == blobs
    assert server.client.get("/peak-rss-kib").status_code == 200
    assert "Traceback" not in server.log.read_text()


@pytest.mark.parametrize(
    ("content", "detail"),
    [
        (b"not a multipart body at all", "malformed multipart body"),
        (body(*COMPLETE)[:-40], "the body ended before the closing multipart boundary"),
        (b"", "the body ended before the closing multipart boundary"),
        (body(*COMPLETE, part("extra", b"x")), "unknown field 'extra'"),
        (body(*COMPLETE, part("iso", b"again", "iso.mp4")), "field 'iso' is given more than once"),
        (
            body(b"--" + BOUNDARY.encode() + b"\r\nContent-Type: text/plain\r\n\r\nx\r\n"),
            "a part has no Content-Disposition: form-data header",
        ),
        (
            body(b"--" + BOUNDARY.encode() + b"\r\nContent-Disposition: form-data\r\n\r\nx\r\n"),
            "a part's Content-Disposition has no field name",
        ),
        (body(*COMPLETE[:2], part("metadata", b"\xff\xfe")), "field 'metadata' is not UTF-8 text"),
    ],
    ids=[
        "garbage",
        "truncated",
        "empty",
        "unknown",
        "duplicated",
        "no-disposition",
        "no-name",
        "not-utf8",
    ],
)
def test_a_malformed_body_is_400(server, content, detail):
    response = post(server, content)
    assert response.status_code == 400, response.text
    assert detail in response.json()["detail"]
    assert server.temporary() == []


def test_a_body_that_is_not_multipart_is_415(server):
    response = server.client.post("/upload", json={"side": "video"})
    assert response.status_code == 415
    assert response.json() == {
        "detail": "expected a multipart/form-data body, not application/json"
    }


def test_a_multipart_type_without_boundary_is_400(server):
    response = post(server, body(*COMPLETE), **{"content-type": "multipart/form-data"})
    assert response.status_code == 400
    assert "boundary" in response.json()["detail"]


def test_a_missing_field_is_422_and_named(server):
    response = post(server, body(COMPLETE[0]))
    assert response.status_code == 422
    assert response.json() == {"detail": "missing field(s): iso, metadata"}


@pytest.mark.parametrize(
    ("sent", "shown"),
    [
        ("../../etc/passwd", "passwd"),
        ("..\\..\\windows\\system.ini", "system.ini"),
        ("side\x00.mp4", "side.mp4"),
        ("\u202egpm.exe", "gpm.exe"),
        ("x" * 1000 + ".mp4", "x" * MAX_FILENAME_CHARS),
        ("caf\u0065\u0301 vidéo.mp4", "café vidéo.mp4"),
        ("..", None),
    ],
    ids=["traversal", "backslashes", "nul", "bidi", "long", "unicode", "dots"],
)
def test_a_client_filename_is_a_display_name_only(server, sent, shown):
    content = body(
        part("side", b"a side video", "PLACEHOLDER"),
        *COMPLETE[1:],
    ).replace(b"PLACEHOLDER", sent.encode("utf-8"))
    response = post(server, content)
    assert response.status_code == 200, response.text
    assert response.json()["files"]["side"]["filename"] == shown
    assert {p.name for p in server.root.iterdir()} <= {"sha256", "tmp"}
    assert server.temporary() == []


@given(st.binary(max_size=400) | st.text(max_size=400).map(lambda s: s.encode("utf-8")))
def test_display_filename_is_always_printable_short_and_flat(raw):
    name = display_filename(raw)
    if name is None:
        return
    assert 0 < len(name) <= MAX_FILENAME_CHARS
    assert name not in (".", "..")
    assert "/" not in name and "\\" not in name
    assert not any(unicodedata.category(c).startswith("C") for c in name)


@pytest.fixture
def tiny_server(tmp_path, tiny_disk):
    """A server whose store is a 1 MiB tmpfs; skipped where this process may not mount."""
    server = Server(tiny_disk / "blobs", tmp_path / "server.log")
    try:
        yield server
    finally:
        server.close()


def test_a_full_or_read_only_store_is_reported_and_loses_nothing(tiny_server):
    earlier = post(tiny_server, body(*COMPLETE))
    assert earlier.status_code == 200, earlier.text
    blobs = tiny_server.blobs()

    response = post(tiny_server, body(part("side", os.urandom(2 * MIB), "side.mp4"), *COMPLETE[1:]))
    assert response.status_code == 507
    assert response.json() == {"detail": "blob store is full (No space left on device)"}
    assert tiny_server.temporary() == []
    assert tiny_server.blobs() == blobs

    subprocess.run(["mount", "-o", "remount,ro", str(tiny_server.root.parent)], check=True)
    response = post(tiny_server, body(part("side", b"new video", "side.mp4"), *COMPLETE[1:]))
    assert response.status_code == 503
    assert response.json() == {"detail": "blob store is read-only (Read-only file system)"}
    for name, f in earlier.json()["files"].items():
        assert tiny_server.store.size(f["digest"]) == f["size"], name


def chunks_of(content: bytes, size: int) -> Iterator[bytes]:
    for start in range(0, len(content), size):
        yield content[start : start + size]


def test_a_chunked_body_without_content_length_is_bounded_too(server):
    video = os.urandom(3 * MIB)
    content = body(part("side", video, "side.mp4"), *COMPLETE[1:])
    response = server.client.post(
        "/upload",
        content=chunks_of(content, 100_000),
        params={"max_file_bytes": 4 * MIB},
        headers={"content-type": f"multipart/form-data; boundary={BOUNDARY}"},
    )
    assert response.status_code == 200, response.text
    assert response.json()["files"]["side"]["digest"] == hashlib.sha256(video).hexdigest()
    response = server.client.post(
        "/upload",
        content=chunks_of(content, 100_000),
        params={"max_file_bytes": 2 * MIB},
        headers={"content-type": f"multipart/form-data; boundary={BOUNDARY}"},
    )
    assert response.status_code == 413
    assert server.temporary() == []


if __name__ == "__main__":
    serve(sys.argv[1])
