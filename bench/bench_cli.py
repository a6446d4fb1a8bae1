"""How fast the command line starts, and what `helixlab track` costs over decoding its videos.

    .venv/bin/python bench/bench_cli.py [--repeat 5]

Measured in one run, best of ``--repeat`` each (the machine is shared and noisy):

1. ``helixlab --help`` as a fresh process, against the baseline of ``python -c pass`` (the
   interpreter's own start). Target (issue 14): ≤ 0.3 s.
2. ``helixlab track`` on an 11 s, 640×480, 30 fps marker run (``helixlab synth``), as a fresh
   process, against the baseline of decoding its two videos in this process
   (``services.video.read_frames``, frames consumed and nothing else) plus the command line's
   start (1.). Target (issue 14): ≤ 1.3 × (decode + start).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HELIXLAB = Path(sys.executable).with_name("helixlab")


def best(repeat: int, run) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def quiet(*args: str | Path) -> None:
    subprocess.run([str(a) for a in args], check=True, capture_output=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    from services.video import read_frames

    python = best(args.repeat, lambda: quiet(sys.executable, "-c", "pass"))
    help_s = best(args.repeat, lambda: quiet(HELIXLAB, "--help"))
    print(f"helixlab --help: {help_s:.3f} s (target <= 0.3 s); python -c pass: {python:.3f} s")
    print(f"  ratio to the interpreter's start: {help_s / python:.2f}")

    with tempfile.TemporaryDirectory(prefix="helixlab-bench-cli-") as scratch:
        run = Path(scratch) / "run"
        quiet(HELIXLAB, "synth", "--outer-diameter-mm", "17", "--voltage-v", "1.5", "--out", run)
        videos = [run / "side.mp4", run / "iso.mp4"]

        def decode() -> None:
            for video in videos:
                for _ in read_frames(video):
                    pass

        def track() -> None:
            metadata, out = run / "metadata.json", Path(scratch) / "out"
            quiet(HELIXLAB, "track", "--side", videos[0], "--iso", videos[1], "--metadata",
                  metadata, "--out", out)  # fmt: skip

        decode_s = best(max(2, args.repeat // 2), decode)
        track_s = best(max(2, args.repeat // 2), track)
    ratio = track_s / (decode_s + help_s)
    print(
        f"helixlab track, 11 s 640x480: {track_s:.2f} s; decode of both videos {decode_s:.2f} s "
        f"+ start {help_s:.3f} s; ratio {ratio:.2f} (target <= 1.3)"
    )


if __name__ == "__main__":
    main()
