"""Running a job: its stages in order, each cached by key, under a lease with a heartbeat.

A worker claims the job (``services.jobs.lease``), records every stage as it goes, and resumes
a job whose previous worker died after its last succeeded stage. A stage whose cache key a
succeeded run has already made lends that run's outputs (``services.jobs.cache``); stage
outputs are content-addressed artifacts, stored once however often they are made.
"""

from __future__ import annotations

import functools
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from importlib import metadata as package_metadata
from typing import TYPE_CHECKING, Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from helixlab.names import MESH_NAMES
from pipeline.stages import VIDEO_INPUTS, Stage, StageFailed, params_from_dict
from services.jobs.cache import artifact_bytes, cached_run, made_by_another, store_artifact
from services.jobs.catalogue import IMPORTED_TRACK, STAGES, pipeline_of, stage_params
from services.jobs.lease import Heartbeat, Lease, LeaseLost, claim, finish, retry_or_fail
from services.media.video import VideoFile, VideoLimits
from services.storage import lists
from services.storage.db import insert_unless_present, session_scope, utcnow
from services.storage.models import Artifact, Experiment, Job, Mesh, ParameterSet, StageRun, Upload
from services.version import commit

if TYPE_CHECKING:  # the runner's context is built at the edge and handed in
    from services.storage.blobs import BlobStore

LIBRARIES = ("numpy", "scipy", "opencv-python-headless", "trimesh", "helixlab")
PROGRESS_EVERY_S = 0.5
#: the ``meshes`` rows' key of a run's own meshes, made with its export options
DEFAULT_OPTIONS_KEY = "0" * 64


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


@dataclass(frozen=True)
class RunnerContext:
    """What a worker needs: sessions, the blob store, its lease, what a video may cost and
    a stage's time budget."""

    sessions: sessionmaker[Session]
    blobs: BlobStore
    lease: Lease
    #: the settings' limits of a video the stages decode
    limits: VideoLimits
    #: how long one stage may run, s (HELIXLAB_MAX_STAGE_S): past it the stage fails, saying so,
    #: the next time it reports progress
    max_stage_s: float = 3600.0


@dataclass(frozen=True)
class JobRun:
    """One claimed job as its worker runs it: what every stage of it is run with."""

    ctx: RunnerContext
    job_id: str
    heartbeat: Heartbeat
    #: a reproduction: every stage runs again, whatever the cache holds
    force: bool

    def check_owner(self, session: Session) -> None:
        """Raise :class:`LeaseLost` unless this worker still holds the job's lease."""
        owner = session.scalar(select(Job.lease_owner).where(Job.id == self.job_id))
        if owner != self.ctx.lease.worker_id:  # taken over, or cancelled or deleted with its
            raise LeaseLost("the job's lease was taken over")  # experiment


@dataclass(frozen=True)
class Step:
    """One stage of a job: where it stands in the pipeline, its params and its cache key."""

    position: int
    stage: Stage
    params: Any
    key: str


def execute(ctx: RunnerContext, job_id: str) -> None:
    """Run job ``job_id`` if this worker can claim it; every outcome lands in its rows."""
    if not claim(ctx.sessions, ctx.lease, job_id):
        return
    with Heartbeat(ctx.sessions, ctx.lease, job_id) as heartbeat:
        try:
            _run_stages(ctx, job_id, heartbeat)
        except LeaseLost:
            return
        except StageFailed as e:
            finish(ctx.sessions, ctx.lease, job_id, "failed", str(e))
        except Exception as e:  # a fault, not the data's: try again while attempts remain
            reason = f"{type(e).__name__}: {e}".strip()
            traceback.print_exc()
            retry_or_fail(ctx.sessions, ctx.lease, job_id, reason)


def _run_stages(ctx: RunnerContext, job_id: str, heartbeat: Heartbeat) -> None:
    with session_scope(ctx.sessions) as session:
        job = session.get(Job, job_id)
        experiment = session.get(Experiment, job.experiment_id)
        pipeline = pipeline_of(experiment.track_digest is not None)
        params = stage_params(experiment.stage_defaults, job.params, pipeline)
        run = JobRun(ctx, job_id, heartbeat, force=job.kind == "reproduce")
        if experiment.track_digest is not None:  # a track the lab had: from the fit on
            digests = {IMPORTED_TRACK: experiment.track_digest}
        else:
            side = session.get(Upload, experiment.side_upload_id)
            iso = session.get(Upload, experiment.iso_upload_id)
            digests = {"side.video": side.digest, "iso.video": iso.digest}
        done = {
            row.name: row
            for row in session.scalars(select(StageRun).where(StageRun.job_id == job_id))
        }

    for position, stage in enumerate(pipeline):
        heartbeat.check()
        step = Step(
            position, stage, params[stage.name], stage.cache_key(params[stage.name], digests)
        )
        previous = done.get(stage.name)
        if (
            previous is not None
            and previous.status == "succeeded"
            and previous.cache_key == step.key
        ):
            digests.update(previous.outputs)  # resumed after a lost worker: already done
            continue
        digests.update(_run_stage(run, step, digests))

    if run.force:  # what is compared must exist on both sides
        _make_reference_outputs(ctx, job_id)
    with session_scope(ctx.sessions) as session:
        run.check_owner(session)
        job = session.get(Job, job_id)
        # a run's parameter set enters the lists; every job's status is in /experiments
        kinds = (lists.PARAMETER_SETS,) if job.kind == "run" else ()
        lists.changed(session, *kinds, lists.EXPERIMENTS)
        _record_results(session, job, digests)
        if run.force:
            job.reproduction = _reproduction(session, job)
        job.status, job.error, job.finished_at = "succeeded", None, utcnow()
        job.lease_expires_at = None


def _run_stage(run: JobRun, step: Step, digests: Mapping[str, str]) -> dict[str, str]:
    """Run one stage, or lend it a cached run's outputs; the digests of its outputs."""
    started = _start(run, step, digests)
    if started.cached is not None:
        return started.cached
    stage, params = step.stage, step.params
    clock = time.perf_counter()
    try:
        outputs = stage.run(started.values, params, _progress_writer(run, started.run_id))
        if run.force and stage.deferred:  # a reproduction compares every output
            outputs.update(stage.make(started.values, params, stage.deferred))
    except LeaseLost:
        raise
    except Exception as e:
        failed = isinstance(e, StageFailed | ValueError)
        reason = str(e) if failed else f"{type(e).__name__}: {e}"
        with session_scope(run.ctx.sessions) as session:
            _end_stage(
                session,
                started.run_id,
                status="failed",
                error=reason,
                duration_s=time.perf_counter() - clock,
            )
        if failed:
            raise StageFailed(f"stage {stage.name} failed: {reason}") from e
        raise
    seconds = time.perf_counter() - clock
    with session_scope(run.ctx.sessions) as session:
        run.heartbeat.check()
        written = {name: store_artifact(session, name, data) for name, data in outputs.items()}
        _end_stage(
            session,
            started.run_id,
            status="succeeded",
            progress=1.0,
            outputs=written,
            duration_s=seconds,
        )
    return written


@dataclass(frozen=True)
class _Started:
    """A stage run recorded as running: its row, and its inputs' values; or, when a run of
    the same cache key lent its outputs (recorded as succeeded already), those outputs."""

    run_id: int
    values: dict[str, Any]
    cached: dict[str, str] | None = None


def _start(run: JobRun, step: Step, digests: Mapping[str, str]) -> _Started:
    stage = step.stage
    with session_scope(run.ctx.sessions) as session:
        run.check_owner(session)
        row = session.scalar(
            select(StageRun).where(StageRun.job_id == run.job_id, StageRun.name == stage.name)
        )
        if row is None:
            row = StageRun(job_id=run.job_id, name=stage.name, position=step.position)
            session.add(row)
        row.version, row.cache_key, row.params = stage.version, step.key, asdict(step.params)
        row.inputs, row.outputs, row.error = {n: digests[n] for n in stage.inputs}, {}, None
        row.status, row.progress, row.cache_hit = "running", 0.0, False
        row.started_at, row.finished_at, row.duration_s = utcnow(), None, None
        row.library_versions = library_versions()
        cached = None if run.force else cached_run(session, step.key)
        if cached is not None:
            row.status, row.progress, row.cache_hit = "succeeded", 1.0, True
            row.outputs = dict(cached.outputs)
            row.finished_at, row.duration_s = utcnow(), 0.0
            return _Started(-1, {}, dict(cached.outputs))
        session.flush()
        return _Started(row.id, _inputs(session, run.ctx, stage, digests))


def _end_stage(session: Session, run_id: int, **values: Any) -> None:
    session.execute(
        update(StageRun).where(StageRun.id == run_id).values(finished_at=utcnow(), **values)
    )


def _progress_writer(run: JobRun, stage_run_id: int) -> Callable[[float], None]:
    ctx = run.ctx
    last = [0.0]
    deadline = time.monotonic() + ctx.max_stage_s

    def report(fraction: float) -> None:
        run.heartbeat.check()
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
    session: Session, ctx: RunnerContext, stage: Stage, digests: Mapping[str, str]
) -> dict[str, Any]:
    """What ``stage`` runs on: its videos' files (with the limits they are decoded under)
    and its other inputs' bytes."""
    values: dict[str, Any] = {}
    for name in stage.inputs:
        if name in VIDEO_INPUTS:
            values[name] = VideoFile(ctx.blobs.path(digests[name]), ctx.limits)
        else:
            if session.get(Artifact, digests[name]) is None:
                raise RuntimeError(f"artifact {name} ({digests[name]}) is missing")
            values[name] = artifact_bytes(session, digests[name])
    return values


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
            digest = made_by_another(session, run, name)
            if digest is None:
                inputs = _inputs(session, ctx, stage, run.inputs)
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


def _record_results(session: Session, job: Job, digests: Mapping[str, str]) -> None:
    """Index the run's fitted model and reconstruction (one row per run) and its meshes."""
    experiment = session.get(Experiment, job.experiment_id)
    # one row per run, made once however often the job's last step is retried; a reproduce
    # job only checks digests and enters no list
    if job.kind == "run":
        pipeline = pipeline_of(experiment.track_digest is not None)
        insert_unless_present(
            session,
            ParameterSet,
            index_elements=["job_id"],
            experiment_id=experiment.id,
            job_id=job.id,
            fit_digest=digests["fit.json"],
            reconstruction_digest=digests["reconstruction.json"],
            outer_diameter_mm=experiment.metadata_doc["actuator"]["outer_diameter_mm"],
            voltage_v=experiment.voltage_v,
            degree=stage_params(experiment.stage_defaults, job.params, pipeline)["fit"].degree,
            created_at=utcnow(),
        )
    for name in MESH_NAMES:
        if name in digests:  # a deferred mesh (the animation) is indexed when it is made
            _index_mesh(session, experiment.id, digests["reconstruction.json"], name, digests[name])


def _index_mesh(
    session: Session, experiment_id: str, reconstruction_digest: str, name: str, digest: str
) -> None:
    """The ``meshes`` row of a run's mesh ``name`` with the run's own export options."""
    insert_unless_present(
        session,
        Mesh,
        experiment_id=experiment_id,
        reconstruction_digest=reconstruction_digest,
        name=name,
        options_key=DEFAULT_OPTIONS_KEY,
        artifact_digest=digest,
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
