"""list_versions: the version of the rows /models, /comparisons and /experiments are made of

One row per list, its version raised in every transaction that writes the list's rows (for
``parameter_sets``: a run's results recorded, an experiment deleted; for ``experiments``: a
job made, its status changed, an experiment deleted), so that a process can
keep an answer by that version and know with one read of the row whether it still holds.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    table = op.create_table(
        "list_versions",
        sa.Column("name", sa.String(length=50), nullable=False),
        sa.Column("version", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_list_versions")),
    )
    op.bulk_insert(
        table, [{"name": "parameter_sets", "version": 0}, {"name": "experiments", "version": 0}]
    )


def downgrade() -> None:
    op.drop_table("list_versions")
