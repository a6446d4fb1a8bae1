"""Every run's results kept, imported tracks, lists paged newest first (SPEC §6)

- ``parameter_sets``: one row per succeeded run (unique on ``job_id``) instead of one per
  (experiment, fit digest). The old constraint made a run that fitted what an earlier one had
  fitted share (or silently lose) its row, so ``/models`` and ``/comparisons`` could use
  another run's fit than ``/fit`` served. Succeeded runs left without a row are given theirs
  from their fit and reconstruct stages' outputs.
- ``experiments``: the videos may be absent (``side_upload_id``, ``iso_upload_id`` nullable)
  when the run starts from a track the lab already had, ``track_digest`` (the ``track.json``
  artifact made of its CSV); ``created_at`` indexed for the lists' pages.

Downgrading removes the experiments of imported tracks (the old schema cannot hold them),
with their jobs and results, and keeps the newest row per (experiment, fit digest).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17
"""

import json

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def _document(value):
    return value if isinstance(value, dict) else json.loads(value or "{}")


def _backfill_parameter_sets() -> None:
    """A row for each succeeded run that has a fit and a reconstruction but no row."""
    connection = op.get_bind()
    jobs = connection.execute(
        sa.text(
            "SELECT j.id, j.experiment_id, j.finished_at, e.metadata, e.voltage_v "
            "FROM jobs j JOIN experiments e ON e.id = j.experiment_id "
            "WHERE j.status = 'succeeded' AND j.kind = 'run' "
            "AND NOT EXISTS (SELECT 1 FROM parameter_sets p WHERE p.job_id = j.id)"
        )
    ).all()
    for job_id, experiment_id, finished_at, metadata, voltage_v in jobs:
        stages = {
            name: (_document(params), _document(outputs))
            for name, params, outputs in connection.execute(
                sa.text("SELECT name, params, outputs FROM stage_runs WHERE job_id = :job"),
                {"job": job_id},
            )
        }
        fit = stages.get("fit", ({}, {}))
        reconstruction = stages.get("reconstruct", ({}, {}))[1].get("reconstruction.json")
        if "fit.json" not in fit[1] or reconstruction is None:
            continue
        connection.execute(
            sa.text(
                "INSERT INTO parameter_sets (experiment_id, job_id, fit_digest, "
                "reconstruction_digest, outer_diameter_mm, voltage_v, degree, created_at) "
                "VALUES (:experiment, :job, :fit, :rec, :diameter, :voltage, :degree, :at)"
            ),
            {
                "experiment": experiment_id,
                "job": job_id,
                "fit": fit[1]["fit.json"],
                "rec": reconstruction,
                "diameter": _document(metadata)["actuator"]["outer_diameter_mm"],
                "voltage": voltage_v,
                "degree": fit[0].get("degree", 5),
                "at": finished_at,
            },
        )


def upgrade() -> None:
    with op.batch_alter_table("parameter_sets", schema=None) as batch_op:
        batch_op.drop_constraint("uq_parameter_sets_experiment_id_fit_digest", type_="unique")
        batch_op.create_unique_constraint(batch_op.f("uq_parameter_sets_job_id"), ["job_id"])
    with op.batch_alter_table("experiments", schema=None) as batch_op:
        batch_op.alter_column("side_upload_id", existing_type=sa.Integer(), nullable=True)
        batch_op.alter_column("iso_upload_id", existing_type=sa.Integer(), nullable=True)
        batch_op.add_column(sa.Column("track_digest", sa.String(length=64), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_experiments_track_digest_artifacts"),
            "artifacts",
            ["track_digest"],
            ["digest"],
        )
        batch_op.create_index(batch_op.f("ix_experiments_created_at"), ["created_at"], unique=False)
    _backfill_parameter_sets()


def downgrade() -> None:
    connection = op.get_bind()
    imported = "SELECT id FROM experiments WHERE track_digest IS NOT NULL"
    jobs = f"SELECT id FROM jobs WHERE experiment_id IN ({imported})"
    for statement in (
        f"DELETE FROM meshes WHERE experiment_id IN ({imported})",
        f"DELETE FROM parameter_sets WHERE experiment_id IN ({imported})",
        f"DELETE FROM stage_runs WHERE job_id IN ({jobs})",
        f"DELETE FROM jobs WHERE experiment_id IN ({imported})",
        "DELETE FROM experiments WHERE track_digest IS NOT NULL",
        # the row of the newest run of each (experiment, fit digest) stays, as 0003 kept it
        "DELETE FROM parameter_sets WHERE EXISTS (SELECT 1 FROM parameter_sets newer "
        "JOIN jobs newer_job ON newer_job.id = newer.job_id "
        "JOIN jobs this_job ON this_job.id = parameter_sets.job_id "
        "WHERE newer.experiment_id = parameter_sets.experiment_id "
        "AND newer.fit_digest = parameter_sets.fit_digest AND (newer_job.created_at > "
        "this_job.created_at OR (newer_job.created_at = this_job.created_at "
        "AND newer.job_id > parameter_sets.job_id)))",
    ):
        connection.execute(sa.text(statement))
    with op.batch_alter_table("experiments", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_experiments_created_at"))
        batch_op.drop_constraint(
            batch_op.f("fk_experiments_track_digest_artifacts"), type_="foreignkey"
        )
        batch_op.drop_column("track_digest")
        batch_op.alter_column("iso_upload_id", existing_type=sa.Integer(), nullable=False)
        batch_op.alter_column("side_upload_id", existing_type=sa.Integer(), nullable=False)
    with op.batch_alter_table("parameter_sets", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("uq_parameter_sets_job_id"), type_="unique")
        batch_op.create_unique_constraint(
            "uq_parameter_sets_experiment_id_fit_digest", ["experiment_id", "fit_digest"]
        )
