"""The database schema: SQLAlchemy 2 typed models. Alembic's migrations follow it exactly."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

# stable constraint names, so that migrations can name what they change
NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

DIGEST = String(64)  # sha256, hex


def now() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map: ClassVar = {dict[str, Any]: JSON, list[Any]: JSON}


class Token(Base):
    """An API token, stored as the sha256 of its secret (the secret is shown once)."""

    __tablename__ = "tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    scope: Mapped[str] = mapped_column(String(10))
    secret_hash: Mapped[str] = mapped_column(DIGEST, unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=now)


class Actuator(Base):
    """One actuator geometry (docs/model.md); experiments of the same strip share it."""

    __tablename__ = "actuators"
    __table_args__ = (
        UniqueConstraint(
            "outer_diameter_mm",
            "width_mm",
            "inner_radius_mm",
            "coils",
            "thickness_mm",
            "handedness",
            name="uq_actuators_geometry",
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    outer_diameter_mm: Mapped[float] = mapped_column(Float, index=True)
    width_mm: Mapped[float] = mapped_column(Float)
    inner_radius_mm: Mapped[float] = mapped_column(Float)
    coils: Mapped[float] = mapped_column(Float)
    thickness_mm: Mapped[float] = mapped_column(Float)
    handedness: Mapped[str] = mapped_column(String(5))


class Upload(Base):
    """A video in the blob store, by content: an identical re-upload is one row."""

    __tablename__ = "uploads"

    id: Mapped[int] = mapped_column(primary_key=True)
    digest: Mapped[str] = mapped_column(DIGEST, unique=True)
    size: Mapped[int] = mapped_column(BigInteger)
    media_type: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=now)


class Calibration(Base):
    """Stereo cameras made from checkerboard images (or imported)."""

    __tablename__ = "calibrations"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    #: the cameras (docs/rig-and-metadata.md) in the calibration's own world (the board's,
    #: anipose's camera 1's)
    cameras: Mapped[dict[str, Any]] = mapped_column(JSON)
    report: Mapped[dict[str, Any]] = mapped_column(JSON)
    #: where the actuator stands in that world, ``{"R", "t_mm"}`` (docs/rig-and-metadata.md
    #: ``base_frame``):
    #: the runs on this calibration inherit it; null when the world is the base frame
    base_frame: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=now)


class Experiment(Base):
    """One actuation run: two videos, its metadata (docs/rig-and-metadata.md), its jobs."""

    __tablename__ = "experiments"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    label: Mapped[str] = mapped_column(String(500), index=True)
    actuator_id: Mapped[int] = mapped_column(ForeignKey("actuators.id"), index=True)
    voltage_v: Mapped[float] = mapped_column(Float, index=True)
    metadata_doc: Mapped[dict[str, Any]] = mapped_column("metadata", JSON)
    # each stage's params as the metadata (and its calibration) set them
    stage_defaults: Mapped[dict[str, Any]] = mapped_column(JSON)
    #: the two videos; null for an imported track (``track_digest``)
    side_upload_id: Mapped[int | None] = mapped_column(ForeignKey("uploads.id"))
    iso_upload_id: Mapped[int | None] = mapped_column(ForeignKey("uploads.id"))
    #: a tip track the lab already had (SPEC §6 ``track``), as the ``track.json`` artifact made
    #: of its CSV at upload; its runs start at the fit. Null for videos and recordings.
    track_digest: Mapped[str | None] = mapped_column(ForeignKey("artifacts.digest"))
    calibration_id: Mapped[str | None] = mapped_column(ForeignKey("calibrations.id"))
    #: the base frame the cameras were moved by at upload, ``{"source", "R", "t_mm"}``
    #: (docs/rig-and-metadata.md: the metadata's base_points_px or base_frame, or the
    #: calibration's); null when the
    #: cameras were in the base frame already. Every stage gets the moved cameras.
    base_frame: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), unique=True)
    request_digest: Mapped[str] = mapped_column(DIGEST)
    #: indexed: the lists page newest first by (created_at, id)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=now, index=True)

    actuator: Mapped[Actuator] = relationship(lazy="raise")
    side_upload: Mapped[Upload] = relationship(foreign_keys=[side_upload_id], lazy="raise")
    iso_upload: Mapped[Upload] = relationship(foreign_keys=[iso_upload_id], lazy="raise")


class Job(Base):
    """One pass of the stages over an experiment; the row, not the queue, is the truth."""

    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id"), index=True)
    kind: Mapped[str] = mapped_column(String(20))  # run | reproduce
    status: Mapped[str] = mapped_column(String(20), index=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text)
    lease_owner: Mapped[str | None] = mapped_column(String(200))
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    #: when the job was made: the order of an experiment's jobs (``queued_at`` moves when the
    #: sweeper hands the job to the queue again)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=now)
    #: the token whose request made the job, for the per-token limit of active jobs
    token_id: Mapped[int | None] = mapped_column(ForeignKey("tokens.id"), index=True)
    queued_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=now)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    reproduction: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class StageRun(Base):
    """A stage of a job: its cache key, what went in and came out, and how it went."""

    __tablename__ = "stage_runs"
    __table_args__ = (UniqueConstraint("job_id", "name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    name: Mapped[str] = mapped_column(String(50))
    position: Mapped[int] = mapped_column(Integer)
    version: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(20))
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    cache_key: Mapped[str] = mapped_column(DIGEST, index=True)
    cache_hit: Mapped[bool] = mapped_column(Boolean, default=False)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    inputs: Mapped[dict[str, Any]] = mapped_column(JSON)
    outputs: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    library_versions: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    duration_s: Mapped[float | None] = mapped_column(Float)
    error: Mapped[str | None] = mapped_column(Text)


class Artifact(Base):
    """A stage output by content (sha256 of its bytes): parameter sets, tracks, meshes. The
    bytes are the blob of that digest in the blob store (``services.jobs.cache``)."""

    __tablename__ = "artifacts"

    digest: Mapped[str] = mapped_column(DIGEST, primary_key=True)
    media_type: Mapped[str] = mapped_column(String(100))
    size: Mapped[int] = mapped_column(BigInteger)


class ParameterSet(Base):
    """The fitted model (fit.json) and reconstruction of one succeeded run, indexed for
    ``GET /models`` and ``/comparisons``: one row per run, so every run's results stay
    addressable; what an experiment contributes is the row of its newest succeeded run."""

    __tablename__ = "parameter_sets"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id"), index=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), unique=True)
    fit_digest: Mapped[str] = mapped_column(ForeignKey("artifacts.digest"))
    reconstruction_digest: Mapped[str] = mapped_column(ForeignKey("artifacts.digest"))
    outer_diameter_mm: Mapped[float] = mapped_column(Float, index=True)
    voltage_v: Mapped[float] = mapped_column(Float)
    degree: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=now)


class Mesh(Base):
    """A mesh file of an experiment for one set of export options."""

    __tablename__ = "meshes"
    __table_args__ = (
        UniqueConstraint(
            "experiment_id", "reconstruction_digest", "name", "options_key", name="uq_meshes_key"
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id"), index=True)
    reconstruction_digest: Mapped[str] = mapped_column(ForeignKey("artifacts.digest"))
    name: Mapped[str] = mapped_column(String(50))
    options_key: Mapped[str] = mapped_column(DIGEST)
    artifact_digest: Mapped[str] = mapped_column(ForeignKey("artifacts.digest"))


class ListVersion(Base):
    """How often a list's rows have changed: ``/models`` and ``/comparisons`` keep their
    answers by the version of ``parameter_sets`` (services.storage.lists), so one read of this row
    tells whether a kept answer is still the one the rows give."""

    __tablename__ = "list_versions"

    name: Mapped[str] = mapped_column(String(50), primary_key=True)
    version: Mapped[int] = mapped_column(BigInteger)
