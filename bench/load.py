"""Reads under load, shared by the benchmarks: concurrent clients against a route and
``GET /health`` in the same run, as requests/s and the ratio of throughputs.

``CLIENTS`` threads, each with its own httpx client, make ``REQUESTS_EACH`` requests each of
a route; every route is hammered ``ROUNDS`` times in turn and the better round of each is
reported, so that a round another process slowed is not the one kept.
"""

from __future__ import annotations

import statistics
import threading
import time

import httpx

from tests.service import API

CLIENTS, REQUESTS_EACH, ROUNDS = 32, 20, 2

#: (name, path, query parameters) of a route to hammer; the first one is the baseline
Route = tuple[str, str, dict]


def hammer(url: str, token: str, path: str, params: dict) -> tuple[float, list[float], int]:
    """``CLIENTS`` threads, ``REQUESTS_EACH`` requests each: wall time, latencies, non-200s."""
    barrier = threading.Barrier(CLIENTS + 1)
    latencies: list[float] = []
    errors = [0]
    lock = threading.Lock()
    headers = {"Authorization": f"Bearer {token}"}

    def client() -> None:
        mine, bad = [], 0
        with httpx.Client(base_url=url + API, headers=headers, timeout=120) as c:
            c.get("/health")  # connected before the clock starts
            barrier.wait()
            for _ in range(REQUESTS_EACH):
                start = time.perf_counter()
                response = c.get(path, params=params)
                mine.append(time.perf_counter() - start)
                bad += response.status_code != 200
        with lock:
            latencies.extend(mine)
            errors[0] += bad

    threads = [threading.Thread(target=client) for _ in range(CLIENTS)]
    for t in threads:
        t.start()
    barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    return time.perf_counter() - start, latencies, errors[0]


def percentile(values: list[float], q: int) -> float:
    return statistics.quantiles(values, n=100, method="inclusive")[q - 1]


def under_load(url: str, token: str, routes: tuple[Route, ...]) -> dict[str, float]:
    """Hammer each route ``ROUNDS`` times, print the better round of each (requests/s,
    p50/p99 latency, non-200s, the ratio to the first route's rate) and return the ratios."""
    best: dict[str, tuple[float, list[float], int]] = {}
    for _ in range(ROUNDS):
        for name, path, params in routes:
            seconds, latencies, errors = hammer(url, token, path, params)
            rate = len(latencies) / seconds
            if name not in best or rate > best[name][0]:
                best[name] = (rate, latencies, errors)
    baseline = best[routes[0][0]][0]
    for name, _, _ in routes:
        rate, latencies, errors = best[name]
        verdict = "baseline, same run" if name == routes[0][0] else f"ratio {rate / baseline:.2f}"
        print(
            f"  {name:34s} {rate:7.1f} requests/s, p50 {percentile(latencies, 50) * 1e3:7.1f} ms, "
            f"p99 {percentile(latencies, 99) * 1e3:7.1f} ms, {errors} not 200  ({verdict})"
        )
    return {name: round(best[name][0] / baseline, 3) for name, _, _ in routes}
