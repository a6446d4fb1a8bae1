"""Content-addressed blob store on a local directory (or one that every host mounts).

A blob is named by the sha256 of its bytes and lives at ``root/sha256/<2 hex>/<62 hex>``.
Writers stream into ``root/tmp/`` and move the finished file into place with one atomic
``os.replace`` on the same filesystem, so a blob's final path never shows a half-written file,
and an identical upload is stored once.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import secrets
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Self

from services.errors import BlobStoreError, BlobStoreFull

_DIGEST = re.compile(r"[0-9a-f]{64}")
_TEMP_SUFFIX = ".part"
_PROBE = b"helixlab blob store probe\n"


class InvalidDigest(ValueError):
    """A digest that is not 64 lowercase hex characters; it never becomes a path."""


class BlobTooLarge(Exception):
    """A blob passed its writer's ``max_bytes``.

    Attributes
    ----------
    limit : int
        The writer's ``max_bytes``.
    seen : int
        Bytes offered when the limit was passed (a lower bound on the blob's size).
    """

    def __init__(self, limit: int, seen: int) -> None:
        super().__init__(f"blob is larger than the limit of {limit} bytes (at least {seen})")
        self.limit = limit
        self.seen = seen


@dataclass(frozen=True, slots=True)
class BlobInfo:
    """A stored blob: its sha256 as 64 lowercase hex characters and its size in bytes."""

    digest: str
    size: int


def _store_error(e: OSError, doing: str) -> BlobStoreError:
    reason = e.strerror or str(e)
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return BlobStoreFull(f"blob store is full ({reason})")
    if e.errno == errno.EROFS:
        return BlobStoreError(f"blob store is read-only ({reason})")
    if e.errno in (errno.EACCES, errno.EPERM):
        return BlobStoreError(f"blob store is not writable ({reason})")
    return BlobStoreError(f"blob store failed while {doing} ({reason})")


def _fsync_dir(path: Path) -> None:
    # a rename is durable only once its directory entry is on disk
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class BlobStore:
    """Blobs named by their sha256 under one directory.

    Parameters
    ----------
    root : Path
        The store's directory. Nothing is created until something is written; ``sha256/`` and
        ``tmp/`` under it must be on one filesystem (they are, unless someone mounts over them).

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     store = BlobStore(Path(d))
    ...     info = store.put_bytes(b"hello")
    ...     with store.open(info.digest) as f:
    ...         print(info.digest[:12], info.size, f.read())
    2cf24dba5fb0 5 b'hello'
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.blobs_dir = self.root / "sha256"
        self.tmp_dir = self.root / "tmp"

    def __repr__(self) -> str:
        return f"BlobStore({str(self.root)!r})"

    def path(self, digest: str) -> Path:
        """Where the blob ``digest`` lives (whether or not it exists).

        Raises
        ------
        InvalidDigest
            Unless ``digest`` is 64 lowercase hex characters.
        """
        if not isinstance(digest, str) or not _DIGEST.fullmatch(digest):
            raise InvalidDigest(f"not a sha256 digest (64 lowercase hex characters): {digest!r}")
        return self.blobs_dir / digest[:2] / digest[2:]

    def exists(self, digest: str) -> bool:
        """Whether the blob ``digest`` is stored."""
        return self.path(digest).is_file()

    def size(self, digest: str) -> int:
        """The stored blob's size in bytes.

        Raises
        ------
        FileNotFoundError
            When the blob is not stored.
        """
        return self.path(digest).stat().st_size

    def open(self, digest: str) -> BinaryIO:
        """The stored blob, opened for reading in binary mode; the caller closes it.

        Raises
        ------
        FileNotFoundError
            When the blob is not stored.
        """
        return self.path(digest).open("rb")

    def writer(self, max_bytes: int | None = None) -> BlobWriter:
        """A new blob, written in chunks; use it as a context manager.

        Parameters
        ----------
        max_bytes : int, optional
            Refuse the blob (``BlobTooLarge``) as soon as more bytes than this are written.

        Raises
        ------
        BlobStoreError
            When the temporary file cannot be made (full, read-only, unreachable).
        """
        return BlobWriter(self, max_bytes)

    def put_bytes(self, data: bytes) -> BlobInfo:
        """Store ``data`` (held in memory already) and return its digest and size."""
        with self.writer() as w:
            w.write(data)
            return w.commit()

    def check(self) -> None:
        """Readiness: write, read back and delete a small probe file under ``tmp/``.

        Raises
        ------
        BlobStoreError
            With the reason the store cannot take blobs now.
        """
        probe = self.tmp_dir / f"probe-{secrets.token_hex(8)}{_TEMP_SUFFIX}"
        try:
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            self.blobs_dir.mkdir(parents=True, exist_ok=True)
            try:
                with probe.open("wb") as f:
                    f.write(_PROBE)
                    f.flush()
                    os.fsync(f.fileno())
                if probe.read_bytes() != _PROBE:
                    raise BlobStoreError("blob store returned different bytes than were written")
            finally:
                probe.unlink(missing_ok=True)
        except OSError as e:
            raise _store_error(e, "probing") from e

    def sweep_temporary(self, older_than_s: float) -> int:
        """Remove temporary files not modified for ``older_than_s`` seconds.

        A writer killed with its process leaves its temporary file behind; a live writer
        touches its file with every chunk. Choose ``older_than_s`` longer than the longest
        pause a slow client may take mid-upload: a swept live upload fails at commit.

        Returns
        -------
        int
            The number of files removed.
        """
        cutoff = time.time() - older_than_s
        removed = 0
        try:
            entries = list(os.scandir(self.tmp_dir))
        except FileNotFoundError:
            return 0
        for entry in entries:
            if not entry.name.endswith(_TEMP_SUFFIX):
                continue
            try:
                if entry.stat(follow_symlinks=False).st_mtime < cutoff:
                    os.unlink(entry.path)
                    removed += 1
            except FileNotFoundError:
                # its writer finished or another sweeper got there first
                continue
        return removed

    def stored(self) -> list[tuple[str, float]]:
        """Every stored blob's digest and when it was last written (``st_mtime``)."""
        found = []
        try:
            prefixes = list(os.scandir(self.blobs_dir))
        except FileNotFoundError:
            return []
        for prefix in prefixes:
            try:
                entries = list(os.scandir(prefix.path))
            except (FileNotFoundError, NotADirectoryError):
                continue
            for entry in entries:
                digest = prefix.name + entry.name
                if not _DIGEST.fullmatch(digest):
                    continue
                try:
                    found.append((digest, entry.stat(follow_symlinks=False).st_mtime))
                except FileNotFoundError:
                    continue
        return found

    def remove(self, digest: str) -> bool:
        """Remove the blob ``digest``; whether it was there."""
        try:
            self.path(digest).unlink()
            return True
        except FileNotFoundError:
            return False
        except OSError as e:
            raise _store_error(e, "removing") from e


class BlobWriter:
    """One blob being written: hashed and counted chunk by chunk, never held whole.

    Made by ``BlobStore.writer``. Leaving the ``with`` block without ``commit`` (an exception,
    a client gone) removes the temporary file; so does any failure inside ``write`` or
    ``commit``.
    """

    def __init__(self, store: BlobStore, max_bytes: int | None) -> None:
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, not {max_bytes}")
        self._store = store
        self._max_bytes = max_bytes
        self._hash = hashlib.sha256()
        self._size = 0
        self._done = False
        self._tmp = store.tmp_dir / f"{secrets.token_hex(16)}{_TEMP_SUFFIX}"
        try:
            store.tmp_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise _store_error(e, "creating a temporary file") from e
        self._file = os.fdopen(fd, "wb")

    @property
    def size(self) -> int:
        """Bytes written so far."""
        return self._size

    @property
    def temporary_path(self) -> Path:
        """The file being written, under the store's ``tmp/``."""
        return self._tmp

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.discard()

    def write(self, chunk: bytes) -> None:
        """Append ``chunk`` to the blob.

        Raises
        ------
        BlobTooLarge
            As soon as the blob passes ``max_bytes``; the temporary file is removed.
        BlobStoreError
            When the disk refuses the bytes; the temporary file is removed.
        """
        if self._done:
            raise ValueError("write to a blob writer that was committed or discarded")
        seen = self._size + len(chunk)
        if self._max_bytes is not None and seen > self._max_bytes:
            self.discard()
            raise BlobTooLarge(self._max_bytes, seen)
        try:
            self._file.write(chunk)
        except OSError as e:
            self.discard()
            raise _store_error(e, "writing") from e
        self._hash.update(chunk)
        self._size = seen

    def commit(self) -> BlobInfo:
        """Make the blob durable and move it to its final path.

        If a blob with the same digest is stored already, it is kept and the new copy is
        dropped.

        Raises
        ------
        BlobStoreError
            When the bytes cannot be made durable or moved; the temporary file is removed.
        """
        if self._done:
            raise ValueError("commit of a blob writer that was committed or discarded")
        info = BlobInfo(self._hash.hexdigest(), self._size)
        final = self._store.path(info.digest)
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            if final.is_file():
                self._tmp.unlink()
                # written again just now: the garbage collector's grace starts over
                os.utime(final)
            else:
                final.parent.mkdir(parents=True, exist_ok=True)
                # a concurrent writer of the same digest may win the race: its bytes are equal
                os.replace(self._tmp, final)
                _fsync_dir(final.parent)
        except OSError as e:
            self.discard()
            raise _store_error(e, "committing") from e
        self._done = True
        return info

    def discard(self) -> None:
        """Drop the blob being written (nothing happens after ``commit``)."""
        if self._done:
            return
        self._done = True
        try:
            self._file.close()
        except OSError:
            # close flushes; on a full disk that fails, and the bytes are unwanted anyway
            pass
        self._tmp.unlink(missing_ok=True)
