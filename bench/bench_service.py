"""The service on the embedded default: a large upload, one job end to end, reads under load.

    .venv/bin/python bench/bench_service.py

One ``helixlab serve`` (API and its embedded worker in one process) on a free loopback port
with a temporary data folder, as the end-to-end tests start it (``tests.service.serve``);
everything below runs against it in order, and it is stopped and the folder removed at the end.

1. Upload. A multipart ``POST /api/v1/experiments`` whose ``side`` part is a 500 MB file of
   random bytes, streamed from disk by httpx (the ``iso`` part and the metadata are a real
   synthetic run's). The service streams it into the blob store, hashing and fsyncing, then
   refuses it at the probe (not a video: 415): the upload is what is timed, request sent to
   response read, against ``cp`` of the same file in the same run (best of 2 and of 3). The
   ratio is upload / cp; cp + fsync is printed beside it, as the store fsyncs and cp does not.
   The API process's peak RSS during the upload: VmHWM of ``/proc/<pid>/status``, reset
   before it through ``clear_refs``, and VmRSS polled every 50 ms. Target (issue 4): < 200 MB.
2. One job. A 10 s, 30 fps, 640×480 dual-camera run (``helixlab synth``, 17 mm, 1.5 V,
   marker, noise 2), three seeds so that nothing is a cache hit: from sending the POST to
   ``GET /api/v1/jobs/{id}`` (polled every 0.2 s) saying succeeded, against decoding its two
   videos with ``services.media.video.read_frames`` in this process (best of 3). Ratio job / decode,
   target ≤ 2; each stage's ``duration_s`` from ``/provenance``.
3. Reads under load. The seed-0 run posted again with other labels until the database holds
   100 experiments (the blobs are stored once and every stage is a cache hit, so the jobs are
   quick); then 32 threads, each with its own httpx client, make 20 requests each of
   ``GET /models?outer_diameter_mm=17`` and of ``GET /comparisons``: requests/s and p50/p99
   latency, against ``GET /health`` under the same load in the same run (ratio of
   throughputs). Two rounds; the better one of each route is printed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

# tests/ is not an installed package: the servers are started as the end-to-end tests do
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import load

from services.media.video import read_frames
from tests.service import API, Server, serve, synth

UPLOAD_BYTES = 500 * 1000**2
CHUNK_BYTES = 4 * 1024**2
UPLOADS, COPIES = 2, 3
POLL_S = 0.05
JOB_SEEDS = (0, 1, 2)
EXPERIMENTS = 100
POSTING_BUDGET_S = 300.0
ROUTES = (
    ("GET /health", "/health", {}),
    ("GET /models?outer_diameter_mm=17", "/models", {"outer_diameter_mm": 17}),
    ("GET /comparisons", "/comparisons", {}),
)


def mb(kib: int) -> float:
    return kib * 1024 / 1e6


def status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def reset_peak(pid: int) -> bool:
    """Reset the process's VmHWM to its current RSS (Linux ``clear_refs`` 5)."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
    except OSError:
        return False
    return True


class RssPoller(threading.Thread):
    """The largest VmRSS of a process seen every ``POLL_S`` until stopped."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.peak_kib = pid, status_kib(pid, "VmRSS")
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(POLL_S):
            self.peak_kib = max(self.peak_kib, status_kib(self.pid, "VmRSS"))

    def stop(self) -> int:
        self.done.set()
        self.join()
        return self.peak_kib


def random_file(path: Path, size: int) -> Path:
    with path.open("wb") as f:
        left = size
        while left:
            chunk = os.urandom(min(CHUNK_BYTES, left))
            f.write(chunk)
            left -= len(chunk)
    return path


def post(server: Server, side: Path, iso: Path, metadata: str) -> httpx.Response:
    # file objects: httpx streams the body from them in 64 KiB chunks
    return server.post_experiment(side.parent, side=side, iso=iso, metadata=metadata)


def copy_seconds(source: Path, target: Path, *, fsync: bool) -> float:
    start = time.perf_counter()
    subprocess.run(["cp", str(source), str(target)], check=True)
    if fsync:
        with target.open("rb") as f:
            os.fsync(f.fileno())
    seconds = time.perf_counter() - start
    target.unlink()
    return seconds


def upload(server: Server, scratch: Path, run: Path) -> None:
    pid = server.process.pid
    big = random_file(scratch / "random.bin", UPLOAD_BYTES)
    try:
        idle_kib = status_kib(pid, "VmRSS")
        uploaded, hwm_kib, polled_kib, answers = float("inf"), 0, 0, set()
        copied = synced = float("inf")
        hwm_reset = True
        for attempt in range(max(UPLOADS, COPIES)):
            if attempt < COPIES:
                copied = min(copied, copy_seconds(big, scratch / "copy.bin", fsync=False))
                synced = min(synced, copy_seconds(big, scratch / "copy.bin", fsync=True))
            if attempt < UPLOADS:
                hwm_reset &= reset_peak(pid)
                poller = RssPoller(pid)
                poller.start()
                start = time.perf_counter()
                response = post(server, big, run / "iso.mp4", (run / "metadata.json").read_text())
                uploaded = min(uploaded, time.perf_counter() - start)
                polled_kib = max(polled_kib, poller.stop())
                hwm_kib = max(hwm_kib, status_kib(pid, "VmHWM"))
                answers.add(f"{response.status_code} {response.json().get('detail')}")
    finally:
        big.unlink()
    print(
        f"1. upload of a {UPLOAD_BYTES / 1e6:.0f} MB file as the side part of POST "
        f"{API}/experiments over loopback, best of {UPLOADS}; it is refused after the upload, "
        f"as it should be: {'; '.join(sorted(answers))}"
    )
    print(
        f"  upload {uploaded:6.2f} s ({UPLOAD_BYTES / 1e6 / uploaded:5.0f} MB/s); "
        f"cp of the same file {copied:6.2f} s (baseline, same run, best of {COPIES}); "
        f"cp + fsync {synced:6.2f} s"
    )
    print(
        f"  ratio upload / cp {uploaded / copied:5.1f}; upload / (cp + fsync) "
        f"{uploaded / synced:5.1f}"
    )
    peak = f"VmHWM {mb(hwm_kib):6.1f} MB" if hwm_reset else "VmHWM not resettable here"
    print(
        f"  API process (pid {pid}) RSS: {mb(idle_kib):6.1f} MB idle before; peak during the "
        f"upload {peak}, polled VmRSS max {mb(polled_kib):6.1f} MB  (target < 200 MB)"
    )


def decode_seconds(run: Path) -> float:
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for name in ("side.mp4", "iso.mp4"):
            for _ in read_frames(run / name):
                pass
        best = min(best, time.perf_counter() - start)
    return best


def one_job(server: Server, runs: list[Path]) -> None:
    print(
        "2. end-to-end job of a 10 s, 30 fps, 640x480 dual-camera run (17 mm, 1.5 V, marker): "
        "POST sent to GET /jobs/{id} saying succeeded (polled every 0.2 s), against decoding "
        "its two videos alone in this process (best of 3); one run per seed, none a cache hit"
    )
    for seed, run in zip(JOB_SEEDS, runs, strict=True):
        decode = decode_seconds(run)
        start = time.perf_counter()
        response = post(
            server, run / "side.mp4", run / "iso.mp4", (run / "metadata.json").read_text()
        )
        posted = time.perf_counter() - start
        job = server.wait(response.json()["job_id"], timeout=600, poll_s=0.2)
        seconds = time.perf_counter() - start
        provenance = server.client.get(
            f"/experiments/{response.json()['experiment_id']}/provenance"
        )
        stages = ", ".join(
            f"{p['stage']} {p['duration_s']:.3f} s" + (" (cache hit)" if p["cache_hit"] else "")
            for p in provenance.json()
        )
        print(
            f"  seed {seed}: job {job['status']} in {seconds:5.2f} s (the POST itself "
            f"{posted:4.2f} s); decode alone {decode:5.2f} s (baseline); "
            f"ratio {seconds / decode:4.1f}  (target <= 2)"
        )
        print(f"    stages: {stages}")


def fill(server: Server, run: Path, have: int) -> int:
    """Post ``run`` with new labels until ``EXPERIMENTS`` exist or the budget is spent."""
    metadata = json.loads((run / "metadata.json").read_text())
    start = time.monotonic()
    jobs = []
    while have + len(jobs) < EXPERIMENTS and time.monotonic() - start < POSTING_BUDGET_S:
        metadata["label"] = f"bench copy {len(jobs)}"
        response = post(server, run / "side.mp4", run / "iso.mp4", json.dumps(metadata))
        jobs.append(response.json()["job_id"])
    statuses = [server.wait(job_id, timeout=600, poll_s=0.2)["status"] for job_id in jobs]
    seconds = time.monotonic() - start
    failed = len(statuses) - statuses.count("succeeded")
    print(
        f"  posted the seed-0 run {len(jobs)} more times with other labels and waited for the "
        f"jobs: {seconds:5.1f} s ({seconds / max(len(jobs), 1):4.2f} s each), {failed} failed"
    )
    return have + len(jobs)


def under_load(server: Server, run: Path, have: int) -> None:
    print(
        f"3. reads under load with {EXPERIMENTS} experiments in the database: {load.CLIENTS} "
        f"concurrent clients (threads, one httpx client each), {load.REQUESTS_EACH} requests "
        "each"
    )
    fill(server, run, have)
    listed = len(server.client.get("/experiments", params={"limit": 500}).json())
    comparisons = server.client.get("/comparisons").json()["comparisons"]
    body = len(server.client.get("/models", params={"outer_diameter_mm": 17}).content)
    runs = ", ".join(
        f"{c['outer_diameter_mm']:g} mm {c['voltage_v']:g} V: {c['n']} runs" for c in comparisons
    )
    print(
        f"  the database holds {listed} experiments; /comparisons reports {runs}; "
        f"/models?outer_diameter_mm=17 is {body / 1e3:.0f} kB"
    )
    load.under_load(server.url, server.token, ROUTES)


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="helixlab-bench-") as scratch:
        scratch = Path(scratch)
        runs = [
            synth(
                scratch / f"run-{seed}",
                17.0,
                1.5,
                *("--duration-s", "10", "--fps", "30", "--size", "640x480"),
                *("--noise", "2", "--seed", str(seed)),
            )
            for seed in JOB_SEEDS
        ]
        data = scratch / "data"
        data.mkdir()
        # the hammer sends hundreds of requests at once with one token: past the default
        # per-token rate limit, which is not what this measures
        with serve(
            data, HELIXLAB_RATE_LIMIT_PER_S="100000", HELIXLAB_RATE_LIMIT_BURST="100000"
        ) as server:
            print(f"helixlab serve on {server.url}, data folder {data} (SQLite, SQLite queue)")
            upload(server, scratch, runs[0])
            one_job(server, runs)
            under_load(server, runs[0], len(JOB_SEEDS))


if __name__ == "__main__":
    main()
