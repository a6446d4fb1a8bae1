"""Every setting of the service, from the environment (and nowhere else)."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

GIB = 1024**3


class Settings(BaseSettings):
    """The embedded default needs none of these; scale-out sets DATABASE_URL and REDIS_URL.

    Attributes
    ----------
    data_dir : Path
        ``HELIXLAB_DATA_DIR``: the SQLite file, the SQLite queue and the blobs by default.
    database_url : str or None
        ``DATABASE_URL``: SQLAlchemy URL (``postgresql+psycopg://…``); SQLite in the data
        folder when unset.
    redis_url : str or None
        ``REDIS_URL``: the Huey queue on Redis; a SQLite queue in the data folder when unset.
    blob_dir : Path or None
        ``HELIXLAB_BLOB_DIR``: where blobs live (a folder every host mounts, for many hosts);
        ``data_dir/blobs`` when unset.
    """

    model_config = SettingsConfigDict(env_prefix="HELIXLAB_", extra="ignore")

    data_dir: Path = Path("data")
    database_url: str | None = Field(default=None, validation_alias="DATABASE_URL")
    redis_url: str | None = Field(default=None, validation_alias="REDIS_URL")
    blob_dir: Path | None = None
    queue_name: str = "helixlab"

    max_upload_bytes: int = Field(default=2 * GIB, gt=0)
    max_metadata_bytes: int = Field(default=1024**2, gt=0)
    lease_s: float = Field(default=30.0, gt=0)
    heartbeat_s: float = Field(default=5.0, gt=0)
    max_attempts: int = Field(default=3, ge=1)
    sweep_s: float = Field(default=5.0, gt=0)
    # a queued job no worker took within this long is queued again (the queue lost it)
    requeue_s: float = Field(default=60.0, gt=0)
    worker_threads: int = Field(default=1, ge=1)
    # helixlab serve: the API process runs a worker too (the embedded default)
    embedded_worker: bool = False

    @field_validator("database_url", "redis_url", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: object) -> object:
        return None if value == "" else value

    @cached_property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'helixlab.db').resolve()}"

    @cached_property
    def resolved_blob_dir(self) -> Path:
        return (self.blob_dir or self.data_dir / "blobs").resolve()

    @cached_property
    def queue_file(self) -> Path:
        return (self.data_dir / "queue.db").resolve()
