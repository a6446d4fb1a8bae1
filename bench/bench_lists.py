"""The lists and the science at 1,000 experiments, under 32 concurrent clients (issue 11).

    .venv/bin/python bench/bench_lists.py [--experiments 1000] [--postgres]

One ``helixlab serve`` (API and its embedded worker, SQLite, SQLite queue) on a free loopback
port with a temporary data folder, as the end-to-end tests start it; with ``--postgres``, on a
database of its own made on ``DATABASE_URL``'s server (dropped at the end) instead of SQLite.
The database is filled with imported tip tracks (``POST /experiments`` with ``track``): six
synthetic tracks, one per paper diameter (8.5, 10.5, 17 mm) and voltage (1.0, 1.5 V), each run
once for real and then posted again with other labels until the database holds
``--experiments`` experiments (every stage of those is a cache hit, so the jobs are quick).
Then 32 threads, each with its own httpx client, make 20 requests each of ``GET
/models?outer_diameter_mm=17`` (compact, the first page of 100), ``GET /comparisons`` and ``GET
/experiments`` (the first page of 100), against ``GET /health`` under the same load in the same
run: requests/s, p50/p99 latency and the ratio of throughputs (``bench/load.py``). Target
(issue 11): each ≥ 0.5 × /health's rate. Two rounds; the better one of each route is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

# tests/ is not an installed package: the servers are started as the end-to-end tests do
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from load import under_load

from services.media.files import format_tip_csv
from tests.service import Server, postgres_database, serve
from tests.test_imported_tracks import metadata, track_of

ROUTES = (
    ("GET /health", "/health", {}),
    ("GET /models?outer_diameter_mm=17", "/models", {"outer_diameter_mm": 17}),
    ("GET /comparisons", "/comparisons", {}),
    ("GET /experiments", "/experiments", {}),
)
GROUPS = [(d, v) for d in (8.5, 10.5, 17.0) for v in (1.0, 1.5)]


def post(server: Server, csv: bytes, meta: str) -> str:
    response = server.client.post(
        "/experiments", files={"track": ("track.csv", csv, "text/csv"), "metadata": (None, meta)}
    )
    response.raise_for_status()
    return response.json()["job_id"]


def fill(server: Server, count: int) -> None:
    tracks = {g: format_tip_csv(*track_of(*g)) for g in GROUPS}
    start = time.monotonic()
    first = [post(server, tracks[g], metadata(*g, f"{g[0]:g} mm {g[1]:g} V")) for g in GROUPS]
    for job in first:
        assert server.wait(job, timeout=900)["status"] == "succeeded"
    real = time.monotonic() - start
    start = time.monotonic()
    jobs = []
    for k in range(count - len(GROUPS)):
        g = GROUPS[k % len(GROUPS)]
        jobs.append(post(server, tracks[g], metadata(*g, f"copy {k}")))
    failed = sum(server.wait(j, timeout=900, poll_s=0.05)["status"] != "succeeded" for j in jobs)
    copies = time.monotonic() - start
    print(
        f"  {len(GROUPS)} tracks run for real in {real:5.1f} s; {len(jobs)} copies posted and "
        f"run (cache hits) in {copies:5.1f} s ({copies / max(len(jobs), 1) * 1e3:4.0f} ms "
        f"each), {failed} failed"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiments", type=int, default=1000, help="experiments to hold")
    parser.add_argument(
        "--postgres",
        action="store_true",
        help="on a database of its own on DATABASE_URL's PostgreSQL server instead of SQLite",
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="helixlab-bench-") as scratch, ExitStack() as stack:
        data = Path(scratch) / "data"
        data.mkdir()
        settings = {}
        if args.postgres:
            if not os.environ.get("DATABASE_URL"):
                sys.exit("bench_lists: --postgres needs DATABASE_URL (postgresql+psycopg://...)")
            settings["DATABASE_URL"] = stack.enter_context(
                postgres_database(os.environ["DATABASE_URL"])
            )
        # one token posts and reads it all: past the default per-token limits, which are not
        # what this measures
        server = stack.enter_context(
            serve(
                data,
                HELIXLAB_RATE_LIMIT_PER_S="100000",
                HELIXLAB_RATE_LIMIT_BURST="100000",
                HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN="100000",
                **settings,
            )
        )
        database = "PostgreSQL" if args.postgres else "SQLite"
        print(f"helixlab serve on {server.url}, data folder {data} ({database}, SQLite queue)")
        fill(server, args.experiments)
        models = server.client.get("/models", params={"outer_diameter_mm": 17})
        comparisons = server.client.get("/comparisons").json()["comparisons"]
        listed = server.client.get("/experiments")
        print(
            f"  {args.experiments} experiments: /comparisons has {len(comparisons)} groups of "
            f"n = {sorted({c['n'] for c in comparisons})}; /models?outer_diameter_mm=17 is "
            f"{len(models.content) / 1e3:.0f} kB for {len(models.json()['models'])} "
            f"models (next page: {'link' in models.headers}); /experiments' first page "
            f"{len(listed.content) / 1e3:.0f} kB"
        )
        print(json.dumps(under_load(server.url, server.token, ROUTES)))


if __name__ == "__main__":
    main()
