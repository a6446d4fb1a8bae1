"""How fast the command line starts, and what `helixlab track` costs over decoding its videos.

    .venv/bin/python bench/bench_cli.py [--repeat 5]

Measured in one run, best of ``--repeat`` each (the machine is shared and noisy):

1. ``helixlab --help`` as a fresh process, against the baseline of ``python -c pass`` (the
   interpreter's own start). Target (issue 14): ≤ 0.3 s.
2. ``helixlab track`` on an 11 s, 640×480, 30 fps marker run (``helixlab synth``), as a fresh
   process, against the baseline of decoding its two videos in this process
   (``services.media.video.read_frames``, frames consumed and nothing else) plus the command line's
   start (1.). Target (issue 14): ≤ 1.3 × (decode + start). Then, in this process, its two
   parts timed apart (both cameras tracked at once, the triangulation with the calibration's
   refinement), so that a miss names what limits it.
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
    from services.media.video import read_frames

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
        parts = phases(run, max(2, args.repeat // 2))
    ratio = track_s / (decode_s + help_s)
    print(
        f"helixlab track, 11 s 640x480: {track_s:.2f} s; decode of both videos {decode_s:.2f} s "
        f"+ start {help_s:.3f} s; ratio {ratio:.2f} (target <= 1.3)"
    )
    print(
        "  where it goes, in this process (x the decode): "
        + ", ".join(
            f"{name} {seconds:.2f} s ({seconds / decode_s:.2f}x)" for name, seconds in parts
        )
        + "; the rest is the interpreter, the imports and writing the files"
    )


def phases(run: Path, repeat: int) -> list[tuple[str, float]]:
    """What ``helixlab track`` does after its start, timed apart: both cameras tracked at once
    (decoding included), then the triangulation with the calibration's refinement."""
    from pipeline.stages import triangulate_document
    from services.jobs.catalogue import stage_params, track_cameras
    from services.media.video import VideoFile
    from services.metadata import cameras_in_base_frame, parse_metadata, stage_defaults

    metadata = parse_metadata((run / "metadata.json").read_bytes())
    cameras, _ = cameras_in_base_frame(metadata, metadata.cameras.model_dump())
    params = stage_params(stage_defaults(metadata, cameras))
    videos = {camera: VideoFile(run / f"{camera}.mp4") for camera in ("side", "iso")}
    documents = {}

    def track() -> None:
        documents.update(track_cameras(videos, params["track"], lambda fraction: None))

    track_s = best(repeat, track)
    triangulate_s = best(
        repeat,
        lambda: triangulate_document(documents["side"], documents["iso"], params["triangulate"]),
    )
    return [("tracking", track_s), ("triangulation and refinement", triangulate_s)]


if __name__ == "__main__":
    main()
