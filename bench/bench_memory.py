"""How much memory an idle ``helixlab serve`` holds, and how much more a large upload takes.

    .venv/bin/python bench/bench_memory.py [--upload-mib 500] [--settle-s 3]

Measured in one run, on a real ``helixlab serve`` (API and its embedded worker, the default
SQLite database and queue in a scratch data folder) on a free loopback port:

1. Idle RSS: once ``/api/v1/health`` answers 200 and the process has settled, the resident set
   of the server and its children, read from ``/proc/<pid>/status`` (``VmRSS``). Target
   (issue 14): ≤ 150 MB.
2. Upload peak: the largest resident set, sampled every 10 ms, while one ``POST
   /api/v1/experiments`` streams a ``--upload-mib`` file (500 MiB of zeros; the metadata is
   refused only once the whole body is read, so every byte crosses the upload path), against
   the idle figure just before it. Target: ≤ idle + 20 MB (the body streams to disk, it is not
   held).

Then which of the heavy packages (numpy, scipy, matplotlib, cv2, trimesh, mcap, huey,
SQLAlchemy) building the served application imports, so a miss names what holds the memory.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

HELIXLAB = Path(sys.executable).with_name("helixlab")
MB = 1_000_000
MIB = 1 << 20
IDLE_TARGET_MB = 150
UPLOAD_TARGET_MB = 20
BOUNDARY = "helixlab-bench-memory"
#: the heavy imports issue 14 names, and what pulls them in
HEAVY = ("numpy", "scipy", "matplotlib", "cv2", "trimesh", "mcap", "huey", "sqlalchemy")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_bytes(pid: int) -> int:
    """The resident set of ``pid`` and of every process below it, bytes."""
    total = 0
    for member in [pid, *descendants(pid)]:
        try:
            status = Path(f"/proc/{member}/status").read_text()
        except FileNotFoundError:  # it ended between the listing and the read
            continue
        for line in status.splitlines():
            if line.startswith("VmRSS:"):
                total += int(line.split()[1]) * 1024
    return total


def descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = (task / "children").read_text().split()
            except FileNotFoundError:
                continue
            for child in map(int, children):
                found.append(child)
                todo.append(child)
    return found


def multipart(size: int, chunk: int = MIB) -> Iterator[bytes]:
    """A ``side`` file of ``size`` zero bytes and a ``metadata`` the service refuses."""
    yield (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="metadata"\r\n\r\n{{}}\r\n'
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="side"; filename="side.mp4"'
        "\r\nContent-Type: video/mp4\r\n\r\n"
    ).encode()
    zeros = bytes(chunk)
    for start in range(0, size, chunk):
        yield zeros[: min(chunk, size - start)]
    yield f"\r\n--{BOUNDARY}--\r\n".encode()


def serve(data_dir: Path, port: int) -> tuple[subprocess.Popen, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DATABASE_URL", "REDIS_URL")}
    server = subprocess.Popen(
        [str(HELIXLAB), "serve", "--port", str(port), "--data-dir", str(data_dir)],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert server.stdout is not None
    lines = [server.stdout.readline(), server.stdout.readline()]
    token = lines[1].split(": ", 1)[1].strip() if lines[1].startswith("write token") else ""
    return server, token


def wait_healthy(url: str, server: subprocess.Popen, timeout_s: float = 120.0) -> float:
    start = time.perf_counter()
    while time.perf_counter() - start < timeout_s:
        if server.poll() is not None:
            raise SystemExit(f"helixlab serve exited with {server.returncode}")
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=2).status_code == 200:
                return time.perf_counter() - start
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise SystemExit(f"{url}/api/v1/health did not answer 200 in {timeout_s} s")


def upload_peak(url: str, token: str, pid: int, size: int) -> tuple[int, int, float]:
    """The largest resident set while the upload streams; the answer's status; seconds."""
    peak = rss_bytes(pid)
    done = threading.Event()

    def sample() -> None:
        nonlocal peak
        while not done.is_set():
            peak = max(peak, rss_bytes(pid))
            time.sleep(0.01)

    sampler = threading.Thread(target=sample)
    sampler.start()
    start = time.perf_counter()
    try:
        response = httpx.post(
            f"{url}/api/v1/experiments",
            content=multipart(size),
            headers={
                "Authorization": f"Bearer {token}",
                "Content-Type": f"multipart/form-data; boundary={BOUNDARY}",
            },
            timeout=600,
        )
    finally:
        seconds = time.perf_counter() - start
        time.sleep(0.2)  # what the answer's last steps take
        done.set()
        sampler.join()
    return max(peak, rss_bytes(pid)), response.status_code, seconds


def imported(data_dir: Path) -> list[str]:
    """The heavy packages that building the served application imports (``api.main``, as
    ``helixlab serve`` builds it), in a process of its own."""
    code = (
        "import sys, api.main, services.settings; "
        "api.main.create(services.settings.Settings()); "
        f"print(' '.join(n for n in {HEAVY!r} if n in sys.modules))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("DATABASE_URL", "REDIS_URL")}
    env |= {"HELIXLAB_DATA_DIR": str(data_dir), "HELIXLAB_EMBEDDED_WORKER": "1"}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True
    )
    return done.stdout.split()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--upload-mib", type=int, default=500)
    parser.add_argument("--settle-s", type=float, default=3.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="helixlab-bench-memory-") as scratch:
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        server, token = serve(Path(scratch) / "data", port)
        try:
            ready_s = wait_healthy(url, server)
            time.sleep(args.settle_s)  # the worker's threads started, the first sweep done
            idle = rss_bytes(server.pid)
            peak, status, seconds = upload_peak(url, token, server.pid, args.upload_mib * MIB)
        finally:
            server.terminate()
            server.wait(timeout=30)
        heavy = imported(Path(scratch) / "data")
    ok = "ok" if idle <= IDLE_TARGET_MB * MB else "MISSED"
    print(
        f"idle RSS of helixlab serve with its embedded worker: {idle / MB:.1f} MB "
        f"(target <= {IDLE_TARGET_MB} MB: {ok}; ratio {idle / (IDLE_TARGET_MB * MB):.2f}); "
        f"/health answered after {ready_s:.1f} s"
    )
    grew = peak - idle
    ok = "ok" if grew <= UPLOAD_TARGET_MB * MB else "MISSED"
    print(
        f"peak RSS during a {args.upload_mib} MiB upload: {peak / MB:.1f} MB, idle + "
        f"{grew / MB:.1f} MB (target <= idle + {UPLOAD_TARGET_MB} MB: {ok}); answered "
        f"{status} after {seconds:.1f} s ({args.upload_mib * MIB / MB / seconds:.0f} MB/s)"
    )
    print(f"heavy packages the served application imports: {json.dumps(heavy)}")


if __name__ == "__main__":
    main()
