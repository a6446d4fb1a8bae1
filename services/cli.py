"""The ``helixlab`` command line (the README's command line).

Bad input to any command is one line on stderr naming the problem, exit status 2, and nothing
half-written in the output folder. ``track`` (and ``submit --wait``) exit 3 when the track
failed the quality gates, with every output still written.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from services import client_cli

EXIT_BAD_INPUT = 2
#: the track was written but failed the quality gates (reprojection error, lost frames)
EXIT_QUALITY_FAILED = client_cli.EXIT_QUALITY_FAILED

#: the inverse-kinematics models of ``pipeline.kinematics.MODELS`` (a test holds them equal),
#: written out so that building the parser imports no numpy
MODELS = ("fixed-length", "fixed-radii")

#: the commands other modules define, and the one line ``helixlab --help`` shows for each (a
#: test holds them to the modules' own). A module is imported only when one of its commands
#: runs or shows its own help: the science and the database stay unimported for the rest, so
#: ``helixlab --help`` answers at once.
LAZY_COMMANDS = {
    "services.synth": {"synth": "render a synthetic dual-camera experiment"},
    "services.service_cli": {
        "serve": "the service: API and a worker",
        "worker": "a worker alone, for scale-out",
        "token": "API tokens",
        "migrate": "bring the database schema up to date",
        "demo": "submit the paper's diameters at two voltages",
    },
}


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in ``--help``, except the ones that mean "not given"."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        unset = action.default is None or action.default is False or action.default == ""
        if unset or action.required:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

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
    from services.files import write_folder
    from services.progress import Bar

    with Bar("model: fit") as bar:
        files = _model_files(args, bar)
    write_folder(args.out, files)
    print(f"wrote {', '.join(files)} to {args.out}")


def _model_files(args: argparse.Namespace, bar) -> dict[str, bytes]:
    from pipeline.actuator import Actuator
    from pipeline.fit import FailedFit, check_track, fit_trajectory
    from pipeline.model import export_meshes, reconstruct, reconstruction_document
    from pipeline.serialize import canonical_json
    from services.files import InputError, read_json, read_tip_csv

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
    bar.update(0.2, "model: reconstruct")
    rec = reconstruct(tip, actuator, model=args.model)
    bar.update(0.4, "model: meshes")
    meshes = export_meshes(rec, t_s, actuator)
    bar.update(0.9, "model: documents")
    return {
        "fit.json": canonical_json(fit.to_dict()),
        "reconstruction.json": canonical_json(
            reconstruction_document(rec, t_s, actuator, links=args.links)
        ),
        **meshes.files,
    }


def run_track(args: argparse.Namespace) -> int:
    """Track the tip in both videos and triangulate it; exit 3 when the quality gates fail."""
    from pipeline.serialize import canonical_json
    from pipeline.stages import triangulate_document
    from pipeline.stereo import track_csv
    from services.files import InputError, write_folder
    from services.jobs.catalogue import stage_params, track_camera
    from services.metadata import cameras_in_base_frame, parse_metadata, stage_defaults
    from services.progress import Bar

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
    documents = {}
    with Bar("track side") as bar:
        for view, (camera, path) in enumerate((("side", args.side), ("iso", args.iso))):
            bar.update(view / 2, f"track {camera}")
            documents[camera] = track_camera(
                Path(path),
                camera,
                params["track"],
                lambda fraction, view=view: bar.update((view + fraction) / 2),
            )
    document = triangulate_document(documents["side"], documents["iso"], params["triangulate"])
    write_folder(
        args.out, {"track.csv": track_csv(document), "track.json": canonical_json(document)}
    )
    quality = document["quality"]
    verdict = "passed" if quality["passed"] else "failed: " + "; ".join(quality["reasons"])
    print(f"wrote track.csv, track.json to {args.out} (quality {verdict})")
    return 0 if quality["passed"] else EXIT_QUALITY_FAILED


class _VersionAction(argparse.Action):
    """``--version``: what ``services.version`` says, read only when asked (it runs git)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_args: object) -> None:
        from services.version import version_line

        print(version_line())
        parser.exit(0)


#: ``build_parser``'s ``command`` for a parser with every command's options
EVERY_COMMAND = "*"


def build_parser(command: str | None = EVERY_COMMAND) -> argparse.ArgumentParser:
    """The ``helixlab`` parser; of the other modules' commands, only ``command``'s module is
    imported to add its options (every module's with ``EVERY_COMMAND``, none with None)."""
    parser = _Parser(
        prog="helixlab",
        description="Kinematic models of helix-forming actuators from two-camera videos.",
    )
    parser.add_argument(
        "--version",
        action=_VersionAction,
        help="the package version and the git commit it was built from",
    )
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    model = commands.add_parser(
        "model",
        help="fitted model, reconstruction and meshes from a measured tip trajectory",
        description="From a tip trajectory (CSV t_s,x_mm,y_mm,z_mm in the base frame) write "
        "fit.json, reconstruction.json, final.stl, final.glb, animated.glb and rest.stl.",
    )
    model.add_argument(
        "--actuator", type=Path, required=True, help="actuator.json (docs/rig-and-metadata.md)"
    )
    model.add_argument("--tip", type=Path, required=True, help="tip trajectory CSV")
    model.add_argument("--out", type=Path, required=True, help="output folder")
    model.add_argument(
        "--model", choices=MODELS, default="fixed-length", help="inverse kinematics (docs/model.md)"
    )
    model.add_argument("--links", type=_positive_int, default=60, help="kinematic links")
    model.add_argument(
        "--voltage-v", type=_finite_float, default=None, help="the step's voltage, for fit.json"
    )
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
        "DIR/track.csv (t_s,x_mm,y_mm,z_mm, pixels, error, confidence) and DIR/track.json. "
        "Exit status 3 when the track fails the quality gates (reprojection error, lost "
        "frames; the reasons are printed and in track.json): the outputs are written all the "
        "same.",
    )
    track.add_argument("--side", type=Path, required=True, help="the side camera's video")
    track.add_argument("--iso", type=Path, required=True, help="the iso camera's video")
    track.add_argument(
        "--metadata", type=Path, required=True, help="metadata.json (docs/rig-and-metadata.md)"
    )
    track.add_argument("--out", type=Path, required=True, help="output folder")
    track.set_defaults(run=run_track)

    for module, helps in LAZY_COMMANDS.items():
        if command == EVERY_COMMAND or command in helps:
            _add_module_commands(importlib.import_module(module), commands)
        else:
            for name, line in helps.items():
                commands.add_parser(name, help=line)
    client_cli.add_parsers(commands)
    return parser


def _add_module_commands(module, commands) -> None:
    if module.__name__ == "services.synth":
        module.add_parser(commands)
    else:
        module.add_parsers(commands, _Parser, _positive_int, _finite_float)


def _command(argv: Sequence[str]) -> str | None:
    """The command ``argv`` names: its first word that is no option (``helixlab``'s own
    options, --help and --version, take no value)."""
    return next((word for word in argv if not word.startswith("-")), None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command(argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already printed on one line
        return int(e.code or 0)
    from services.files import InputError

    try:
        status = args.run(args)
    except (InputError, ValueError) as e:
        message = " ".join(str(e).split())  # one line, whatever the message held
        print(f"helixlab {args.command}: error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return status or 0


if __name__ == "__main__":
    sys.exit(main())
