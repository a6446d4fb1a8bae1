"""The job's versioned stages (README): each a name, a version, a params model and a pure run.

A stage reads named artifacts (bytes, or the path of a video it is handed) and returns named
artifacts as bytes, serialised canonically so that a rerun is byte-identical. Its cache key
is the sha256 of a canonical dump of its name, version, params and sorted input digests —
nothing else — so changing what a stage outputs means bumping its version (the golden-digest
tests in ``tests/pipeline/test_stages.py`` fail loudly when that is forgotten).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

# the meshes' names are the client's too; helixlab.names is standard library only
from helixlab.names import MESH_NAMES
from pipeline.actuator import Actuator
from pipeline.camera import CameraPair
from pipeline.figures import FIGURE_NAMES, experiment_figures
from pipeline.fit import FailedFit, fit_trajectory
from pipeline.kinematics import MODELS
from pipeline.mesh import MAX_MESH_VERTICES, MeshOptions
from pipeline.meshio import never_stopped
from pipeline.model import (
    ReconstructionDocument,
    export_meshes,
    reconstruct,
    reconstruction_document,
)
from pipeline.serialize import canonical_json
from pipeline.stereo import TrackDocument, track_csv, track_document
from pipeline.tolerances import TOL

Progress = Callable[[float], None]

MEDIA_TYPES = {
    ".json": "application/json",
    ".csv": "text/csv",
    ".stl": "model/stl",
    ".glb": "model/gltf-binary",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    # MCAP has no registered media type; this is the one Foxglove's tools use
    ".mcap": "application/x-mcap",
}


class StageFailed(ValueError):
    """The stage cannot produce its outputs from these inputs; the message says why."""


def media_type(name: str) -> str:
    """The media type of an artifact, by its name's suffix."""
    suffix = name[name.rfind(".") :] if "." in name else ""
    return MEDIA_TYPES.get(suffix, "application/octet-stream")


@dataclass(frozen=True)
class Stage:
    """One versioned stage.

    Attributes
    ----------
    name, version :
        Identity; bump ``version`` whenever the outputs for the same inputs change.
    params :
        A frozen dataclass whose defaults are the stage's; ``params_from_dict`` validates.
    inputs, outputs :
        Artifact names read and written.
    run :
        ``run(inputs, params, progress) -> {output name: bytes}``; ``progress(fraction)``.
        It makes every output but the deferred ones.
    deferred :
        Outputs made on first request instead of by the job, then stored by digest like the
        others (``services.jobs.run.deferred_output``): what only some users read and costs
        more than the rest of the job (the figures, the record). A reproduction makes them
        all, so that it compares every output.
    make :
        ``make(inputs, params, names) -> {name: bytes}`` for deferred ``names``, from the same
        inputs and params as ``run``; the bytes do not depend on which names are asked together.
    """

    name: str
    version: int
    params: type[Any]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    run: Callable[[Mapping[str, Any], Any, Progress], dict[str, bytes]]
    deferred: tuple[str, ...] = ()
    make: Callable[[Mapping[str, Any], Any, tuple[str, ...]], dict[str, bytes]] | None = None

    def __post_init__(self) -> None:
        if not set(self.deferred) <= set(self.outputs):
            raise ValueError(f"stage {self.name}: deferred outputs must be among its outputs")
        if self.deferred and self.make is None:
            raise ValueError(f"stage {self.name}: deferred outputs need a make function")

    def cache_key(self, params: Any, input_digests: Mapping[str, str]) -> str:
        """sha256 of the canonical (name, version, params, sorted input digests)."""
        missing = set(self.inputs) - set(input_digests)
        if missing:
            raise ValueError(f"stage {self.name} needs input(s) {', '.join(sorted(missing))}")
        dump = {
            "stage": self.name,
            "version": self.version,
            "params": dataclasses.asdict(params),
            "inputs": {name: input_digests[name] for name in sorted(self.inputs)},
        }
        return hashlib.sha256(canonical_json(dump)).hexdigest()


# -- params ---------------------------------------------------------------------------------


def _check(value: Any, annotation: Any, where: str) -> Any:
    """``value`` as the annotated type, or ValueError naming ``where``."""
    origin = typing.get_origin(annotation)
    if origin in (types.UnionType, typing.Union):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _check(value, option, where)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if errors else f"{where} must not be null")
    if origin is typing.Literal:
        choices = typing.get_args(annotation)
        if value not in choices:
            raise ValueError(f"{where} must be one of {', '.join(map(repr, choices))}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} must be a whole number")
        if not -(2**63) <= value < 2**63:
            raise ValueError(f"{where} is out of range")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where} must be a number")
        try:
            number = float(value)
        except OverflowError:  # an int past float's range
            raise ValueError(f"{where} must be finite") from None
        if not np.isfinite(number):
            raise ValueError(f"{where} must be finite")
        return number
    if annotation is str:
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string")
        return value
    if origin is tuple:
        item = typing.get_args(annotation)[0]
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where} must be a list")
        return tuple(_check(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if annotation is dict or origin is dict:
        if not isinstance(value, Mapping):
            raise ValueError(f"{where} must be an object")
        return dict(value)
    raise TypeError(f"unsupported params annotation {annotation!r} at {where}")


def params_from_dict(cls: type[Any], data: Mapping[str, Any], where: str = "params") -> Any:
    """An instance of the params dataclass ``cls`` from JSON-like ``data``.

    Unknown names and wrong types are refused with a ValueError naming the field (e.g.
    ``params.fit.degree must be a whole number``); missing names take their defaults.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"{where} must be an object")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)}")
    required = [
        f.name
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    for name in required:
        if name not in data:
            raise ValueError(f"{where}.{name} is required")
    values = {name: _check(data[name], hints[name], f"{where}.{name}") for name in data}
    return cls(**values)


# -- ingest and track (their runs read videos: services.jobs.catalogue) ---------------------

VIDEO_INPUTS = ("side.video", "iso.video")


@dataclass(frozen=True)
class IngestParams:
    side_size: tuple[int, ...]
    iso_size: tuple[int, ...]


@dataclass(frozen=True)
class TrackParams:
    side_size: tuple[int, ...]
    iso_size: tuple[int, ...]
    method: typing.Literal["marker", "markerless"] = "marker"
    hsv_low: tuple[int, ...] = (0, 120, 80)
    hsv_high: tuple[int, ...] = (10, 255, 255)
    initial_tip_px_side: tuple[float, ...] | None = None
    initial_tip_px_iso: tuple[float, ...] | None = None
    interpolate_max_gap: int = 0
    #: where the actuator moves in each view, [u0, v0, u1, v1] px (metadata ``roi_px``): the
    #: trackers look nowhere else
    roi_px_side: tuple[float, ...] | None = None
    roi_px_iso: tuple[float, ...] | None = None
    #: where the tip rests in each view, [u, v] px (``pipeline.rig.rest_tip_px`` through the
    #: cameras): the marker's first search, before the whole view
    rest_tip_px_side: tuple[float, ...] | None = None
    rest_tip_px_iso: tuple[float, ...] | None = None
    #: points on the strip just behind the resting tip in each view, [[u, v], …] px
    #: (``pipeline.rig.rest_body_px``): markerless tracking reads the strip's colour there
    rest_body_px_side: tuple[tuple[float, ...], ...] | None = None
    rest_body_px_iso: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        if self.method == "markerless" and (
            self.initial_tip_px_side is None or self.initial_tip_px_iso is None
        ):
            raise ValueError("params.track: markerless tracking needs initial_tip_px for both")
        if not 0 <= self.interpolate_max_gap <= 30:
            raise ValueError("params.track.interpolate_max_gap must be 0 to 30 frames")
        for camera, size in (("side", self.side_size), ("iso", self.iso_size)):
            box = getattr(self, f"roi_px_{camera}")
            if box is not None and not _box_within(box, size):
                raise ValueError(
                    f"params.track.roi_px_{camera} (roi_px.{camera}) must be [u0, v0, u1, v1] "
                    f"with 0 <= u0 < u1 <= {size[0]} and 0 <= v0 < v1 <= {size[1]}, the "
                    f"{size[0]}x{size[1]} image, got {list(box)}"
                )
            rest = getattr(self, f"rest_tip_px_{camera}")
            if rest is not None and len(rest) != 2:
                raise ValueError(f"params.track.rest_tip_px_{camera} must be [u, v] px")
            body = getattr(self, f"rest_body_px_{camera}")
            if body is not None and (not body or any(len(point) != 2 for point in body)):
                raise ValueError(f"params.track.rest_body_px_{camera} must be [[u, v], …] px")

    def roi(self, camera: str) -> tuple[float, float, float, float] | None:
        """The camera's region of interest, [u0, v0, u1, v1] px, or None for the whole view."""
        box = getattr(self, f"roi_px_{camera}")
        return None if box is None else tuple(box)


def _box_within(box: tuple[float, ...], size: tuple[int, ...]) -> bool:
    """``box`` is [u0, v0, u1, v1] inside an image of ``size`` (width, height) px."""
    if len(box) != 4 or len(size) != 2:
        return False
    u0, v0, u1, v1 = box
    return 0 <= u0 < u1 <= size[0] and 0 <= v0 < v1 <= size[1]


# -- triangulate ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TriangulateParams:
    cameras: dict[str, Any]
    #: the actuator's rest geometry places the tip: it anchors the refinement, scales the
    #: quality gates to the image and checks the rig
    actuator: dict[str, Any]
    #: the tracking method, whose reprojection gate it is (``params.track.method``)
    method: typing.Literal["marker", "markerless"] = "marker"
    iso_offset_s: float | None = None
    #: refine the cameras from the run itself (pipeline.refine) where that improves the fit
    refine: bool = True
    #: the clicked (docs/rig-and-metadata.md) points; the clamp's hold the refinement's origin
    base_points_px: dict[str, Any] | None = None
    #: a fixed reprojection gate, px; None scales it to the image (TOL, per method)
    max_rms_px: float | None = None
    max_lost_fraction: float = TOL.quality_max_lost_fraction
    #: the rig's sanity check: how far, as a share of the outer diameter, the first tracked
    #: tip may be from where the rig puts the tip at rest
    max_rest_fraction: float = TOL.quality_rest_max_fraction_of_diameter

    def __post_init__(self) -> None:
        self.camera_pair  # noqa: B018 (parsed here, so that bad cameras are refused at once)
        Actuator.from_dict(self.actuator)
        if self.base_points_px is not None:
            for view in ("side", "iso"):
                clamp = self.base_points_px.get(view, {}).get("clamp")
                if clamp is not None and not (
                    isinstance(clamp, list | tuple)
                    and len(clamp) == 2
                    and all(isinstance(v, int | float) and math.isfinite(v) for v in clamp)
                ):
                    raise ValueError(
                        f"params.triangulate.base_points_px.{view}.clamp must be [u, v] px"
                    )
        if self.max_rms_px is not None and not self.max_rms_px > 0:
            raise ValueError("params.triangulate.max_rms_px must be positive")
        if not 0 <= self.max_lost_fraction <= 1:
            raise ValueError("params.triangulate.max_lost_fraction must be 0 to 1")
        if not 0 < self.max_rest_fraction <= 100:
            raise ValueError("params.triangulate.max_rest_fraction must be in (0, 100]")

    @functools.cached_property
    def camera_pair(self) -> CameraPair:
        """``cameras`` parsed, once (the params stay the plain dict the cache key hashes)."""
        return CameraPair.from_dict(self.cameras)


def _clamp_points(base_points_px: Mapping[str, Any] | None) -> Mapping[str, Any] | None:
    """The clicked clamp of both views, or None when either is missing."""
    if base_points_px is None:
        return None
    views = [base_points_px.get(view) for view in ("side", "iso")]
    if not all(isinstance(v, Mapping) and v.get("clamp") is not None for v in views):
        return None
    return base_points_px


def triangulate_document(
    side_track: Mapping[str, Any], iso_track: Mapping[str, Any], params: TriangulateParams
) -> dict[str, Any]:
    """The track document (docs/rest.md) of the two cameras' pixel tracks, as the stage makes it."""
    return track_document(
        side_track,
        iso_track,
        params.camera_pair,
        iso_offset_s=params.iso_offset_s,
        actuator=Actuator.from_dict(params.actuator),
        method=params.method,
        refine=params.refine,
        base_points_px=_clamp_points(params.base_points_px),
        max_rms_px=params.max_rms_px,
        max_lost_fraction=params.max_lost_fraction,
        max_rest_fraction=params.max_rest_fraction,
    )


def run_triangulate(
    inputs: Mapping[str, Any], params: TriangulateParams, progress: Progress
) -> dict[str, bytes]:
    try:
        document = triangulate_document(
            json.loads(inputs["side_track.json"]), json.loads(inputs["iso_track.json"]), params
        )
    except ValueError as e:  # no onset to estimate the offset from, in one view or both
        raise StageFailed(str(e)) from None
    progress(1.0)
    return {"track.json": canonical_json(document), "track.csv": track_csv(document)}


# 2: the calibration refinement, and gates per method and scaled to the image; 3: an applied
# refinement without the clamp clicked says what it left to the given cameras
TRIANGULATE = Stage(
    "triangulate",
    3,
    TriangulateParams,
    ("side_track.json", "iso_track.json"),
    ("track.json", "track.csv"),
    run_triangulate,
)


# -- fit ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FitParams:
    degree: int = 5
    anchored: bool = False
    robust: bool = False
    onset_s: float | None = None
    window_s: float | None = None
    voltage_v: float | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.degree <= 9:
            raise ValueError(f"params.fit.degree must be between 1 and 9, got {self.degree}")
        if self.window_s is not None and self.window_s <= 0:
            raise ValueError(f"params.fit.window_s must be positive, got {self.window_s}")


def _tracked(track: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Times and tips of the frames of a track document that have a 3D tip."""
    try:
        t_s, tip = TrackDocument.from_dict(track).tips(whole=True)
    except ValueError as e:
        raise StageFailed(str(e)) from None
    if len(t_s) < 2:
        raise StageFailed(f"{len(t_s)} frame(s) with a 3D tip; at least 2 are needed")
    return t_s, tip


def run_fit(inputs: Mapping[str, Any], params: FitParams, progress: Progress) -> dict[str, bytes]:
    t_s, tip = _tracked(json.loads(inputs["track.json"]))
    fit = fit_trajectory(
        t_s,
        tip,
        onset_s=params.onset_s,
        window_s=params.window_s,
        degree=params.degree,
        anchored=params.anchored,
        robust=params.robust,
        voltage_v=params.voltage_v,
    )
    if isinstance(fit, FailedFit):
        raise StageFailed(f"the tip trajectory cannot be fitted: {fit.reason}")
    progress(1.0)
    return {"fit.json": canonical_json(fit.to_dict())}


FIT = Stage("fit", 1, FitParams, ("track.json",), ("fit.json",), run_fit)


# -- reconstruct ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ReconstructParams:
    actuator: dict[str, Any]
    model: typing.Literal["fixed-length", "fixed-radii"] = "fixed-length"
    links: int = 60
    torsion_factor: float = 0.0

    def __post_init__(self) -> None:
        Actuator.from_dict(self.actuator)
        if self.model not in MODELS:
            raise ValueError(f"params.reconstruct.model must be one of {', '.join(MODELS)}")
        if not 1 <= self.links <= 10_000:
            raise ValueError(f"params.reconstruct.links must be 1 to 10000, got {self.links}")


def run_reconstruct(
    inputs: Mapping[str, Any], params: ReconstructParams, progress: Progress
) -> dict[str, bytes]:
    actuator = Actuator.from_dict(params.actuator)
    t_s, tip = _tracked(json.loads(inputs["track.json"]))
    rec = reconstruct(tip, actuator, model=params.model, torsion_factor=params.torsion_factor)
    progress(1.0)
    document = reconstruction_document(rec, t_s, actuator, links=params.links)
    return {"reconstruction.json": canonical_json(document)}


RECONSTRUCT = Stage(
    "reconstruct",
    1,
    ReconstructParams,
    ("track.json",),
    ("reconstruction.json",),
    run_reconstruct,
)


# -- export ---------------------------------------------------------------------------------


#: what ``export`` reads: the videos (for the record's images) and every earlier document
EXPORT_INPUTS = (
    *VIDEO_INPUTS,
    "side_track.json",
    "iso_track.json",
    "track.json",
    "fit.json",
    "reconstruction.json",
)
FIGURE_FILES = tuple(f"{name}.{fmt}" for name in FIGURE_NAMES for fmt in ("png", "svg"))
RECORD_NAME = "record.mcap"
EXPORT_OUTPUTS = (*MESH_NAMES, *FIGURE_FILES, RECORD_NAME)
#: the animation: its keyframe basis (a few hundred frames of the whole mesh) was most of a
#: job's export, and of a 640×480 run's whole job as much as its tracking (bench/bench_job.py)
ANIMATION_NAME = "animated.glb"
#: made on first request (``Stage.deferred``): together they cost several times the rest of
#: the job, and many runs are only fitted, compared and meshed
EXPORT_DEFERRED = (ANIMATION_NAME, *FIGURE_FILES, RECORD_NAME)
#: the meshes the job makes itself
JOB_MESH_NAMES = tuple(name for name in MESH_NAMES if name not in EXPORT_DEFERRED)

#: per camera, (t_s on that camera's clock, BGR image) in order
Images = Mapping[str, Iterable[tuple[float, np.ndarray]]]


@dataclass(frozen=True)
class ExportParams:
    actuator: dict[str, Any]
    links: int | None = None
    thickness_scale: float = 1.0
    min_thickness_mm: float = 0.0
    time_s: float | None = None
    #: the metadata's cameras, for the record's calibrations, transforms and reprojected model tip
    cameras: dict[str, Any] | None = None
    #: leave the camera images out of record.mcap to keep it small
    record_images: bool = True
    jpeg_quality: int = 80

    def __post_init__(self) -> None:
        Actuator.from_dict(self.actuator)
        self.mesh_options()
        self.camera_pair  # noqa: B018 (parsed here, so that bad cameras are refused at once)
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(
                f"params.export.jpeg_quality must be 1 to 100, got {self.jpeg_quality}"
            )

    def mesh_options(self) -> MeshOptions:
        return MeshOptions(self.links, self.thickness_scale, self.min_thickness_mm)

    @functools.cached_property
    def camera_pair(self) -> CameraPair | None:
        """``cameras`` parsed, once; None without them."""
        return None if self.cameras is None else CameraPair.from_dict(self.cameras)


def mesh_files(
    reconstruction_json: bytes,
    params: ExportParams,
    max_vertices: int = MAX_MESH_VERTICES,
    checkpoint: Callable[[], None] = never_stopped,
    names: Iterable[str] = MESH_NAMES,
) -> dict[str, bytes]:
    """The meshes ``names`` (of ``MESH_NAMES``) of a reconstruction.json, with ``params``'
    options, the four of at most ``max_vertices`` vertices together
    (``pipeline.mesh.MeshBudgetError``); ``checkpoint`` as
    :func:`pipeline.model.export_meshes` calls it."""
    actuator = Actuator.from_dict(params.actuator)
    read = ReconstructionDocument.from_dict(json.loads(reconstruction_json))
    rec, t_s = read.reconstruction, read.t_s
    export = export_meshes(
        rec,
        t_s,
        actuator,
        params.mesh_options(),
        time_s=params.time_s,
        max_vertices=max_vertices,
        checkpoint=checkpoint,
        names=names,
    )
    return dict(export.files)


def export_files(
    inputs: Mapping[str, Any], params: ExportParams, progress: Progress
) -> dict[str, bytes]:
    """What the job's ``export`` makes: the meshes but the animation (``JOB_MESH_NAMES``).

    The animation, the figures and record.mcap are its deferred outputs
    (:func:`deferred_export_files`).
    """
    files = mesh_files(inputs["reconstruction.json"], params, names=JOB_MESH_NAMES)
    progress(1.0)
    return files


def deferred_export_files(
    inputs: Mapping[str, Any],
    params: ExportParams,
    names: Iterable[str],
    images: Callable[[], Images] | None = None,
) -> dict[str, bytes]:
    """The animation, figures and record.mcap of ``names`` (``EXPORT_DEFERRED``), from the
    run's documents.

    Each figure file is drawn alone (one figure in one format); ``images()`` gives the frames
    for the record's image channels (``services.jobs`` decodes them from the videos) and is
    called only when the record is asked for; without it the record has none.
    """
    names = tuple(names)
    unknown = sorted(set(names) - set(EXPORT_DEFERRED))
    if unknown:
        raise ValueError(f"export makes no deferred {', '.join(unknown)}")
    documents = {
        name: json.loads(inputs[name])
        for name in ("side_track.json", "iso_track.json", "track.json", "fit.json")
    }
    reconstruction = json.loads(inputs["reconstruction.json"])
    files = {}
    for file_name in names:
        if file_name == ANIMATION_NAME:
            files.update(mesh_files(inputs["reconstruction.json"], params, names=(file_name,)))
            continue
        if file_name == RECORD_NAME:
            # here: MCAP, protobuf and SciPy's rotations weigh on every process that imports
            # the stage catalogue (an idle API among them), and only an export writes a record
            from pipeline.record import record_bytes

            files[RECORD_NAME] = record_bytes(
                track=documents["track.json"],
                side_track=documents["side_track.json"],
                iso_track=documents["iso_track.json"],
                fit=documents["fit.json"],
                reconstruction=reconstruction,
                cameras=params.camera_pair,
                images=None if images is None else images(),
                jpeg_quality=params.jpeg_quality,
            )
            continue
        figure, fmt = file_name.rsplit(".", 1)
        files.update(
            experiment_figures(
                track=documents["track.json"],
                fit=documents["fit.json"],
                reconstruction=reconstruction,
                formats=(fmt,),
                names=(figure,),
            )
        )
    return files
