"""``helixlab model`` and ``helixlab track``: the science on files of this computer, without a
service. Their modules are imported when they run, so that ``--help`` answers at once."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from services.cli.parser import EXIT_QUALITY_FAILED, add_command, finite_float, positive_int

#: the inverse-kinematics models of ``pipeline.kinematics.MODELS`` (a test holds them equal),
#: written out so that building the parser imports no numpy
MODELS = ("fixed-length", "fixed-radii")


def settings():  # -> services.settings.Settings
    """The service's settings from the environment: a video's limits hold here too."""
    from services.media.files import InputError
    from services.settings import Settings

    try:
        return Settings()
    except Exception as e:
        raise InputError(f"bad setting: {' '.join(str(e).split())}") from None


def run_model(args: argparse.Namespace) -> None:
    """Fit, reconstruct and mesh a measured tip trajectory."""
    from services.cli.progress import Bar
    from services.media.files import write_folder

    with Bar("model: fit") as bar:
        files = _model_files(args, bar)
    write_folder(args.out, files)
    print(f"wrote {', '.join(files)} to {args.out}")


def _model_files(args: argparse.Namespace, bar) -> dict[str, bytes]:
    from pipeline.actuator import Actuator
    from pipeline.fit import FailedFit, check_track, fit_trajectory
    from pipeline.model import export_meshes, reconstruct, reconstruction_document
    from pipeline.serialize import canonical_json
    from services.media.files import InputError, read_json, read_tip_csv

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
    from services.cli.progress import Bar
    from services.jobs.catalogue import stage_params, track_cameras
    from services.media.files import InputError, write_folder
    from services.media.video import VideoFile, VideoLimits, quiet_decoders
    from services.metadata import cameras_in_base_frame, parse_metadata, stage_defaults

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
    limits = VideoLimits.of(settings())
    quiet_decoders()
    videos = {"side": VideoFile(Path(args.side), limits), "iso": VideoFile(Path(args.iso), limits)}
    # both at once, as a job's track stage does: decoding lets go of the GIL, so the two
    # videos take about one video's time on two cores
    with Bar("track side + iso") as bar:
        documents = track_cameras(videos, params["track"], bar.update)
    document = triangulate_document(documents["side"], documents["iso"], params["triangulate"])
    write_folder(
        args.out, {"track.csv": track_csv(document), "track.json": canonical_json(document)}
    )
    quality = document["quality"]
    verdict = "passed" if quality["passed"] else "failed: " + "; ".join(quality["reasons"])
    print(f"wrote track.csv, track.json to {args.out} (quality {verdict})")
    return 0 if quality["passed"] else EXIT_QUALITY_FAILED


def add_parsers(commands: Any) -> None:
    model = add_command(
        commands,
        "model",
        run_model,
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
    model.add_argument("--links", type=positive_int, default=60, help="kinematic links")
    model.add_argument(
        "--voltage-v", type=finite_float, default=None, help="the step's voltage, for fit.json"
    )
    model.add_argument(
        "--onset-s",
        type=finite_float,
        default=None,
        help="time of the voltage step; detected from the motion when left out",
    )

    track = add_command(
        commands,
        "track",
        run_track,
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
