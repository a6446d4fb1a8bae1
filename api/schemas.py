"""Request and response models, so ``/openapi.json`` documents every field."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from services import experiments as ex
from services.models import Experiment, Job

V1 = "/api/v1"


class ExperimentCreated(BaseModel):
    experiment_id: str
    job_id: str


class RunRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    params: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description='per stage, the params to change, e.g. {"fit": {"degree": 4}}',
    )


class StageOut(BaseModel):
    name: str
    version: int
    status: str
    progress: float
    cache_hit: bool
    started_at: datetime | None
    finished_at: datetime | None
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


class ExperimentOut(BaseModel):
    experiment_id: str
    label: str
    status: str
    outer_diameter_mm: float
    voltage_v: float
    metadata: dict[str, Any]
    created_at: datetime
    latest_job_id: str | None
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


def experiment_out(session: Session, experiment: Experiment) -> dict[str, Any]:
    latest = ex.latest_job(session, experiment.id)
    base = f"{V1}/experiments/{experiment.id}"
    links = {
        "self": base,
        "track": f"{base}/track",
        "fit": f"{base}/fit",
        "reconstruction": f"{base}/reconstruction",
        "provenance": f"{base}/provenance",
        **{f"mesh {name}": f"{base}/meshes/{name}" for name in ex.MESH_NAMES},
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
        created_at=experiment.created_at,
        latest_job_id=latest.id if latest else None,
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


class Quality(BaseModel):
    reprojection_rms_px: float | None
    lost_fraction: float
    passed: bool
    reasons: list[str]


class TrackOut(BaseModel):
    """SPEC §6 ``GET .../track``."""

    frames: list[TrackFrame]
    iso_offset_s: float
    iso_offset_estimated: bool
    quality: Quality
    timestamps_source: dict[str, str | None]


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


class HealthOut(BaseModel):
    status: str = Field(description="ok, or degraded (503) with the failing check's reason")
    database: str
    queue: str
    blob_store: str
