"""The stages' cache: a stage run's outputs found by its cache key, and the outputs' bytes.

A stage's cache key (``pipeline.stages.Stage.cache_key``) hashes its name, version, params and
input digests; a succeeded run of the same key lends its outputs to every later run of it.
The outputs are artifacts: files in the blob store, named by their sha256, whose row holds only
the digest, the size and the media type.

A session finds the store in its ``info`` (``services.storage.db.session_factory`` puts it
there), so that whatever reads a row can read its bytes without being handed the store through
every call in between. The blob is written before its row is inserted: a committed row always
has its file, and a crash between the two leaves a blob no row refers to, which
``services.deletion.collect_blobs`` removes after its grace period.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import select
from sqlalchemy.orm import Session

from pipeline.stages import media_type
from services.storage.db import BLOBS, insert_unless_present
from services.storage.models import Artifact, StageRun

if TYPE_CHECKING:  # the store comes with the session
    from services.storage.blobs import BlobStore


def cached_run(session: Session, key: str) -> StageRun | None:
    """The first succeeded stage run of cache key ``key``, whose outputs a new run reuses."""
    return session.scalar(
        select(StageRun)
        .where(StageRun.cache_key == key, StageRun.status == "succeeded")
        .order_by(StageRun.id)
        .limit(1)
    )


def made_by_another(session: Session, run: StageRun, name: str) -> str | None:
    """The digest of the deferred output ``name`` that another succeeded run of ``run``'s
    cache key made; None when none has."""
    others = session.scalars(
        select(StageRun.outputs).where(
            StageRun.cache_key == run.cache_key,
            StageRun.status == "succeeded",
            StageRun.id != run.id,
        )
    )
    return next((outputs[name] for outputs in others if name in outputs), None)


def blob_store(session: Session) -> BlobStore:
    """The blob store the session's artifacts live in.

    Raises
    ------
    RuntimeError
        When the session was made by a factory that names no store.
    """
    blobs = session.info.get(BLOBS)
    if blobs is None:
        raise RuntimeError(
            "the session names no blob store: make it with session_factory(…, blobs)"
        )
    return blobs


def store_artifact(session: Session, name: str, data: bytes) -> str:
    """Store ``data`` as the artifact ``name`` (its media type follows the name) unless its
    digest is stored already; its digest. The file is durable before the row is inserted."""
    info = blob_store(session).put_bytes(data)
    insert_unless_present(
        session, Artifact, digest=info.digest, media_type=media_type(name), size=info.size
    )
    return info.digest


def artifact_path(session: Session, digest: str) -> Path:
    """The file of the artifact ``digest``.

    Raises
    ------
    RuntimeError
        When the row's file is missing: the store lost it (a committed row always had one).
    """
    path = blob_store(session).path(digest)
    if not path.is_file():
        raise RuntimeError(f"artifact {digest} has no file in the blob store")
    return path


def artifact_bytes(session: Session, digest: str) -> bytes:
    """The bytes of the artifact ``digest``, read whole (documents and the stages' inputs)."""
    return artifact_path(session, digest).read_bytes()
