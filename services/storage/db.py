"""The database: engine, sessions and the schema's migrations (SQLite file or PostgreSQL)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session, sessionmaker

if TYPE_CHECKING:  # only handed in, to go with the sessions
    from services.storage.blobs import BlobStore

# beside services/, in a checkout and in site-packages alike (this file is services/storage/db.py)
MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations"
#: the key of a session's ``info`` that holds its blob store (``services.jobs.cache``)
BLOBS = "blobs"


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets WAL, foreign keys and a busy timeout.

    WAL lets the API read while a worker writes; the timeout makes a writer wait for another
    instead of failing at once (several worker threads and the API share the file).
    """
    if url.startswith("sqlite"):
        path = url.split("///", 1)[1] if "///" in url else ""
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _pragmas(connection, _record) -> None:  # type: ignore[no-untyped-def]
            cursor = connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute("PRAGMA busy_timeout=30000")
            cursor.close()

        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)


def session_factory(engine: Engine, blobs: BlobStore | None = None) -> sessionmaker[Session]:
    """Sessions on ``engine`` whose artifacts' bytes are in ``blobs`` (``services.jobs.cache``)."""
    return sessionmaker(
        engine, expire_on_commit=False, info={BLOBS: blobs} if blobs is not None else None
    )


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session that commits when the block ends and rolls back if it raises (the boundary
    owns the transaction; the services it calls only flush)."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def utcnow() -> datetime:
    """Now, in UTC: every timestamp a row holds."""
    return datetime.now(UTC)


def insert_unless_present(
    session: Session, model: type, index_elements: Sequence[str] | None = None, **values: Any
) -> None:
    """Insert a ``model`` row of ``values`` unless a row with the same unique key exists.

    Race-free (``ON CONFLICT DO NOTHING``), so that two requests or two workers making the
    same row both succeed and one row is left; ``index_elements`` names the unique key when
    the conflict must be on that one alone. Both dialects spell it alike but each builds it
    with its own ``insert``.
    """
    insert = pg_insert if session.get_bind().dialect.name == "postgresql" else sqlite_insert
    statement = insert(model).values(**values)
    session.execute(statement.on_conflict_do_nothing(index_elements=index_elements))


def alembic_config(url: str, blob_dir: Path | None = None):  # -> alembic.config.Config
    """The migrations of the database at ``url``; those that move artifacts' bytes (0005)
    use the blob store at ``blob_dir`` (unset: the environment's, ``services.settings``)."""
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    if blob_dir is not None:
        config.set_main_option("blob_dir", str(blob_dir).replace("%", "%%"))
    return config


def migrate(url: str, blob_dir: Path | None = None) -> None:
    """Bring the database at ``url`` to the newest schema (alembic ``upgrade head``), with
    its artifacts' blobs at ``blob_dir``."""
    from alembic import command

    command.upgrade(alembic_config(url, blob_dir), "head")
