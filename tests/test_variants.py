"""The cache of files made on request (``services.storage.variants``): bounded, least recently used
dropped first, a file two entries share kept while one of them is."""

from __future__ import annotations

import hashlib
import os
import time

from services.storage.variants import VariantCache


def key(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def backdate(cache: VariantCache, name: str, seconds: float) -> None:
    """Mark the entry ``name`` as last used ``seconds`` ago."""
    (entry,) = cache.entries_dir.rglob(key(name))
    then = time.time() - seconds
    os.utime(entry, (then, then))


def test_the_least_recently_used_entry_goes_first_and_the_bound_holds(tmp_path):
    cache = VariantCache(tmp_path, max_bytes=250)
    made = []

    def files(text: str) -> dict[str, bytes]:
        made.append(text)
        return {"a.stl": text.encode() * 100}  # 100 bytes

    for name in ("one", "two"):
        cache.get_or_make(key(name), lambda name=name: files(name[0]))
    backdate(cache, "one", 20)
    backdate(cache, "two", 10)
    assert cache.get(key("one")) is not None  # used now: "two" is the oldest
    cache.get_or_make(key("three"), lambda: files("3"))
    assert cache.size() == 200 <= cache.max_bytes
    assert cache.get(key("two")) is None
    assert not cache.files.exists(hashlib.sha256(b"t" * 100).hexdigest())
    # what is cached is not made again; what was dropped is, the same bytes
    cache.get_or_make(key("one"), lambda: files("o"))
    again = cache.get_or_make(key("two"), lambda: files("t"))
    assert made == ["o", "t", "3", "t"]
    assert cache.path(again["a.stl"]).read_bytes() == b"t" * 100


def test_a_file_two_entries_share_stays_while_one_refers_to_it(tmp_path):
    cache = VariantCache(tmp_path, max_bytes=150)
    shared = b"s" * 100
    cache.get_or_make(key("old"), lambda: {"a.stl": shared})
    backdate(cache, "old", 10)
    cache.get_or_make(key("new"), lambda: {"a.stl": shared, "b.stl": b"n" * 40})
    assert cache.size() == 140  # the shared file counts once: nothing dropped
    assert cache.get(key("old")) is not None
    backdate(cache, "old", 10)
    cache.get_or_make(key("newest"), lambda: {"c.stl": b"x" * 100})
    # "old" and "new" went, oldest first, and with the last the shared file
    assert cache.get(key("old")) is None and cache.get(key("new")) is None
    assert cache.size() == 100


def test_an_entry_larger_than_the_bound_is_served_then_dropped(tmp_path):
    cache = VariantCache(tmp_path, max_bytes=10)
    big = cache.get_or_make(key("big"), lambda: {"a.glb": b"b" * 50})
    assert cache.path(big["a.glb"]).read_bytes() == b"b" * 50
    cache.get_or_make(key("small"), lambda: {"a.glb": b"s" * 5})
    assert cache.get(key("big")) is None and cache.size() == 5
