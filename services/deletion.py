"""Removing an experiment, and collecting what nothing refers to any more (SPEC §6 DELETE).

An experiment goes with its jobs, stage runs, parameter sets and meshes. Its outputs are
content-addressed artifacts that other experiments' runs may share (a cache hit reuses them),
and its videos are blobs another upload may share: both are removed only when no row refers
to them. An artifact's bytes are a blob too (``services.jobs.cache``). A blob no upload and no
artifact refers to — a deleted experiment's video or result, one a refused upload left, one a
crash left between writing an artifact's blob and committing its row — is removed once it
has not been written for a grace period, so that a request or a job still between writing a
blob and committing its row keeps it (writing a stored blob again starts its grace over).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import TYPE_CHECKING

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from services.experiments import get_experiment
from services.storage import lists
from services.storage.db import utcnow
from services.storage.models import Artifact, Experiment, Job, Mesh, ParameterSet, StageRun, Upload

if TYPE_CHECKING:  # the store is handed in
    from services.storage.blobs import BlobStore

#: what a job of a deleted experiment that was still queued or running says, while it lasts
CANCELLED = "cancelled: its experiment was deleted"


def delete_experiment(session: Session, experiment_id: str) -> list[str]:
    """Remove the experiment and every row of its runs; the ids of its jobs that were still
    queued or running (cancelled first: a worker holding one loses its lease and stops).

    Raises
    ------
    NotFound
        No such experiment.
    """
    experiment = get_experiment(session, experiment_id)
    # it leaves every list; first, before any lock (services.storage.lists)
    lists.changed(session, lists.PARAMETER_SETS, lists.EXPERIMENTS)
    jobs = select(Job.id).where(Job.experiment_id == experiment_id)
    # first lock the rows that a worker's new stage, mesh or parameter set would refer to: a
    # worker's insert under way is waited for (and then deleted below); a later one waits for
    # this commit and then fails for want of its job (PostgreSQL; SQLite has one writer)
    session.execute(select(Experiment.id).where(Experiment.id == experiment_id).with_for_update())
    session.execute(jobs.with_for_update())
    active = list(session.scalars(jobs.where(Job.status.in_(("queued", "running")))).all())
    if active:
        # the heartbeat of the worker that holds one finds its lease gone and stops the job
        session.execute(
            update(Job)
            .where(Job.id.in_(active))
            .values(status="failed", error=CANCELLED, lease_owner=None, finished_at=utcnow())
        )
        session.flush()
    session.execute(delete(Mesh).where(Mesh.experiment_id == experiment_id))
    session.execute(delete(ParameterSet).where(ParameterSet.experiment_id == experiment_id))
    session.execute(delete(StageRun).where(StageRun.job_id.in_(jobs)))
    session.execute(delete(Job).where(Job.experiment_id == experiment_id))
    uploads = {experiment.side_upload_id, experiment.iso_upload_id} - {None}
    session.delete(experiment)
    session.flush()
    for upload_id in uploads:
        uses = (Experiment.side_upload_id == upload_id) | (Experiment.iso_upload_id == upload_id)
        used = session.scalar(select(Experiment.id).where(uses).limit(1))
        if used is None:
            session.execute(delete(Upload).where(Upload.id == upload_id))
    return active


def _referenced_artifacts(session: Session) -> set[str]:
    """Every artifact digest a row refers to: stage outputs, meshes, parameter sets, imported
    tracks."""
    digests: set[str] = set()
    for (outputs,) in session.execute(select(StageRun.outputs)):
        digests.update((outputs or {}).values())
    for column in (
        Mesh.artifact_digest,
        Mesh.reconstruction_digest,
        ParameterSet.fit_digest,
        ParameterSet.reconstruction_digest,
        Experiment.track_digest,
    ):
        digests.update(d for (d,) in session.execute(select(column).distinct()) if d)
    return digests


def _chunks(values: list[str], size: int = 500) -> Iterable[list[str]]:
    return (values[i : i + size] for i in range(0, len(values), size))


def collect_artifacts(session: Session) -> int:
    """Remove the artifacts no row refers to; how many."""
    # the artifacts before the references: one a worker stores with its reference between
    # the two reads is not yet listed, so it is not taken for unused
    stored = list(session.scalars(select(Artifact.digest)))
    keep = _referenced_artifacts(session)
    unused = [d for d in stored if d not in keep]
    for chunk in _chunks(unused):
        session.execute(delete(Artifact).where(Artifact.digest.in_(chunk)))
    return len(unused)


def collect_blobs(session: Session, blobs: BlobStore, grace_s: float) -> int:
    """Remove the stored blobs no upload or artifact refers to and nothing wrote for
    ``grace_s``; how many. Call it after the removal of the rows has committed: a blob goes
    only once no committed row can want it."""
    keep = set(session.scalars(select(Upload.digest)))
    keep.update(session.scalars(select(Artifact.digest)))
    cutoff = time.time() - grace_s
    removed = 0
    for digest, written in blobs.stored():
        if digest not in keep and written <= cutoff and blobs.remove(digest):
            removed += 1
    return removed
