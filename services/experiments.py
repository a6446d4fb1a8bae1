"""What the API does with experiments, jobs and results; services flush, the caller commits."""

from __future__ import annotations

import base64
import hashlib
import json
import threading
import uuid
from collections import Counter, OrderedDict, defaultdict
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from helixlab.names import MESH_NAMES, run_prefix
from pipeline import compare
from pipeline.actuator import Actuator as ActuatorGeometry
from pipeline.fit import TrajectoryFit, fit_voltage_model
from pipeline.mesh import MeshBudgetError
from pipeline.meshio import never_stopped
from pipeline.serialize import canonical_json
from pipeline.stages import (
    TRIANGULATE,
    ExportParams,
    StageFailed,
    media_type,
    mesh_files,
    params_from_dict,
)
from services.errors import Conflict, Invalid, NotFound, TooLarge, UnsupportedMedia
from services.jobs.cache import artifact_bytes, artifact_path, store_artifact
from services.jobs.catalogue import (
    IMPORT,
    IMPORTED_PIPELINE,
    IMPORTED_TRACK,
    PIPELINE,
    STAGES,
    Stage,
    pipeline_of,
    stage_params,
)
from services.media.recording import RecordingError, split_recording
from services.media.tracks import TrackError, import_track
from services.media.video import VideoError, VideoLimits, check_start
from services.metadata import (
    ExperimentMetadata,
    cameras_in_base_frame,
    check_run_params,
    parse_metadata,
    stage_defaults,
)
from services.storage import lists
from services.storage.db import insert_unless_present, utcnow
from services.storage.models import (
    Actuator,
    Artifact,
    Calibration,
    Experiment,
    Job,
    ParameterSet,
    StageRun,
    Upload,
)
from services.storage.uploads import MultipartUpload, UploadedFile

if TYPE_CHECKING:  # handed in by the caller, who built them
    from services.jobs.run import RunnerContext
    from services.storage.blobs import BlobStore
    from services.storage.variants import VariantCache

#: vertices a mesh request may build, its four meshes together: it is built while the request
#: waits, in the API's process (a job's export may build pipeline.mesh.MAX_MESH_VERTICES); a
#: paper run's default meshes have under a million
REQUEST_MESH_VERTICES = 2_000_000
#: the largest imported track (64 MiB: hours of frames at 1 kHz), read whole to parse it
MAX_TRACK_BYTES = 64 * 1024**2


def _get_or_create(session: Session, model: type, keys: Mapping[str, Any], values: Mapping):
    """The row with ``keys``, inserted with ``values`` unless it exists (race-free)."""
    insert_unless_present(session, model, **keys, **values)
    return session.scalar(select(model).filter_by(**keys))


# -- experiments ----------------------------------------------------------------------------


def _cameras(
    session: Session, metadata: ExperimentMetadata
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The run's cameras in the base frame, and the base frame applied to them."""
    if metadata.cameras is not None:
        cameras, inherited = metadata.cameras.model_dump(), None
    else:
        calibration = session.get(Calibration, metadata.calibration_id)
        if calibration is None:
            raise Invalid(f"calibration_id: no calibration {metadata.calibration_id}")
        cameras, inherited = calibration.cameras, calibration.base_frame
    try:
        return cameras_in_base_frame(metadata, cameras, inherited)
    except ValueError as e:
        message = str(e)
        if message.startswith("calibration_id"):
            raise Invalid(message) from None
        if message.startswith("cameras.") and metadata.cameras is None:
            raise Invalid(f"calibration_id: its {message}") from None
        raise Invalid(f"metadata: {message}") from None


def _probe(
    blobs: BlobStore, upload: UploadedFile, camera: str, size: list[int], limits: VideoLimits
) -> None:
    try:
        check_start(blobs.path(upload.blob.digest), expected_size=size, limits=limits)
    except VideoError as e:
        kind = UnsupportedMedia if e.reason.startswith("not a video") else Invalid
        # the reason alone: the path is the store's, not the client's
        raise kind(f"{camera}: {e.reason}") from None


def _split(
    blobs: BlobStore, upload: UploadedFile, metadata: ExperimentMetadata
) -> tuple[UploadedFile, UploadedFile]:
    """The side and iso cameras of a recording, each as an MCAP file of its own."""
    topics = {"side": metadata.recording.side_topic, "iso": metadata.recording.iso_topic}
    try:
        stored = split_recording(blobs.path(upload.blob.digest), topics, blobs)
    except RecordingError as e:
        kind = UnsupportedMedia if str(e).startswith("not an MCAP") else Invalid
        raise kind(f"recording: {e}") from None
    return tuple(UploadedFile(stored[c], f"{c}.mcap", "application/x-mcap") for c in topics)


def create_from_upload(
    session: Session,
    blobs: BlobStore,
    upload: MultipartUpload,
    idempotency_key: str | None,
    *,
    token_id: int | None,
    bind: Callable[[str], None],
    limits: VideoLimits,
) -> tuple[str, str, bool, str | None]:
    """The experiment of a ``POST /experiments`` upload: its two videos, one recording, or a
    track (:func:`create_imported_experiment`), and its job.

    ``bind`` is told the job's id before the session commits (the request's slot counts the
    job once); the videos' start is checked under ``limits``. Returns the experiment's and the
    job's ids, whether they are new, and the experiment an identical upload duplicates (None
    unless it does).

    Raises
    ------
    Invalid
        A track with videos or a recording too.
    TooLarge
        A track over :data:`MAX_TRACK_BYTES`.
    """
    track = upload.files.get("track")
    if track is not None:
        others = sorted(set(upload.files) - {"track"})
        if others:
            raise Invalid(f"give a track or videos, not both ({', '.join(others)} too)")
        if track.blob.size > MAX_TRACK_BYTES:
            raise TooLarge(f"track: larger than {MAX_TRACK_BYTES} bytes")
        experiment, job, created = create_imported_experiment(
            session,
            upload.fields["metadata"],
            track,
            blobs.path(track.blob.digest).read_bytes(),
            idempotency_key,
            token_id=token_id,
        )
        duplicate_of = None
    else:
        experiment, job, created, duplicate_of = create_experiment(
            session,
            blobs,
            upload.fields["metadata"],
            upload.files.get("side"),
            upload.files.get("iso"),
            idempotency_key,
            recording=upload.files.get("recording"),
            token_id=token_id,
            limits=limits,
        )
    bind(job.id)
    return experiment.id, job.id, created, duplicate_of


def create_experiment(
    session: Session,
    blobs: BlobStore,
    metadata_text: str,
    side: UploadedFile | None,
    iso: UploadedFile | None,
    idempotency_key: str | None,
    recording: UploadedFile | None = None,
    token_id: int | None = None,
    *,
    limits: VideoLimits,
) -> tuple[Experiment, Job, bool, str | None]:
    """The experiment and its first job (queued), whether they are new, and the experiment
    this upload duplicates (then returned instead of a new one), if it does.

    The cameras come as two videos, ``side`` and ``iso``, or as one MCAP ``recording`` whose
    image topics the metadata's ``recording`` names; its topics, split into an MCAP file each
    (``services.media.recording``), stand in for the videos.

    An ``Idempotency-Key`` seen before returns what it made, if the request is the same, and
    is a conflict (409) if it is not. Videos and metadata equal to an existing experiment's
    return that experiment, unless the metadata asks for a ``replicate``. The videos' start
    is checked under ``limits`` (the settings') before the job is queued.
    """
    if recording is not None and (side is not None or iso is not None):
        raise Invalid("give either side and iso videos or one recording, not both")
    missing = [name for name, f in (("side", side), ("iso", iso)) if f is None]
    if recording is None and missing:
        raise Invalid(f"missing field(s): {', '.join(missing)} (or a recording instead of both)")
    try:
        metadata = parse_metadata(metadata_text)
    except ValueError as e:
        raise Invalid(f"metadata: {e}") from None
    if recording is not None and metadata.recording is None:
        raise Invalid("metadata.recording: required with a recording, to name its two topics")
    if recording is None and metadata.recording is not None:
        raise Invalid("metadata.recording: only with a recording, not with side and iso videos")
    # without a recording the document is what it was before recordings, and so is the digest
    # an Idempotency-Key was stored with
    unused = ({"recording"} if metadata.recording is None else set()) | (
        set() if metadata.replicate else {"replicate"}
    )
    document = json.loads(metadata.model_dump_json(exclude=unused))
    sources = (
        {"recording": recording.blob.digest}
        if recording is not None
        else {"side": side.blob.digest, "iso": iso.blob.digest}
    )
    request_digest = hashlib.sha256(canonical_json({"metadata": document, **sources})).hexdigest()
    if idempotency_key is not None:
        existing = session.scalar(
            select(Experiment.id).where(Experiment.idempotency_key == idempotency_key)
        )
        if existing is not None:
            return (*_same_request(session, idempotency_key, request_digest), None)

    cameras, placement = _cameras(session, metadata)
    if recording is not None:
        side, iso = _split(blobs, recording, metadata)
    _probe(blobs, side, "side", cameras["side"]["image_size"], limits)
    _probe(blobs, iso, "iso", cameras["iso"]["image_size"], limits)
    try:
        defaults = stage_defaults(metadata, cameras)
        stage_params(defaults)
    except ValueError as e:
        raise Invalid(f"metadata: {e}") from None

    uploads = [
        _get_or_create(
            session,
            Upload,
            {"digest": f.blob.digest},
            {
                "size": f.blob.size,
                "media_type": f.content_type or "video/mp4",
                "created_at": utcnow(),
            },
        )
        for f in (side, iso)
    ]
    if not metadata.replicate:
        # a retry of this request that made its experiment while this one waited for the
        # uploads' rows is the same request, not a duplicate
        if idempotency_key is not None and session.scalar(
            select(Experiment.id).where(Experiment.idempotency_key == idempotency_key)
        ):
            return (*_same_request(session, idempotency_key, request_digest), None)
        original = _duplicated(session, uploads, document)
        if original is not None and idempotency_key is not None:
            if original.idempotency_key == idempotency_key:
                # the retry's twin committed between the check above and this one
                return (*_same_request(session, idempotency_key, request_digest), None)
        if original is not None:
            first = session.scalar(
                select(Job).where(Job.experiment_id == original.id).order_by(Job.created_at)
            )
            return original, first, False, original.id
    actuator = _get_or_create(session, Actuator, metadata.actuator.model_dump(), {})
    experiment_id = str(uuid.uuid4())
    # insert-or-return: a request with the same key may have passed the check above at the
    # same time; the key's unique constraint decides which one made the experiment (the
    # other waits for its commit, then finds it)
    insert_unless_present(
        session,
        Experiment,
        id=experiment_id,
        label=metadata.label,
        actuator_id=actuator.id,
        voltage_v=metadata.voltage_v,
        metadata_doc=document,
        stage_defaults=defaults,
        side_upload_id=uploads[0].id,
        iso_upload_id=uploads[1].id,
        calibration_id=metadata.calibration_id,
        base_frame=placement,
        idempotency_key=idempotency_key,
        request_digest=request_digest,
        created_at=utcnow(),
    )
    experiment = session.get(Experiment, experiment_id)
    if experiment is None:
        return (*_same_request(session, idempotency_key, request_digest), None)
    job = new_job(session, experiment, "run", {}, token_id)
    return experiment, job, True, None


def _duplicated(
    session: Session, uploads: list[Upload], document: Mapping[str, Any]
) -> Experiment | None:
    """The oldest experiment of the same side and iso bytes and the same metadata, if any."""
    same = canonical_json(document)
    candidates = session.scalars(
        select(Experiment)
        .where(
            Experiment.side_upload_id == uploads[0].id,
            Experiment.iso_upload_id == uploads[1].id,
        )
        .order_by(Experiment.created_at, Experiment.id)
    )
    return next((e for e in candidates if canonical_json(e.metadata_doc) == same), None)


def _same_request(
    session: Session, idempotency_key: str, request_digest: str
) -> tuple[Experiment, Job, bool]:
    """The experiment an ``Idempotency-Key`` made and its first job, if the request is the
    same; a conflict (409) if it is not."""
    existing = session.scalar(
        select(Experiment).where(Experiment.idempotency_key == idempotency_key)
    )
    if existing.request_digest != request_digest:
        raise Conflict("Idempotency-Key was used for a different request")
    first = session.scalar(
        select(Job).where(Job.experiment_id == existing.id).order_by(Job.created_at)
    )
    return existing, first, False


def create_imported_experiment(
    session: Session,
    metadata_text: str,
    track: UploadedFile,
    track_bytes: bytes,
    idempotency_key: str | None,
    token_id: int | None = None,
) -> tuple[Experiment, Job, bool]:
    """An experiment of a tip track the lab already has (``services.media.tracks``), and its first
    job (queued), and whether they are new: only fit, reconstruct and export run.

    The metadata needs ``track_import`` (``{}`` for a ``t_s,x_mm,y_mm,z_mm`` CSV, the body
    part and frame rate for anipose); cameras are not needed. An ``Idempotency-Key`` is
    honoured as for videos.
    """
    try:
        metadata = parse_metadata(metadata_text)
    except ValueError as e:
        raise Invalid(f"metadata: {e}") from None
    if metadata.track_import is None:
        raise Invalid(
            "metadata.track_import: required with a track ({} for a t_s,x_mm,y_mm,z_mm CSV, "
            '{"bodypart": …, "fps": …} for anipose pose-3d)'
        )
    if metadata.recording is not None:
        raise Invalid("metadata.recording: only with a recording, not with a track")
    document = json.loads(metadata.model_dump_json(exclude={"recording"}))
    request_digest = hashlib.sha256(
        canonical_json({"metadata": document, "track": track.blob.digest})
    ).hexdigest()
    if idempotency_key is not None:
        existing = session.scalar(
            select(Experiment).where(Experiment.idempotency_key == idempotency_key)
        )
        if existing is not None:
            if existing.request_digest != request_digest:
                raise Conflict("Idempotency-Key was used for a different request")
            first = session.scalar(
                select(Job).where(Job.experiment_id == existing.id).order_by(Job.created_at)
            )
            return existing, first, False
    options = metadata.track_import
    base_frame = metadata.base_frame.model_dump() if metadata.base_frame is not None else None
    try:
        imported = import_track(track_bytes, options.bodypart, options.fps, base_frame)
    except TrackError as e:
        raise Invalid(str(e)) from None
    actuator_doc = metadata.actuator.model_dump()
    defaults = {
        "import": {},
        "fit": {"voltage_v": metadata.voltage_v, "onset_s": metadata.onset_s},
        "reconstruct": {"actuator": actuator_doc, **metadata.reconstruct.model_dump()},
        "export": {"actuator": actuator_doc, "cameras": None, "record_images": False},
    }
    try:
        stage_params(defaults, pipeline=IMPORTED_PIPELINE)
    except ValueError as e:
        raise Invalid(f"metadata: {e}") from None
    digest = store_artifact(session, IMPORTED_TRACK, canonical_json(imported))
    actuator = _get_or_create(session, Actuator, actuator_doc, {})
    experiment = Experiment(
        id=str(uuid.uuid4()),
        label=metadata.label,
        actuator_id=actuator.id,
        voltage_v=metadata.voltage_v,
        metadata_doc=document,
        stage_defaults=defaults,
        track_digest=digest,
        base_frame=None if base_frame is None else {"source": "base_frame", **base_frame},
        idempotency_key=idempotency_key,
        request_digest=request_digest,
        created_at=utcnow(),
    )
    session.add(experiment)
    session.flush()
    job = new_job(session, experiment, "run", {}, token_id)
    return experiment, job, True


def new_job(
    session: Session,
    experiment: Experiment,
    kind: str,
    params: Mapping,
    token_id: int | None = None,
) -> Job:
    """A queued job; the caller commits, then hands its id to the queue."""
    try:
        check_run_params(params)
        stage_params(experiment.stage_defaults, params, pipeline_of_experiment(experiment))
    except ValueError as e:
        raise Invalid(str(e)) from None
    lists.changed(session, lists.EXPERIMENTS)
    job = Job(
        id=str(uuid.uuid4()),
        experiment_id=experiment.id,
        kind=kind,
        status="queued",
        params=dict(params),
        attempts=0,
        created_at=utcnow(),
        queued_at=utcnow(),
        token_id=token_id,
    )
    session.add(job)
    session.flush()
    return job


def reproduce(session: Session, experiment_id: str, token_id: int | None = None) -> Job:
    """A job that runs the newest finished run's stages again, with its params, uncached."""
    experiment = get_experiment(session, experiment_id)
    reference = latest_job(session, experiment_id, succeeded=True)
    if reference is None:
        raise Conflict("nothing to reproduce: the experiment has no finished run")
    job = new_job(session, experiment, "reproduce", reference.params, token_id)
    job.reproduction = {"reference_job_id": reference.id}
    return job


def get_experiment(session: Session, experiment_id: str) -> Experiment:
    experiment = session.get(Experiment, experiment_id)
    if experiment is None:
        raise NotFound(f"no experiment {experiment_id}")
    return experiment


def download_prefix(session: Session, experiment_id: str, job_id: str, run: str | None) -> str:
    """The start of a result's file name, as ``helixlab get`` names it (``17mm-1.5V-LABEL``);
    an older run's (``?run=``, the job ``job_id``) names that run too."""
    experiment = get_experiment(session, experiment_id)
    prefix = run_prefix(
        {
            "experiment_id": experiment.id,
            "label": experiment.label,
            "voltage_v": experiment.voltage_v,
            "outer_diameter_mm": experiment.metadata_doc["actuator"]["outer_diameter_mm"],
        }
    )
    return prefix if run is None else f"{prefix}-run-{job_id[:8]}"


def get_job(session: Session, job_id: str) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound(f"no job {job_id}")
    return job


def latest_job(session: Session, experiment_id: str, succeeded: bool = False) -> Job | None:
    query = select(Job).where(Job.experiment_id == experiment_id)
    if succeeded:
        query = query.where(Job.status == "succeeded", Job.kind == "run")
    # ties of created_at go to the larger id, as every "newest run" of this module does
    return session.scalar(query.order_by(Job.created_at.desc(), Job.id.desc()).limit(1))


def pipeline_of_experiment(experiment: Experiment) -> tuple[Stage, ...]:
    """The stages of the experiment's runs: from the fit on for an imported track."""
    return pipeline_of(experiment.track_digest is not None)


def stage_runs(session: Session, job_id: str) -> list[StageRun]:
    runs = session.scalars(select(StageRun).where(StageRun.job_id == job_id)).all()
    order = {stage.name: i for i, stage in enumerate((IMPORT, *PIPELINE))}
    return sorted(runs, key=lambda r: order.get(r.name, len(order)))


def job_status(session: Session, job_id: str) -> tuple[Job, list[dict[str, Any]]]:
    """The job, and each stage of its experiment's pipeline in order: version, status,
    progress, cache hit, times and error (``pending`` for a stage not started).

    Raises
    ------
    NotFound
        No such job.
    """
    job = get_job(session, job_id)
    runs = {r.name: r for r in stage_runs(session, job.id)}
    stages = []
    for stage in pipeline_of_experiment(session.get(Experiment, job.experiment_id)):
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
    return job, stages


def experiment_status(session: Session, experiment_id: str) -> tuple[Experiment, ExperimentState]:
    """The experiment and its :class:`ExperimentState`.

    Raises
    ------
    NotFound
        No such experiment.
    """
    experiment = get_experiment(session, experiment_id)
    return experiment, experiment_states(session, [experiment.id])[experiment.id]


def list_experiments(
    session: Session,
    outer_diameter_mm: float | None,
    voltage_v: float | None,
    label: str | None,
    limit: int | None = None,
    cursor: str | None = None,
) -> Page:
    """The ids of experiments, newest first, a page of at most ``limit`` from ``cursor`` on
    (the rows themselves: :func:`experiments_by_id`)."""
    query = select(Experiment.id, Experiment.created_at)
    if outer_diameter_mm is not None:  # every experiment has its actuator: only to filter
        query = query.join(Actuator, Experiment.actuator_id == Actuator.id).where(
            Actuator.outer_diameter_mm == outer_diameter_mm
        )
    if voltage_v is not None:
        query = query.where(Experiment.voltage_v == voltage_v)
    if label is not None:
        query = query.where(Experiment.label == label)
    if cursor is not None:
        created, last = decode_cursor(cursor, (str, str))
        try:
            at = datetime.fromisoformat(created)
        except ValueError:
            raise Invalid(
                "cursor: not a cursor of this list (take it from the Link header)"
            ) from None
        query = query.where(
            (Experiment.created_at < at) | ((Experiment.created_at == at) & (Experiment.id < last))
        )
    query = query.order_by(Experiment.created_at.desc(), Experiment.id.desc())
    if limit is None:
        return Page([row.id for row in session.execute(query)], None)
    found = session.execute(query.limit(limit + 1)).all()
    page = [row.id for row in found[:limit]]
    if len(found) <= limit:
        return Page(page, None)
    last_row = found[limit - 1]
    created_at = last_row.created_at
    if created_at.tzinfo is None:  # SQLite hands back naive datetimes for what was UTC
        created_at = created_at.replace(tzinfo=UTC)
    return Page(page, encode_cursor((created_at.isoformat(), last_row.id)))


def experiments_by_id(session: Session, experiment_ids: list[str]) -> dict[str, Experiment]:
    """The experiments of these ids (one query per :data:`IN_CHUNK` of them)."""
    found: dict[str, Experiment] = {}
    for chunk in _chunks(experiment_ids):
        rows = session.scalars(select(Experiment).where(Experiment.id.in_(chunk)))
        found.update((e.id, e) for e in rows)
    return found


# -- results --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Result:
    """A stored output of one run: its file, the sha256 and media type of its bytes, the run
    (``job_id``) and the stage that made it."""

    path: Path
    digest: str
    media_type: str
    job_id: str
    stage: str

    @classmethod
    def of(cls, session: Session, digest: str, job_id: str, stage: str) -> Result:
        """The artifact ``digest`` (its file in the blob store) as a result of ``job_id``."""
        artifact = session.get(Artifact, digest)
        if artifact is None:
            raise RuntimeError(f"artifact {digest} of run {job_id} is missing")
        return cls(artifact_path(session, digest), digest, artifact.media_type, job_id, stage)

    def read(self) -> bytes:
        """The bytes, read whole."""
        return self.path.read_bytes()


def run_of(session: Session, experiment_id: str, run: str | None = None) -> Job:
    """The run whose results are served: ``run`` (a job id of this experiment), or the
    experiment's newest succeeded run.

    Raises
    ------
    NotFound
        No such experiment; a run of another experiment or none at all; a run that has not
        succeeded (it has no results to serve); no succeeded run yet.
    """
    get_experiment(session, experiment_id)
    if run is None:
        job = latest_job(session, experiment_id, succeeded=True)
        if job is None:
            raise NotFound(f"experiment {experiment_id} has no finished run yet")
        return job
    job = session.get(Job, run)
    if job is None or job.experiment_id != experiment_id:
        raise NotFound(f"experiment {experiment_id} has no run {run}")
    if job.status != "succeeded":
        raise NotFound(f"run {run} is {job.status}: it has no results")
    return job


def run_result(
    session: Session,
    experiment_id: str,
    name: str,
    run: str | None = None,
    ctx: RunnerContext | None = None,
) -> Result:
    """The output ``name`` of the run :func:`run_of` chooses.

    A stage's deferred output (the figures, the record) is made on this first request and
    stored, with ``ctx``'s sessions and blob store (``services.jobs.run.deferred_output``).
    """
    job = run_of(session, experiment_id, run)
    for stage_run in stage_runs(session, job.id):
        if name in stage_run.outputs:
            return Result.of(session, stage_run.outputs[name], job.id, stage_run.name)
        stage = STAGES.get(stage_run.name)  # an imported track's import stage defers nothing
        if stage is not None and name in stage.deferred and stage_run.status == "succeeded":
            if ctx is None:
                raise RuntimeError(f"{name} is made on request: the caller must pass ctx")
            # the runner for one thing only, an output made on its first request
            from services.jobs.run import deferred_output

            try:
                digest = deferred_output(ctx, stage_run.id, name)
            except StageFailed as e:  # the run's documents or videos cannot make it
                raise Invalid(str(e)) from None
            return Result.of(session, digest, job.id, stage_run.name)
    raise NotFound(f"experiment {experiment_id} has no {name}")


def mesh(
    session: Session,
    experiment: Experiment,
    name: str,
    options: Mapping[str, Any],
    variants: VariantCache,
    run: str | None = None,
    checkpoint: Callable[[], None] = never_stopped,
    ctx: RunnerContext | None = None,
) -> Result:
    """A mesh file of the run, for export options other than the run's if asked.

    The options not given are the run's own export params (a run at ``thickness_scale: 4``
    stays that thick when only ``min_thickness_mm`` is asked for). A variant is a file of
    ``variants``, by the digest of the reconstruction, the export stage's version and every
    option it was made with: evicted, it is made again, the same bytes. ``checkpoint`` is
    called while a variant is built (``pipeline.model.export_meshes``); what it raises
    (``services.cancel.Cancelled``) stops the build, and nothing is kept. The run's own
    animation is made on its first request (:func:`run_result`, with ``ctx``).
    """
    if name not in MESH_NAMES:
        raise NotFound(f"no mesh {name}; there are {', '.join(MESH_NAMES)}")
    given = {k: v for k, v in options.items() if v is not None}
    if not given:
        return run_result(session, experiment.id, name, run, ctx)
    reconstruction = run_result(session, experiment.id, "reconstruction.json", run)
    export = next(
        (r for r in stage_runs(session, reconstruction.job_id) if r.name == "export"), None
    )
    made_with = export.params if export is not None else experiment.stage_defaults["export"]
    try:
        params = params_from_dict(ExportParams, {**made_with, **given}, "query")
    except ValueError as e:
        raise Invalid(str(e)) from None
    if params == params_from_dict(ExportParams, made_with, "export"):
        # options that change nothing (?min_thickness_mm=0): the run's own meshes, which its
        # export made within the job's vertex budget, not a copy held to a request's
        return run_result(session, experiment.id, name, reconstruction.job_id, ctx)
    key = variant_key(
        "meshes",
        reconstruction=reconstruction.digest,
        vertices=REQUEST_MESH_VERTICES,
        actuator=params.actuator,
        links=params.links,
        thickness_scale=params.thickness_scale,
        min_thickness_mm=params.min_thickness_mm,
        time_s=params.time_s,
    )

    def make() -> dict[str, bytes]:
        try:
            return mesh_files(reconstruction.read(), params, REQUEST_MESH_VERTICES, checkpoint)
        except MeshBudgetError as e:
            raise Invalid(f"query: {e}") from None

    made = variants.get_or_make(key, make)[name]
    return Result(
        variants.path(made), made.digest, media_type(name), reconstruction.job_id, "export"
    )


def variant_key(kind: str, **inputs: Any) -> str:
    """The key in a ``VariantCache`` of a file of ``kind`` made from ``inputs`` (digests and
    params) by the export stage's version of the code."""
    made_by = {"kind": kind, "export_version": STAGES["export"].version, **inputs}
    return hashlib.sha256(canonical_json(made_by)).hexdigest()


def runs(session: Session, experiment_id: str) -> list[dict[str, Any]]:
    """Every job of the experiment, oldest first: kind, params, status, quality, each stage's
    output digests and times; ``current`` marks the run whose results are served by default."""
    experiment = get_experiment(session, experiment_id)
    jobs = session.scalars(
        select(Job).where(Job.experiment_id == experiment_id).order_by(Job.created_at, Job.id)
    ).all()
    current = latest_job(session, experiment_id, succeeded=True)
    qualities = run_qualities(session, [j.id for j in jobs if j.status == "succeeded"])
    out = []
    for job in jobs:
        outputs: dict[str, str] = {}
        for stage_run in stage_runs(session, job.id):
            outputs.update(stage_run.outputs)
        out.append(
            {
                "job_id": job.id,
                "kind": job.kind,
                "status": job.status,
                "params": job.params,
                "error": job.error,
                "quality": qualities.get(job.id),
                "imported": experiment.track_digest is not None,
                "current": current is not None and job.id == current.id,
                "outputs": outputs,
                "created_at": job.created_at,
                "started_at": job.started_at,
                "finished_at": job.finished_at,
            }
        )
    return out


def provenance(
    session: Session, experiment_id: str, run: str | None = None
) -> list[dict[str, Any]]:
    """Every stage run of every job of the experiment; of one job only when ``run`` names it."""
    get_experiment(session, experiment_id)
    query = select(Job).where(Job.experiment_id == experiment_id)
    if run is not None:
        job = session.get(Job, run)
        if job is None or job.experiment_id != experiment_id:
            raise NotFound(f"experiment {experiment_id} has no run {run}")
        query = query.where(Job.id == run)
    jobs = session.scalars(query.order_by(Job.created_at, Job.id)).all()
    out = []
    for job in jobs:
        for run in stage_runs(session, job.id):
            out.append(
                {
                    "job_id": job.id,
                    "stage": run.name,
                    "version": run.version,
                    "status": run.status,
                    "cache_hit": run.cache_hit,
                    "cache_key": run.cache_key,
                    "params": run.params,
                    "inputs": run.inputs,
                    "outputs": run.outputs,
                    "library_versions": run.library_versions,
                    "started_at": run.started_at,
                    "finished_at": run.finished_at,
                    "duration_s": run.duration_s,
                }
            )
    return out


# -- models and comparisons -----------------------------------------------------------------


def _latest_parameter_sets(
    session: Session,
    outer_diameter_mm: float | Sequence[float] | None = None,
    voltage_v: float | Sequence[float] | None = None,
) -> list[ParameterSet]:
    """One parameter set per experiment: its newest succeeded run's (as :func:`latest_job`
    chooses it, so that /models and /comparisons use what ``.../fit`` serves); the filters
    take one value or several."""
    query = select(ParameterSet).join(Job, Job.id == ParameterSet.job_id)
    for column, wanted in (
        (ParameterSet.outer_diameter_mm, outer_diameter_mm),
        (ParameterSet.voltage_v, voltage_v),
    ):
        if wanted is None:
            continue
        values = [wanted] if isinstance(wanted, int | float) else list(wanted)
        if values:
            query = query.where(column.in_(values))
    newest: dict[str, ParameterSet] = {}
    for row in session.scalars(query.order_by(Job.created_at, Job.id)):
        newest[row.experiment_id] = row
    return sorted(newest.values(), key=lambda r: (r.outer_diameter_mm, r.voltage_v, r.id))


def _document(session: Session, digest: str) -> dict[str, Any]:
    return json.loads(artifact_bytes(session, digest))


Value = TypeVar("Value")

#: ids per ``IN (…)`` of one query: SQLite and PostgreSQL cap the parameters of a statement
IN_CHUNK = 500


def _chunks(ids: list[str]) -> list[list[str]]:
    return [ids[i : i + IN_CHUNK] for i in range(0, len(ids), IN_CHUNK)]


class LruCache(Generic[Value]):
    """Values that never go stale, by key: the cache only bounds its size (least recently
    used out)."""

    def __init__(self, size: int) -> None:
        self._values: OrderedDict[Hashable, Value] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def lookup(self, key: Hashable) -> Value | None:
        with self._lock:
            if key not in self._values:
                return None
            self._values.move_to_end(key)
            return self._values[key]

    def store(self, key: Hashable, value: Value) -> Value:
        with self._lock:
            self._values[key] = value
            while len(self._values) > self._size:
                self._values.popitem(last=False)
        return value

    def get(self, key: Hashable, make: Callable[[], Value]) -> Value:
        found = self.lookup(key)
        # made outside the lock: reading the documents is the slow part
        return found if found is not None else self.store(key, make())


#: answers made of a list's rows, by the version of its rows and what was asked; fewer of
#: /experiments, whose pages are the largest (250 kB of 100 experiments)
_BY_VERSION: dict[str, LruCache[Any]] = {
    lists.PARAMETER_SETS: LruCache(500),
    lists.EXPERIMENTS: LruCache(32),
}


def per_version(
    session: Session, key: Hashable, make: Callable[[], Value], name: str = lists.PARAMETER_SETS
) -> Value:
    """``make()``, kept by ``key`` and the version of the list ``name``'s rows
    (:mod:`services.storage.lists`): for the parameter sets, made again only once a run's
    results are recorded or an experiment is deleted; for the experiments, once a job is made
    or its status changes. ``make`` must read nothing else that changes (the runs' documents,
    verdicts and labels never do)."""
    version = lists.version(session, name)  # before the rows: what is made is at least as new
    if version is None:
        return make()
    return _BY_VERSION[name].get((version, key), make)


#: run summaries by (fit digest, reconstruction digest): the documents are content-addressed,
#: so a summary never goes stale; reading and parsing them was most of ``/comparisons``' time
_SUMMARIES: LruCache[compare.RunSummary] = LruCache(10_000)

#: each run's track verdict, (passed, reasons), by job id: a run's stage outputs never change
#: once made, and reading its track (every frame) for the verdict alone is the slow part
_VERDICTS: LruCache[tuple[bool, tuple[str, ...]]] = LruCache(10_000)


def _run_summary(session: Session, row: ParameterSet) -> compare.RunSummary:
    key = (row.fit_digest, row.reconstruction_digest)
    return _SUMMARIES.get(
        key, lambda: compare.run_summary(_document(session, key[0]), _document(session, key[1]))
    )


# -- quality in the science (docs/rig-and-metadata.md) --------------------------------------------


def run_qualities(session: Session, job_ids: list[str]) -> dict[str, dict[str, Any]]:
    """Each run's track verdict, ``{"passed": bool, "reasons": [str]}``, by job id.

    A run whose triangulate stage has made no track (yet) is not in the answer.
    """
    verdicts = {j: v for j in job_ids if (v := _VERDICTS.lookup(j)) is not None}
    unknown = [j for j in job_ids if j not in verdicts]
    for chunk in _chunks(unknown):
        outputs = session.execute(
            select(StageRun.job_id, StageRun.outputs).where(
                StageRun.job_id.in_(chunk),
                # an imported track's verdict is its import stage's
                StageRun.name.in_((TRIANGULATE.name, IMPORT.name)),
                StageRun.status == "succeeded",
            )
        )
        for job_id, made in outputs:
            if "track.json" in made:
                quality = _document(session, made["track.json"])["quality"]
                verdict = (bool(quality["passed"]), tuple(quality["reasons"]))
                verdicts[job_id] = _VERDICTS.store(job_id, verdict)
    return {
        j: {"passed": passed, "reasons": list(reasons)} for j, (passed, reasons) in verdicts.items()
    }


@dataclass(frozen=True)
class ExperimentState:
    """What changes of an experiment as its jobs run: its newest job (id and status), the run
    its results come from (:func:`latest_job` with ``succeeded``) and that run's verdict."""

    latest_job_id: str | None
    status: str
    results_job_id: str | None
    quality: dict[str, Any] | None


def experiment_states(session: Session, experiment_ids: list[str]) -> dict[str, ExperimentState]:
    """Each experiment's :class:`ExperimentState`: one query for the jobs of all of them (and
    one for the verdicts not known yet), whatever their number."""
    latest: dict[str, tuple[str, str]] = {}
    current: dict[str, str] = {}
    for chunk in _chunks(experiment_ids):
        jobs = session.execute(
            select(Job.experiment_id, Job.id, Job.status, Job.kind)
            .where(Job.experiment_id.in_(chunk))
            # as latest_job orders them, the newest last
            .order_by(Job.created_at, Job.id)
        )
        for experiment_id, job_id, status, kind in jobs:
            latest[experiment_id] = (job_id, status)
            if status == "succeeded" and kind == "run":
                current[experiment_id] = job_id
    verdicts = run_qualities(session, list(current.values()))
    states = {}
    for e in experiment_ids:
        job_id, status = latest.get(e, (None, "none"))
        results = current.get(e)
        states[e] = ExperimentState(job_id, status, results, verdicts.get(results))
    return states


@dataclass(frozen=True)
class Selection:
    """The runs that enter ``/models``, ``/comparisons`` and their figure, and those that do
    not because their track failed the quality gates.

    Attributes
    ----------
    runs : list of ParameterSet
        One per experiment (its newest run's), in :func:`_latest_parameter_sets`' order.
    excluded : list of dict
        The runs left out: ``experiment_id``, ``job_id``, ``label``, ``outer_diameter_mm``,
        ``voltage_v``, ``reasons``; empty when failed runs were asked for.
    quality : dict of str to dict
        Every selected or excluded run's verdict by job id (see :func:`run_qualities`).
    facts : dict of str to (str, bool)
        Each experiment's label and whether it is an imported track, by experiment id.
    """

    runs: list[ParameterSet]
    excluded: list[dict[str, Any]]
    quality: dict[str, dict[str, Any]]
    facts: dict[str, tuple[str, bool]]

    def none_left(self, of: str = "") -> NotFound:
        """The refusal when only failed runs are there (``of`` says of what: "of a 17 mm
        actuator")."""
        reasons = sorted({reason for run in self.excluded for reason in run["reasons"]})
        n = len(self.excluded)
        runs = "the only fitted run" if n == 1 else f"all {n} fitted runs"
        return NotFound(
            f"{runs}{' ' + of if of else ''} failed the quality gates ({'; '.join(reasons)}); "
            "ask with include_failed=true to use them anyway"
        )


def experiment_facts(session: Session, experiment_ids: list[str]) -> dict[str, tuple[str, bool]]:
    """Each experiment's label and whether its runs start from an imported track."""
    facts: dict[str, tuple[str, bool]] = {}
    for chunk in _chunks(experiment_ids):
        query = select(Experiment.id, Experiment.label, Experiment.track_digest).where(
            Experiment.id.in_(chunk)
        )
        facts.update((i, (label, track is not None)) for i, label, track in session.execute(query))
    return facts


def _run_identity(row: ParameterSet, facts: Mapping[str, tuple[str, bool]]) -> dict[str, Any]:
    """Which run a row is: its experiment and job, the experiment's label, whether imported."""
    label, imported = facts[row.experiment_id]
    return {
        "experiment_id": row.experiment_id,
        "job_id": row.job_id,
        "label": label,
        "imported": imported,
    }


def _excluded(row: ParameterSet, facts: Mapping[str, tuple[str, bool]], reasons: list[str]):
    return {
        **_run_identity(row, facts),
        "outer_diameter_mm": row.outer_diameter_mm,
        "voltage_v": row.voltage_v,
        "reasons": reasons,
    }


def select_runs(
    session: Session,
    outer_diameter_mm: float | Sequence[float] | None = None,
    voltage_v: float | Sequence[float] | None = None,
    include_failed: bool = False,
) -> Selection:
    """The experiments' newest parameter sets, without the runs that failed the quality
    gates unless ``include_failed``; a run without a track verdict is not failed."""
    rows = _latest_parameter_sets(session, outer_diameter_mm, voltage_v)
    quality = run_qualities(session, [r.job_id for r in rows])
    failed = (
        []
        if include_failed
        else [r for r in rows if not quality.get(r.job_id, {}).get("passed", True)]
    )
    facts = experiment_facts(session, [r.experiment_id for r in rows])
    excluded = [_excluded(r, facts, quality[r.job_id]["reasons"]) for r in failed]
    left_out = {id(r) for r in failed}
    return Selection([r for r in rows if id(r) not in left_out], excluded, quality, facts)


# -- pages ------------------------------------------------------------------------------------

BAD_CURSOR = "cursor: not a cursor of this list (take it from the Link header)"
#: the largest page a list answers with
MAX_PAGE = 500


def encode_cursor(key: Sequence[Any]) -> str:
    """An opaque cursor: where the next page starts after (base64url of the last key)."""
    return base64.urlsafe_b64encode(json.dumps(list(key)).encode()).decode().rstrip("=")


def decode_cursor(cursor: str, types: Sequence[type]) -> list[Any]:
    """The key a cursor of :func:`encode_cursor` holds; 422 for one not made here."""
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        key = json.loads(base64.urlsafe_b64decode(padded.encode()).decode())
        if (
            isinstance(key, list)
            and len(key) == len(types)
            and all(
                isinstance(k, t) and not isinstance(k, bool)
                for k, t in zip(key, types, strict=True)
            )
        ):
            return key
    except (ValueError, UnicodeDecodeError):
        pass
    raise Invalid(BAD_CURSOR)


@dataclass(frozen=True)
class Page:
    """One page of a list and the cursor of the next (None on the last page)."""

    items: list[Any]
    next_cursor: str | None


def models(
    session: Session,
    outer_diameter_mm: float | None,
    voltage_v: float | None,
    include_failed: bool = False,
    detail: str = "compact",
    limit: int = 100,
    cursor: str | None = None,
) -> tuple[dict[str, Any], str | None]:
    """Fitted parameter sets of a diameter (a page of them, by voltage), compact or with
    their whole fits; without a diameter, the diameters there are. Runs that failed the
    quality gates are listed under ``excluded`` instead, unless ``include_failed``. The
    cursor of the next page comes second."""
    chosen = select_runs(session, outer_diameter_mm, voltage_v, include_failed)
    if outer_diameter_mm is None:
        counts = Counter(r.outer_diameter_mm for r in chosen.runs)
        answer = {
            "diameters": [{"outer_diameter_mm": d, "runs": n} for d, n in sorted(counts.items())],
            "excluded": chosen.excluded,
        }
        return answer, None
    rows = chosen.runs
    if cursor is not None:
        after = tuple(decode_cursor(cursor, (float | int, int)))
        rows = [r for r in rows if (r.voltage_v, r.id) > after]
    page, rest = rows[:limit], rows[limit:]
    out = []
    for r in page:
        label, imported = chosen.facts[r.experiment_id]
        model: dict[str, Any] = {
            "experiment_id": r.experiment_id,
            "job_id": r.job_id,
            "label": label,
            "imported": imported,
            "voltage_v": r.voltage_v,
            "degree": r.degree,
            "fit_digest": r.fit_digest,
            "reconstruction_digest": r.reconstruction_digest,
            "quality": chosen.quality.get(r.job_id),
        }
        if detail == "full":
            model["fit"] = _document(session, r.fit_digest)
        else:
            summary = _run_summary(session, r)
            model["coefficients_u"] = summary.to_dict()["coefficients_u"]
            model["fit_rmse_mm"] = summary.fit_rmse_mm
        out.append(model)
    following = encode_cursor((page[-1].voltage_v, page[-1].id)) if rest and page else None
    answer = {
        "outer_diameter_mm": outer_diameter_mm,
        "detail": detail,
        "models": out,
        "excluded": chosen.excluded,
    }
    return answer, following


def _actuator_of(session: Session, rows: list[ParameterSet]) -> ActuatorGeometry:
    """The geometry most of these runs share."""
    ids = Counter(session.get(Experiment, r.experiment_id).actuator_id for r in rows)
    row = session.get(Actuator, ids.most_common(1)[0][0])
    return ActuatorGeometry(
        outer_diameter_mm=row.outer_diameter_mm,
        width_mm=row.width_mm,
        inner_radius_mm=row.inner_radius_mm,
        coils=row.coils,
        thickness_mm=row.thickness_mm,
        handedness=row.handedness,
    )


#: each fit document's (degree, anchored), by fit digest: documents never change
_FIT_KINDS: LruCache[tuple[int, bool]] = LruCache(10_000)


#: fits read back from their documents, by fit digest: a voltage model is made of every run
#: of a diameter, and reading a thousand documents again after each new run was most of the
#: time of ``/comparisons``
_FITS: LruCache[Any] = LruCache(5_000)


def _fit(session: Session, digest: str) -> Any:
    """The fit of a fit document (:meth:`pipeline.fit.TrajectoryFit.from_dict`), shared: the
    voltage model only reads it."""
    return _FITS.get(digest, lambda: TrajectoryFit.from_dict(_document(session, digest)))


def _fit_kind(session: Session, row: ParameterSet) -> tuple[int, bool]:
    def read() -> tuple[int, bool]:
        doc = _document(session, row.fit_digest)
        return int(doc["degree"]), bool(doc["anchored"])

    return _FIT_KINDS.get(row.fit_digest, read)


def one_kind_of_fit(
    session: Session, rows: list[ParameterSet], facts: Mapping[str, tuple[str, bool]]
) -> tuple[list[ParameterSet], list[dict[str, Any]], tuple[int, bool] | None]:
    """The runs a voltage model can be made of: those of one degree
    (:func:`pipeline.compare.coefficient_degree`) and, among them, of the anchoring most have;
    the others as excluded runs with their reason; and that (degree, anchored)."""
    if not rows:
        return [], [], None
    kinds = {r.job_id: _fit_kind(session, r) for r in rows}
    degree = compare.coefficient_degree([kinds[r.job_id][0] for r in rows])
    anchorings = Counter(kinds[r.job_id][1] for r in rows if kinds[r.job_id][0] == degree)
    anchored = max(anchorings, key=lambda a: (anchorings[a], not a))
    kept, left_out = [], []
    for r in rows:
        d, a = kinds[r.job_id]
        if (d, a) == (degree, anchored):
            kept.append(r)
            continue
        why = f"fitted at degree {d}" if d != degree else f"fitted with anchored={a}"
        reason = f"{why}; the voltage model uses the runs of degree {degree}, anchored={anchored}"
        left_out.append(_excluded(r, facts, [reason]))
    return kept, left_out, (degree, anchored)


def predict(
    session: Session, outer_diameter_mm: float, voltage_v: float, include_failed: bool = False
) -> dict[str, Any]:
    chosen = select_runs(session, outer_diameter_mm, include_failed=include_failed)
    if not chosen.runs and chosen.excluded:
        raise chosen.none_left(f"of a {outer_diameter_mm:g} mm actuator")
    if not chosen.runs:
        raise NotFound(f"no fitted runs of a {outer_diameter_mm:g} mm actuator")
    rows, other_fits, _ = one_kind_of_fit(session, chosen.runs, chosen.facts)
    fits = [(_document(session, r.fit_digest), r.voltage_v) for r in rows]
    try:
        prediction = compare.predict(fits, _actuator_of(session, rows), voltage_v)
    except ValueError as e:
        raise Invalid(str(e)) from None
    return {
        "outer_diameter_mm": outer_diameter_mm,
        "runs": len(rows),
        "job_ids": [r.job_id for r in rows],
        **prediction,
        "excluded": chosen.excluded + other_fits,
    }


def comparison_selection(
    session: Session,
    diameters: Sequence[float],
    include_failed: bool = False,
    voltages: Sequence[float] = (),
) -> Selection:
    """The runs ``/comparisons`` and its figure compare: of ``diameters`` and ``voltages``
    (every one when empty); a diameter asked for whose runs all failed, or that has none, is
    a 404, and so is a voltage asked for that none of them has."""
    chosen = select_runs(session, list(diameters), list(voltages), include_failed)
    present = {r.outer_diameter_mm for r in chosen.runs}
    for d in diameters:
        failed = [r for r in chosen.excluded if r["outer_diameter_mm"] == d]
        if d not in present and failed:
            raise Selection([], failed, chosen.quality, chosen.facts).none_left(
                f"of a {d:g} mm actuator"
            )
    missing = [d for d in diameters if d not in present]
    if missing:
        at = f" at {', '.join(f'{v:g}' for v in voltages)} V" if voltages else ""
        raise NotFound(f"no fitted runs of {', '.join(f'{d:g}' for d in missing)} mm actuators{at}")
    volts = {r.voltage_v for r in chosen.runs}
    absent = [v for v in voltages if v not in volts]
    if absent and not any(r["voltage_v"] in absent for r in chosen.excluded):
        raise NotFound(f"no fitted runs at {', '.join(f'{v:g}' for v in absent)} V")
    return chosen


#: whole /comparisons answers by what they summarise: the runs' ids and digests, the runs
#: left out and the filters; the documents behind a digest never change, so neither does
#: the answer
_COMPARISONS: LruCache[dict[str, Any]] = LruCache(200)


def _run_ref(row: ParameterSet, facts: Mapping[str, tuple[str, bool]]) -> dict[str, Any]:
    return {
        **_run_identity(row, facts),
        "degree": row.degree,
        "fit_digest": row.fit_digest,
        "reconstruction_digest": row.reconstruction_digest,
    }


def comparisons(
    session: Session,
    diameters: Sequence[float],
    include_failed: bool = False,
    voltages: Sequence[float] = (),
) -> dict[str, Any]:
    """The ``/comparisons`` answer: one group per (diameter, voltage) with its runs compared
    (pipeline.compare), per diameter the voltage response across its groups and its voltage
    model, and the runs left out with their reasons."""
    chosen = comparison_selection(session, diameters, include_failed, voltages)
    key = (
        tuple(diameters),
        tuple(voltages),
        include_failed,
        tuple((r.job_id, r.fit_digest, r.reconstruction_digest) for r in chosen.runs),
        tuple(r["job_id"] for r in chosen.excluded),
    )
    return _COMPARISONS.get(key, lambda: _comparisons(session, chosen, diameters, voltages))


def _comparisons(
    session: Session, chosen: Selection, diameters: Sequence[float], voltages: Sequence[float]
) -> dict[str, Any]:
    by_group: dict[tuple[float, float], list[ParameterSet]] = defaultdict(list)
    for r in chosen.runs:
        by_group[(r.outer_diameter_mm, r.voltage_v)].append(r)
    summaries = {k: [_run_summary(session, r) for r in rows] for k, rows in by_group.items()}
    groups = compare.compare(summaries)
    out_groups, excluded = [], list(chosen.excluded)
    for group in groups:
        rows = by_group[(group.outer_diameter_mm, group.voltage_v)]
        body = group.to_dict()
        body["imported_runs"] = sum(chosen.facts[r.experiment_id][1] for r in rows)
        body["runs"] = [_run_ref(r, chosen.facts) for r in rows]
        left = [r for i, r in enumerate(rows) if i not in group.coefficient_runs]
        body["coefficients_u"]["excluded"] = [
            {
                **_run_ref(r, chosen.facts),
                "reason": f"fitted at degree {r.degree}; the mean coefficients are of the "
                f"{len(group.coefficient_runs)} run(s) of degree {group.degree}",
            }
            for r in left
        ]
        out_groups.append(body)
    per_diameter = []
    for d in sorted({g.outer_diameter_mm for g in groups}):
        mine = [g for g in groups if g.outer_diameter_mm == d]
        rows = [r for r in chosen.runs if r.outer_diameter_mm == d]
        kept, other_fits, _ = one_kind_of_fit(session, rows, chosen.facts)
        try:
            fits = [_fit(session, r.fit_digest) for r in kept]
            model = fit_voltage_model(fits, [r.voltage_v for r in kept]).to_dict()
        except ValueError as e:  # documents the model cannot be made of: said, not a 500
            model = {"error": str(e)}
        per_diameter.append(
            {
                "outer_diameter_mm": d,
                "n": len(rows),
                "voltages_v": [g.voltage_v for g in mine],
                "voltage_response": compare.voltage_response(mine),
                "voltage_model": model,
                "voltage_model_runs": [r.job_id for r in kept],
                "voltage_model_excluded": other_fits,
            }
        )
    return {
        "filters": {"outer_diameter_mm": list(diameters), "voltage_v": list(voltages)},
        "comparisons": out_groups,
        "diameters": per_diameter,
        "excluded": excluded,
    }


def comparison_csv_rows(answer: Mapping[str, Any]) -> list[list[Any]]:
    """The CSV of a :func:`comparisons` answer: the same groups, figures and exclusions."""
    groups = [_group_from_dict(g) for g in answer["comparisons"]]
    excluded: dict[tuple[float, float], list[str]] = defaultdict(list)
    for run in answer["excluded"]:
        text = f"{run['label']} ({run['experiment_id']}): {'; '.join(run['reasons'])}"
        excluded[(run["outer_diameter_mm"], run["voltage_v"])].append(text)
    for g in answer["comparisons"]:
        for run in g["coefficients_u"]["excluded"]:
            text = f"{run['label']} ({run['experiment_id']}), coefficients only: {run['reason']}"
            excluded[(g["outer_diameter_mm"], g["voltage_v"])].append(text)
    return compare.to_csv_rows(groups, excluded)


def _group_from_dict(body: Mapping[str, Any]) -> compare.GroupComparison:
    def spread(d: Mapping[str, Any]) -> compare.Spread:
        return compare.Spread(d["mean"], d["sd"], None if d["ci95"] is None else tuple(d["ci95"]))

    def per_axis(d: Mapping[str, list[float]] | None) -> Any:
        return None if d is None else np.array([d[a] for a in ("x", "y", "z")])

    coefficients = body["coefficients_u"]
    return compare.GroupComparison(
        outer_diameter_mm=body["outer_diameter_mm"],
        voltage_v=body["voltage_v"],
        runs=body["n"],
        quantities={n: spread(body[n]) for n in compare.QUANTITIES},
        normalised={n: spread(v) for n, v in body["normalised_by_diameter"].items()},
        degree=coefficients["degree"],
        coefficient_runs=tuple(range(coefficients["runs"])),
        coefficients_mean_u=per_axis(coefficients["mean"]),
        coefficients_sd_u=per_axis(coefficients["sd"]),
    )
