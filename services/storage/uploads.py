"""Streaming multipart/form-data for the upload route: from the socket into the blob store.

A file part goes chunk by chunk from ``request.stream()`` through python-multipart's streaming
parser into a ``BlobWriter``, hashed as it goes: never whole in memory, never spooled to a
second temporary file. Text parts (the JSON metadata) are small and buffered up to a limit.

On an error the request's unfinished parts leave nothing behind (their temporary files are
removed). Files committed before the error stay in the store: they are content-addressed, so
another request may hold the same digest already, and deleting them could break it; blobs no
row refers to are the garbage collector's to remove, not the request's.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Callable, Collection
from contextlib import aclosing
from dataclasses import dataclass
from typing import TYPE_CHECKING

import anyio.to_thread
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import (
    DEFAULT_MAX_HEADER_COUNT,
    DEFAULT_MAX_HEADER_SIZE,
    MAX_BOUNDARY_LENGTH,
    MultipartParser,
    parse_options_header,
)
from starlette.requests import ClientDisconnect, Request

from services.errors import Invalid, Malformed, TooLarge, UnsupportedMedia

if TYPE_CHECKING:  # the store is handed in
    from services.storage.blobs import BlobInfo, BlobStore, BlobWriter

MAX_FILENAME_CHARS = 255
# file bytes gathered before one hop to a worker thread writes and hashes them: big enough
# that the hops cost little, small enough that memory stays flat
_FLUSH_BYTES = 1 << 20
# the most a part's boundary line and headers can take under the parser's header limits
_PART_FRAMING_BYTES = (
    MAX_BOUNDARY_LENGTH + 8 + DEFAULT_MAX_HEADER_COUNT * (DEFAULT_MAX_HEADER_SIZE + 2) + 2
)
_MEDIA_TYPE = re.compile(r"[a-z0-9][a-z0-9!#$&^_.+-]*/[a-z0-9][a-z0-9!#$&^_.+-]*")


@dataclass(frozen=True, slots=True)
class UploadedFile:
    """A file part, committed to the blob store.

    ``filename`` and ``content_type`` are what the client said, cleaned for display; nothing
    derives a path from them.
    """

    blob: BlobInfo
    filename: str | None
    content_type: str | None


@dataclass(frozen=True, slots=True)
class MultipartUpload:
    """A parsed upload: every file field's blob, every text field's value."""

    files: dict[str, UploadedFile]
    fields: dict[str, str]


def display_filename(raw: bytes) -> str | None:
    """A client's filename as a display name: the last path component, printable, bounded.

    Parameters
    ----------
    raw : bytes
        The ``filename`` parameter of a part's Content-Disposition, as sent.

    Returns
    -------
    str or None
        UTF-8 text (undecodable bytes replaced), NFC-normalised, every character but printable
        ones and the space dropped (NUL and other controls, bidi overrides, line separators),
        directories dropped, at most ``MAX_FILENAME_CHARS`` characters; None when nothing is
        left.

    Examples
    --------
    >>> display_filename(b"../../etc/passwd")
    'passwd'
    >>> display_filename(b"C:\\\\videos\\\\side\\x00.mp4")
    'side.mp4'
    >>> display_filename(b"..") is None
    True
    """
    text = unicodedata.normalize("NFC", raw.decode("utf-8", errors="replace"))
    text = "".join(c for c in text if c.isprintable())
    name = re.split(r"[/\\]", text)[-1].strip()
    if name in ("", ".", ".."):
        return None
    return name[:MAX_FILENAME_CHARS]


def _media_type(raw: bytes) -> str | None:
    ctype, _ = parse_options_header(raw.decode("latin-1"))
    text = ctype.decode("latin-1")
    return text if len(text) <= 127 and _MEDIA_TYPE.fullmatch(text) else None


def _field_label(name: str) -> str:
    return repr(name if len(name) <= 64 else name[:64] + "…")


class _FilePart:
    """A file part on its way to the store; its writer is used only inside ``apply``."""

    def __init__(self, name: str, filename: str | None, content_type: str | None) -> None:
        self.name = name
        self.filename = filename
        self.content_type = content_type
        self.received = 0
        self.writer: BlobWriter | None = None
        self.info: BlobInfo | None = None


class _Receiver:
    """python-multipart callbacks: route parts by name, queue file bytes for the store."""

    def __init__(
        self,
        store: BlobStore,
        file_fields: Collection[str],
        json_fields: Collection[str],
        max_file_bytes: int,
        max_json_bytes: int,
    ) -> None:
        self.store = store
        self.file_fields = frozenset(file_fields)
        self.json_fields = frozenset(json_fields)
        self.max_file_bytes = max_file_bytes
        self.max_json_bytes = max_json_bytes
        self.ended = False
        self.seen: set[str] = set()
        self.files: list[_FilePart] = []
        self.fields: dict[str, str] = {}
        # (part, bytes) to write, (part, None) to commit, in body order
        self.queue: list[tuple[_FilePart, bytes | None]] = []
        self.queued_bytes = 0
        self._headers: list[tuple[bytes, bytes]] = []
        self._header_field = b""
        self._header_value = b""
        self._file: _FilePart | None = None
        self._text: bytearray | None = None
        self._name = ""

    def callbacks(self) -> dict[str, Callable[..., None]]:
        return {
            "on_part_begin": self.on_part_begin,
            "on_header_field": self.on_header_field,
            "on_header_value": self.on_header_value,
            "on_header_end": self.on_header_end,
            "on_headers_finished": self.on_headers_finished,
            "on_part_data": self.on_part_data,
            "on_part_end": self.on_part_end,
            "on_end": self.on_end,
        }

    def on_part_begin(self) -> None:
        self._headers = []
        self._file = None
        self._text = None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        self._headers.append((self._header_field.strip().lower(), self._header_value.strip()))
        self._header_field = b""
        self._header_value = b""

    def on_headers_finished(self) -> None:
        headers = dict(self._headers)
        disposition, options = parse_options_header(
            headers.get(b"content-disposition", b"").decode("latin-1")
        )
        if disposition != b"form-data":
            raise Malformed("a part has no Content-Disposition: form-data header")
        if b"name" not in options:
            raise Malformed("a part's Content-Disposition has no field name")
        try:
            name = options[b"name"].decode("utf-8")
        except UnicodeDecodeError:
            raise Malformed("a part's field name is not UTF-8") from None
        if name not in self.file_fields and name not in self.json_fields:
            expected = ", ".join(sorted(self.file_fields | self.json_fields))
            raise Malformed(f"unknown field {_field_label(name)} (expected {expected})")
        if name in self.seen:
            raise Malformed(f"field {_field_label(name)} is given more than once")
        self.seen.add(name)
        self._name = name
        if name in self.file_fields:
            filename = options.get(b"filename")
            self._file = _FilePart(
                name,
                display_filename(filename) if filename is not None else None,
                _media_type(headers[b"content-type"]) if b"content-type" in headers else None,
            )
            self.files.append(self._file)
        else:
            self._text = bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._file is not None:
            # counted here rather than by the writer, which sees bytes a batch later
            self._file.received += end - start
            if self._file.received > self.max_file_bytes:
                raise TooLarge(
                    f"file {_field_label(self._name)} is larger than the limit of "
                    f"{self.max_file_bytes} bytes",
                )
            self.queue.append((self._file, data[start:end]))
            self.queued_bytes += end - start
        elif self._text is not None:
            if len(self._text) + end - start > self.max_json_bytes:
                raise TooLarge(
                    f"field {_field_label(self._name)} is larger than the limit of "
                    f"{self.max_json_bytes} bytes",
                )
            self._text += data[start:end]

    def on_part_end(self) -> None:
        if self._file is not None:
            self.queue.append((self._file, None))
        elif self._text is not None:
            try:
                self.fields[self._name] = self._text.decode("utf-8")
            except UnicodeDecodeError:
                raise Malformed(f"field {_field_label(self._name)} is not UTF-8 text") from None
        self._file = None
        self._text = None

    def on_end(self) -> None:
        self.ended = True

    def take_queue(self) -> list[tuple[_FilePart, bytes | None]]:
        queue, self.queue, self.queued_bytes = self.queue, [], 0
        return queue

    def apply(self, queue: list[tuple[_FilePart, bytes | None]]) -> None:
        """Write and commit queued file bytes; blocking, so it runs in a worker thread."""
        for part, chunk in queue:
            if part.writer is None:
                part.writer = self.store.writer()
            if chunk is None:
                part.info = part.writer.commit()
            else:
                part.writer.write(chunk)

    def discard_unfinished(self) -> None:
        for part in self.files:
            if part.writer is not None:
                part.writer.discard()


async def read_multipart(
    request: Request,
    store: BlobStore,
    *,
    file_fields: set[str],
    json_fields: set[str],
    max_file_bytes: int,
    max_json_bytes: int,
    optional_fields: Collection[str] = frozenset(),
) -> MultipartUpload:
    """Stream a multipart/form-data request body: file fields into ``store``, text buffered.

    Every named field but ``optional_fields`` is required, and each may appear once; any other
    field is refused. A part is routed by its field name, not by whether it carries a filename,
    so ``curl -F metadata=@m.json`` is a text field. Disk writes, hashing and fsync run in
    worker threads, so the event loop never waits on the disk.

    Parameters
    ----------
    request : starlette.requests.Request
        A request whose body has not been read.
    store : BlobStore
    file_fields : set of str
        Fields streamed to the store, each at most ``max_file_bytes``.
    json_fields : set of str
        Text fields (UTF-8, JSON for the API to validate), each at most ``max_json_bytes``.
    max_file_bytes, max_json_bytes : int
        Limits per field, in bytes.
    optional_fields : collection of str
        Fields of the two sets that may be left out; the caller checks which were given.

    Returns
    -------
    MultipartUpload
        ``files`` for every file field, ``fields`` for every text field.

    Raises
    ------
    UnsupportedMedia
        Not multipart/form-data (415).
    Malformed
        A malformed or truncated body, an unknown or repeated field, or the client gone
        mid-body (400).
    TooLarge
        A field over its limit, or a Content-Length (or a body) larger than the limits allow,
        refused before reading (413).
    Invalid
        A field missing, named (422).
    BlobStoreError
        The store cannot take the file (:class:`~services.errors.BlobStoreFull`, 507, when it
        is full; read-only, unreachable: 503).
    """
    ctype, params = parse_options_header(request.headers.get("content-type"))
    if ctype != b"multipart/form-data":
        shown = ctype.decode("latin-1")[:64] or "none"
        raise UnsupportedMedia(f"expected a multipart/form-data body, not {shown}")
    boundary = params.get(b"boundary")
    if not boundary:
        raise Malformed("the multipart/form-data Content-Type has no boundary")
    max_body = (
        len(file_fields) * max_file_bytes
        + len(json_fields) * max_json_bytes
        + (len(file_fields) + len(json_fields) + 1) * _PART_FRAMING_BYTES
    )
    announced = request.headers.get("content-length")
    if announced is not None:
        if not (announced.isascii() and announced.isdigit()):
            raise Malformed(f"Content-Length is not a number: {announced[:32]!r}")
        if int(announced) > max_body:
            raise TooLarge(
                f"the body of {int(announced)} bytes is larger than the {max_body} the upload "
                f"limits allow ({max_file_bytes} bytes per file)",
            )

    receiver = _Receiver(store, file_fields, json_fields, max_file_bytes, max_json_bytes)
    try:
        parser = MultipartParser(boundary, receiver.callbacks())
    except FormParserError as e:
        raise Malformed(f"malformed multipart body: {e}") from None
    received = 0
    try:
        async with aclosing(request.stream()) as body:
            async for chunk in body:
                received += len(chunk)
                if received > max_body:
                    raise TooLarge(
                        f"the body is larger than the {max_body} bytes the upload limits "
                        f"allow ({max_file_bytes} bytes per file)",
                    )
                parser.write(chunk)
                if receiver.queued_bytes >= _FLUSH_BYTES:
                    await anyio.to_thread.run_sync(receiver.apply, receiver.take_queue())
        parser.finalize()
        if not receiver.ended:
            raise Malformed("the body ended before the closing multipart boundary")
        await anyio.to_thread.run_sync(receiver.apply, receiver.take_queue())
    except ClientDisconnect:
        raise Malformed("the client disconnected before the body was complete") from None
    except FormParserError as e:
        raise Malformed(f"malformed multipart body: {e}") from None
    finally:
        receiver.discard_unfinished()

    missing = sorted((file_fields | json_fields) - set(optional_fields) - receiver.seen)
    if missing:
        raise Invalid(f"missing field(s): {', '.join(missing)}")
    files = {
        part.name: UploadedFile(part.info, part.filename, part.content_type)
        for part in receiver.files
        if part.info is not None
    }
    return MultipartUpload(files=files, fields=dict(receiver.fields))
