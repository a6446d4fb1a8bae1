"""Every setting of the service, from the environment (and nowhere else)."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

GIB = 1024**3
#: what one video may cost by default (``services.media.video.VideoLimits``)
MAX_VIDEO_FRAMES = 100_000
MAX_FRAME_PIXELS = 4096 * 4096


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
    max_upload_bytes, max_metadata_bytes : int
        ``HELIXLAB_MAX_UPLOAD_BYTES`` (2 GiB) per uploaded file and
        ``HELIXLAB_MAX_METADATA_BYTES`` (1 MiB) per JSON part: 413 past them.
    max_video_frames : int
        ``HELIXLAB_MAX_VIDEO_FRAMES`` (100 000): frames one video may have; refused at the upload
        when the container lists more, otherwise as they are decoded (the job fails, saying so).
    max_frame_pixels : int
        ``HELIXLAB_MAX_FRAME_PIXELS`` (4096 × 4096): width × height of a frame, checked from
        the container's headers before anything is decoded.
    max_active_jobs_per_token : int
        ``HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN`` (200): jobs a token may have queued or running;
        one more is refused with 429.
    max_stage_s : float
        ``HELIXLAB_MAX_STAGE_S`` (3600): how long one stage of a job may run; past it the stage
        fails with that reason (checked whenever the stage reports progress: every frame
        while tracking).
    blob_grace_s : float
        ``HELIXLAB_BLOB_GRACE_S`` (3600): a stored blob no upload refers to (the videos of a
        deleted experiment, or of a refused upload) is collected once it has not been written
        for this long; a request that writes one is done with it well within that.
    variant_cache_bytes : int
        ``HELIXLAB_VARIANT_CACHE_BYTES`` (256 MiB): the files made on request from a run's
        results — meshes for other export options, figures at another width — kept under
        ``blob_dir/variants`` by the digests they were made from; past it the least recently
        used are dropped (and made again, the same bytes, when asked for).
    rate_limit_per_s, rate_limit_burst : float, int
        ``HELIXLAB_RATE_LIMIT_PER_S`` (50) and ``HELIXLAB_RATE_LIMIT_BURST`` (500): each token's
        requests, as a token bucket of ``burst`` refilled at ``per_s``; past it, 429 with
        ``Retry-After``.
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
    # what one client may ask of the service (a mistake or an attack costs this much at most)
    max_video_frames: int = Field(default=MAX_VIDEO_FRAMES, ge=2)
    max_frame_pixels: int = Field(default=MAX_FRAME_PIXELS, ge=1)
    max_active_jobs_per_token: int = Field(default=200, ge=1)
    max_stage_s: float = Field(default=3600.0, gt=0, allow_inf_nan=False)
    rate_limit_per_s: float = Field(default=50.0, gt=0, allow_inf_nan=False)
    rate_limit_burst: int = Field(default=500, ge=1)
    blob_grace_s: float = Field(default=3600.0, ge=0, allow_inf_nan=False)
    variant_cache_bytes: int = Field(default=256 * 1024**2, ge=0)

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


class ClientSettings(BaseSettings):
    """What ``helixlab submit`` and ``helixlab get`` fall back on when not given them.

    Attributes
    ----------
    url : str or None
        ``HELIXLAB_URL``: the service's URL.
    token : str or None
        ``HELIXLAB_TOKEN``: an API token.
    """

    model_config = SettingsConfigDict(env_prefix="HELIXLAB_", extra="ignore")

    url: str | None = None
    token: str | None = None
