"""One process's services: database sessions, blob store, queue, and the runner's context."""

from __future__ import annotations

import os
import socket
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from services.jobs.lease import Lease
from services.jobs.queue import Queue, make_huey
from services.jobs.run import RunnerContext
from services.media.video import VideoLimits
from services.storage.blobs import BlobStore
from services.storage.db import make_engine, session_factory
from services.storage.variants import VariantCache
from services.tokens import KnownTokens

if TYPE_CHECKING:  # read at the edge and handed in
    from services.settings import Settings


@dataclass
class Services:
    settings: Settings
    engine: Engine
    sessions: sessionmaker[Session]
    blobs: BlobStore
    queue: Queue
    runner: RunnerContext
    #: mesh variants and figures at another width, made on request (``services.storage.variants``)
    variants: VariantCache
    #: what a video may cost to decode: an upload's, a preview's and a job's
    limits: VideoLimits
    #: the tokens found lately, so that a request need not look its token up again
    tokens: KnownTokens = field(default_factory=KnownTokens)


def build(settings: Settings) -> Services:
    """Connect to what the settings name (the schema must be migrated already)."""
    engine = make_engine(settings.resolved_database_url)
    blobs = BlobStore(settings.resolved_blob_dir)
    sessions = session_factory(engine, blobs)
    lease = Lease(
        worker_id=f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}",
        lease_s=settings.lease_s,
        heartbeat_s=settings.heartbeat_s,
        max_attempts=settings.max_attempts,
    )
    limits = VideoLimits.of(settings)
    runner = RunnerContext(sessions, blobs, lease, limits, max_stage_s=settings.max_stage_s)
    queue = Queue(make_huey(settings), runner)
    variants = VariantCache(blobs.root / "variants", settings.variant_cache_bytes)
    return Services(settings, engine, sessions, blobs, queue, runner, variants, limits)
