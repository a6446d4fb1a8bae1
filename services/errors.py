"""Every refusal the service answers a client with: one family, each kind with its HTTP status.

A use case raises the kind that says what went wrong (:class:`NotFound`, :class:`Invalid`, …)
with a ``detail`` for the client; the API renders every one of them the same way, as
``{"detail": ...}`` with the kind's status (and its ``headers``, such as ``Retry-After``).
Nothing here knows about HTTP beyond the numbers, so the worker and the command line raise
and catch the same classes.
"""

from __future__ import annotations

from collections.abc import Mapping


class ServiceError(Exception):
    """A refusal with the HTTP status it is answered with and a detail for the client.

    Parameters
    ----------
    detail : str
        What is wrong, naming the field, the limit or the thing.
    status : int, optional
        Instead of the kind's own (for a refusal whose status is decided where it is raised).
    headers : Mapping[str, str], optional
        Headers the answer carries (``Retry-After`` of a 429 or a 503).
    """

    status = 400

    def __init__(
        self, detail: str, status: int | None = None, *, headers: Mapping[str, str] | None = None
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        if status is not None:
            self.status = status
        self.headers = dict(headers or {})


class Malformed(ServiceError):
    """A request that does not parse: a bad multipart framing, an unknown or repeated field."""

    status = 400


class Unauthorized(ServiceError):
    """No bearer token, or not one of this service's."""

    status = 401


class Forbidden(ServiceError):
    """A token that may not do this (a read token asked to write)."""

    status = 403


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    status = 409


class TooLarge(ServiceError):
    """Larger than a limit (a file, a field, a whole body)."""

    status = 413


class UnsupportedMedia(ServiceError):
    """Not the kind of content asked for: not multipart, not a video, not a ZIP."""

    status = 415


class Invalid(ServiceError):
    status = 422


class TooManyRequests(ServiceError):
    """Over a token's request rate or its active jobs; ``Retry-After`` when a wait helps."""

    status = 429


class Unavailable(ServiceError):
    """Something the service needs is away (the database, the blob store): try again."""

    status = 503


class BlobStoreError(Unavailable):
    """The blob store cannot do its job: read-only, unreachable, not writable (503)."""


class BlobStoreFull(BlobStoreError):
    """The blob store is out of space (507 Insufficient Storage)."""

    status = 507
