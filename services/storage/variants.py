"""Files made on request from a run's stored results — meshes for other export options,
figures at another column width — kept by the digest of everything they were made from.

They are a cache, not results: rebuilt identically from the run's artifacts whenever asked,
so they are bounded in size and the least recently used are dropped first. The files are
content-addressed (a ``BlobStore`` of the cache's own, apart from the store the garbage
collector of ``services.deletion`` walks); each key's entry is a small JSON file naming its
files' digests and sizes, whose ``st_mtime`` is when it was last used.
"""

from __future__ import annotations

import json
import os
import secrets
import threading
from collections.abc import Callable, Mapping
from pathlib import Path

from services.storage.blobs import BlobInfo, BlobStore

#: a temporary file of the cache's store older than this was left by a process that died
TEMPORARY_MAX_AGE_S = 3600.0


class VariantCache:
    """At most ``max_bytes`` of made files under ``root``, by key; LRU eviction.

    Parameters
    ----------
    root : Path
        The cache's folder (``blobs/variants`` of the service's blob folder).
    max_bytes : int
        ``HELIXLAB_VARIANT_CACHE_BYTES``: the files of all entries, in bytes. An entry larger
        than that on its own is still served once, then dropped by the next one.
    """

    def __init__(self, root: Path, max_bytes: int) -> None:
        self.files = BlobStore(root)
        self.entries_dir = Path(root) / "keys"
        self.max_bytes = max_bytes
        # one eviction at a time in this process; another process's is harmless (removing a
        # file twice is a no-op)
        self._evicting = threading.Lock()

    def _entry(self, key: str) -> Path:
        self.files.path(key)  # refuses what is not a sha256 before it becomes a path
        return self.entries_dir / key[:2] / key

    def get(self, key: str) -> dict[str, BlobInfo] | None:
        """The files of ``key`` (name → digest and size), marked as used now; None when the
        entry or one of its files is gone."""
        entry = self._entry(key)
        try:
            files = {n: BlobInfo(d, s) for n, (d, s) in json.loads(entry.read_bytes()).items()}
            os.utime(entry)
        except (FileNotFoundError, ValueError):
            return None
        if not all(self.files.exists(info.digest) for info in files.values()):
            return None
        return files

    def get_or_make(self, key: str, make: Callable[[], Mapping[str, bytes]]) -> dict[str, BlobInfo]:
        """The files of ``key``, made by ``make`` (name → bytes) and stored if not cached."""
        found = self.get(key)
        if found is not None:
            return found
        files = {name: self.files.put_bytes(data) for name, data in make().items()}
        entry = self._entry(key)
        entry.parent.mkdir(parents=True, exist_ok=True)
        partial = entry.with_name(f".{key}.{secrets.token_hex(4)}.part")
        partial.write_text(json.dumps({n: [i.digest, i.size] for n, i in files.items()}))
        os.replace(partial, entry)  # a reader sees the whole entry or none
        self.evict(keep=key)
        return files

    def path(self, info: BlobInfo) -> Path:
        """Where a cached file is."""
        return self.files.path(info.digest)

    def _entries(self) -> list[tuple[float, str, dict[str, int]]]:
        """Every entry: when it was last used, its key, its files' digests and sizes."""
        found = []
        for entry in self.entries_dir.glob("??/*"):
            if entry.name.startswith("."):
                continue
            try:
                used = entry.stat().st_mtime
                files = {d: s for d, s in json.loads(entry.read_bytes()).values()}
            except (FileNotFoundError, ValueError):
                continue
            found.append((used, entry.name, files))
        return sorted(found)

    def size(self) -> int:
        """The bytes of every cached file (a file two entries share counts once)."""
        return sum({d: s for _, _, files in self._entries() for d, s in files.items()}.values())

    def evict(self, keep: str | None = None) -> int:
        """Drop the least recently used entries, never ``keep``, until the files fit in
        ``max_bytes``; how many entries were dropped."""
        with self._evicting:
            entries = self._entries()
            sizes = {d: s for _, _, files in entries for d, s in files.items()}
            users = {d: sum(d in files for _, _, files in entries) for d in sizes}
            total = sum(sizes.values())
            dropped = 0
            for _, key, files in entries:
                if total <= self.max_bytes:
                    break
                if key == keep:
                    continue
                self._entry(key).unlink(missing_ok=True)
                dropped += 1
                for digest in files:
                    users[digest] -= 1
                    if users[digest] == 0:
                        self.files.remove(digest)
                        total -= sizes[digest]
            self.files.sweep_temporary(TEMPORARY_MAX_AGE_S)
            return dropped
