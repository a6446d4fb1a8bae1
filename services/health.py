"""Whether this process can serve: the database, the queue and the blob store answer."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # only its type: the services are built at the edge and handed here
    from services.context import Services


def readiness(services: Services) -> dict[str, str]:
    """``"ok"`` per check, or ``"unavailable: <error>"`` with the reason it failed."""
    checks: dict[str, str] = {}
    for name, check in (
        ("database", lambda: services.engine.connect().close()),
        ("queue", services.queue.ping),
        ("blob_store", services.blobs.check),
    ):
        try:
            check()
            checks[name] = "ok"
        except Exception as e:  # readiness reports the reason instead of failing
            checks[name] = f"unavailable: {type(e).__name__}: {e}"
    return checks
