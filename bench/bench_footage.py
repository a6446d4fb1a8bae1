"""The trackers on a real lab's footage: 3D accuracy per condition, before and after issue 10.

    .venv/bin/python bench/bench_footage.py [--duration-s 4] [--conditions clean,red-lead,…]

For each footage condition of ``helixlab synth --conditions`` alone, all of them together,
and all of them through H.264 (crf 28, B-frames) at 1280×720 and 1920×1080, 60 fps, a run of
the 17 mm actuator at 1.5 V (noise 2) is rendered for each method (marker, markerless) and
tracked twice: by the trackers of this checkout and by the trackers as they were before
issue 10 (``pipeline/tracking.py`` at ``BASELINE``, read with ``git show``, run through the
same ``services.jobs.catalogue.track_camera``). Each track is triangulated as ``helixlab track``
does, and compared with the renderer's truth (``truth.json``'s ``tip_mm``).

Printed, one row per clip and tracker: the condition, the method, the 3D tip RMS as a share
of the outer diameter, the lost frames (no 3D tip), and the triangulate stage's quality: each
gate's value against its threshold (reprojection RMS, lost fraction, the rest tip in each
view), passed or failed, and the reasons. Targets (issue 10): marker ≤ 0.5 % of OD, markerless
≤ 2 %, lost ≤ 5 %.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from pipeline.stages import triangulate_document
from services.jobs import catalogue
from services.jobs.catalogue import stage_params, track_camera
from services.metadata import parse_metadata, stage_defaults

HELIXLAB = Path(sys.executable).with_name("helixlab")
ROOT = Path(__file__).resolve().parents[1]
#: the last commit before issue 10's tracker changes
BASELINE = "fb3f95b"
CONDITIONS = ("clean", "red-lead", "clutter", "shadow", "motion-blur", "flicker", "specular")
#: (name, extra synth options): every condition alone, all together, all through H.264
CLIPS = (
    *((name, () if name == "clean" else ("--conditions", name)) for name in CONDITIONS),
    ("all", ("--conditions", "all")),
    (
        "all h264 720p60",
        ("--conditions", "all", "--codec", "h264", "--size", "1280x720", "--fps", "60"),
    ),
    (
        "all h264 1080p60",
        ("--conditions", "all", "--codec", "h264", "--size", "1920x1080", "--fps", "60"),
    ),
)
#: clutter with one other condition: run only when named in ``--clips``; markerless holds on
#: every condition alone and on every pair without clutter, and fails with clutter and
#: shadow, motion blur or shine (issue 10's open case, all together)
PAIRS = tuple(
    (f"clutter+{other}", ("--conditions", f"clutter,{other}"))
    for other in ("shadow", "motion-blur", "flicker", "specular")
)
METHODS = ("marker", "markerless")
TARGET_PCT = {"marker": 0.5, "markerless": 2.0}
TARGET_LOST_PCT = 5.0


def baseline_tracking():
    """``pipeline.tracking`` as it was at ``BASELINE``, as a module of its own."""
    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{BASELINE}:pipeline/tracking.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    spec = importlib.util.spec_from_loader("baseline_tracking", loader=None)
    module = importlib.util.module_from_spec(spec)
    exec(compile(source, f"{BASELINE}:pipeline/tracking.py", "exec"), module.__dict__)
    return module


class Trackers:
    """Switch ``services.jobs.catalogue.track_camera`` between this checkout's trackers and the
    baseline's (which take none of ``rest_px``, ``roi_px``, ``body_px``)."""

    def __init__(self) -> None:
        self.current = (catalogue.track_marker, catalogue.track_markerless)
        old = baseline_tracking()

        def marker(frames, low, high, *, rest_px=None, roi_px=None, **kwargs):
            return old.track_marker(frames, low, high, **kwargs)

        def markerless(frames, initial, *, roi_px=None, body_px=None, **kwargs):
            return old.track_markerless(frames, initial, **kwargs)

        self.baseline = (marker, markerless)

    def use(self, which: str) -> None:
        catalogue.track_marker, catalogue.track_markerless = getattr(self, which)


def synth(folder: Path, method: str, extra: tuple[str, ...], duration_s: float) -> Path:
    args = [str(HELIXLAB), "synth", "--outer-diameter-mm", "17", "--voltage-v", "1.5"]
    args += ["--out", str(folder), "--duration-s", f"{duration_s:g}", "--noise", "2"]
    args += ["--method", method, *extra]
    subprocess.run(args, check=True, capture_output=True, timeout=3600)
    return folder


def track(folder: Path) -> dict:
    """What ``helixlab track`` does with the files (``services.cli.local.run_track``)."""
    metadata = parse_metadata((folder / "metadata.json").read_bytes())
    cameras = metadata.cameras.model_dump()
    params = stage_params(stage_defaults(metadata, cameras))
    documents = {
        camera: track_camera(folder / f"{camera}.mp4", camera, params["track"], lambda f: None)
        for camera in ("side", "iso")
    }
    # the triangulate stage itself: its calibration refinement and its gates, per method and
    # scaled to the image
    return triangulate_document(documents["side"], documents["iso"], params["triangulate"])


def accuracy(folder: Path, document: dict) -> tuple[float, float]:
    """3D tip RMS, % of the outer diameter, over the frames with a 3D tip; lost frames, %."""
    truth = json.loads((folder / "truth.json").read_text())
    diameter = truth["actuator"]["outer_diameter_mm"]
    frames = document["frames"]
    both = [k for k, f in enumerate(frames) if f["tip_mm"] is not None and None not in f["tip_mm"]]
    lost = 100.0 * (1 - len(both) / len(frames))
    if not both:
        return float("nan"), lost
    got = np.array([frames[k]["tip_mm"] for k in both])
    want = np.array([truth["frames"][k]["tip_mm"] for k in both])
    rms = float(np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1))))
    return 100.0 * rms / diameter, lost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=4.0)
    parser.add_argument(
        "--clips", default="", help="comma list of clip names (default: all but the pairs)"
    )
    args = parser.parse_args()
    chosen = {c.strip() for c in args.clips.split(",") if c.strip()}
    clips = [clip for clip in CLIPS if not chosen or clip[0] in chosen]
    clips += [clip for clip in PAIRS if clip[0] in chosen]
    trackers = Trackers()
    print(
        f"17 mm, 1.5 V, noise 2, {args.duration_s:g} s; 3D RMS % of OD (targets: marker <= "
        f"{TARGET_PCT['marker']:g} %, markerless <= {TARGET_PCT['markerless']:g} %, lost <= "
        f"{TARGET_LOST_PCT:g} %); before = the trackers at {BASELINE}"
    )
    header = f"{'condition':18s} {'method':10s} {'tracker':8s} {'3D RMS %OD':>10s} {'lost %':>7s}"
    print(f"{header} {'reproj px':>9s}  quality")
    with tempfile.TemporaryDirectory(prefix="helixlab-footage-") as scratch:
        for name, extra in clips:
            for method in METHODS:
                folder = Path(scratch) / f"{method}-{name.replace(' ', '-')}"
                synth(folder, method, extra, args.duration_s)
                for which, label in (("baseline", "before"), ("current", "after")):
                    trackers.use(which)
                    document = track(folder)
                    rms, lost = accuracy(folder, document)
                    quality = document["quality"]
                    gates = " ".join(
                        f"{g['name']}={g['value'] if g['value'] is None else round(g['value'], 3)}"
                        f"/{g['threshold']:.3g}{'' if g['passed'] else '!'}"
                        for g in quality.get("gates", [])
                    )
                    verdict = ("passed" if quality["passed"] else "failed") + f" [{gates}]"
                    if quality["reasons"]:
                        verdict += ": " + "; ".join(quality["reasons"])
                    meets = rms <= TARGET_PCT[method] and lost <= TARGET_LOST_PCT
                    print(
                        f"{name:18s} {method:10s} {label:8s} {rms:10.3f} {lost:7.1f} "
                        f"{quality['reprojection_rms_px']:9.2f}  {verdict}"
                        f"{'' if meets or label == 'before' else '  << over target'}",
                        flush=True,
                    )
        trackers.use("current")


if __name__ == "__main__":
    main()
