"""The versions of the lists' rows (``list_versions``): what lets an answer be kept.

``/models`` and ``/comparisons`` are made of the ``parameter_sets`` rows and of what never
changes once such a row exists (the run's documents, its quality verdict, its experiment's
label). Every transaction that writes those rows raises their version first, so an answer
kept by the version it was made at is the answer the rows give for as long as the version
reads the same, in every process that shares the database.
"""

from __future__ import annotations

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from services.storage.models import ListVersion

PARAMETER_SETS = "parameter_sets"
#: ``/experiments``: made of the experiments' rows and their jobs' statuses
EXPERIMENTS = "experiments"


def version(session: Session, name: str = PARAMETER_SETS) -> int | None:
    """The list's version now; None when the row is missing (nothing may be kept then).

    Read it before the rows: an answer made after the read is then at least as new as the
    version it is kept by.
    """
    return session.scalar(select(ListVersion.version).where(ListVersion.name == name))


def changed(session: Session, *names: str) -> None:
    """Raise the versions of the lists ``names``, in the transaction that writes their rows.

    Call it once, before the transaction locks any other row: on PostgreSQL the versions'
    rows are then the first locks of every writer of the lists, so two of them wait for each
    other instead of deadlocking (a deletion cancelling the job whose results are being
    recorded).
    """
    session.execute(
        update(ListVersion)
        .where(ListVersion.name.in_(names))
        .values(version=ListVersion.version + 1)
    )
