"""Tracking + triangulation against decoding alone, and peak memory against video length.

    .venv/bin/python bench/bench_tracking.py

1. Throughput. For each method (marker, markerless) at 640×480 and 1280×720, a 10 s, 30 fps
   synthetic run of the 17 mm actuator at 1.5 V (``helixlab synth … --noise 2``), clean and
   on a cluttered bench (``--conditions clutter,shadow``, and the red lead for the marker).
   Timed: what ``helixlab track`` does between reading the metadata and writing its files —
   ``services.jobs.catalogue.track_camera`` for the side and then the iso video, then
   ``pipeline.stages.triangulate_document`` — against the baseline of
   ``services.media.video.read_frames`` over the same two files, consumed and nothing else, in the
   same run; best of 3 each, interleaved. The figure is baseline time / tracking time, so 1 would
   mean tracking costs nothing on top of decoding. Target (issue 3): ≥ 0.8. ``probe_video`` alone
   over the two files is printed beside it: ``track_camera`` calls it before reading the frames.
   Each clip is tracked by this checkout's trackers and by the trackers before issue 10
   (``bench_footage.BASELINE``); target (issue 10): the robustness costs at most 20 % on clean
   footage, i.e. ratio after / ratio before ≥ 0.8.
2. Memory. Peak RSS of ``helixlab track`` on a 60 s run against a 6 s one (640×480, marker),
   each a fresh subprocess whose own peak comes from ``os.wait4``'s rusage for that child
   (``RUSAGE_CHILDREN`` would report the largest of every child so far, the renderers
   included). Target: ratio ≤ 1.2. Absolute figures printed too.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from services.media.video import probe_video, read_frames

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_footage import Trackers, track  # a script beside this one

HELIXLAB = Path(sys.executable).with_name("helixlab")
REPEATS = 3
DURATION_S = 10.0
SIZES = ("640x480", "1280x720")
METHODS = ("marker", "markerless")
#: the footage: clean, and a cluttered bench with the strip's shadow (and, for the marker,
#: a lead of its colour)
FOOTAGE = {
    "clean": {"marker": (), "markerless": ()},
    "cluttered": {
        "marker": ("--conditions", "clutter,shadow,red-lead"),
        "markerless": ("--conditions", "clutter,shadow"),
    },
}
RSS_DURATIONS_S = (6.0, 60.0)


def synth(folder: Path, size: str, method: str, duration_s: float, extra=()) -> Path:
    args = [str(HELIXLAB), "synth", "--outer-diameter-mm", "17", "--voltage-v", "1.5"]
    args += ["--out", str(folder), "--duration-s", f"{duration_s:g}", "--size", size]
    args += ["--method", method, "--noise", "2", *extra]
    subprocess.run(args, check=True, capture_output=True, timeout=600)
    return folder


def decode(folder: Path) -> int:
    """The baseline: every frame of both videos decoded and dropped."""
    frames = 0
    for name in ("side.mp4", "iso.mp4"):
        for _ in read_frames(folder / name):
            frames += 1
    return frames


def probe(folder: Path) -> None:
    for name in ("side.mp4", "iso.mp4"):
        probe_video(folder / name)


def timed(function, *args) -> tuple[float, object]:
    start = time.perf_counter()
    result = function(*args)
    return time.perf_counter() - start, result


def throughput(scratch: Path) -> None:
    print(
        f"tracking + triangulation of a {DURATION_S:g} s, 30 fps dual-camera run (17 mm, 1.5 V, "
        f"noise 2) against decoding its two videos alone, best of {REPEATS}; before = the "
        "trackers before issue 10, after = this checkout's"
    )
    trackers = Trackers()
    for footage, extras in FOOTAGE.items():
        for size in SIZES:
            for method in METHODS:
                folder = scratch / f"{method}-{size}-{footage}"
                synth(folder, size, method, DURATION_S, extras[method])
                bare = probed = float("inf")
                tracked = {"baseline": float("inf"), "current": float("inf")}
                frames, documents = 0, {}
                for _ in range(REPEATS):
                    seconds, frames = timed(decode, folder)
                    bare = min(bare, seconds)
                    for which in tracked:
                        trackers.use(which)
                        seconds, documents[which] = timed(track, folder)
                        tracked[which] = min(tracked[which], seconds)
                    probed = min(probed, timed(probe, folder)[0])
                trackers.use("current")
                print(f"  {method:10s} {size:>9s} {footage}: {frames} frames (both videos)")
                print(
                    f"    decode alone {bare:6.2f} s ({frames / bare:5.0f} frames/s, baseline); "
                    f"probe_video of both files alone {probed:5.2f} s"
                )
                ratios = {}
                for which, label in (("baseline", "before"), ("current", "after")):
                    quality = documents[which]["quality"]
                    verdict = (
                        "passed"
                        if quality["passed"]
                        else "failed: " + "; ".join(quality["reasons"])
                    )
                    ratios[which] = bare / tracked[which]
                    print(
                        f"    {label:6s} track + triangulate {tracked[which]:6.2f} s "
                        f"({frames / tracked[which]:5.0f} frames/s), ratio decode / track "
                        f"{ratios[which]:5.2f} (target >= 0.8), quality {verdict}"
                    )
                target = "  (target >= 0.8 on clean footage)" if footage == "clean" else ""
                print(f"    after / before {ratios['current'] / ratios['baseline']:5.2f}{target}")


def peak_rss_kib(folder: Path, out: Path) -> int:
    """Peak RSS of one ``helixlab track`` subprocess, KiB (Linux's ``ru_maxrss`` unit)."""
    args = [str(HELIXLAB), "track", "--side", str(folder / "side.mp4")]
    args += ["--iso", str(folder / "iso.mp4"), "--metadata", str(folder / "metadata.json")]
    args += ["--out", str(out)]
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # wait4 reaps it and gives that child's own rusage; Popen must not wait for it again
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    error = process.stderr.read().decode(errors="replace")
    process.stderr.close()
    if process.returncode != 0:
        raise RuntimeError(f"helixlab track exited with {process.returncode}: {error}")
    return usage.ru_maxrss


def memory(scratch: Path) -> None:
    peaks = {}
    for duration_s in RSS_DURATIONS_S:
        folder = synth(scratch / f"rss-{duration_s:g}s", "640x480", "marker", duration_s)
        peaks[duration_s] = peak_rss_kib(folder, folder / "track")
    short, long = (peaks[d] / 1024 for d in RSS_DURATIONS_S)
    print(
        "peak RSS of `helixlab track` (a fresh process each, 640x480, marker): "
        f"{RSS_DURATIONS_S[1]:g} s video {long:6.1f} MiB, {RSS_DURATIONS_S[0]:g} s video "
        f"{short:6.1f} MiB (baseline, same run)"
    )
    print(f"  ratio {long / short:.2f}  (target <= 1.2)")


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="helixlab-bench-") as scratch:
        throughput(Path(scratch))
        memory(Path(scratch))


if __name__ == "__main__":
    main()
