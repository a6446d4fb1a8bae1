"""One uncached job against decoding its two videos, stage by stage, for two kinds of run.

    .venv/bin/python bench/bench_job.py [--repeats N] [--renders DIR]

Two synthetic dual-camera runs (``helixlab synth``, 17 mm, 1.5 V, marker, noise 2):

- ``640x480``: 10 s at 30 fps, MPEG-4 Part 2 (synth's default codec);
- ``1280x720 60 fps H.264``: 6 s at 60 fps, libx264 at CRF 28.

One ``helixlab serve`` (API and embedded worker, SQLite, SQLite queue) on a free loopback port
with a temporary data folder, as the end-to-end tests start it. A 2 s run is posted first and
waited for, so that what a process loads for its first job is not in any figure. Then, per
repeat and per run, in alternation:

- the baseline: both videos decoded to BGR with ``services.media.video.read_frames`` in this process
  (what any job must do at least once);
- the job: the run rendered with the repeat's seed (other noise and texture: other videos,
  other tracks, so no stage is a cache hit) is posted; the time from sending the POST to
  ``GET /jobs/{id}`` saying succeeded, polled every 20 ms.

``--renders DIR`` keeps the rendered runs (a few minutes of ``helixlab synth`` on 2 cores) for
the next call, which reuses them: two checkouts measured on the same videos.

After each job, animated.glb, record.mcap and the six figures are fetched once each (timed):
what a job leaves to be made on first request is paid there.

The ratio job / decode is taken per repeat (the two measured back to back, so the load of a
shared machine weighs on both alike) and its median is printed against the target (issue 14:
<= 3, aim 1.5), with the median of each stage's ``duration_s`` (``/provenance``), the POST
(upload and probe), and the rest: the queue's wake-up, the runner's bookkeeping between
stages and the poll.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

# tests/ is not an installed package: the servers are started as the end-to-end tests do
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.media.video import read_frames
from tests.service import Server, serve, synth

RUNS = {
    "640x480 30 fps MPEG-4, 10 s": ("--duration-s", "10", "--fps", "30", "--size", "640x480"),
    "1280x720 60 fps H.264, 6 s": (
        *("--duration-s", "6", "--fps", "60", "--size", "1280x720"),
        *("--codec", "h264", "--crf", "28"),
    ),
}
FIGURES = [f"{n}.{f}" for n in ("trajectory", "shape", "sequence") for f in ("png", "svg")]
STAGES = ("ingest", "track", "triangulate", "fit", "reconstruct", "export")
TARGET, AIM = 3.0, 1.5
POLL_S = 0.02


def decode_seconds(run: Path) -> float:
    start = time.perf_counter()
    for name in ("side.mp4", "iso.mp4"):
        for _ in read_frames(run / name):
            pass
    return time.perf_counter() - start


def moment(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def one_job(server: Server, run: Path) -> dict[str, float]:
    """The job's wall time and its parts, s."""
    sent = time.time()
    start = time.perf_counter()
    response = server.post_experiment(run)
    posted = time.perf_counter() - start
    assert response.status_code == 202, response.text
    job = server.wait(response.json()["job_id"], timeout=600, poll_s=POLL_S)
    seconds = time.perf_counter() - start
    assert job["status"] == "succeeded", job
    rows = server.client.get(f"/experiments/{response.json()['experiment_id']}/provenance")
    stages = {r["stage"]: r for r in rows.json()}
    assert not any(r["cache_hit"] for r in stages.values()), "a stage was a cache hit"
    parts = {name: stages[name]["duration_s"] for name in STAGES}
    parts["job"], parts["POST"] = seconds, posted
    parts["queue"] = moment(stages["ingest"]["started_at"]) - (sent + posted)
    parts["rest"] = seconds - posted - sum(parts[name] for name in STAGES)
    # what the job leaves to the first request (the export's deferred outputs), one by one
    base = f"/experiments/{response.json()['experiment_id']}"
    firsts = (
        ("GET animation", "/meshes/animated.glb"),
        ("GET record", "/record.mcap"),
        ("GET figures", None),
    )
    for name, path in firsts:
        start = time.perf_counter()
        for url in [base + path] if path else [f"{base}/figures/{f}" for f in FIGURES]:
            assert server.client.get(url).status_code == 200, url
        parts[name] = time.perf_counter() - start
    return parts


def rendered(folder: Path, *args: str) -> Path:
    """``helixlab synth`` into ``folder``, unless a finished render is there already."""
    if (folder / "truth.json").exists():
        return folder
    return synth(folder, *args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="jobs per run (default 3)")
    parser.add_argument(
        "--renders",
        type=Path,
        help="keep the rendered runs in this folder and reuse those found there (to measure "
        "two checkouts on the same videos); default: a temporary folder",
    )
    options = parser.parse_args()
    repeats = options.repeats
    with tempfile.TemporaryDirectory(prefix="helixlab-bench-") as scratch:
        scratch = Path(scratch)
        renders = options.renders or scratch
        runs = {
            (name, repeat): rendered(
                renders / f"run-{i}-{repeat}",
                *("17", "1.5", *args, "--noise", "2", "--seed", str(repeat)),
            )
            for repeat in range(repeats)
            for i, (name, args) in enumerate(RUNS.items())
        }
        warm = rendered(renders / "warm", "17", "1.5", "--duration-s", "2", "--seed", "99")
        data = scratch / "data"
        data.mkdir()
        with serve(data) as server:
            print(f"helixlab serve on {server.url} (SQLite, SQLite queue, embedded worker)")
            server.wait(server.post_experiment(warm).json()["job_id"], timeout=600)
            measured: dict[str, list[dict[str, float]]] = {name: [] for name in RUNS}
            for (name, _), run in runs.items():
                decode = decode_seconds(run)
                parts = one_job(server, run)
                parts["decode"] = decode
                parts["ratio"] = parts["job"] / decode
                measured[name].append(parts)
    for name, rows in measured.items():
        median = {key: statistics.median(r[key] for r in rows) for key in rows[0]}
        ratios = ", ".join(f"{r['ratio']:.2f}" for r in rows)
        verdict = "met" if median["ratio"] <= TARGET else "MISSED"
        print(
            f"{name}: job {median['job']:.2f} s, decode of its two videos {median['decode']:.2f} s "
            f"(baseline, same run); ratio job / decode {median['ratio']:.2f} (median of "
            f"{len(rows)}: {ratios}); target <= {TARGET:g} {verdict}, aim {AIM:g}"
        )
        stages = ", ".join(
            f"{key} {median[key]:.3f} ({median[key] / median['decode']:.2f}x)"
            for key in ("POST", "queue", *STAGES, "rest")
        )
        print(f"  median s (x decode): {stages}")
        firsts = ", ".join(
            f"{key} {median[key]:.3f} s ({median[key] / median['decode']:.2f}x)"
            for key in ("GET animation", "GET record", "GET figures")
        )
        print(
            "  then the first GET of animated.glb, of record.mcap, and of the six figures in "
            f"turn: {firsts}"
        )
    print("rest = job - POST - stages: the queue's wake-up, the runner's bookkeeping, the poll")


if __name__ == "__main__":
    main()
