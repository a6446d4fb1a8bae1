"""``helixlab synth``: render a synthetic dual-camera experiment (the README's command line).

Writes ``side.mp4`` and ``iso.mp4`` (the forward model of ``pipeline.synthetic`` imaged by
``pipeline.render``), ``metadata.json`` (``docs/rig-and-metadata.md``, with the true cameras)
and ``truth.json``:

- ``frames``: per side frame ``k``, at ``t_s = k/fps`` on the side clock, the true tip
  ``tip_mm`` (base frame), its pixels ``side_px`` in side frame ``k`` and ``iso_px`` in the
  iso view at that same instant (what a synchronised track reports), and the true helix
  ``height_mm, rotation_rad, outer_radius_mm, coils``;
- ``iso_frames``: per iso frame ``k``, which shows the actuator at ``t_s = k/fps + offset``,
  that time, the tip and its pixels ``iso_px`` in that frame (what a 2D tracker of the iso
  video finds);
- the true ``onset_s`` and ``iso_offset_s``, the frames whose marker was hidden, and how the
  run was made.

The videos are rendered into a staging folder beside ``--out`` and moved in only when all four
files are complete, so a failure leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from pipeline.actuator import Actuator
from pipeline.footage import (
    DEFAULT_FLICKER_DEPTH,
    DEFAULT_SHUTTER_S,
    FLICKER_HZ,
    NAMES,
    Conditions,
    lay_bench,
)
from pipeline.kinematics import Helix, backbone
from pipeline.render import (
    MARKER_HSV,
    Rig,
    Style,
    ViewRenderer,
    motion_cameras,
    motion_envelope,
    render_stations,
    tip_path,
)
from pipeline.serialize import canonical_json
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse
from pipeline.tolerances import TOL
from services.cli.parser import Parser, add_command
from services.cli.progress import Bar
from services.media.files import InputError, make_staging
from services.media.video import quiet_decoders, write_video

OUTPUTS = ("side.mp4", "iso.mp4", "metadata.json", "truth.json")
METHODS = ("marker", "markerless")
#: the rest before the voltage step (issue 3: 1 s), the response's onset
REST_S = 1.0
#: longest run rendered; 10 minutes is far past any actuation and still a bounded job
MAX_DURATION_S = 600.0
#: the writers of ``services.media.video.write_video``, and H.264's default and largest CRF
CODECS = ("mpeg4", "h264")
DEFAULT_CRF = 28
MAX_CRF = 51
#: a deeper flicker than this is not a lamp's but a strobe's
MAX_FLICKER_DEPTH = 0.5


def _add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--outer-diameter-mm",
        type=float,
        required=True,
        help="the spiral's outer diameter: 8.5, 10.5 or 17 (the paper's), any other with "
        "--width-mm",
    )
    parser.add_argument("--voltage-v", type=float, required=True, help="the step's voltage")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--method", choices=METHODS, default="marker", help="tracking method")
    parser.add_argument("--seed", type=int, default=0, help="seeds the texture and the noise")
    parser.add_argument(
        "--width-mm", type=float, default=None, help="strip width (default: the paper spiral's)"
    )
    parser.add_argument("--duration-s", type=float, default=11.0, help="video length")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate of both videos")
    parser.add_argument("--noise", type=float, default=0.0, help="noise σ, grey levels")
    parser.add_argument("--blur-px", type=float, default=0.0, help="optical blur σ, px")
    parser.add_argument(
        "--iso-offset-s",
        type=float,
        default=0.0,
        help="when the iso video's first frame happened on the side video's clock",
    )
    parser.add_argument(
        "--omit-iso-offset",
        action="store_true",
        help="leave offset_s out of the metadata (it is still in truth.json)",
    )
    parser.add_argument(
        "--record-onset",
        action="store_true",
        help="write the true onset_s into the metadata (default null: found from the motion)",
    )
    parser.add_argument("--size", default="640x480", help="frame size WxH, px")
    parser.add_argument(
        "--hide-marker-frames",
        default="",
        help="frame numbers whose marker is not drawn, e.g. 100-109,150",
    )
    footage = parser.add_argument_group(
        "footage a real lab records",
        "Conditions of a real bench and camera, alone or together (the truth stays the "
        "projected tip): red-lead (an electrode lead of the marker's colour on the bench "
        "behind the tip's path), clutter (a cutting mat with its grid, a ruler, cables, "
        "screws), shadow (the strip's soft drop shadow on the bench), motion-blur (each "
        "frame exposed for --shutter-s), flicker (--flicker-hz rolling-shutter bands), "
        "specular (a shiny strip's highlights). E.g. --conditions all --codec h264.",
    )
    footage.add_argument(
        "--conditions",
        default="",
        metavar="LIST",
        help=f"comma list of {','.join(NAMES)}, or all",
    )
    footage.add_argument(
        "--shutter-s",
        type=float,
        default=None,
        help="exposure of each frame with motion-blur, s (default 1/60, at most 1/fps)",
    )
    footage.add_argument(
        "--flicker-hz",
        type=float,
        choices=FLICKER_HZ,
        default=None,
        help="the light's flicker with flicker: 100 (50 Hz mains, the default) or 120; a "
        "motion-blur shutter averages the bands as a camera does (1/60 s keeps 17 %% of "
        "100 Hz bands and none of 120 Hz)",
    )
    footage.add_argument(
        "--flicker-depth",
        type=float,
        default=None,
        help=f"the light's flicker amplitude, a fraction of its brightness (default "
        f"{DEFAULT_FLICKER_DEPTH:g})",
    )
    footage.add_argument(
        "--codec",
        choices=CODECS,
        default="mpeg4",
        help="mpeg4 (MPEG-4 Part 2, the default) or h264 (libx264 with B-frames, --crf)",
    )
    footage.add_argument(
        "--crf", type=int, default=None, help="H.264's constant rate factor (default 28)"
    )


def add_parsers(commands: Any) -> None:
    """Add ``synth`` to the ``helixlab`` command's ``commands``."""
    parser = add_command(
        commands,
        "synth",
        run,
        help="render a synthetic dual-camera experiment",
        description="Render side.mp4 and iso.mp4 of a simulated actuation with metadata.json "
        "(docs/rig-and-metadata.md) and truth.json (the true tip, pixels and helix of every "
        "frame).",
    )
    _add_options(parser)


@dataclasses.dataclass(frozen=True)
class _Plan:
    """A validated synth request."""

    actuator: Actuator
    response: StepResponse
    style: Style
    rig: Rig
    fps: float
    frame_count: int
    iso_offset_s: float
    hidden: tuple[int, ...]
    conditions: Conditions
    codec: str
    crf: int | None


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value}")
    return value


def _size(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    if not (sep and width.isdigit() and height.isdigit()):
        raise InputError(f"--size must be WxH in pixels, e.g. 640x480, got {text!r}")
    size = int(width), int(height)
    # MPEG-4 stores colour at half resolution: an odd size cannot be encoded as it is
    if min(size) < 64 or size[0] % 2 or size[1] % 2:
        raise InputError(f"--size must be even and at least 64x64 pixels, got {text}")
    return size


def _frame_list(text: str, frame_count: int) -> tuple[int, ...]:
    frames: set[int] = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        first, sep, last = part.partition("-")
        if not (first.isdigit() and (not sep or last.isdigit())):
            raise InputError(f"--hide-marker-frames: {part!r} is not a frame number or range a-b")
        lo, hi = int(first), int(last) if sep else int(first)
        if lo > hi or hi >= frame_count:
            raise InputError(
                f"--hide-marker-frames: {part} is not within frames 0-{frame_count - 1}"
            )
        frames.update(range(lo, hi + 1))
    return tuple(sorted(frames))


def _plan(args: argparse.Namespace) -> _Plan:
    diameter = _finite("--outer-diameter-mm", args.outer_diameter_mm)
    if args.width_mm is None:
        if diameter not in PAPER_ACTUATORS:
            paper = ", ".join(f"{d:g}" for d in PAPER_ACTUATORS)
            raise InputError(
                f"--outer-diameter-mm {diameter:g} is not one of the paper's ({paper} mm); "
                "give --width-mm for another spiral"
            )
        actuator = PAPER_ACTUATORS[diameter]
    else:
        try:
            actuator = Actuator(outer_diameter_mm=diameter, width_mm=args.width_mm)
        except ValueError as e:
            raise InputError(f"actuator: {e}") from None

    voltage = _finite("--voltage-v", args.voltage_v)
    if voltage <= 0:
        raise InputError(f"--voltage-v must be positive, got {voltage:g}")
    response = StepResponse(voltage_v=voltage, onset_s=REST_S)
    settled = response.helix(actuator, np.array([np.inf]))
    radius, coils = float(settled.outer_radius_mm[0]), float(settled.coils[0])
    if radius <= actuator.inner_radius_mm or coils <= TOL.min_coils:
        raise InputError(
            f"--voltage-v {voltage:g} is past the step-response model's reach: the settled "
            f"shape would have outer radius {radius:.3g} mm (r1 = {actuator.inner_radius_mm:g})"
            f" and {coils:.3g} coils"
        )

    fps = _finite("--fps", args.fps)
    if not 0 < fps <= 1000:
        raise InputError(f"--fps must be in (0, 1000], got {fps:g}")
    duration = _finite("--duration-s", args.duration_s)
    if not REST_S < duration <= MAX_DURATION_S:
        raise InputError(
            f"--duration-s must be longer than the {REST_S:g} s of rest before the onset and at "
            f"most {MAX_DURATION_S:g} s, got {duration:g}"
        )
    frame_count = round(duration * fps)
    if frame_count <= round(REST_S * fps):
        raise InputError(f"--duration-s {duration:g} at {fps:g} fps has no frame after the onset")
    offset = _finite("--iso-offset-s", args.iso_offset_s)
    if not abs(offset) < REST_S:
        raise InputError(
            f"--iso-offset-s must be within ±{REST_S:g} s, so that both videos see the rest "
            f"before the onset, got {offset:g}"
        )
    for name, value in (("--noise", args.noise), ("--blur-px", args.blur_px)):
        if not _finite(name, value) >= 0:
            raise InputError(f"{name} must be >= 0, got {value:g}")
    if args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    hidden = _frame_list(args.hide_marker_frames, frame_count)
    if hidden and args.method != "marker":
        raise InputError("--hide-marker-frames needs --method marker (there is no marker)")
    conditions = _conditions(args, fps)
    if args.crf is not None and args.codec != "h264":
        raise InputError("--crf needs --codec h264")
    crf = (DEFAULT_CRF if args.crf is None else args.crf) if args.codec == "h264" else None
    if crf is not None and not 0 <= crf <= MAX_CRF:
        raise InputError(f"--crf must be in 0-{MAX_CRF}, got {crf}")
    return _Plan(
        actuator=actuator,
        response=response,
        style=Style(
            noise_sigma=args.noise, blur_sigma_px=args.blur_px, marker=args.method == "marker"
        ),
        rig=Rig(image_size=_size(args.size)),
        fps=fps,
        frame_count=frame_count,
        iso_offset_s=offset,
        hidden=hidden,
        conditions=conditions,
        codec=args.codec,
        crf=crf,
    )


def _conditions(args: argparse.Namespace, fps: float) -> Conditions:
    """The footage conditions ``--conditions`` names, with their parameters checked."""
    names = [n.strip() for n in args.conditions.split(",") if n.strip()]
    if names == ["all"]:
        names = list(NAMES)
    unknown = [n for n in names if n not in NAMES]
    if unknown:
        raise InputError(
            f"--conditions: {unknown[0]!r} is not a condition; choose from "
            f"{', '.join(NAMES)}, or all"
        )
    for option, value, needs in (
        ("--shutter-s", args.shutter_s, "motion-blur"),
        ("--flicker-hz", args.flicker_hz, "flicker"),
        ("--flicker-depth", args.flicker_depth, "flicker"),
    ):
        if value is not None and needs not in names:
            raise InputError(f"{option} needs --conditions {needs}")
    shutter = DEFAULT_SHUTTER_S
    if args.shutter_s is not None:
        shutter = _finite("--shutter-s", args.shutter_s)
    # a frame cannot be exposed for longer than it lasts (1 µs of slack for 1/60 at 60 fps)
    if not 0 < shutter <= 1 / fps + 1e-6:
        raise InputError(f"--shutter-s must be in (0, 1/fps = {1 / fps:.4g} s], got {shutter:g}")
    depth = DEFAULT_FLICKER_DEPTH if args.flicker_depth is None else args.flicker_depth
    if not (math.isfinite(depth) and 0 < depth <= MAX_FLICKER_DEPTH):
        raise InputError(f"--flicker-depth must be in (0, {MAX_FLICKER_DEPTH:g}], got {depth:g}")
    return Conditions.named(
        names,
        shutter_s=min(shutter, 1 / fps),
        flicker_hz=FLICKER_HZ[0] if args.flicker_hz is None else args.flicker_hz,
        flicker_depth=depth,
    )


def _helix_record(helix: Helix, k: int) -> dict[str, float]:
    return {
        "height_mm": helix.height_mm[k],
        "rotation_rad": helix.rotation_rad[k],
        "outer_radius_mm": helix.outer_radius_mm[k],
        "coils": helix.coils[k],
    }


def run(args: argparse.Namespace) -> None:
    """Render the experiment ``args`` asks for into ``args.out``."""
    quiet_decoders()
    plan = _plan(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    actuator, response = plan.actuator, plan.response
    side_t = np.arange(plan.frame_count) / plan.fps
    iso_t = side_t + plan.iso_offset_s
    side_helix = response.helix(actuator, side_t)
    iso_helix = response.helix(actuator, iso_t)

    cameras = motion_cameras(actuator, response, plan.rig, iso_offset_s=plan.iso_offset_s)
    side, iso = cameras["side"], cameras["iso"]

    tip = backbone(side_helix, np.array([1.0]))[:, 0]
    iso_tip = backbone(iso_helix, np.array([1.0]))[:, 0]
    side_px, iso_px, iso_frame_px = side.project(tip), iso.project(tip), iso.project(iso_tip)

    camera_docs = {"side": side.to_dict(), "iso": iso.to_dict()}
    del camera_docs["side"]["offset_s"]  # the side camera is the reference clock
    if args.omit_iso_offset:
        del camera_docs["iso"]["offset_s"]
    if args.method == "marker":
        tracking: dict[str, Any] = {"method": "marker", "marker": MARKER_HSV}
    else:
        tracking = {
            "method": "markerless",
            "initial_tip_px": {"side": side_px[0], "iso": iso_frame_px[0]},
        }
    metadata = {
        "label": f"synthetic {actuator.outer_diameter_mm:g}mm {response.voltage_v:g}V "
        f"seed {args.seed}",
        "actuator": actuator.to_dict(),
        "voltage_v": response.voltage_v,
        "onset_s": response.onset_s if args.record_onset else None,
        "cameras": camera_docs,
        "tracking": tracking,
        "reconstruct": {"model": "fixed-length", "links": 60, "torsion_factor": 0.0},
    }
    truth = {
        "actuator": actuator.to_dict(),
        "response": dataclasses.asdict(response),
        "voltage_v": response.voltage_v,
        "onset_s": response.onset_s,
        "iso_offset_s": plan.iso_offset_s,
        "fps": plan.fps,
        "frame_count": plan.frame_count,
        "image_size": list(plan.rig.image_size),
        "method": args.method,
        "seed": args.seed,
        "style": dataclasses.asdict(plan.style),
        "conditions": plan.conditions.to_dict(),
        "codec": {"name": plan.codec, "crf": plan.crf},
        "marker_hidden_frames": list(plan.hidden),
        "frames": [
            {
                "t_s": side_t[k],
                "tip_mm": tip[k],
                "side_px": side_px[k],
                "iso_px": iso_px[k],
                **_helix_record(side_helix, k),
            }
            for k in range(plan.frame_count)
        ],
        "iso_frames": [
            {"t_s": iso_t[k], "tip_mm": iso_tip[k], "iso_px": iso_frame_px[k]}
            for k in range(plan.frame_count)
        ],
    }

    s = render_stations(response.helix(actuator, np.concatenate([side_t, iso_t])))
    conditions = plan.conditions
    bench = None
    if conditions.on_bench:
        envelope, path = motion_envelope(actuator, response), tip_path(actuator, response)
        bench = lay_bench(conditions, actuator, envelope, path, cameras, args.seed)
    staging = make_staging(out)
    try:
        with Bar("synth") as bar:
            views = (("side", side, side_t), ("iso", iso, iso_t))
            for view, (name, camera, t) in enumerate(views):
                renderer = ViewRenderer(
                    camera,
                    actuator,
                    s,
                    plan.style,
                    seed=args.seed,
                    conditions=conditions,
                    bench=bench,
                    fps=plan.fps,
                )
                frames = _counted(
                    renderer.exposed_frames(response, t, plan.hidden), plan.frame_count, view, bar
                )
                write_video(
                    staging / f"{name}.mp4", frames, plan.fps, codec=plan.codec, crf=plan.crf
                )
        (staging / "metadata.json").write_bytes(canonical_json(metadata))
        (staging / "truth.json").write_bytes(canonical_json(truth))
        if not out.exists():
            staging.rename(out)
        else:
            for name in OUTPUTS:
                os.replace(staging / name, out / name)
    except OSError as e:
        raise InputError(f"cannot write to {out}: {e.strerror}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    print(f"wrote {', '.join(OUTPUTS)} to {out}")


def _counted(frames: Iterator[np.ndarray], count: int, view: int, bar: Bar) -> Iterator:
    """``frames``, moving ``bar`` along: the side view is its first half, the iso its second."""
    for k, frame in enumerate(frames):
        bar.update((view + k / count) / 2, f"synth {('side', 'iso')[view]}")
        yield frame


class _Refusing(Parser):
    def error(self, message: str) -> NoReturn:
        raise InputError(message)


def parse(argv: Sequence[str]) -> argparse.Namespace:
    """The synth options from ``argv`` (for ``helixlab demo``); InputError when they are bad."""
    parser = _Refusing(prog="helixlab synth")
    _add_options(parser)
    return parser.parse_args(argv)
