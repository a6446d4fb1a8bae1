"""Artifacts' bytes in the blob store, not in their rows (issue 14: results as files)

``artifacts.data`` held every result whole — meshes, record.mcap, figures — so the database
grew by megabytes per run and every download was read into memory. Each row's bytes are
written to the blob store as the blob of its digest (checked: a row whose bytes do not hash
to its digest stops the migration, naming it), then the column is dropped; a row keeps its
digest, size and media type.

Downgrading adds the column back and reads every row's bytes from the store (a row whose
blob is gone stops it, naming the digest); the blobs stay where they are.

The blob store is the service's: ``blob_dir`` of the alembic config
(``services.storage.db.alembic_config``), else ``HELIXLAB_BLOB_DIR`` / ``HELIXLAB_DATA_DIR`` of the
environment (``services.settings``), as the service finds it.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17
"""

import hashlib
from pathlib import Path

import sqlalchemy as sa
from alembic import context, op

from services.storage.blobs import BlobStore

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def _blobs() -> BlobStore:
    configured = context.config.get_main_option("blob_dir")
    if configured:
        return BlobStore(Path(configured))
    from services.settings import Settings

    return BlobStore(Settings().resolved_blob_dir)


def _digests(connection: sa.Connection) -> list[str]:
    return list(
        connection.execute(sa.text("SELECT digest FROM artifacts ORDER BY digest")).scalars()
    )


def upgrade() -> None:
    connection = op.get_bind()
    digests = _digests(connection)
    if digests:
        blobs = _blobs()
        for digest in digests:  # one row's bytes in memory at a time
            data = connection.execute(
                sa.text("SELECT data FROM artifacts WHERE digest = :digest"), {"digest": digest}
            ).scalar_one()
            if hashlib.sha256(data).hexdigest() != digest:
                raise RuntimeError(f"artifact {digest}: its bytes do not hash to its digest")
            # durable before the column goes; the migration's transaction commits after
            blobs.put_bytes(bytes(data))
    with op.batch_alter_table("artifacts") as batch:
        batch.drop_column("data")


def downgrade() -> None:
    with op.batch_alter_table("artifacts") as batch:
        batch.add_column(sa.Column("data", sa.LargeBinary(), nullable=True))
    connection = op.get_bind()
    digests = _digests(connection)
    blobs = _blobs() if digests else None
    for digest in digests:
        try:
            data = blobs.path(digest).read_bytes()
        except FileNotFoundError:
            raise RuntimeError(
                f"artifact {digest} has no blob in {blobs.root}: its bytes cannot go back"
            ) from None
        connection.execute(
            sa.text("UPDATE artifacts SET data = :data WHERE digest = :digest"),
            {"data": data, "digest": digest},
        )
    with op.batch_alter_table("artifacts") as batch:
        batch.alter_column("data", existing_type=sa.LargeBinary(), nullable=False)
