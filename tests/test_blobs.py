"""The blob store on real directories, including a full and a read-only filesystem (tmpfs)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.errors import BlobStoreError
from services.storage.blobs import BlobInfo, BlobStore, BlobTooLarge, InvalidDigest

EMPTY_SHA256 = "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"


def stored_files(store: BlobStore) -> list[Path]:
    return sorted(p for p in store.root.rglob("*") if p.is_file())


def temporary_files(store: BlobStore) -> list[Path]:
    return sorted(store.tmp_dir.iterdir()) if store.tmp_dir.exists() else []


@pytest.fixture
def store(tmp_path):
    return BlobStore(tmp_path / "blobs")


def test_a_blob_lives_at_its_digest_and_reads_back(store):
    data = b"side camera, 30 fps"
    info = store.put_bytes(data)
    digest = hashlib.sha256(data).hexdigest()
    assert info == BlobInfo(digest, len(data))
    assert store.path(digest) == store.root / "sha256" / digest[:2] / digest[2:]
    assert store.exists(digest)
    assert store.size(digest) == len(data)
    with store.open(digest) as f:
        assert f.read() == data
    assert stored_files(store) == [store.path(digest)]


def test_an_empty_blob_is_a_blob(store):
    with store.writer() as w:
        info = w.commit()
    assert info == BlobInfo(EMPTY_SHA256, 0)
    assert store.size(EMPTY_SHA256) == 0


@pytest.fixture(scope="module")
def shared_store(tmp_path_factory):
    return BlobStore(tmp_path_factory.mktemp("shared"))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.binary(max_size=5000), max_size=12))
def test_writing_in_chunks_hashes_the_concatenation(shared_store, chunks):
    with shared_store.writer() as w:
        for chunk in chunks:
            w.write(chunk)
        assert w.size == sum(map(len, chunks))
        info = w.commit()
    whole = b"".join(chunks)
    assert info == BlobInfo(hashlib.sha256(whole).hexdigest(), len(whole))
    assert shared_store.path(info.digest).read_bytes() == whole
    assert temporary_files(shared_store) == []


def test_an_identical_blob_is_stored_once_and_the_first_copy_kept(store):
    first = store.put_bytes(b"x" * 10_000)
    inode = store.path(first.digest).stat().st_ino
    second = store.put_bytes(b"x" * 10_000)
    assert second == first
    assert store.path(first.digest).stat().st_ino == inode
    assert stored_files(store) == [store.path(first.digest)]


def test_a_blob_being_written_is_not_visible_at_its_final_path(store):
    data = b"half of a video"
    final = store.path(hashlib.sha256(data).hexdigest())
    with store.writer() as w:
        w.write(data[:5])
        assert not final.exists()
        assert temporary_files(store) == [w.temporary_path]
        w.write(data[5:])
        assert not final.exists()
        w.commit()
    assert final.read_bytes() == data
    assert temporary_files(store) == []


def test_leaving_the_writer_without_commit_removes_its_temporary_file(store):
    with pytest.raises(ConnectionResetError), store.writer() as w:
        w.write(b"the client went away")
        raise ConnectionResetError
    assert stored_files(store) == []
    with store.writer() as w:
        w.write(b"forgotten")
    assert stored_files(store) == []


def test_a_blob_over_max_bytes_is_refused_as_soon_as_it_passes(store):
    with store.writer(max_bytes=10) as w:
        w.write(b"12345")
        w.write(b"67890")
        with pytest.raises(BlobTooLarge) as e:
            w.write(b"1")
        assert (e.value.limit, e.value.seen) == (10, 11)
        assert temporary_files(store) == []
        with pytest.raises(ValueError, match="discarded"):
            w.write(b"more")
    with store.writer(max_bytes=10) as w:
        w.write(b"1234567890")
        assert w.commit().size == 10


@pytest.mark.parametrize(
    "digest",
    [
        "",
        "0" * 63,
        "0" * 65,
        EMPTY_SHA256.upper(),
        EMPTY_SHA256 + "\n",
        "../" + EMPTY_SHA256[3:],
        "g" * 64,
        "0" * 32 + "/" + "0" * 31,
        b"0" * 64,
        None,
    ],
)
def test_only_a_64_lowercase_hex_digest_becomes_a_path(store, digest):
    for method in (store.path, store.exists, store.size, store.open):
        with pytest.raises(InvalidDigest):
            method(digest)


def test_a_missing_blob(store):
    assert not store.exists(EMPTY_SHA256)
    with pytest.raises(FileNotFoundError):
        store.open(EMPTY_SHA256)
    with pytest.raises(FileNotFoundError):
        store.size(EMPTY_SHA256)


def test_check_probes_and_leaves_nothing(store):
    store.check()
    assert stored_files(store) == []


def test_sweep_removes_only_stale_temporary_files(store):
    with store.writer() as stale:
        stale.write(b"left by a killed worker")
        # the process dies here: nothing runs its cleanup, the file ages
        old = time.time() - 7200
        os.utime(stale.temporary_path, (old, old))
        with store.writer() as live:
            live.write(b"still uploading")
            assert store.sweep_temporary(older_than_s=3600) == 1
            assert temporary_files(store) == [live.temporary_path]
            live.commit()
    assert temporary_files(store) == []
    assert store.sweep_temporary(older_than_s=0) == 0
    assert BlobStore(store.root / "never-written").sweep_temporary(older_than_s=0) == 0


def test_a_full_disk_is_reported_and_loses_nothing(tiny_disk):
    store = BlobStore(tiny_disk / "blobs")
    earlier = store.put_bytes(b"an earlier video")
    with store.writer() as w, pytest.raises(BlobStoreError) as e:
        for _ in range(32):
            w.write(os.urandom(64 * 1024))
        w.commit()
    assert str(e.value) == "blob store is full (No space left on device)"
    assert e.value.status == 507
    assert temporary_files(store) == []
    with store.open(earlier.digest) as f:
        assert f.read() == b"an earlier video"
    # the failed upload's space came back
    assert store.put_bytes(os.urandom(512 * 1024)).size == 512 * 1024

    with (tiny_disk / "filler").open("wb", buffering=0) as filler, pytest.raises(OSError):
        while True:
            filler.write(os.urandom(64 * 1024))
    with pytest.raises(BlobStoreError, match=r"^blob store is full \("):
        store.check()
    assert store.exists(earlier.digest)


def test_a_read_only_disk_is_reported_and_still_read(tiny_disk):
    store = BlobStore(tiny_disk / "blobs")
    earlier = store.put_bytes(b"an earlier video")
    subprocess.run(["mount", "-o", "remount,ro", str(tiny_disk)], check=True)
    for attempt in (store.writer, lambda: store.put_bytes(b"new"), store.check):
        with pytest.raises(BlobStoreError) as e:
            attempt()
        assert str(e.value) == "blob store is read-only (Read-only file system)"
        assert e.value.status == 503
    with store.open(earlier.digest) as f:
        assert f.read() == b"an earlier video"
