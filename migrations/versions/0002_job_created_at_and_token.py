"""jobs: created_at (their order) and token_id (the per-token limit of active jobs)

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("created_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("token_id", sa.Integer(), nullable=True))
        batch_op.create_index(batch_op.f("ix_jobs_token_id"), ["token_id"], unique=False)
        batch_op.create_foreign_key(
            batch_op.f("fk_jobs_token_id_tokens"), "tokens", ["token_id"], ["id"]
        )
    # the jobs made before this revision: queued_at is the best record of when that was
    op.execute("UPDATE jobs SET created_at = queued_at")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.alter_column(
            "created_at", existing_type=sa.DateTime(timezone=True), nullable=False
        )


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_jobs_token_id_tokens"), type_="foreignkey")
        batch_op.drop_index(batch_op.f("ix_jobs_token_id"))
        batch_op.drop_column("token_id")
        batch_op.drop_column("created_at")
