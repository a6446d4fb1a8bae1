"""Request and response models, so ``/openapi.json`` documents every field."""

from __future__ import annotations

import json
import math
import re
import secrets
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter
from pydantic_core import PydanticCustomError

from pipeline.stages import FIGURE_FILES
from services import experiments as ex
from services.storage.models import Experiment, Job

#: the prefix of every REST path (docs/rest.md)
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


#: what a read of one thing can answer besides 200
READ_ONE = errors(401, 404, 422, 429)


class ExperimentCreated(BaseModel):
    experiment_id: str = Field(description="the new experiment's id (a UUID)")
    job_id: str = Field(description="its first job, to poll at GET /jobs/{job_id}")
    duplicate_of: str | None = Field(
        None,
        description="only when the upload equals an existing experiment (200): that "
        "experiment's id, which experiment_id and job_id are then",
    )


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
    name: str = Field(
        description="ingest, track, triangulate, fit, reconstruct or export; import, fit, "
        "reconstruct and export for an imported track"
    )
    version: int = Field(description="the stage's version; a new one changes its outputs")
    status: str = Field(description="pending, running, succeeded or failed")
    progress: float = Field(description="0–1")
    cache_hit: bool = Field(description="outputs reused from an earlier run of the same inputs")
    started_at: UtcDatetime | None = Field(description="RFC 3339, UTC; null before it starts")
    finished_at: UtcDatetime | None = Field(description="RFC 3339, UTC; null until it ends")
    error: str | None = Field(description="why it failed; null otherwise")


class JobOut(BaseModel):
    job_id: str = Field(description="the job's id (a UUID)")
    experiment_id: str = Field(description="the experiment it runs")
    kind: str = Field(description="run (a post or POST .../runs) or reproduce")
    status: str = Field(description="queued, running, succeeded or failed")
    attempts: int = Field(description="workers that took it so far (it fails after 3)")
    error: str | None = Field(description="why it failed; null otherwise")
    params: dict[str, Any] = Field(description="per stage, the params this run changed")
    stages: list[StageOut] = Field(description="every stage of the pipeline, in order")
    reproduction: dict[str, Any] | None = Field(
        None, description="a reproduce job's result (as POST .../reproduce answers)"
    )


class RunQuality(BaseModel):
    """A run's verdict on its track's quality gates (the track's ``quality``,
    docs/rig-and-metadata.md)."""

    passed: bool = Field(
        description="whether the track passed every quality gate; a failed run keeps its "
        "outputs but is left out of /models, /models/predict and /comparisons unless "
        "include_failed=true"
    )
    reasons: list[str] = Field(description="one sentence per gate failed; empty when passed")


class ExperimentOut(BaseModel):
    experiment_id: str = Field(description="the experiment's id (a UUID)")
    label: str = Field(description="the metadata's label")
    status: str = Field(description="its latest job's status, or none")
    outer_diameter_mm: float = Field(description="the actuator's outer diameter, mm")
    voltage_v: float = Field(description="the step voltage, V")
    metadata: dict[str, Any] = Field(description="the metadata as posted, validated")
    base_frame: dict[str, Any] | None = Field(
        description="the base frame the cameras were moved by at upload "
        "(docs/rig-and-metadata.md): source (base_points_px, base_frame or calibration), R and "
        "t_mm, with X_world = R·X_base + t_mm; null when the cameras were in the base frame "
        "already"
    )
    created_at: UtcDatetime = Field(description="RFC 3339, UTC")
    latest_job_id: str | None = Field(description="its newest job; null before any")
    results_job_id: str | None = Field(
        description="the run the results, /models and /comparisons come from: the newest "
        "succeeded run (an older one when the newest failed); null before any succeeded"
    )
    imported: bool = Field(
        description="made from an imported tip track (POST /experiments with track): its runs "
        "start at the fit"
    )
    quality: RunQuality | None = Field(
        description="the quality verdict of the newest succeeded run; null when no run has "
        "succeeded yet"
    )
    links: dict[str, str] = Field(description="name → path of each of its results")


def job_out(job: Job, stages: list[dict[str, Any]]) -> dict[str, Any]:
    """The job as ``GET /jobs/{id}`` shows it, with its stages (``ex.job_status``)."""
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


def json_bytes(body: Any) -> bytes:
    """``body`` as the API's JSON answers write it (Starlette's ``JSONResponse``)."""
    return json.dumps(
        body, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")
    ).encode("utf-8")


_TIME = TypeAdapter(datetime)


def _experiment_body(experiment: Experiment, state: ex.ExperimentState) -> dict[str, Any]:
    """:class:`ExperimentOut`'s fields in its order, as ``model_dump(mode="json")`` gives
    them, made without validating the metadata document again."""
    base = f"{V1}/experiments/{experiment.id}"
    links = {
        "self": base,
        "runs": f"{base}/runs",
        "track": f"{base}/track",
        "fit": f"{base}/fit",
        "reconstruction": f"{base}/reconstruction",
        "provenance": f"{base}/provenance",
        **{f"mesh {name}": f"{base}/meshes/{name}" for name in ex.MESH_NAMES},
        "record": f"{base}/record.mcap",
        **{f"figure {name}": f"{base}/figures/{name}" for name in FIGURE_FILES},
    }
    if state.latest_job_id is not None:
        links["job"] = f"{V1}/jobs/{state.latest_job_id}"
    return {
        "experiment_id": experiment.id,
        "label": experiment.label,
        "status": state.status,
        "outer_diameter_mm": float(experiment.metadata_doc["actuator"]["outer_diameter_mm"]),
        "voltage_v": float(experiment.voltage_v),
        "metadata": experiment.metadata_doc,
        "base_frame": experiment.base_frame,
        "created_at": _TIME.dump_python(_as_utc(experiment.created_at), mode="json"),
        "latest_job_id": state.latest_job_id,
        "results_job_id": state.results_job_id,
        "imported": experiment.track_digest is not None,
        # run_qualities' {"passed", "reasons"}: RunQuality's fields, in its order
        "quality": state.quality,
        "links": links,
    }


def experiment_out(experiment: Experiment, state: ex.ExperimentState) -> dict[str, Any]:
    """The experiment as ``GET /experiments/{id}`` shows it (``ex.experiment_status``)."""
    return _experiment_body(experiment, state)


class _Template:
    """An experiment's JSON with a hole for each part :class:`ExperimentState` holds: the
    rest never changes, so it is encoded once and kept (a page of 100 is joined, not
    encoded, on each listing)."""

    #: what no document can hold: a marker string made in this process
    _MARK = f"\x00{secrets.token_hex(8)}"
    _HOLES = ("status", "latest_job_id", "results_job_id", "quality")
    _SPLIT = re.compile(
        rb',"'
        + re.escape(json_bytes(_MARK)[1:-1])
        + rb'job":null|"'
        + re.escape(json_bytes(_MARK)[1:-1])
        + rb'(\w+)"'
    )

    def __init__(self, experiment: Experiment) -> None:
        holes = ex.ExperimentState(**{name: self._MARK + name for name in self._HOLES})
        body = _experiment_body(experiment, holes)
        links = body["links"]
        del links["job"]
        links[self._MARK + "job"] = None
        parts = self._SPLIT.split(json_bytes(body))
        # text, hole, text, hole, …: a hole is its name, or None for the link to the job
        self.texts = parts[::2]
        self.holes = [(h or b"job").decode() for h in parts[1::2]]
        # the last one rendered: most listings find an experiment as the one before did
        self._last: tuple[tuple[str | None, str, str | None], bytes] | None = None

    def render(self, state: ex.ExperimentState) -> bytes:
        # the verdict is the results run's, which never changes: these three say it all
        key = (state.latest_job_id, state.status, state.results_job_id)
        last = self._last
        if last is not None and last[0] == key:
            return last[1]
        rendered = self._fill(state)
        self._last = (key, rendered)
        return rendered

    def _fill(self, state: ex.ExperimentState) -> bytes:
        values = {
            "status": json_bytes(state.status),
            "latest_job_id": json_bytes(state.latest_job_id),
            "results_job_id": json_bytes(state.results_job_id),
            "quality": json_bytes(state.quality),
            "job": b""
            if state.latest_job_id is None
            else b',"job":' + json_bytes(f"{V1}/jobs/{state.latest_job_id}"),
        }
        out = [self.texts[0]]
        for hole, text in zip(self.holes, self.texts[1:], strict=True):
            out += (values[hole], text)
        return b"".join(out)


#: each listed experiment's template, by id: an experiment's row never changes
_TEMPLATES: ex.LruCache[_Template] = ex.LruCache(10_000)


def experiments_json(
    experiment_ids: list[str],
    states: Mapping[str, ex.ExperimentState],
    rows: Callable[[list[str]], Mapping[str, Experiment]],
) -> bytes:
    """The JSON array of these experiments as ``GET /experiments`` lists them, from their
    states (``ex.experiment_states``) and, for the rows not seen before, ``rows``
    (``ex.experiments_by_id``): an experiment's row never changes, so it is read once."""
    templates = {i: t for i in experiment_ids if (t := _TEMPLATES.lookup(i)) is not None}
    unseen = [i for i in experiment_ids if i not in templates]
    for i, experiment in rows(unseen).items():
        templates[i] = _TEMPLATES.store(i, _Template(experiment))
    return b"[" + b",".join(templates[i].render(states[i]) for i in experiment_ids) + b"]"


# -- documents the results routes return as stored (canonical bytes, documented here) --------


class XYZ(BaseModel):
    x: float = Field(description="along the base frame's x")
    y: float = Field(description="along the base frame's y")
    z: float = Field(description="along the base frame's z (up)")


class CoefficientsXYZ(BaseModel):
    x: list[float] = Field(description="constant term first: c0 + c1·τ + … + c5·τ⁵")
    y: list[float] = Field(description="as x, for y")
    z: list[float] = Field(description="as x, for z")


class IntervalsXYZ(BaseModel):
    x: list[tuple[float, float]] = Field(description="per coefficient of x, [lo, hi], mm")
    y: list[tuple[float, float]] = Field(description="per coefficient of y, [lo, hi], mm")
    z: list[tuple[float, float]] = Field(description="per coefficient of z, [lo, hi], mm")


class FitOut(BaseModel):
    """docs/rest.md ``GET .../fit``: the quintic parameter set of docs/model.md."""

    degree: int = Field(description="polynomial degree (5, the paper's Eq. 18)")
    onset_s: float = Field(description="the voltage step on the side video's clock, s")
    onset_detected: bool = Field(description="true: found from the motion; false: given")
    window_s: tuple[float, float] = Field(description="[0, T] after the onset, s")
    voltage_v: float | None = Field(description="the run's step voltage, V")
    anchored: bool = Field(description="constant terms fixed at 0")
    robust: bool = Field(description="soft-L1 loss (outliers weigh less)")
    rest_mm: tuple[float, float, float] = Field(
        description="the rest tip the displacements start from, base frame, mm"
    )
    n_samples: int = Field(description="frames fitted")
    coefficients_s: CoefficientsXYZ = Field(description="in τ = t − onset, seconds")
    coefficients_u: CoefficientsXYZ = Field(description="in u = τ/T, dimensionless (Eq. 19)")
    ci95_s: IntervalsXYZ = Field(description="95 % confidence intervals of coefficients_s")
    ci95_u: IntervalsXYZ = Field(description="95 % confidence intervals of coefficients_u")
    rmse_mm: XYZ = Field(description="root mean square residual per axis, mm")
    r2: XYZ = Field(description="coefficient of determination per axis")
    residuals_mm: CoefficientsXYZ = Field(description="per axis, per fitted sample, mm")


class TrackFrame(BaseModel):
    t_s: float = Field(description="the frame's time on the side video's clock, s")
    tip_mm: tuple[float, float | None, float] | None = Field(
        description="base frame; null when lost; y null for a side-only frame"
    )
    side_px: tuple[float, float] | None = Field(
        description="the tip in the side image, [u, v] px; null when not found"
    )
    iso_px: tuple[float, float] | None = Field(
        description="the tip in the iso image at t_s, [u, v] px (resampled onto the side "
        "camera's clock)"
    )
    reprojection_error_px: float | None = Field(
        description="RMS distance of the 3D tip's projections from the tracked pixels, px"
    )
    confidence: float = Field(description="0–1; 0 when lost")
    lost: bool = Field(description="no tip in this frame")
    interpolated: bool = Field(description="filled across a short gap")
    side_only: bool = Field(description="from the side view alone (y unknown)")


class Gate(BaseModel):
    name: str = Field(description="reprojection_rms_px, lost_fraction, rest_tip_side_px, …")
    value: float | None = Field(description="null when there was nothing to measure")
    threshold: float = Field(description="the largest value that passes, in the value's unit")
    passed: bool = Field(description="whether the value is within the threshold")


class Quality(BaseModel):
    reprojection_rms_px: float | None = Field(description="RMS reprojection error, px")
    lost_fraction: float = Field(description="share of frames lost, 0–1")
    passed: bool = Field(description="whether the track passes the quality gates")
    reasons: list[str] = Field(description="why it does not, one line each")
    gates: list[Gate] = Field(default=[], description="every gate applied, passed or not")


class CameraChange(BaseModel):
    rotation_deg: float = Field(description="the camera's turn by the refinement, degrees")
    translation_mm: tuple[float, float, float] = Field(
        description="the change of its t (world → camera translation), mm"
    )
    translation_norm_mm: float = Field(description="the length of that change, mm")
    focal_percent: float = Field(description="the change of its focal length, %; 0 when held")
    focal_freed: bool = Field(
        description="whether the run determined the focal length well enough to refine it"
    )
    focal_sigma_percent: float | None = Field(
        description="1σ of the focal length as the run determines it, %"
    )


class CalibrationRefinement(BaseModel):
    """What the triangulate stage's calibration refinement did (pipeline.refine)."""

    applied: bool = Field(description="whether the track was triangulated with refined cameras")
    reason: str = Field(description="why it was applied, or why not, in one sentence")
    rms_before_px: float | None = Field(
        default=None, description="reprojection RMS with the given cameras, px"
    )
    rms_after_px: float | None = Field(
        default=None, description="reprojection RMS with the refined cameras, px"
    )
    changes: dict[str, CameraChange] = Field(
        default={}, description="per camera (side, iso), how the refinement moved it"
    )
    determined_directions: int | None = Field(
        default=None,
        description="how many directions of the cameras' parameters the run determines",
    )
    rest_frames: int | None = Field(default=None, description="frames taken as the rest")
    frames: int | None = Field(default=None, description="frames used")
    cameras: dict[str, dict[str, Any]] | None = Field(
        default=None, description="the refined cameras (docs/rig-and-metadata.md), when applied"
    )


class TrackOut(BaseModel):
    """docs/rest.md ``GET .../track``."""

    frames: list[TrackFrame] = Field(description="one per side frame")
    iso_offset_s: float = Field(
        description="when the iso video's first frame happened on the side video's clock, s"
    )
    iso_offset_estimated: bool = Field(description="true: found from the motion; false: given")
    quality: Quality = Field(description="the track's quality gates")
    timestamps_source: dict[str, str | None] = Field(
        description="per camera, where frame times came from: container or frame-rate"
    )
    calibration_refinement: CalibrationRefinement | None = Field(
        default=None, description="what the calibration refinement did (docs/rest.md)"
    )


class ReconstructionFrame(BaseModel):
    t_s: float = Field(description="the frame's time, s")
    height_mm: float = Field(description="v, the helix height (negative downward), mm")
    rotation_rad: float = Field(description="ψ, rotation about z, rad")
    outer_radius_mm: float = Field(description="r2′, the backbone's outer radius, mm")
    coils: float = Field(description="l′, turns of the helix")
    torsion_factor: float = Field(description="k (φ = kγ), dimensionless")
    arc_length_mm: float = Field(description="the backbone's length, mm")
    tip_residual_mm: float = Field(description="distance of the model's tip from the measured")


class ReconstructionOut(BaseModel):
    """docs/rest.md ``GET .../reconstruction``: per-frame helix parameters (docs/model.md)."""

    model: str = Field(description="fixed-length or fixed-radii")
    links: int = Field(description="N, the kinematic chain's links")
    torsion_factor: float = Field(description="k, dimensionless")
    actuator: dict[str, Any] = Field(description="the metadata's actuator")
    rest_length_mm: float = Field(description="the backbone's length at rest, mm")
    infeasible_frames: int = Field(description="frames whose tip was out of reach")
    frames: list[ReconstructionFrame] = Field(description="one per tracked 3D frame")
    rest_backbone_mm: list[tuple[float, float, float]] = Field(
        description="the backbone at rest at the N + 1 stations, base frame, mm"
    )
    final_backbone_mm: list[tuple[float, float, float]] = Field(
        description="the backbone in the last frame, base frame, mm"
    )


# -- the science: models, predictions, comparisons (quality: docs/rig-and-metadata.md) ----


class RunOut(BaseModel):
    """One run (job) of an experiment (``GET .../runs``)."""

    job_id: str = Field(description="the run's id: ?run= of the result routes")
    kind: str = Field(description="run (a post or POST .../runs) or reproduce")
    status: str = Field(description="queued, running, succeeded or failed")
    params: dict[str, Any] = Field(description="per stage, the params this run changed")
    error: str | None = Field(description="why it failed; null otherwise")
    quality: RunQuality | None = Field(
        description="its track's quality verdict; null unless it succeeded"
    )
    imported: bool = Field(description="a run of an imported tip track (no videos)")
    current: bool = Field(
        description="the run the result routes, /models and /comparisons use by default"
    )
    outputs: dict[str, str] = Field(description="each output file's name → sha256 digest")
    created_at: UtcDatetime = Field(description="when it was made, RFC 3339, UTC")
    started_at: UtcDatetime | None = Field(description="when a worker took it last; null before")
    finished_at: UtcDatetime | None = Field(description="when it ended; null until then")


class ExcludedRun(BaseModel):
    """A run left out of the answer: its track failed the quality gates, or (predictions and
    voltage models) its fit is of another degree or anchoring than the others'."""

    experiment_id: str = Field(description="the experiment whose run was left out")
    job_id: str = Field(description="the run whose parameter set was left out")
    label: str = Field(description="the experiment's label")
    imported: bool = Field(description="a run of an imported tip track")
    outer_diameter_mm: float = Field(description="its actuator's outer diameter, mm")
    voltage_v: float = Field(description="its step voltage, V")
    reasons: list[str] = Field(description="why its track failed, one sentence per gate")


EXCLUDED = Field(
    description="the runs of what was asked for whose track failed the quality gates, left "
    "out of the answer; empty with include_failed=true, which uses them"
)


class ModelOut(BaseModel):
    experiment_id: str = Field(description="the experiment the parameter set is of")
    job_id: str = Field(description="the run that made this parameter set (its newest succeeded)")
    label: str = Field(description="the experiment's label")
    imported: bool = Field(description="a run of an imported tip track")
    voltage_v: float = Field(description="its step voltage, V")
    degree: int = Field(description="the degree of its fitted polynomials")
    fit_digest: str = Field(description="sha256 of its fit.json, as GET .../fit serves it")
    reconstruction_digest: str = Field(description="sha256 of its reconstruction.json")
    coefficients_u: CoefficientsXYZ | None = Field(
        None, description="compact: the u-coefficients per axis, mm, constant term first"
    )
    fit_rmse_mm: float | None = Field(
        None, description="compact: RMS of every residual component, pooled over the axes, mm"
    )
    fit: FitOut | None = Field(
        None, description="detail=full: the parameter set (docs/model.md), as GET .../fit"
    )
    quality: RunQuality | None = Field(
        description="the run's quality verdict; failed only with include_failed=true"
    )


class DiameterRuns(BaseModel):
    outer_diameter_mm: float = Field(description="an outer diameter with fitted runs, mm")
    runs: int = Field(description="experiments with a fitted run that enters the science")


class ModelsOut(BaseModel):
    """``GET /models``: a diameter's parameter sets, or without one the diameters there are."""

    outer_diameter_mm: float | None = Field(None, description="the diameter asked for")
    detail: str | None = Field(None, description="compact or full, as asked")
    models: list[ModelOut] | None = Field(
        None, description="with outer_diameter_mm: a page of them (next page: the Link header)"
    )
    diameters: list[DiameterRuns] | None = Field(None, description="without outer_diameter_mm")
    excluded: list[ExcludedRun] = EXCLUDED


class PredictionOut(BaseModel):
    """``GET /models/predict``: the predicted trajectory and final helix (docs/model.md)."""

    outer_diameter_mm: float = Field(description="the diameter predicted for, mm")
    voltage_v: float = Field(description="the voltage predicted for, V")
    extrapolated: bool = Field(description="outside the voltages of the runs")
    runs: int = Field(description="runs the voltage model was fitted to")
    job_ids: list[str] = Field(description="those runs' ids")
    voltage_model: dict[str, Any] = Field(
        description="each coefficient as a polynomial of the voltage (docs/model.md, A_n(V))"
    )
    trajectory: dict[str, Any] = Field(
        description="the predicted tip over time: t_s and tip_mm, base frame"
    )
    final_helix: dict[str, Any] = Field(
        description="the helix parameters of the predicted final shape (docs/model.md)"
    )
    excluded: list[ExcludedRun] = EXCLUDED


class ComparisonsOut(BaseModel):
    """``GET /comparisons``: one group per (diameter, voltage), per diameter its voltage
    response (docs/rest.md "Comparisons")."""

    filters: dict[str, list[float]] = Field(
        description="outer_diameter_mm and voltage_v as asked (empty: all)"
    )
    comparisons: list[dict[str, Any]] = Field(
        description="per (outer_diameter_mm, voltage_v), ordered so: n, runs (each with its "
        "job_id and digests, imported or not), imported_runs, final_displacement_mm, "
        "final_height_mm, final_rotation_rad, t90_s and fit_rmse_mm each as {mean, sd, ci95} "
        "(95 % Student t; sd and ci95 null for n = 1), normalised_by_diameter (the lengths "
        "over the diameter), coefficients_u {degree, runs, mean, sd, excluded}: the mean over "
        "the runs of one degree, the others listed with the reason"
    )
    diameters: list[dict[str, Any]] = Field(
        description="per diameter: n, voltages_v, voltage_response (each figure's group means "
        "by voltage and their slope per V), voltage_model (docs/model.md A_n(V)) with the runs "
        "it is made of and those left out of it"
    )
    excluded: list[ExcludedRun] = EXCLUDED


class HealthOut(BaseModel):
    status: str = Field(description="ok, or degraded (503) with the failing check's reason")
    database: str = Field(description="ok, or unavailable: the reason")
    queue: str = Field(description="ok, or unavailable: the reason")
    blob_store: str = Field(description="ok, or unavailable: the reason")


class ProvenanceRun(BaseModel):
    """One stage run behind an experiment's results (``GET .../provenance``)."""

    job_id: str = Field(description="the job that ran it")
    stage: str = Field(description="the stage's name")
    version: int = Field(description="the stage's version")
    status: str = Field(description="succeeded, failed or running")
    cache_hit: bool = Field(description="outputs reused from an earlier run")
    cache_key: str = Field(description="sha256 of the stage's name, version, params and inputs")
    params: dict[str, Any] = Field(description="the stage's params")
    inputs: dict[str, Any] = Field(description="input name → sha256 digest")
    outputs: dict[str, Any] = Field(description="output name → sha256 digest")
    library_versions: dict[str, Any] = Field(description="package → version it ran with")
    started_at: UtcDatetime | None = Field(description="RFC 3339, UTC")
    finished_at: UtcDatetime | None = Field(description="RFC 3339, UTC")
    duration_s: float | None = Field(description="wall time, s")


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
        "track": _file(
            "instead of videos: tip positions a lab already has, a CSV t_s,x_mm,y_mm,z_mm in "
            "the base frame or an anipose pose-3d CSV (metadata.track_import says which); only "
            "fit, reconstruct and export run"
        ),
        "metadata": {
            "type": "string",
            "description": "JSON: the metadata (docs/rig-and-metadata.md): label, actuator, "
            "voltage_v, onset_s, cameras or calibration_id, base_frame or base_points_px, "
            "roi_px, tracking, reconstruct, recording, track_import",
        },
    },
    description="side and iso, or recording, or track, with metadata",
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
    stage: str = Field(description="the stage that wrote it")
    name: str = Field(description="the output's name, e.g. fit.json")
    digest: str | None = Field(description="sha256 in the run reproduced")
    reproduced_digest: str | None = Field(description="sha256 in this rerun")
    match: bool = Field(description="the two digests are equal")


class ReproductionOut(BaseModel):
    """docs/rest.md ``POST .../reproduce``, once the rerun has finished."""

    job_id: str = Field(description="the reproduce job")
    reference_job_id: str | None = Field(None, description="the run reproduced")
    all_match: bool | None = Field(None, description="null when the rerun failed")
    artifacts: list[ReproducedArtifact] | None = Field(None, description="one per output")
    detail: str | None = Field(None, description="why the rerun failed, when it did")


class JobStatusOut(BaseModel):
    """A job still queued or running: poll ``GET /jobs/{job_id}``."""

    job_id: str = Field(description="the job to poll")
    status: str = Field(description="queued or running")
