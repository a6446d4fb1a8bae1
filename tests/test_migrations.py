"""The models and the migrations agree: ``upgrade head`` on a fresh SQLite file and on a fresh
PostgreSQL database builds exactly the schema ``services.storage.models`` declares, under the names
its naming convention gives."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pprint import pformat

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import CheckConstraint, Connection, ForeignKeyConstraint, UniqueConstraint, inspect
from sqlalchemy import text as sql

from pipeline.stages import media_type
from services.storage.blobs import BlobStore
from services.storage.db import alembic_config, make_engine, migrate
from services.storage.models import Base
from tests.service import postgres_database

# PostgreSQL's NAMEDATALEN - 1; a longer name is cut short without an error, and a later
# migration that names the constraint then misses it
POSTGRES_MAX_NAME = 63

needs_postgres = pytest.mark.skipif(
    not os.environ.get("DATABASE_URL"), reason="DATABASE_URL is unset: no PostgreSQL to migrate"
)


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=needs_postgres)])
def fresh_url(request: pytest.FixtureRequest, tmp_path) -> Iterator[str]:
    """An empty database: a new SQLite file, or a new database on ``DATABASE_URL``'s server."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'helixlab.db'}"
    else:
        with postgres_database(os.environ["DATABASE_URL"]) as url:
            yield url


@contextmanager
def connected(url: str) -> Iterator[Connection]:
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            yield connection
    finally:
        engine.dispose()


def differences(connection: Connection) -> list:
    """What autogenerate would write into a new migration (empty when models and database
    agree)."""
    context = MigrationContext.configure(connection, opts={"compare_type": True})
    return compare_metadata(context, Base.metadata)


def model_names() -> set[tuple[str, str, str]]:
    """(table, kind, name) of every constraint and index the models declare."""
    names = set()
    for table in Base.metadata.sorted_tables:
        names.add((table.name, "pk", str(table.primary_key.name)))
        for constraint in table.constraints:
            for kind, cls in (
                ("fk", ForeignKeyConstraint),
                ("uq", UniqueConstraint),
                ("ck", CheckConstraint),
            ):
                if isinstance(constraint, cls):
                    names.add((table.name, kind, str(constraint.name)))
        names.update((table.name, "ix", str(index.name)) for index in table.indexes)
    return names


def database_names(connection: Connection) -> set[tuple[str, str, str]]:
    """(table, kind, name) of every constraint and index the database has (alembic's own
    table aside)."""
    inspector = inspect(connection)
    names = set()
    for table in inspector.get_table_names():
        if table == "alembic_version":
            continue
        names.add((table, "pk", inspector.get_pk_constraint(table)["name"]))
        names.update((table, "fk", fk["name"]) for fk in inspector.get_foreign_keys(table))
        names.update((table, "uq", uq["name"]) for uq in inspector.get_unique_constraints(table))
        names.update((table, "ck", ck["name"]) for ck in inspector.get_check_constraints(table))
        names.update(
            (table, "ix", ix["name"])
            for ix in inspector.get_indexes(table)
            # PostgreSQL lists the index behind each unique constraint as well
            if "duplicates_constraint" not in ix
        )
    return names


def schema(connection: Connection) -> dict:
    """The revision and every table's columns and constraint names, to compare two states."""
    inspector = inspect(connection)
    return {
        "revision": MigrationContext.configure(connection).get_current_heads(),
        "versions": connection.execute(sql("SELECT version_num FROM alembic_version")).all(),
        "names": database_names(connection),
        "columns": {
            table: [
                (c["name"], str(c["type"]), c["nullable"]) for c in inspector.get_columns(table)
            ]
            for table in inspector.get_table_names()
        },
    }


def test_upgrade_head_builds_the_models_schema(fresh_url: str) -> None:
    migrate(fresh_url)
    with connected(fresh_url) as connection:
        found = differences(connection)
    assert found == [], "models and migrations disagree:\n" + "\n".join(map(pformat, found))


def test_the_comparison_sees_a_missing_index(fresh_url: str) -> None:
    # the test above would pass vacuously if the comparison saw nothing
    migrate(fresh_url)
    with connected(fresh_url) as connection:
        connection.execute(sql("DROP INDEX ix_jobs_status"))
        found = differences(connection)
        connection.rollback()
    assert [(d[0], d[1].name) for d in found] == [("add_index", "ix_jobs_status")], found


def test_the_database_has_the_names_of_the_naming_convention(fresh_url: str) -> None:
    migrate(fresh_url)
    with connected(fresh_url) as connection:
        assert database_names(connection) == model_names()


def test_upgrade_head_twice_is_a_no_op(fresh_url: str) -> None:
    head = ScriptDirectory.from_config(alembic_config(fresh_url)).get_heads()
    migrate(fresh_url)
    with connected(fresh_url) as connection:
        first = schema(connection)
    migrate(fresh_url)
    with connected(fresh_url) as connection:
        second = schema(connection)
    assert first["revision"] == tuple(head)
    assert len(first["versions"]) == 1
    assert second == first


def test_every_constraint_name_fits_postgresql() -> None:
    names = model_names()
    assert all(name not in ("", "None") for _, _, name in names), sorted(names)
    too_long = sorted(n for n in names if len(n[2]) > POSTGRES_MAX_NAME)
    assert too_long == [], f"longer than {POSTGRES_MAX_NAME} characters: {too_long}"


def test_calibrations_made_before_0003_keep_their_cameras_with_no_base_frame(
    fresh_url: str,
) -> None:
    from alembic import command

    command.upgrade(alembic_config(fresh_url), "0002")
    with connected(fresh_url) as connection:
        connection.execute(
            sql(
                "INSERT INTO calibrations (id, cameras, report, created_at) "
                "VALUES ('old', '{\"side\": {}}', '{\"source\": \"anipose\"}', '2026-12-01')"
            )
        )
        connection.commit()
    migrate(fresh_url)
    with connected(fresh_url) as connection:
        row = connection.execute(
            sql("SELECT cameras, base_frame FROM calibrations WHERE id = 'old'")
        ).one()
        assert "base_frame" in {c["name"] for c in inspect(connection).get_columns("experiments")}
    cameras = row[0] if isinstance(row[0], dict) else json.loads(row[0])
    assert cameras == {"side": {}} and row[1] is None


def _rows_before_0004(connection: Connection) -> None:
    """An experiment with two succeeded runs of the same fit, as 0003 kept them: one
    parameter set, taken over by the second run."""
    statements = [
        "INSERT INTO actuators (id, outer_diameter_mm, width_mm, inner_radius_mm, coils, "
        "thickness_mm, handedness) VALUES (1, 17, 1, 1.5, 3, 0.17, 'left')",
        "INSERT INTO uploads (id, digest, size, media_type, created_at) "
        "VALUES (1, 'v', 1, 'video/mp4', '2026-12-01')",
        "INSERT INTO experiments (id, label, actuator_id, voltage_v, metadata, stage_defaults, "
        "side_upload_id, iso_upload_id, request_digest, created_at) VALUES ('e', 'old', 1, 1.5, "
        "'{\"actuator\": {\"outer_diameter_mm\": 17}}', '{}', 1, 1, 'r', '2026-12-01')",
        *(
            f"INSERT INTO artifacts (digest, media_type, size, data) "
            f"VALUES ('{d}', 'application/json', 2, :blob)"
            for d in ("fit", "rec")
        ),
    ]
    for statement in statements:
        connection.execute(sql(statement), {"blob": b"{}"})
    for n, job in enumerate(("j1", "j2")):
        connection.execute(
            sql(
                "INSERT INTO jobs (id, experiment_id, kind, status, params, attempts, "
                "created_at, queued_at, finished_at) VALUES (:job, 'e', 'run', 'succeeded', "
                "'{}', 1, :at, :at, :at)"
            ),
            {"job": job, "at": f"2026-12-0{n + 1}"},
        )
        for position, (stage, params, outputs) in enumerate(
            (
                ("fit", '{"degree": 5}', '{"fit.json": "fit"}'),
                ("reconstruct", "{}", '{"reconstruction.json": "rec"}'),
            )
        ):
            connection.execute(
                sql(
                    "INSERT INTO stage_runs (job_id, name, position, version, status, progress, "
                    "cache_key, cache_hit, params, inputs, outputs, library_versions) VALUES "
                    "(:job, :stage, :position, 1, 'succeeded', 1, 'k', false, :params, '{}', "
                    ":outputs, '{}')"
                ),
                {
                    "job": job,
                    "stage": stage,
                    "position": position,
                    "params": params,
                    "outputs": outputs,
                },
            )
    connection.execute(
        sql(
            "INSERT INTO parameter_sets (experiment_id, job_id, fit_digest, "
            "reconstruction_digest, outer_diameter_mm, voltage_v, degree, created_at) "
            "VALUES ('e', 'j2', 'fit', 'rec', 17, 1.5, 5, '2026-12-02')"
        )
    )


def test_0004_gives_every_succeeded_run_its_parameter_set_and_downgrades(fresh_url: str) -> None:
    from alembic import command

    config = alembic_config(fresh_url)
    command.upgrade(config, "0003")
    with connected(fresh_url) as connection:
        before = schema(connection)
        _rows_before_0004(connection)
        connection.commit()
    # not head: 0005 moves artifacts' bytes to the blob store, and these are not sha256
    command.upgrade(config, "0004")
    with connected(fresh_url) as connection:
        rows = connection.execute(
            sql("SELECT job_id, fit_digest, degree FROM parameter_sets ORDER BY job_id")
        ).all()
        assert [tuple(r) for r in rows] == [("j1", "fit", 5), ("j2", "fit", 5)]
        # an imported track: no videos, the track as an artifact
        connection.execute(
            sql(
                "INSERT INTO experiments (id, label, actuator_id, voltage_v, metadata, "
                "stage_defaults, track_digest, request_digest, created_at) VALUES ('t', "
                "'imported', 1, 1.5, '{}', '{}', 'rec', 'r2', '2026-12-03')"
            )
        )
        connection.commit()
    command.downgrade(config, "0003")
    with connected(fresh_url) as connection:
        assert schema(connection) == before
        experiments = connection.execute(sql("SELECT id FROM experiments")).scalars().all()
        kept = connection.execute(sql("SELECT job_id FROM parameter_sets")).scalars().all()
    assert experiments == ["e"] and kept == ["j2"]


#: artifacts as 0004 held them: bytes in the row (an empty one and a binary one among them)
ARTIFACT_BYTES = {
    "fit.json": b'{"degree": 5}',
    "final.stl": bytes(range(256)) * 40,
    "empty.csv": b"",
}


def _artifacts_before_0005(connection: Connection) -> dict[str, bytes]:
    """Insert ``ARTIFACT_BYTES`` as artifact rows; their digests and bytes."""
    stored = {}
    for name, data in ARTIFACT_BYTES.items():
        digest = hashlib.sha256(data).hexdigest()
        connection.execute(
            sql(
                "INSERT INTO artifacts (digest, media_type, size, data) "
                "VALUES (:digest, :media_type, :size, :data)"
            ),
            {"digest": digest, "media_type": media_type(name), "size": len(data), "data": data},
        )
        stored[digest] = data
    return stored


def test_0005_moves_artifacts_into_the_blob_store_and_downgrades(fresh_url: str, tmp_path) -> None:
    from alembic import command

    store = BlobStore(tmp_path / "blobs")
    config = alembic_config(fresh_url, store.root)
    command.upgrade(config, "0004")
    with connected(fresh_url) as connection:
        before = schema(connection)
        stored = _artifacts_before_0005(connection)
        connection.commit()
    migrate(fresh_url, store.root)
    with connected(fresh_url) as connection:
        columns = {c["name"] for c in inspect(connection).get_columns("artifacts")}
        rows = connection.execute(sql("SELECT digest, size FROM artifacts")).all()
        assert differences(connection) == []
    assert columns == {"digest", "media_type", "size"}
    assert {d: s for d, s in rows} == {d: len(b) for d, b in stored.items()}
    for digest, data in stored.items():
        assert store.path(digest).read_bytes() == data

    command.downgrade(config, "0004")
    with connected(fresh_url) as connection:
        assert schema(connection) == before
        back = connection.execute(sql("SELECT digest, data FROM artifacts")).all()
    assert {d: bytes(b) for d, b in back} == stored


def test_0005_refuses_a_row_whose_bytes_are_not_its_digest(fresh_url: str, tmp_path) -> None:
    from alembic import command

    config = alembic_config(fresh_url, tmp_path / "blobs")
    command.upgrade(config, "0004")
    wrong = "0" * 64
    with connected(fresh_url) as connection:
        connection.execute(
            sql(
                "INSERT INTO artifacts (digest, media_type, size, data) "
                "VALUES (:digest, 'application/json', 2, :data)"
            ),
            {"digest": wrong, "data": b"{}"},
        )
        connection.commit()
    with pytest.raises(RuntimeError, match=f"artifact {wrong}: its bytes do not hash"):
        command.upgrade(config, "0005")
    with connected(fresh_url) as connection:
        # the migration's transaction rolled back: the bytes are still in the row
        assert MigrationContext.configure(connection).get_current_heads() == ("0004",)
        assert bytes(connection.execute(sql("SELECT data FROM artifacts")).scalar_one()) == b"{}"


def test_0006_starts_the_versions_of_the_lists_and_raises_them(fresh_url: str, tmp_path) -> None:
    from alembic import command

    from services.storage import lists
    from services.storage.db import session_factory

    migrate(fresh_url, tmp_path / "blobs")
    engine = make_engine(fresh_url)
    try:
        with session_factory(engine)() as session:
            assert lists.version(session, lists.PARAMETER_SETS) == 0
            assert lists.version(session, lists.EXPERIMENTS) == 0
            lists.changed(session, lists.PARAMETER_SETS, lists.EXPERIMENTS)
            lists.changed(session, lists.EXPERIMENTS)
            session.commit()
            assert lists.version(session, lists.PARAMETER_SETS) == 1
            assert lists.version(session, lists.EXPERIMENTS) == 2
    finally:
        engine.dispose()
    command.downgrade(alembic_config(fresh_url, tmp_path / "blobs"), "0005")
    with connected(fresh_url) as connection:
        assert "list_versions" not in inspect(connection).get_table_names()
