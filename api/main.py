"""The ASGI application as ``helixlab serve`` runs it, from the settings the command built."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from api.app import create_app
from services.context import build
from services.jobs.queue import Worker
from services.media.video import quiet_decoders
from services.settings import Settings
from services.storage.db import migrate


def create(settings: Settings) -> FastAPI:
    """Migrate, connect, and (``settings.embedded_worker``) run a worker in this process."""
    quiet_decoders()  # before the first upload's video opens
    migrate(settings.resolved_database_url, settings.resolved_blob_dir)
    services = build(settings)
    app = create_app(services)
    if settings.embedded_worker:
        worker = Worker(
            services.queue,
            settings.requeue_s,
            settings.sweep_s,
            settings.worker_threads,
            blob_grace_s=settings.blob_grace_s,
        )

        @asynccontextmanager
        async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
            worker.start()
            try:
                yield
            finally:
                worker.stop()

        app.router.lifespan_context = lifespan
    return app
