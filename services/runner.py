"""Running a job: its stages in order, each cached by key, under a lease with a heartbeat.

The job's row is the truth. A worker claims it by an atomic update (queued, or running with a
lapsed lease), renews the lease while it works, and records every stage as it goes; a job
whose worker died is claimed again and resumes after its last succeeded stage. Stage outputs
are content-addressed artifacts, stored once however often they are made.
"""

from __future__ import annotations

import functools
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from datetime import UTC, datetime, timedelta
from importlib import metadata as package_metadata
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, sessionmaker

from helixlab.names import MESH_NAMES
from pipeline.stages import VIDEO_INPUTS, Stage, StageFailed, params_from_dict
from services import lists
from services.artifacts import artifact_bytes, store_artifact
from services.blobs import BlobStore
from services.db import session_scope
from services.models import Artifact, Experiment, Job, Mesh, ParameterSet, StageRun, Upload
from services.stages import IMPORTED_TRACK, STAGES, pipeline_of, stage_params
from services.version import commit

LIBRARIES = ("numpy", "scipy", "opencv-python-headless", "trimesh", "helixlab")
PROGRESS_EVERY_S = 0.5


@functools.cache
def _library_versions() -> tuple[tuple[str, str], ...]:
    # once per process: the code and libraries a process runs are the ones it loaded
    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = package_metadata.version(name)
        except package_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    # the code itself, as ``helixlab --version`` prints it
    versions["helixlab commit"] = commit()
    return tuple(versions.items())


def library_versions() -> dict[str, str]:
    """The versions of ``LIBRARIES`` and the commit that a stage run records."""
    return dict(_library_versions())


def utcnow() -> datetime:
    return datetime.now(UTC)


def _aware(value: datetime | None) -> datetime | None:
    # SQLite hands back naive datetimes for what was stored as UTC
    return value.replace(tzinfo=UTC) if value is not None and value.tzinfo is None else value


class LeaseLost(RuntimeError):
    """Another worker holds the job now; this one stops without recording anything more."""


@dataclass
class RunnerContext:
    """What a worker needs: sessions, the blob store and its lease timing."""

    sessions: sessionmaker[Session]
    blobs: BlobStore
    lease_s: float
    heartbeat_s: float
    max_attempts: int
    worker_id: str
    #: how long one stage may run, s (HELIXLAB_MAX_STAGE_S): past it the stage fails, saying so,
    #: the next time it reports progress
    max_stage_s: float = 3600.0


def claim(ctx: RunnerContext, job_id: str) -> bool:
    """Take the job's lease if it is free; False when another worker has it or it is done."""
    now = utcnow()
    with session_scope(ctx.sessions) as session:
        lists.changed(session, lists.EXPERIMENTS)  # first: see services.lists
        result = session.execute(
            update(Job)
            .where(
                Job.id == job_id,
                Job.attempts < ctx.max_attempts,
                (Job.status == "queued")
                | ((Job.status == "running") & (Job.lease_expires_at < now)),
            )
            .values(
                status="running",
                lease_owner=ctx.worker_id,
                lease_expires_at=now + timedelta(seconds=ctx.lease_s),
                attempts=Job.attempts + 1,
                started_at=now,
            )
        )
        return result.rowcount == 1


class _Heartbeat:
    """Renews the lease every ``heartbeat_s`` until stopped; notices when it was lost."""

    def __init__(self, ctx: RunnerContext, job_id: str) -> None:
        self.ctx, self.job_id = ctx, job_id
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"lease {job_id}", daemon=True)

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join()

    def _beat(self) -> None:
        while not self._stop.wait(self.ctx.heartbeat_s):
            try:
                with session_scope(self.ctx.sessions) as session:
                    renewed = session.execute(
                        update(Job)
                        .where(
                            Job.id == self.job_id,
                            Job.lease_owner == self.ctx.worker_id,
                            Job.status == "running",
                        )
                        .values(lease_expires_at=utcnow() + timedelta(seconds=self.ctx.lease_s))
                    ).rowcount
            except Exception:  # the database is away for a moment: try again next beat
                continue
            if renewed != 1:
                self.lost.set()
                return


def _progress_writer(
    ctx: RunnerContext, stage_run_id: int, heartbeat: _Heartbeat
) -> Callable[[float], None]:
    last = [0.0]
    deadline = time.monotonic() + ctx.max_stage_s

    def report(fraction: float) -> None:
        if heartbeat.lost.is_set():
            raise LeaseLost("the job's lease was taken over")
        now = time.monotonic()
        if now > deadline:
            # a stage's work is bounded by its inputs (frames, pixels, vertices); one that
            # still runs this long holds the worker from every other job
            raise StageFailed(
                f"it ran longer than its budget of {ctx.max_stage_s:g} s (HELIXLAB_MAX_STAGE_S)"
            )
        # a finished stage's 1.0 comes with its outputs, in the same commit
        if fraction >= 1.0 or now - last[0] < PROGRESS_EVERY_S:
            return
        last[0] = now
        try:
            with session_scope(ctx.sessions) as session:
                session.execute(
                    update(StageRun)
                    .where(StageRun.id == stage_run_id)
                    .values(progress=max(0.0, min(1.0, float(fraction))))
                )
        except Exception:  # progress is best effort; the stage's result is what counts
            pass

    return report


def _inputs(
    session: Session, blobs: BlobStore, stage: Stage, digests: Mapping[str, str]
) -> dict[str, Any]:
    values: dict[str, Any] = {}
    for name in stage.inputs:
        if name in VIDEO_INPUTS:
            values[name] = blobs.path(digests[name])
        else:
            if session.get(Artifact, digests[name]) is None:
                raise RuntimeError(f"artifact {name} ({digests[name]}) is missing")
            values[name] = artifact_bytes(session, digests[name])
    return values


def execute(ctx: RunnerContext, job_id: str) -> None:
    """Run job ``job_id`` if this worker can claim it; every outcome lands in its rows."""
    if not claim(ctx, job_id):
        return
    with _Heartbeat(ctx, job_id) as heartbeat:
        try:
            _run_stages(ctx, job_id, heartbeat)
        except LeaseLost:
            return
        except StageFailed as e:
            _finish(ctx, job_id, "failed", str(e))
        except Exception as e:  # a fault, not the data's: try again while attempts remain
            reason = f"{type(e).__name__}: {e}".strip()
            traceback.print_exc()
            _retry_or_fail(ctx, job_id, reason)


def _finish(ctx: RunnerContext, job_id: str, status: str, error: str | None) -> None:
    with session_scope(ctx.sessions) as session:
        lists.changed(session, lists.EXPERIMENTS)
        session.execute(
            update(Job)
            .where(Job.id == job_id, Job.lease_owner == ctx.worker_id)
            .values(status=status, error=error, finished_at=utcnow(), lease_expires_at=None)
        )


def _retry_or_fail(ctx: RunnerContext, job_id: str, reason: str) -> None:
    with session_scope(ctx.sessions) as session:
        job = session.get(Job, job_id)
        if job is None or job.lease_owner != ctx.worker_id:
            return
        lists.changed(session, lists.EXPERIMENTS)
        if job.attempts >= ctx.max_attempts:
            job.status, job.finished_at = "failed", utcnow()
            job.error = f"failed after {job.attempts} attempts: {reason}"
        else:
            # queued again; the sweeper hands it to the queue
            job.status, job.error = "queued", reason
            job.queued_at = utcnow() - timedelta(days=1)
        job.lease_expires_at = None


def _run_stages(ctx: RunnerContext, job_id: str, heartbeat: _Heartbeat) -> None:
    with session_scope(ctx.sessions) as session:
        job = session.get(Job, job_id)
        experiment = session.get(Experiment, job.experiment_id)
        pipeline = pipeline_of(experiment.track_digest is not None)
        params = stage_params(experiment.stage_defaults, job.params, pipeline)
        force = job.kind == "reproduce"
        if experiment.track_digest is not None:  # a track the lab had: from the fit on
            digests = {IMPORTED_TRACK: experiment.track_digest}
        else:
            side = session.get(Upload, experiment.side_upload_id)
            iso = session.get(Upload, experiment.iso_upload_id)
            digests = {"side.video": side.digest, "iso.video": iso.digest}
        done = {
            run.name: run
            for run in session.scalars(select(StageRun).where(StageRun.job_id == job_id))
        }

    for position, stage in enumerate(pipeline):
        if heartbeat.lost.is_set():
            raise LeaseLost("the job's lease was taken over")
        stage_params_ = params[stage.name]
        key = stage.cache_key(stage_params_, digests)
        previous = done.get(stage.name)
        if previous is not None and previous.status == "succeeded" and previous.cache_key == key:
            digests.update(previous.outputs)  # resumed after a lost worker: already done
            continue
        digests.update(
            _run_stage(ctx, job_id, position, stage, stage_params_, digests, key, force, heartbeat)
        )

    if force:  # what is compared must exist on both sides
        _make_reference_outputs(ctx, job_id)
    with session_scope(ctx.sessions) as session:
        job = session.get(Job, job_id)
        if job is None or job.lease_owner != ctx.worker_id:  # taken over, or deleted with
            raise LeaseLost("the job's lease was taken over")  # its experiment
        # a run's parameter set enters the lists; every job's status is in /experiments
        run = (lists.PARAMETER_SETS,) if job.kind == "run" else ()
        lists.changed(session, *run, lists.EXPERIMENTS)
        _record_results(session, job, digests)
        if force:
            job.reproduction = _reproduction(session, job)
        job.status, job.error, job.finished_at = "succeeded", None, utcnow()
        job.lease_expires_at = None


def _run_stage(
    ctx: RunnerContext,
    job_id: str,
    position: int,
    stage: Stage,
    params: Any,
    digests: Mapping[str, str],
    key: str,
    force: bool,
    heartbeat: _Heartbeat,
) -> dict[str, str]:
    inputs_used = {name: digests[name] for name in stage.inputs}
    with session_scope(ctx.sessions) as session:
        owner = session.scalar(select(Job.lease_owner).where(Job.id == job_id))
        if owner != ctx.worker_id:  # taken over, or cancelled or deleted with its experiment
            raise LeaseLost("the job's lease was taken over")
        run = session.scalar(
            select(StageRun).where(StageRun.job_id == job_id, StageRun.name == stage.name)
        )
        if run is None:
            run = StageRun(job_id=job_id, name=stage.name, position=position)
            session.add(run)
        run.version, run.cache_key, run.params = stage.version, key, asdict(params)
        run.inputs, run.outputs, run.error = inputs_used, {}, None
        run.status, run.progress, run.cache_hit = "running", 0.0, False
        run.started_at, run.finished_at, run.duration_s = utcnow(), None, None
        run.library_versions = library_versions()
        cached = None
        if not force:
            cached = session.scalar(
                select(StageRun)
                .where(StageRun.cache_key == key, StageRun.status == "succeeded")
                .order_by(StageRun.id)
                .limit(1)
            )
        if cached is not None:
            run.status, run.progress, run.cache_hit = "succeeded", 1.0, True
            run.outputs = dict(cached.outputs)
            run.finished_at, run.duration_s = utcnow(), 0.0
            return dict(cached.outputs)
        session.flush()
        run_id = run.id
        values = _inputs(session, ctx.blobs, stage, digests)

    started = time.perf_counter()
    try:
        outputs = stage.run(values, params, _progress_writer(ctx, run_id, heartbeat))
        if force and stage.deferred:  # a reproduction compares every output
            outputs.update(stage.make(values, params, stage.deferred))
    except LeaseLost:
        raise
    except Exception as e:
        failed = isinstance(e, StageFailed | ValueError)
        reason = str(e) if failed else f"{type(e).__name__}: {e}"
        with session_scope(ctx.sessions) as session:
            session.execute(
                update(StageRun)
                .where(StageRun.id == run_id)
                .values(
                    status="failed",
                    error=reason,
                    finished_at=utcnow(),
                    duration_s=time.perf_counter() - started,
                )
            )
        if failed:
            raise StageFailed(f"stage {stage.name} failed: {reason}") from e
        raise
    seconds = time.perf_counter() - started
    with session_scope(ctx.sessions) as session:
        if heartbeat.lost.is_set():
            raise LeaseLost("the job's lease was taken over")
        written = {name: store_artifact(session, name, data) for name, data in outputs.items()}
        session.execute(
            update(StageRun)
            .where(StageRun.id == run_id)
            .values(
                status="succeeded",
                progress=1.0,
                outputs=written,
                finished_at=utcnow(),
                duration_s=seconds,
            )
        )
    return written


#: the locks the makers of deferred outputs take, by stage run id modulo their number: the
#: requests for one run wait for each other (two runs rarely share one), and they stay few
_MAKING = tuple(threading.Lock() for _ in range(64))


def deferred_output(ctx: RunnerContext, run_id: int, name: str) -> str:
    """The digest of a succeeded stage run's deferred output ``name``, made now if need be.

    Made once per stage cache key: a run of the same key that has it already lends its
    digest; else the stage's ``make`` draws it from the run's recorded inputs and params. The
    artifact and the run's outputs are committed in sessions of their own before this returns,
    so that the next request finds them; the requests of one process for one run wait for
    each other (two processes may both make an output: the same bytes, stored once).
    """
    with _MAKING[run_id % len(_MAKING)]:
        with session_scope(ctx.sessions) as session:
            run = session.get(StageRun, run_id)
            experiment = session.get(Experiment, session.get(Job, run.job_id).experiment_id)
            # an imported track's export reads no videos: its stage is that pipeline's
            stage = {s.name: s for s in pipeline_of(experiment.track_digest is not None)}[run.name]
            if name not in stage.deferred:
                raise ValueError(f"stage {stage.name} defers no output {name}")
            if name in run.outputs:  # made while this request waited for the lock
                return run.outputs[name]
            digest = _made_by_another(session, run, name)
            if digest is None:
                inputs = _inputs(session, ctx.blobs, stage, run.inputs)
                params = params_from_dict(stage.params, run.params, f"params.{stage.name}")
        if digest is None:
            data = stage.make(inputs, params, (name,))[name]
        with session_scope(ctx.sessions) as session:
            if digest is None:
                digest = store_artifact(session, name, data)
            run = session.get(StageRun, run_id, with_for_update=True)
            run.outputs = {**run.outputs, name: digest}  # a new dict: the JSON column sees it
            if name in MESH_NAMES:
                experiment_id = session.get(Job, run.job_id).experiment_id
                reconstruction = run.inputs["reconstruction.json"]
                _index_mesh(session, experiment_id, reconstruction, name, digest)
    return digest


def _made_by_another(session: Session, run: StageRun, name: str) -> str | None:
    """The digest of ``name`` that another run of the same stage and cache key made."""
    others = session.scalars(
        select(StageRun.outputs).where(
            StageRun.cache_key == run.cache_key,
            StageRun.status == "succeeded",
            StageRun.id != run.id,
        )
    )
    return next((outputs[name] for outputs in others if name in outputs), None)


def _record_results(session: Session, job: Job, digests: Mapping[str, str]) -> None:
    """Index the run's fitted model and reconstruction (one row per run) and its meshes."""
    experiment = session.get(Experiment, job.experiment_id)
    dialect = session.get_bind().dialect.name
    insert = pg_insert if dialect == "postgresql" else sqlite_insert
    made = insert(ParameterSet).values(
        experiment_id=experiment.id,
        job_id=job.id,
        fit_digest=digests["fit.json"],
        reconstruction_digest=digests["reconstruction.json"],
        outer_diameter_mm=experiment.metadata_doc["actuator"]["outer_diameter_mm"],
        voltage_v=experiment.voltage_v,
        degree=stage_params(
            experiment.stage_defaults,
            job.params,
            pipeline_of(experiment.track_digest is not None),
        )["fit"].degree,
        created_at=utcnow(),
    )
    # one row per run, made once however often the job's last step is retried; a reproduce
    # job only checks digests and enters no list
    if job.kind != "run":
        made = None
    if made is not None:
        session.execute(made.on_conflict_do_nothing(index_elements=["job_id"]))
    for name in MESH_NAMES:
        if name in digests:  # a deferred mesh (the animation) is indexed when it is made
            _index_mesh(session, experiment.id, digests["reconstruction.json"], name, digests[name])


def _index_mesh(
    session: Session, experiment_id: str, reconstruction_digest: str, name: str, digest: str
) -> None:
    """The ``meshes`` row of a run's mesh ``name`` with the run's own export options."""
    dialect = session.get_bind().dialect.name
    insert = pg_insert if dialect == "postgresql" else sqlite_insert
    session.execute(
        insert(Mesh)
        .values(
            experiment_id=experiment_id,
            reconstruction_digest=reconstruction_digest,
            name=name,
            options_key=DEFAULT_OPTIONS_KEY,
            artifact_digest=digest,
        )
        .on_conflict_do_nothing()
    )


def _make_reference_outputs(ctx: RunnerContext, job_id: str) -> None:
    """Make the deferred outputs the run a reproduction reproduces has not made yet."""
    with session_scope(ctx.sessions) as session:
        job = session.get(Job, job_id)
        reference_id = (job.reproduction or {}).get("reference_job_id")
        missing = [
            (run.id, name)
            for run in session.scalars(select(StageRun).where(StageRun.job_id == reference_id))
            if run.status == "succeeded"
            for name in getattr(STAGES.get(run.name), "deferred", ())
            if name not in run.outputs
        ]
    for run_id, name in missing:
        deferred_output(ctx, run_id, name)


def _reproduction(session: Session, job: Job) -> dict[str, Any]:
    """Per artifact of this forced rerun, whether its digest matches the run it reproduces."""
    reference_id = (job.reproduction or {}).get("reference_job_id")
    reference = session.get(Job, reference_id) if reference_id else None
    mine = {r.name: r for r in session.scalars(select(StageRun).where(StageRun.job_id == job.id))}
    theirs = {}
    if reference is not None:
        runs = session.scalars(select(StageRun).where(StageRun.job_id == reference.id))
        theirs = {r.name: r for r in runs}
    artifacts = []
    experiment = session.get(Experiment, job.experiment_id)
    for stage in pipeline_of(experiment.track_digest is not None):
        run = mine[stage.name]
        before = theirs.get(stage.name)
        for name in stage.outputs:
            digest = before.outputs.get(name) if before is not None else None
            again = run.outputs.get(name)
            artifacts.append(
                {
                    "stage": stage.name,
                    "name": name,
                    "digest": digest,
                    "reproduced_digest": again,
                    "match": digest is not None and digest == again,
                }
            )
    return {
        "reference_job_id": reference.id if reference is not None else None,
        "all_match": bool(artifacts) and all(a["match"] for a in artifacts),
        "artifacts": artifacts,
    }


DEFAULT_OPTIONS_KEY = "0" * 64
