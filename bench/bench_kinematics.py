"""Forward model + inverse kinematics over 10,000 frames × 60 links, against per-frame Python.

    .venv/bin/python bench/bench_kinematics.py

Measures, from measured tips of a 17 mm actuator: fixed-length IK (v, r2′, l′, ψ), then the
forward model of the 60-link chain: every link's position and (t, n, b) frame. The baseline
is the same computation written frame by frame and link by link in pure Python (``math``),
run in the same process on a slice of the frames (it is slow) and reported per frame; both
are checked to agree first. A second line adds the cross-section corners (Eq. 17), which the
meshes need. Targets (issue 2): ≥ 20,000 frames/s and ≥ 50× the baseline.
"""

from __future__ import annotations

import math
import time

import numpy as np

from pipeline.kinematics import cross_section, link_poses, stations
from pipeline.model import reconstruct
from pipeline.synthetic import PAPER_ACTUATORS, tip_track

FRAMES = 10_000
BASELINE_FRAMES = 500
LINKS = 60


def vectorised(tip: np.ndarray, actuator) -> tuple[np.ndarray, np.ndarray]:
    return link_poses(reconstruct(tip, actuator).helix, stations(LINKS))


def vectorised_corners(tip: np.ndarray, actuator) -> np.ndarray:
    helix = reconstruct(tip, actuator).helix
    return cross_section(helix, stations(LINKS), actuator.width_mm, actuator.thickness_mm)


def _length_and_slope(r1: float, r2: float, l: float, v: float) -> tuple[float, float]:
    two_pi_l = 2 * math.pi * l
    k = (r2 - r1) ** 2 + v * v
    b2 = k / two_pi_l**2
    s1, s2 = math.sqrt(r1 * r1 + b2), math.sqrt(r2 * r2 + b2)
    cross = r2 * s1 + r1 * s2
    d = (r2 - r1) * (r2 + r1) / cross
    asinhc = 1.0 if d == 0 else math.asinh(d) / d
    length = (
        math.pi
        * l
        * (r1 + r2)
        * ((r1 * r1 + r2 * r2 + b2) / (r1 * s1 + r2 * s2) + b2 * asinhc / cross)
    )
    return length, (length - k * asinhc * (r1 + r2) / (two_pi_l * cross)) / l


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(a):
    n = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
    return (a[0] / n, a[1] / n, a[2] / n)


def per_frame_python(tip: np.ndarray, actuator) -> list:
    """The same IK and chain, one frame and one link at a time: per link (position, t, n, b)."""
    r1, q = actuator.inner_radius_mm, actuator.q
    rest = _length_and_slope(r1, actuator.outer_radius_mm, actuator.coils, 0.0)[0]
    out = []
    for x, y, v in tip.tolist():
        r2 = math.hypot(x, y)
        # the same Newton iteration from the same start as the vectorised solver
        l = max(math.sqrt(max(rest**2 - (r2 - r1) ** 2 - v * v, 0.0)) / (math.pi * (r1 + r2)), 1e-6)
        for _ in range(60):
            value, slope = _length_and_slope(r1, r2, l, v)
            step = (value - rest) / slope
            l = max(l - step, 1e-6)
            if abs(step) <= 1e-12 * l:
                break
        psi = math.atan2(y, x) - q * 2 * math.pi * l
        cp, sp = math.cos(psi), math.sin(psi)
        m, c = (r2 - r1) / (2 * math.pi * l), v / (2 * math.pi * l)
        links = []
        for i in range(LINKS + 1):
            s = i / LINKS
            g = 2 * math.pi * l * s
            rho = r1 + s * (r2 - r1)
            cg, sg = math.cos(g), math.sin(g)
            p = (rho * cg, q * rho * sg, v * s)
            t = _unit((m * cg - rho * sg, q * (m * sg + rho * cg), c))
            n = _unit(_cross(((r2 - r1) * cg, q * (r2 - r1) * sg, v), t))
            b = _cross(t, n)
            links.append(
                [(cp * v[0] - sp * v[1], sp * v[0] + cp * v[1], v[2]) for v in (p, t, n, b)]
            )
        out.append(links)
    return out


def best_of(repeats: int, function, *args) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function(*args)
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    actuator = PAPER_ACTUATORS[17.0]
    _, tip, _ = tip_track(actuator, duration_s=FRAMES / 30.0 - 1 / 30.0, noise_mm=0.01)
    assert len(tip) == FRAMES
    # the two implementations agree before either is timed
    positions, frames = vectorised(tip[:20], actuator)
    poses = np.concatenate((positions[:, :, None], frames), axis=2)
    np.testing.assert_allclose(poses, np.array(per_frame_python(tip[:20], actuator)), atol=1e-9)

    fast = best_of(7, vectorised, tip, actuator)
    corners = best_of(7, vectorised_corners, tip, actuator)
    slow = best_of(3, per_frame_python, tip[:BASELINE_FRAMES], actuator)
    fast_fps, corners_fps = FRAMES / fast, FRAMES / corners
    slow_fps = BASELINE_FRAMES / slow
    print(f"fixed-length IK + 60-link forward model, {FRAMES} frames (17 mm actuator), best of 7")
    print(f"  vectorised:        {fast * 1e3:7.1f} ms  {fast_fps:9.0f} frames/s (target >= 20000)")
    print(f"  per-frame Python:             {slow_fps:9.0f} frames/s (baseline, same run)")
    print(f"  ratio vectorised / baseline:  {fast_fps / slow_fps:9.0f}x        (target >= 50x)")
    print(f"  with cross-section corners: {corners * 1e3:7.1f} ms  {corners_fps:9.0f} frames/s")


if __name__ == "__main__":
    main()
