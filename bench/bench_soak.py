"""Soak throughput on PostgreSQL and Redis: one worker against two, on this machine.

    DATABASE_URL=postgresql+psycopg://… REDIS_URL=redis://… .venv/bin/python bench/bench_soak.py

The soak of ``tests/test_soak.py`` at full size: ``HELIXLAB_SOAK_COUNT`` (default 40) small,
distinct synthetic runs (320×240, 15 fps, 2 s, one seed each, so nothing is a cache hit),
rendered once, then posted all at once by 8 client threads to the API alone (``helixlab serve
--no-worker``) with 1 and then 2 ``helixlab worker`` processes, each time on a fresh
database and queue (``tests.test_soak.cluster``). Two rounds, 1 then 2 workers each; the
better round of each is printed.

Throughput is experiments per minute from the first POST to the last job succeeded. The
figure is the ratio 2 workers ÷ 1 worker (1 would mean the second worker adds nothing, 2 that
it doubles the rate). What limits it is printed beside it: per stage the mean ``duration_s``
of its runs (from the database), the CPU seconds the API and the workers spent during the
soak (``/proc/<pid>/stat``), and how busy the machine's cores were (``/proc/stat``; other
processes on the machine count too).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

# tests/ is not an installed package: the services are started as the tests start them
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.test_soak import (
    CLIENTS,
    DATABASE_URL,
    REDIS_URL,
    SOAK_COUNT,
    STAGES,
    aware,
    cluster,
    finish,
    latencies_s,
    percentiles,
    render_runs,
    sql,
    stage_seconds,
    submit,
)

WORKER_COUNTS = (1, 2)
ROUNDS = 2
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * TICK_S


def machine_ticks() -> tuple[int, int]:
    """(busy, total) clock ticks of every core since boot."""
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + values[4]  # idle and iowait
    return sum(values) - idle, sum(values)


def soak(folder: Path, runs: list[Path], workers: int) -> dict:
    """One soak with ``workers`` workers; its figures."""
    limit = {"HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN": str(2 * len(runs))}
    with cluster(folder, workers=workers, **limit) as (server, started, database):
        pids = {"API": server.process.pid} | {
            f"worker {i + 1}": w.pid for i, w in enumerate(started)
        }
        cpu_before = {name: cpu_seconds(pid) for name, pid in pids.items()}
        busy_before, total_before = machine_ticks()
        posted = submit(server, runs)
        finish(database, [run["job_id"] for run in posted], timeout=60 + 10 * len(runs))
        busy_after, total_after = machine_ticks()
        cpu = {name: cpu_seconds(pid) - cpu_before[name] for name, pid in pids.items()}
        jobs = sql(database, "SELECT status, attempts, started_at, finished_at FROM jobs")
        first = min(run["submitted"] for run in posted)
        last = max(aware(row[3]) for row in jobs)
        wall_s = (last - first).total_seconds()
        run_s = [(aware(row[3]) - aware(row[2])).total_seconds() for row in jobs]
        return {
            "workers": workers,
            "rate": len(runs) / wall_s * 60.0,
            "wall_s": wall_s,
            "failed": sum(row[0] != "succeeded" for row in jobs),
            "retried": sum(row[1] != 1 for row in jobs),
            "stages": stage_seconds(database),
            "job_run_s": sum(run_s) / len(run_s),
            "latency": percentiles(latencies_s(database, posted)),
            "cpu": cpu,
            "busy": (busy_after - busy_before) / max(total_after - total_before, 1),
        }


def report(figures: dict) -> None:
    stages = figures["stages"]
    print(
        f"  {figures['workers']} worker(s): {figures['rate']:6.1f} experiments/min "
        f"({figures['wall_s']:5.1f} s), {figures['failed']} failed, {figures['retried']} "
        f"retried; latency " + ", ".join(f"{k} {v:5.2f} s" for k, v in figures["latency"].items())
    )
    print(
        "    mean stage s: "
        + ", ".join(f"{name} {stages.get(name, 0.0):.3f}" for name in STAGES)
        + f"; sum {sum(stages.values()):.3f}, a job claimed to succeeded "
        f"{figures['job_run_s']:.3f}"
    )
    cpu = figures["cpu"]
    print(
        "    CPU s during the soak: "
        + ", ".join(f"{name} {seconds:.1f}" for name, seconds in cpu.items())
        + f"; all {os.cpu_count()} cores {figures['busy'] * 100:.0f} % busy "
        f"({figures['busy'] * os.cpu_count() * figures['wall_s']:.1f} core-s)"
    )


def main() -> None:
    if not (DATABASE_URL and REDIS_URL):
        sys.exit("bench_soak: DATABASE_URL and REDIS_URL must name PostgreSQL and Redis")
    with tempfile.TemporaryDirectory(prefix="helixlab-bench-soak-") as scratch:
        scratch = Path(scratch)
        start = time.perf_counter()
        runs = render_runs(scratch / "inputs", SOAK_COUNT)
        print(
            f"rendered {len(runs)} distinct runs (320x240, 15 fps, 2 s) in "
            f"{time.perf_counter() - start:.1f} s; {CLIENTS} clients post them all at once; "
            f"{os.cpu_count()} cores"
        )
        best: dict[int, dict] = {}
        for round_ in range(ROUNDS):
            for workers in WORKER_COUNTS:
                figures = soak(scratch / f"round-{round_}-{workers}", runs, workers)
                if workers not in best or figures["rate"] > best[workers]["rate"]:
                    best[workers] = figures
        print(f"soak of {len(runs)} experiments, better of {ROUNDS} rounds:")
        for workers in WORKER_COUNTS:
            report(best[workers])
        one, two = best[1]["rate"], best[2]["rate"]
        print(
            f"  ratio 2 workers / 1 worker: {two / one:.2f}  ({two:.1f} / {one:.1f} "
            "experiments/min; 1 worker is the baseline, same run)"
        )


if __name__ == "__main__":
    main()
