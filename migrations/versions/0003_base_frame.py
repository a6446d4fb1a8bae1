"""calibrations.base_frame and experiments.base_frame: where the actuator stands (SPEC §5)

A calibration's cameras live in its own world; its base_frame says where the actuator stands
in it, for the runs on it to inherit. An experiment records the base frame its cameras were
moved by at upload. Rows made before this revision had their cameras in the base frame: null.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("calibrations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("base_frame", sa.JSON(), nullable=True))
    with op.batch_alter_table("experiments", schema=None) as batch_op:
        batch_op.add_column(sa.Column("base_frame", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("experiments", schema=None) as batch_op:
        batch_op.drop_column("base_frame")
    with op.batch_alter_table("calibrations", schema=None) as batch_op:
        batch_op.drop_column("base_frame")
