"""The ``helixlab`` command line (the README's command line).

Bad input to any command is one line on stderr naming the problem, exit status 2, and nothing
half-written in the output folder.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from pipeline.actuator import Actuator
from pipeline.fit import FailedFit, check_track, fit_trajectory
from pipeline.kinematics import MODELS
from pipeline.model import export_meshes, reconstruct, reconstruction_document
from pipeline.serialize import canonical_json
from pipeline.stages import triangulate_document
from pipeline.stereo import track_csv
from services import service_cli, synth
from services.files import InputError, read_json, read_tip_csv, write_folder
from services.metadata import cameras_in_base_frame, parse_metadata, stage_defaults
from services.stages import stage_params, track_camera

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        # one line, like every other refusal of this command
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"not finite: {text!r}")
    return value


def run_model(args: argparse.Namespace) -> None:
    """Fit, reconstruct and mesh a measured tip trajectory."""
    data = read_json(args.actuator, "actuator")
    try:
        actuator = Actuator.from_dict(data)
    except ValueError as e:
        raise InputError(f"actuator {args.actuator}: {e}") from None
    t_s, tip, _lost = read_tip_csv(args.tip)
    try:
        t_s, tip = check_track(t_s, tip)
    except ValueError as e:
        raise InputError(f"tip track {args.tip}: {e}") from None
    fit = fit_trajectory(t_s, tip, onset_s=args.onset_s, voltage_v=args.voltage_v)
    if isinstance(fit, FailedFit):
        raise InputError(f"tip track {args.tip}: the quintic cannot be fitted: {fit.reason}")
    rec = reconstruct(tip, actuator, model=args.model)
    meshes = export_meshes(rec, t_s, actuator)
    files = {
        "fit.json": canonical_json(fit.to_dict()),
        "reconstruction.json": canonical_json(
            reconstruction_document(rec, t_s, actuator, links=args.links)
        ),
        **meshes.files,
    }
    write_folder(args.out, files)
    print(f"wrote {', '.join(files)} to {args.out}")


def run_track(args: argparse.Namespace) -> None:
    """Track the tip in both videos and triangulate it (``helixlab track``, in the README)."""
    try:
        text = Path(args.metadata).read_bytes()
    except OSError as e:
        raise InputError(f"cannot read metadata {args.metadata}: {e.strerror}") from None
    try:
        metadata = parse_metadata(text)
    except ValueError as e:
        raise InputError(f"metadata {args.metadata}: {e}") from None
    if metadata.cameras is None:
        raise InputError(
            f"metadata {args.metadata}: calibration_id names a calibration of the service; "
            "give the cameras themselves to track from the command line"
        )
    try:
        cameras, _placement = cameras_in_base_frame(metadata, metadata.cameras.model_dump())
    except ValueError as e:
        raise InputError(f"metadata {args.metadata}: {e}") from None
    params = stage_params(stage_defaults(metadata, cameras))
    documents = {
        camera: track_camera(Path(path), camera, params["track"], lambda fraction: None)
        for camera, path in (("side", args.side), ("iso", args.iso))
    }
    document = triangulate_document(documents["side"], documents["iso"], params["triangulate"])
    write_folder(
        args.out, {"track.csv": track_csv(document), "track.json": canonical_json(document)}
    )
    quality = document["quality"]
    verdict = "passed" if quality["passed"] else "failed: " + "; ".join(quality["reasons"])
    print(f"wrote track.csv, track.json to {args.out} (quality {verdict})")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="helixlab", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    model = commands.add_parser(
        "model",
        help="fitted model, reconstruction and meshes from a measured tip trajectory",
        description="From a tip trajectory (CSV t_s,x_mm,y_mm,z_mm in the base frame) write "
        "fit.json, reconstruction.json, final.stl, final.glb, animated.glb and rest.stl.",
    )
    model.add_argument("--actuator", type=Path, required=True, help="actuator.json (see docs/)")
    model.add_argument("--tip", type=Path, required=True, help="tip trajectory CSV")
    model.add_argument("--out", type=Path, required=True, help="output folder")
    model.add_argument("--model", choices=MODELS, default="fixed-length")
    model.add_argument("--links", type=_positive_int, default=60, help="kinematic links")
    model.add_argument("--voltage-v", type=_finite_float, default=None)
    model.add_argument(
        "--onset-s",
        type=_finite_float,
        default=None,
        help="time of the voltage step; detected from the motion when left out",
    )
    model.set_defaults(run=run_model)

    track = commands.add_parser(
        "track",
        help="3D tip track from the side and iso videos",
        description="Track the tip in both videos, put them on one clock and triangulate: "
        "DIR/track.csv (t_s,x_mm,y_mm,z_mm, pixels, error, confidence) and DIR/track.json.",
    )
    track.add_argument("--side", type=Path, required=True, help="the side camera's video")
    track.add_argument("--iso", type=Path, required=True, help="the iso camera's video")
    track.add_argument("--metadata", type=Path, required=True, help="metadata.json (see docs/)")
    track.add_argument("--out", type=Path, required=True, help="output folder")
    track.set_defaults(run=run_track)

    synth.add_parser(commands)
    service_cli.add_parsers(commands, _Parser, _positive_int, _finite_float)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already printed on one line
        return int(e.code or 0)
    try:
        args.run(args)
    except (InputError, ValueError) as e:
        message = " ".join(str(e).split())  # one line, whatever the message held
        print(f"helixlab {args.command}: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
