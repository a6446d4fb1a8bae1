"""What the API does with experiments, jobs and results; services flush, the caller commits."""

from __future__ import annotations

import hashlib
import json
import threading
import uuid
from collections import Counter, OrderedDict, defaultdict
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from sqlalchemy import select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from pipeline import compare
from pipeline.actuator import Actuator as ActuatorGeometry
from pipeline.mesh import MeshBudgetError
from pipeline.serialize import canonical_json
from pipeline.stages import (
    TRIANGULATE,
    ExportParams,
    StageFailed,
    mesh_files,
    params_from_dict,
)
from services.blobs import BlobStore
from services.metadata import (
    ExperimentMetadata,
    cameras_in_base_frame,
    check_run_params,
    parse_metadata,
    stage_defaults,
)
from services.models import (
    Actuator,
    Artifact,
    Calibration,
    Experiment,
    Job,
    Mesh,
    ParameterSet,
    StageRun,
    Upload,
)
from services.recording import RecordingError, split_recording
from services.runner import RunnerContext, deferred_output, store_artifact, utcnow
from services.stages import PIPELINE, STAGES, stage_params
from services.uploads import UploadedFile
from services.video import VideoError, check_start

MESH_NAMES = ("final.stl", "final.glb", "animated.glb", "rest.stl")
#: vertices a mesh request may build, its four meshes together: it is built while the request
#: waits, in the API's process (a job's export may build pipeline.mesh.MAX_MESH_VERTICES); a
#: paper run's default meshes have under a million
REQUEST_MESH_VERTICES = 2_000_000


class ServiceError(Exception):
    """A refusal with the HTTP status it is answered with and a message for the client."""

    status = 400

    def __init__(self, detail: str, status: int | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        if status is not None:
            self.status = status


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    status = 409


class Invalid(ServiceError):
    status = 422


def _insert(session: Session):
    return pg_insert if session.get_bind().dialect.name == "postgresql" else sqlite_insert


def _get_or_create(session: Session, model: type, keys: Mapping[str, Any], values: Mapping):
    """The row with ``keys``, inserted with ``values`` unless it exists (race-free)."""
    session.execute(_insert(session)(model).values(**keys, **values).on_conflict_do_nothing())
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


def _probe(blobs: BlobStore, upload: UploadedFile, camera: str, size: list[int]) -> None:
    try:
        check_start(blobs.path(upload.blob.digest), expected_size=size)
    except VideoError as e:
        status = 415 if e.reason.startswith("not a video") else 422
        # the reason alone: the path is the store's, not the client's
        raise ServiceError(f"{camera}: {e.reason}", status) from None


def _split(
    blobs: BlobStore, upload: UploadedFile, metadata: ExperimentMetadata
) -> tuple[UploadedFile, UploadedFile]:
    """The side and iso cameras of a recording, each as an MCAP file of its own."""
    topics = {"side": metadata.recording.side_topic, "iso": metadata.recording.iso_topic}
    try:
        stored = split_recording(blobs.path(upload.blob.digest), topics, blobs)
    except RecordingError as e:
        status = 415 if str(e).startswith("not an MCAP") else 422
        raise ServiceError(f"recording: {e}", status) from None
    return tuple(UploadedFile(stored[c], f"{c}.mcap", "application/x-mcap") for c in topics)


def create_experiment(
    session: Session,
    blobs: BlobStore,
    metadata_text: str,
    side: UploadedFile | None,
    iso: UploadedFile | None,
    idempotency_key: str | None,
    recording: UploadedFile | None = None,
    token_id: int | None = None,
) -> tuple[Experiment, Job, bool, str | None]:
    """The experiment and its first job (queued), whether they are new, and the experiment
    this upload duplicates (then returned instead of a new one), if it does.

    The cameras come as two videos, ``side`` and ``iso``, or as one MCAP ``recording`` whose
    image topics the metadata's ``recording`` names; its topics, split into an MCAP file each
    (``services.recording``), stand in for the videos.

    An ``Idempotency-Key`` seen before returns what it made, if the request is the same, and
    is a conflict (409) if it is not. Videos and metadata equal to an existing experiment's
    return that experiment, unless the metadata asks for a ``replicate``.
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
    _probe(blobs, side, "side", cameras["side"]["image_size"])
    _probe(blobs, iso, "iso", cameras["iso"]["image_size"])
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
    session.execute(
        _insert(session)(Experiment)
        .values(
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
        .on_conflict_do_nothing()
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
        stage_params(experiment.stage_defaults, params)
    except ValueError as e:
        raise Invalid(str(e)) from None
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


def get_job(session: Session, job_id: str) -> Job:
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound(f"no job {job_id}")
    return job


def latest_job(session: Session, experiment_id: str, succeeded: bool = False) -> Job | None:
    query = select(Job).where(Job.experiment_id == experiment_id)
    if succeeded:
        query = query.where(Job.status == "succeeded", Job.kind == "run")
    return session.scalar(query.order_by(Job.created_at.desc(), Job.id).limit(1))


def stage_runs(session: Session, job_id: str) -> list[StageRun]:
    runs = session.scalars(select(StageRun).where(StageRun.job_id == job_id)).all()
    order = {stage.name: i for i, stage in enumerate(PIPELINE)}
    return sorted(runs, key=lambda r: order.get(r.name, len(order)))


def list_experiments(
    session: Session,
    outer_diameter_mm: float | None,
    voltage_v: float | None,
    label: str | None,
) -> list[Experiment]:
    query = select(Experiment).join(Actuator, Experiment.actuator_id == Actuator.id)
    if outer_diameter_mm is not None:
        query = query.where(Actuator.outer_diameter_mm == outer_diameter_mm)
    if voltage_v is not None:
        query = query.where(Experiment.voltage_v == voltage_v)
    if label is not None:
        query = query.where(Experiment.label == label)
    return list(session.scalars(query.order_by(Experiment.created_at, Experiment.id)))


# -- results --------------------------------------------------------------------------------


def result(
    session: Session, experiment_id: str, name: str, ctx: RunnerContext | None = None
) -> Artifact:
    """The artifact ``name`` of the experiment's newest succeeded run.

    A stage's deferred output (the figures, the record) is made on this first request and
    stored, with ``ctx``'s sessions and blob store (``services.runner.deferred_output``).
    """
    get_experiment(session, experiment_id)
    job = latest_job(session, experiment_id, succeeded=True)
    if job is None:
        raise NotFound(f"experiment {experiment_id} has no finished run yet")
    for run in stage_runs(session, job.id):
        if name in run.outputs:
            return session.get(Artifact, run.outputs[name])
        if name in STAGES[run.name].deferred and run.status == "succeeded":
            if ctx is None:
                raise RuntimeError(f"{name} is made on request: the caller must pass ctx")
            try:
                digest = deferred_output(ctx, run.id, name)
            except StageFailed as e:  # the run's documents or videos cannot make it
                raise Invalid(str(e)) from None
            return session.get(Artifact, digest)
    raise NotFound(f"experiment {experiment_id} has no {name}")


def mesh(
    session: Session, experiment: Experiment, name: str, options: Mapping[str, Any]
) -> Artifact:
    """A mesh file of the newest run, for export options other than the stage's if asked."""
    if name not in MESH_NAMES:
        raise NotFound(f"no mesh {name}; there are {', '.join(MESH_NAMES)}")
    given = {k: v for k, v in options.items() if v is not None}
    if not given:
        return result(session, experiment.id, name)
    reconstruction = result(session, experiment.id, "reconstruction.json")
    try:
        params = params_from_dict(
            ExportParams, {**experiment.stage_defaults["export"], **given}, "query"
        )
    except ValueError as e:
        raise Invalid(str(e)) from None
    key = hashlib.sha256(canonical_json(given)).hexdigest()
    cached = session.scalar(
        select(Mesh).where(
            Mesh.experiment_id == experiment.id,
            Mesh.reconstruction_digest == reconstruction.digest,
            Mesh.name == name,
            Mesh.options_key == key,
        )
    )
    if cached is not None:
        return session.get(Artifact, cached.artifact_digest)
    try:
        files = mesh_files(reconstruction.data, params, REQUEST_MESH_VERTICES)
    except MeshBudgetError as e:
        raise Invalid(f"query: {e}") from None
    for file_name, data in files.items():
        digest = store_artifact(session, file_name, data)
        session.execute(
            _insert(session)(Mesh)
            .values(
                experiment_id=experiment.id,
                reconstruction_digest=reconstruction.digest,
                name=file_name,
                options_key=key,
                artifact_digest=digest,
            )
            .on_conflict_do_nothing()
        )
    session.flush()
    return session.get(Artifact, hashlib.sha256(files[name]).hexdigest())


def provenance(session: Session, experiment_id: str) -> list[dict[str, Any]]:
    get_experiment(session, experiment_id)
    jobs = session.scalars(
        select(Job).where(Job.experiment_id == experiment_id).order_by(Job.created_at)
    ).all()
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
    session: Session, outer_diameter_mm: float | None = None, voltage_v: float | None = None
) -> list[ParameterSet]:
    """One parameter set per experiment: its newest run's."""
    query = select(ParameterSet)
    if outer_diameter_mm is not None:
        query = query.where(ParameterSet.outer_diameter_mm == outer_diameter_mm)
    if voltage_v is not None:
        query = query.where(ParameterSet.voltage_v == voltage_v)
    newest: dict[str, ParameterSet] = {}
    for row in session.scalars(query.order_by(ParameterSet.created_at, ParameterSet.id)):
        newest[row.experiment_id] = row
    return sorted(newest.values(), key=lambda r: (r.outer_diameter_mm, r.voltage_v, r.id))


def _document(session: Session, digest: str) -> dict[str, Any]:
    return json.loads(session.get(Artifact, digest).data)


Value = TypeVar("Value")

#: ids per ``IN (…)`` of one query: SQLite and PostgreSQL cap the parameters of a statement
IN_CHUNK = 500


def _chunks(ids: list[str]) -> list[list[str]]:
    return [ids[i : i + IN_CHUNK] for i in range(0, len(ids), IN_CHUNK)]


class _Cache(Generic[Value]):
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


#: run summaries by (fit digest, reconstruction digest): the documents are content-addressed,
#: so a summary never goes stale; reading and parsing them was most of ``/comparisons``' time
_SUMMARIES: _Cache[compare.RunSummary] = _Cache(10_000)

#: each run's track verdict, (passed, reasons), by job id: a run's stage outputs never change
#: once made, and reading its track (every frame) for the verdict alone is the slow part
_VERDICTS: _Cache[tuple[bool, tuple[str, ...]]] = _Cache(10_000)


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
                StageRun.name == TRIANGULATE.name,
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


def experiment_qualities(
    session: Session, experiment_ids: list[str]
) -> dict[str, dict[str, Any] | None]:
    """Each experiment's newest succeeded run's verdict (see :func:`run_qualities`), None
    before a run succeeded; one query for the runs, whatever the number of experiments."""
    newest: dict[str, str] = {}
    for chunk in _chunks(experiment_ids):
        jobs = session.execute(
            select(Job.experiment_id, Job.id)
            .where(Job.experiment_id.in_(chunk), Job.status == "succeeded", Job.kind == "run")
            # as latest_job orders them, the newest last
            .order_by(Job.created_at, Job.id.desc())
        )
        newest.update(jobs.all())
    verdicts = run_qualities(session, list(newest.values()))
    return {e: verdicts.get(newest[e]) if e in newest else None for e in experiment_ids}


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
    """

    runs: list[ParameterSet]
    excluded: list[dict[str, Any]]
    quality: dict[str, dict[str, Any]]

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


def select_runs(
    session: Session,
    outer_diameter_mm: float | None = None,
    voltage_v: float | None = None,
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
    if not failed:
        return Selection(rows, [], quality)
    labels: dict[str, str] = {}
    for chunk in _chunks([r.experiment_id for r in failed]):
        query = select(Experiment.id, Experiment.label).where(Experiment.id.in_(chunk))
        labels.update(session.execute(query).all())
    excluded = [
        {
            "experiment_id": r.experiment_id,
            "job_id": r.job_id,
            "label": labels[r.experiment_id],
            "outer_diameter_mm": r.outer_diameter_mm,
            "voltage_v": r.voltage_v,
            "reasons": quality[r.job_id]["reasons"],
        }
        for r in failed
    ]
    left_out = {id(r) for r in failed}
    return Selection([r for r in rows if id(r) not in left_out], excluded, quality)


def models(
    session: Session,
    outer_diameter_mm: float | None,
    voltage_v: float | None,
    include_failed: bool = False,
) -> dict[str, Any]:
    """Fitted parameter sets of a diameter; without one, the diameters there are. Runs that
    failed the quality gates are listed under ``excluded`` instead, unless ``include_failed``."""
    chosen = select_runs(session, outer_diameter_mm, voltage_v, include_failed)
    if outer_diameter_mm is None:
        counts = Counter(r.outer_diameter_mm for r in chosen.runs)
        return {
            "diameters": [{"outer_diameter_mm": d, "runs": n} for d, n in sorted(counts.items())],
            "excluded": chosen.excluded,
        }
    return {
        "outer_diameter_mm": outer_diameter_mm,
        "models": [
            {
                "experiment_id": r.experiment_id,
                "job_id": r.job_id,
                "voltage_v": r.voltage_v,
                "fit": _document(session, r.fit_digest),
                "quality": chosen.quality.get(r.job_id),
            }
            for r in chosen.runs
        ],
        "excluded": chosen.excluded,
    }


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


def predict(
    session: Session, outer_diameter_mm: float, voltage_v: float, include_failed: bool = False
) -> dict[str, Any]:
    chosen = select_runs(session, outer_diameter_mm, include_failed=include_failed)
    rows = chosen.runs
    if not rows and chosen.excluded:
        raise chosen.none_left(f"of a {outer_diameter_mm:g} mm actuator")
    if not rows:
        raise NotFound(f"no fitted runs of a {outer_diameter_mm:g} mm actuator")
    fits = [(_document(session, r.fit_digest), r.voltage_v) for r in rows]
    try:
        prediction = compare.predict(fits, _actuator_of(session, rows), voltage_v)
    except ValueError as e:
        raise Invalid(str(e)) from None
    return {
        "outer_diameter_mm": outer_diameter_mm,
        "runs": len(rows),
        **prediction,
        "excluded": chosen.excluded,
    }


def comparison_selection(
    session: Session, diameters: list[float], include_failed: bool = False
) -> Selection:
    """The runs ``/comparisons`` and its figure compare: of ``diameters`` (every diameter when
    empty); a diameter asked for whose runs all failed, or that has none, is a 404."""
    chosen = select_runs(session, include_failed=include_failed)
    if diameters:
        wanted = set(diameters)
        chosen = Selection(
            [r for r in chosen.runs if r.outer_diameter_mm in wanted],
            [r for r in chosen.excluded if r["outer_diameter_mm"] in wanted],
            chosen.quality,
        )
    present = {r.outer_diameter_mm for r in chosen.runs}
    for d in diameters:
        failed = [r for r in chosen.excluded if r["outer_diameter_mm"] == d]
        if d not in present and failed:
            raise Selection([], failed, chosen.quality).none_left(f"of a {d:g} mm actuator")
    missing = [d for d in diameters if d not in present]
    if missing:
        raise NotFound(f"no fitted runs of {', '.join(f'{d:g}' for d in missing)} mm actuators")
    return chosen


def comparisons(
    session: Session, diameters: list[float], include_failed: bool = False
) -> tuple[list[compare.DiameterComparison], list[dict[str, Any]]]:
    """Per diameter, its runs compared; and the runs left out for failing the quality gates."""
    chosen = comparison_selection(session, diameters, include_failed)
    by_diameter: dict[float, list[compare.RunSummary]] = defaultdict(list)
    for r in chosen.runs:
        by_diameter[r.outer_diameter_mm].append(_run_summary(session, r))
    return compare.compare(by_diameter), chosen.excluded
