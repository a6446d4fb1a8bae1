"""The whole job, stage by stage: the two that read videos, then ``pipeline.stages``'s.

``ingest`` and ``track`` open the video files they are handed
(:class:`services.media.video.VideoFile`: the blob store's path and the limits it is decoded
under); the rest are pure. ``stage_params`` turns an experiment's metadata and a run's
overrides into every stage's validated params.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from pipeline.calibration import CAMERA_NAMES
from pipeline.serialize import canonical_json
from pipeline.stages import (
    EXPORT_DEFERRED,
    EXPORT_INPUTS,
    EXPORT_OUTPUTS,
    FIT,
    RECONSTRUCT,
    TRIANGULATE,
    VIDEO_INPUTS,
    ExportParams,
    IngestParams,
    Progress,
    Stage,
    StageFailed,
    TrackParams,
    deferred_export_files,
    export_files,
    params_from_dict,
)
from pipeline.stereo import camera_track_document, track_csv
from pipeline.tolerances import TOL
from pipeline.tracking import interpolate_gaps, track_marker, track_markerless
from services.media.video import (
    VideoError,
    VideoFile,
    VideoLimits,
    frame_count_hint,
    read_frames,
    scan_video,
)

T = TypeVar("T")
#: the two cameras, in the order their errors are told
CAMERAS = CAMERA_NAMES


def _both_cameras(work: Callable[[str, Progress], T], progress: Progress) -> dict[str, T]:
    """``work(camera, progress)`` for the side and the iso camera at once, a thread each.

    Decoding lets go of the GIL, so the two videos take about one video's time on two cores;
    ``progress`` hears the mean of the two. The side camera's error is raised before the iso's,
    as when they ran one after the other.
    """
    fractions = dict.fromkeys(CAMERAS, 0.0)
    lock = threading.Lock()

    def report(camera: str, fraction: float) -> None:
        with lock:  # one report at a time: a progress bar draws it
            fractions[camera] = fraction
            progress(sum(fractions.values()) / len(fractions))

    with ThreadPoolExecutor(len(CAMERAS), thread_name_prefix="camera") as pool:
        futures = {c: pool.submit(work, c, functools.partial(report, c)) for c in CAMERAS}
        return {camera: future.result() for camera, future in futures.items()}


def _video(inputs: Mapping[str, Any], camera: str) -> VideoFile:
    """The camera's video among a stage's inputs; a bare path is decoded under the default
    limits."""
    video = inputs[f"{camera}.video"]
    return video if isinstance(video, VideoFile) else VideoFile(Path(video))


def run_ingest(inputs: Mapping[str, Any], params: IngestParams, progress: Progress) -> dict:
    sizes = {"side": params.side_size, "iso": params.iso_size}

    def probe(camera: str, progress: Progress) -> dict[str, Any]:
        video = _video(inputs, camera)
        try:
            info = scan_video(video.path, expected_size=sizes[camera], limits=video.limits)
        except VideoError as e:
            # the reason alone: the path is the blob store's, and a job's error is shown to users
            raise StageFailed(f"{camera} video: {e.reason}") from None
        progress(1.0)
        return {
            "frame_count": info.frame_count,
            "width": info.width,
            "height": info.height,
            "fps": info.fps,
            "duration_s": info.duration_s,
            "timestamps_source": info.timestamps_source,
        }

    return {"ingest.json": canonical_json(_both_cameras(probe, progress))}


# 2: the videos described from their packets (services.media.video.scan_video), the first frame
# decoded; the track stage decodes the rest, with its checks
INGEST = Stage("ingest", 2, IngestParams, VIDEO_INPUTS, ("ingest.json",), run_ingest)


def track_camera(
    path: Path,
    camera: str,
    params: TrackParams,
    progress: Progress,
    limits: VideoLimits | None = None,
) -> dict[str, Any]:
    """One camera's pixel track document, reading its video frame by frame (under ``limits``,
    the settings' defaults when left out)."""
    size = params.side_size if camera == "side" else params.iso_size
    # read_frames checks the size, every frame and the end itself: ingest decoded only the
    # first frame (scan_video)
    total = frame_count_hint(path)
    times: list[float] = []

    described: list = []

    def images():
        for frame in read_frames(path, expected_size=size, described=described, limits=limits):
            times.append(frame.t_s)
            yield frame.image

    def report(done: int, total: int | None) -> None:
        progress(done / total if total else 0.0)

    try:
        if params.method == "marker":
            track = track_marker(
                images(),
                params.hsv_low,
                params.hsv_high,
                rest_px=getattr(params, f"rest_tip_px_{camera}"),
                roi_px=params.roi(camera),
                progress=report,
                total=total,
            )
        else:
            initial = getattr(params, f"initial_tip_px_{camera}")
            track = track_markerless(
                images(),
                initial,
                roi_px=params.roi(camera),
                body_px=body_px(params, camera),
                progress=report,
                total=total,
            )
    except VideoError as e:
        raise StageFailed(f"{camera} video: {e.reason}") from None
    if params.interpolate_max_gap:
        track = interpolate_gaps(track, params.interpolate_max_gap, times)
    return camera_track_document(camera, times, track, described[0].timestamps_source)


def track_cameras(
    videos: Mapping[str, VideoFile], params: TrackParams, progress: Progress
) -> dict[str, dict[str, Any]]:
    """Both cameras' pixel track documents (:func:`track_camera`), tracked at once."""

    def track(camera: str, progress: Progress) -> dict[str, Any]:
        video = videos[camera]
        return track_camera(video.path, camera, params, progress, video.limits)

    return _both_cameras(track, progress)


def body_px(params: TrackParams, camera: str) -> np.ndarray | None:
    """The strip behind the clicked first-frame tip, (N, 2) px: the rest body's points
    (``rest_body_px``) moved by as much as the click is from the rest tip's projection, so
    that a rig placed a few pixels off still reads the strip; None when either is unknown."""
    body = getattr(params, f"rest_body_px_{camera}")
    rest = getattr(params, f"rest_tip_px_{camera}")
    initial = getattr(params, f"initial_tip_px_{camera}")
    if body is None or rest is None or initial is None:
        return None
    return np.asarray(body, dtype=np.float64) + (np.asarray(initial) - np.asarray(rest))


def run_track(inputs: Mapping[str, Any], params: TrackParams, progress: Progress) -> dict:
    videos = {camera: _video(inputs, camera) for camera in CAMERAS}
    documents = track_cameras(videos, params, progress)
    return {f"{camera}_track.json": canonical_json(documents[camera]) for camera in CAMERAS}


# 2: the marker tracker starts where the tip rests, refuses blobs that are not round or
# belong to the still background; the markerless alignment leaves out the still background;
# both keep to roi_px
# 3: markerless aligns the strip's silhouette, by its colour read just behind the tip; the
# marker's blob takes in pixels just past its hue range (H.264); a still tip the rig misplaces
# is the static blob that moves, its first frames revised
TRACK = Stage(
    "track", 3, TrackParams, VIDEO_INPUTS, ("side_track.json", "iso_track.json"), run_track
)


def run_export(inputs: Mapping[str, Any], params: ExportParams, progress: Progress) -> dict:
    try:
        return export_files(inputs, params, progress)
    except ValueError as e:  # a reconstruction the meshes cannot be made from
        raise StageFailed(f"export: {e}") from None


def make_export(inputs: Mapping[str, Any], params: ExportParams, names: tuple[str, ...]) -> dict:
    """The export's deferred outputs ``names``: figures, and the record with the videos' frames."""

    def images() -> dict[str, Any]:
        videos = {camera: _video(inputs, camera) for camera in CAMERAS}
        return {
            camera: (
                (frame.t_s, frame.image) for frame in read_frames(video.path, limits=video.limits)
            )
            for camera, video in videos.items()
        }

    try:
        return deferred_export_files(
            inputs, params, names, images if params.record_images else None
        )
    except VideoError as e:
        camera = "side" if str(e.path) == str(_video(inputs, "side").path) else "iso"
        raise StageFailed(f"record.mcap images: {camera} video: {e.reason}") from None
    except ValueError as e:  # documents the record or a figure cannot be drawn from
        raise StageFailed(f"export: {e}") from None


# 3: print-ready figures (7.16 in at 300 dpi, pHYs, Okabe–Ito colours, text at 7 pt or more)
EXPORT = Stage(
    "export",
    3,
    ExportParams,
    EXPORT_INPUTS,
    EXPORT_OUTPUTS,
    run_export,
    deferred=EXPORT_DEFERRED,
    make=make_export,
)

#: the job's stages, in order
PIPELINE: tuple[Stage, ...] = (INGEST, TRACK, TRIANGULATE, FIT, RECONSTRUCT, EXPORT)
STAGES = {stage.name: stage for stage in PIPELINE}


# -- imported tracks (services.media.tracks) --------------------------------------------------

#: the input of an imported track's run: the document ``services.media.tracks`` made at upload
IMPORTED_TRACK = "imported_track.json"


@dataclass(frozen=True)
class ImportParams:
    """The import stage's one quality gate: the share of rows without a tip (the lab's own
    tracker judged the rest); as ``triangulate``'s."""

    max_lost_fraction: float = TOL.quality_max_lost_fraction

    def __post_init__(self) -> None:
        if not 0 <= self.max_lost_fraction <= 1:
            raise ValueError("params.import.max_lost_fraction must be 0 to 1")


def run_import(inputs: Mapping[str, Any], params: ImportParams, progress: Progress) -> dict:
    """The imported track as ``triangulate`` would have written it, with its quality gate,
    and camera tracks without pixels (the record's image channels stay empty)."""
    document = json.loads(inputs[IMPORTED_TRACK])
    quality = document["quality"]
    lost, most = quality["lost_fraction"], params.max_lost_fraction
    passed = lost <= most
    reason = f"{100 * lost:.3g} % of frames lost, more than {100 * most:.3g} %"
    quality["gates"] = [
        {"name": "lost_fraction", "value": lost, "threshold": most, "passed": passed}
    ]
    quality["passed"], quality["reasons"] = passed, [] if passed else [reason]
    times = [f["t_s"] for f in document["frames"]]
    cameras = {
        f"{camera}_track.json": canonical_json(
            {
                "camera": camera,
                "t_s": times,
                "px": [None] * len(times),
                "confidence": [0.0] * len(times),
                "lost": [True] * len(times),
                "interpolated": [False] * len(times),
                "timestamps_source": "imported",
            }
        )
        for camera in ("side", "iso")
    }
    progress(1.0)
    return {
        "track.json": canonical_json(document),
        "track.csv": track_csv(document),
        **cameras,
    }


IMPORT = Stage(
    "import",
    1,
    ImportParams,
    (IMPORTED_TRACK,),
    ("track.json", "track.csv", "side_track.json", "iso_track.json"),
    run_import,
)
#: export without the videos: the record has no images (``record_images`` is false)
IMPORTED_EXPORT = dataclasses.replace(
    EXPORT, inputs=tuple(name for name in EXPORT_INPUTS if name not in VIDEO_INPUTS)
)
#: the stages of an imported track's run, in order: the science from the fit on
IMPORTED_PIPELINE: tuple[Stage, ...] = (IMPORT, FIT, RECONSTRUCT, IMPORTED_EXPORT)


def pipeline_of(imported: bool) -> tuple[Stage, ...]:
    """The stages of a run: of an imported track, or of videos."""
    return IMPORTED_PIPELINE if imported else PIPELINE


def stage_params(
    defaults: Mapping[str, Mapping[str, Any]],
    overrides: Mapping[str, Any] | None = None,
    pipeline: tuple[Stage, ...] = PIPELINE,
) -> dict[str, Any]:
    """Every stage's params: ``defaults`` (from the metadata) with ``overrides`` on top.

    ``overrides`` maps stage names to partial params (``{"fit": {"degree": 4}}``); an unknown
    stage or field, or a wrong value, raises ValueError naming it (``params.fit.degree …``).
    ``pipeline`` is the run's stages (:func:`pipeline_of`).
    """
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - {stage.name for stage in pipeline})
    if unknown:
        raise ValueError(f"params: unknown stage(s) {', '.join(unknown)}")
    params = {}
    for stage in pipeline:
        given = overrides.get(stage.name, {})
        if not isinstance(given, Mapping):
            raise ValueError(f"params.{stage.name} must be an object")
        merged = {**defaults.get(stage.name, {}), **given}
        params[stage.name] = params_from_dict(stage.params, merged, f"params.{stage.name}")
    return params
