"""Request and response models, so ``/openapi.json`` documents every field."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field
from pydantic_core import PydanticCustomError
from sqlalchemy.orm import Session

from pipeline.stages import FIGURE_FILES
from services import experiments as ex
from services.models import Experiment, Job

V1 = "/api/v1"


def _as_utc(value: datetime) -> datetime:
    # SQLite hands back naive datetimes for what was stored as UTC
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value


#: a time stored as UTC, sent with its offset (RFC 3339), whichever database kept it
UtcDatetime = Annotated[datetime, AfterValidator(_as_utc)]


class ErrorOut(BaseModel):
    """Every refusal: 4xx (and 5xx) answers are this JSON."""

    detail: str = Field(description="what is wrong, naming the field, the limit or the thing")


ERROR_DESCRIPTIONS = {
    400: "Malformed request: a body that does not parse, a bad multipart framing or field",
    401: "No bearer token, or not one of this service's",
    403: "A read token where writing needs a write token",
    404: "No such experiment, job, calibration, result or file",
    409: "In conflict with what exists: an Idempotency-Key used for another request, nothing "
    "to reproduce",
    413: "Larger than a limit (HELIXLAB_MAX_UPLOAD_BYTES, HELIXLAB_MAX_METADATA_BYTES)",
    415: "Not multipart/form-data, or a file that is not a video (a ZIP for calibrations)",
    422: "A field is invalid; the detail names it",
    429: "Over the token's request rate (see Retry-After) or its jobs queued and running",
    503: "The blob store cannot be reached or is read-only",
    507: "The blob store is full",
}


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for error statuses, each answered with :class:`ErrorOut`.

    >>> sorted(errors(404, 401))
    [401, 404]
    """
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        out[status] = {"model": ErrorOut, "description": ERROR_DESCRIPTIONS[status]}
        if status == 429:
            out[status]["headers"] = {
                "Retry-After": {
                    "description": "seconds until the token may ask again (request rate only)",
                    "schema": {"type": "integer"},
                }
            }
    return out


class ExperimentCreated(BaseModel):
    experiment_id: str
    job_id: str


def _plain_numbers(params: dict[str, Any]) -> dict[str, Any]:
    """Refuse numbers no stage param can be: not finite, or too large for 64 bits."""
    stack: list[tuple[str, Any]] = [("params", params)]
    while stack:  # iteratively: json.loads nests deeper than a recursion here could
        where, value = stack.pop()
        if isinstance(value, dict):
            stack.extend((f"{where}.{key}", item) for key, item in value.items())
        elif isinstance(value, list):
            stack.extend((f"{where}[{i}]", item) for i, item in enumerate(value))
        elif isinstance(value, float) and not math.isfinite(value):
            raise PydanticCustomError("finite", "{where} must be finite", {"where": where})
        elif isinstance(value, int) and not -(2**63) <= value < 2**63:
            raise PydanticCustomError("too_large", "{where} is too large", {"where": where})
    return params


class RunRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    params: Annotated[dict[str, dict[str, Any]], AfterValidator(_plain_numbers)] = Field(
        default_factory=dict,
        description='per stage, the params to change, e.g. {"fit": {"degree": 4}}',
    )


class StageOut(BaseModel):
    name: str
    version: int
    status: str
    progress: float
    cache_hit: bool
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
    error: str | None


class JobOut(BaseModel):
    job_id: str
    experiment_id: str
    kind: str
    status: str = Field(description="queued, running, succeeded or failed")
    attempts: int
    error: str | None
    params: dict[str, Any]
    stages: list[StageOut]
    reproduction: dict[str, Any] | None = None


class RunQuality(BaseModel):
    """A run's verdict on its track's quality gates (the track's ``quality``, SPEC §5)."""

    passed: bool = Field(
        description="whether the track passed every quality gate; a failed run keeps its "
        "outputs but is left out of /models, /models/predict and /comparisons unless "
        "include_failed=true"
    )
    reasons: list[str] = Field(description="one sentence per gate failed; empty when passed")


class ExperimentOut(BaseModel):
    experiment_id: str
    label: str
    status: str
    outer_diameter_mm: float
    voltage_v: float
    metadata: dict[str, Any]
    base_frame: dict[str, Any] | None = Field(
        description="the base frame the cameras were moved by at upload (SPEC §5): source "
        "(base_points_px, base_frame or calibration), R and t_mm, with X_world = R·X_base + "
        "t_mm; null when the cameras were in the base frame already"
    )
    created_at: UtcDatetime
    latest_job_id: str | None
    quality: RunQuality | None = Field(
        description="the quality verdict of the newest succeeded run; null when no run has "
        "succeeded yet"
    )
    links: dict[str, str]


def job_out(session: Session, job: Job) -> dict[str, Any]:
    runs = {r.name: r for r in ex.stage_runs(session, job.id)}
    stages = []
    for stage in ex.PIPELINE:
        run = runs.get(stage.name)
        stages.append(
            {
                "name": stage.name,
                "version": stage.version,
                "status": run.status if run else "pending",
                "progress": run.progress if run else 0.0,
                "cache_hit": run.cache_hit if run else False,
                "started_at": run.started_at if run else None,
                "finished_at": run.finished_at if run else None,
                "error": run.error if run else None,
            }
        )
    return JobOut(
        job_id=job.id,
        experiment_id=job.experiment_id,
        kind=job.kind,
        status=job.status,
        attempts=job.attempts,
        error=job.error,
        params=job.params,
        stages=stages,
        reproduction=job.reproduction,
    ).model_dump(mode="json")


def experiment_out(
    session: Session, experiment: Experiment, quality: dict[str, Any] | None
) -> dict[str, Any]:
    """The experiment as ``GET /experiments`` shows it, with its newest succeeded run's
    ``quality`` (:func:`services.experiments.experiment_qualities`)."""
    latest = ex.latest_job(session, experiment.id)
    base = f"{V1}/experiments/{experiment.id}"
    links = {
        "self": base,
        "track": f"{base}/track",
        "fit": f"{base}/fit",
        "reconstruction": f"{base}/reconstruction",
        "provenance": f"{base}/provenance",
        **{f"mesh {name}": f"{base}/meshes/{name}" for name in ex.MESH_NAMES},
        "record": f"{base}/record.mcap",
        **{f"figure {name}": f"{base}/figures/{name}" for name in FIGURE_FILES},
    }
    if latest is not None:
        links["job"] = f"{V1}/jobs/{latest.id}"
    return ExperimentOut(
        experiment_id=experiment.id,
        label=experiment.label,
        status=latest.status if latest else "none",
        outer_diameter_mm=experiment.metadata_doc["actuator"]["outer_diameter_mm"],
        voltage_v=experiment.voltage_v,
        metadata=experiment.metadata_doc,
        base_frame=experiment.base_frame,
        created_at=experiment.created_at,
        latest_job_id=latest.id if latest else None,
        quality=quality,
        links=links,
    ).model_dump(mode="json")


# -- documents the results routes return as stored (canonical bytes, documented here) --------


class XYZ(BaseModel):
    x: float
    y: float
    z: float


class CoefficientsXYZ(BaseModel):
    x: list[float] = Field(description="constant term first: c0 + c1·τ + … + c5·τ⁵")
    y: list[float]
    z: list[float]


class IntervalsXYZ(BaseModel):
    x: list[tuple[float, float]]
    y: list[tuple[float, float]]
    z: list[tuple[float, float]]


class FitOut(BaseModel):
    """SPEC §6 ``GET .../fit``: the quintic parameter set of SPEC §4."""

    degree: int
    onset_s: float
    onset_detected: bool
    window_s: tuple[float, float] = Field(description="[0, T] after the onset, s")
    voltage_v: float | None
    anchored: bool
    robust: bool
    rest_mm: tuple[float, float, float]
    n_samples: int
    coefficients_s: CoefficientsXYZ = Field(description="in τ = t − onset, seconds")
    coefficients_u: CoefficientsXYZ = Field(description="in u = τ/T, dimensionless (Eq. 19)")
    ci95_s: IntervalsXYZ
    ci95_u: IntervalsXYZ
    rmse_mm: XYZ
    r2: XYZ
    residuals_mm: CoefficientsXYZ = Field(description="per axis, per fitted sample, mm")


class TrackFrame(BaseModel):
    t_s: float
    tip_mm: tuple[float, float | None, float] | None = Field(
        description="base frame; null when lost; y null for a side-only frame"
    )
    side_px: tuple[float, float] | None
    iso_px: tuple[float, float] | None = Field(description="on the side camera's clock")
    reprojection_error_px: float | None
    confidence: float
    lost: bool
    interpolated: bool
    side_only: bool


class Gate(BaseModel):
    name: str = Field(description="reprojection_rms_px, lost_fraction, rest_tip_side_px, …")
    value: float | None = Field(description="null when there was nothing to measure")
    threshold: float
    passed: bool


class Quality(BaseModel):
    reprojection_rms_px: float | None
    lost_fraction: float
    passed: bool
    reasons: list[str]
    gates: list[Gate] = Field(default=[], description="every gate applied, passed or not")


class CameraChange(BaseModel):
    rotation_deg: float
    translation_mm: tuple[float, float, float]
    translation_norm_mm: float
    focal_percent: float
    focal_freed: bool
    focal_sigma_percent: float | None


class CalibrationRefinement(BaseModel):
    """What the triangulate stage's calibration refinement did (pipeline.refine)."""

    applied: bool
    reason: str
    rms_before_px: float | None = None
    rms_after_px: float | None = None
    changes: dict[str, CameraChange] = {}
    determined_directions: int | None = None
    rest_frames: int | None = None
    frames: int | None = None
    cameras: dict[str, dict[str, Any]] | None = Field(
        default=None, description="the refined cameras (SPEC §5), when applied"
    )


class TrackOut(BaseModel):
    """SPEC §6 ``GET .../track``."""

    frames: list[TrackFrame]
    iso_offset_s: float
    iso_offset_estimated: bool
    quality: Quality
    timestamps_source: dict[str, str | None]
    calibration_refinement: CalibrationRefinement | None = None


class ReconstructionFrame(BaseModel):
    t_s: float
    height_mm: float = Field(description="v")
    rotation_rad: float = Field(description="ψ")
    outer_radius_mm: float = Field(description="r2′")
    coils: float = Field(description="l′")
    torsion_factor: float
    arc_length_mm: float
    tip_residual_mm: float


class ReconstructionOut(BaseModel):
    """SPEC §6 ``GET .../reconstruction``: per-frame helix parameters (SPEC §3)."""

    model: str
    links: int
    torsion_factor: float
    actuator: dict[str, Any]
    rest_length_mm: float
    infeasible_frames: int
    frames: list[ReconstructionFrame]
    rest_backbone_mm: list[tuple[float, float, float]]
    final_backbone_mm: list[tuple[float, float, float]]


# -- the science: models, predictions, comparisons (SPEC §5 "Quality in the science") ------


class ExcludedRun(BaseModel):
    """A run left out of the answer because its track failed the quality gates."""

    experiment_id: str
    job_id: str = Field(description="the run whose parameter set was left out")
    label: str = Field(description="the experiment's label")
    outer_diameter_mm: float
    voltage_v: float
    reasons: list[str] = Field(description="why its track failed, one sentence per gate")


EXCLUDED = Field(
    description="the runs of what was asked for whose track failed the quality gates, left "
    "out of the answer; empty with include_failed=true, which uses them"
)


class ModelOut(BaseModel):
    experiment_id: str
    job_id: str = Field(description="the run that made this parameter set")
    voltage_v: float
    fit: FitOut = Field(description="the parameter set (SPEC §4), as GET .../fit gives it")
    quality: RunQuality | None = Field(
        description="the run's quality verdict; failed only with include_failed=true"
    )


class DiameterRuns(BaseModel):
    outer_diameter_mm: float
    runs: int = Field(description="experiments with a fitted run that enters the science")


class ModelsOut(BaseModel):
    """``GET /models``: a diameter's parameter sets, or without one the diameters there are."""

    outer_diameter_mm: float | None = Field(None, description="the diameter asked for")
    models: list[ModelOut] | None = Field(None, description="with outer_diameter_mm")
    diameters: list[DiameterRuns] | None = Field(None, description="without outer_diameter_mm")
    excluded: list[ExcludedRun] = EXCLUDED


class PredictionOut(BaseModel):
    """``GET /models/predict``: the predicted trajectory and final helix (SPEC §4)."""

    outer_diameter_mm: float
    voltage_v: float
    extrapolated: bool = Field(description="outside the voltages of the runs")
    runs: int = Field(description="runs the voltage model was fitted to")
    voltage_model: dict[str, Any]
    trajectory: dict[str, Any]
    final_helix: dict[str, Any]
    excluded: list[ExcludedRun] = EXCLUDED


class ComparisonsOut(BaseModel):
    """``GET /comparisons``: per diameter, its runs' figures as mean and sd."""

    comparisons: list[dict[str, Any]]
    excluded: list[ExcludedRun] = EXCLUDED


class HealthOut(BaseModel):
    status: str = Field(description="ok, or degraded (503) with the failing check's reason")
    database: str
    queue: str
    blob_store: str


class ProvenanceRun(BaseModel):
    """One stage run behind an experiment's results (``GET .../provenance``)."""

    job_id: str
    stage: str
    version: int
    status: str
    cache_hit: bool
    cache_key: str = Field(description="sha256 of the stage's name, version, params and inputs")
    params: dict[str, Any]
    inputs: dict[str, Any] = Field(description="input name → sha256 digest")
    outputs: dict[str, Any] = Field(description="output name → sha256 digest")
    library_versions: dict[str, Any]
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
    duration_s: float | None


def multipart_body(required: list[str], properties: dict[str, dict], **schema: str) -> dict:
    """``openapi_extra`` documenting a multipart body that a route streams itself."""
    body = {"type": "object", **schema, "required": required, "properties": properties}
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": body}}}}


def _file(description: str) -> dict[str, str]:
    return {"type": "string", "format": "binary", "description": description}


#: the multipart body of ``POST /experiments``
EXPERIMENT_UPLOAD = multipart_body(
    ["metadata"],
    {
        "side": _file("the side camera's video"),
        "iso": _file("the iso camera's video"),
        "recording": _file(
            "instead of side and iso: one MCAP file with both cameras' images "
            "(metadata.recording names their topics)"
        ),
        "metadata": {
            "type": "string",
            "description": "JSON: the experiment's metadata (SPEC §5): label, actuator, "
            "voltage_v, onset_s, cameras or calibration_id, base_frame or base_points_px, "
            "tracking, reconstruct, recording",
        },
    },
    description="side and iso, or recording, with metadata",
)


#: the multipart body of ``POST /previews``
PREVIEW_UPLOAD = multipart_body(
    ["video"],
    {
        "video": _file(
            "a video file, any container and codec the pipeline reads (MPEG-4 Part 2, H.264, "
            "HEVC, VP9, MJPEG, …), at most HELIXLAB_MAX_UPLOAD_BYTES"
        )
    },
    description="one video",
)


class ReproducedArtifact(BaseModel):
    stage: str
    name: str
    digest: str | None = Field(description="sha256 in the run reproduced")
    reproduced_digest: str | None = Field(description="sha256 in this rerun")
    match: bool


class ReproductionOut(BaseModel):
    """SPEC §6 ``POST .../reproduce``, once the rerun has finished."""

    job_id: str
    reference_job_id: str | None = Field(None, description="the run reproduced")
    all_match: bool | None = Field(None, description="null when the rerun failed")
    artifacts: list[ReproducedArtifact] | None = None
    detail: str | None = Field(None, description="why the rerun failed, when it did")


class JobStatusOut(BaseModel):
    """A job still queued or running: poll ``GET /jobs/{job_id}``."""

    job_id: str
    status: str
