"""Result downloads as files (SPEC §6, issue 14), against a real server: streamed from the
blob store, ``HEAD`` like ``GET`` without the body, ``ETag`` the content digest with
``If-None-Match`` → 304, ``Cache-Control`` immutable only where the URL names its run,
``Range`` → 206 (416 past the end), a ``Content-Disposition`` naming the run as
``helixlab get`` does; mesh variants and figures at another width in a bounded cache; and
a run's growth of the database."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import httpx
import pytest

from helixlab.client import run_prefix
from tests.service import served_run, synth

#: route → (the file name after the run's prefix, whether a browser shows it inline)
FILES = {
    "track": ("track.json", True),
    "track?format=csv": ("track.csv", False),
    "fit": ("fit.json", True),
    "reconstruction": ("reconstruction.json", True),
    "meshes/final.stl": ("final.stl", False),
    "meshes/animated.glb": ("animated.glb", False),
    "meshes/final.stl?thickness_scale=2": ("final.stl", False),
    "record.mcap": ("record.mcap", False),
    "figures/trajectory.png": ("trajectory.png", True),
    "figures/shape.svg?width=single": ("shape-single.svg", True),
}
#: one mesh variant's four files are ~0.6 MB: a cache of 1 MB holds one, never two
VARIANT_CACHE_BYTES = 1_000_000


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("downloads")
    with served_run(root, HELIXLAB_VARIANT_CACHE_BYTES=str(VARIANT_CACHE_BYTES)) as served:
        yield served


def _url(experiment_id: str, route: str, **query: str) -> httpx.URL:
    return httpx.URL(f"/experiments/{experiment_id}/{route}").copy_merge_params(query)


@pytest.mark.parametrize("route", FILES)
def test_a_download_is_a_file_named_after_its_run(service, route):
    server, _, experiment_id, _ = service
    url = _url(experiment_id, route)
    got = server.client.get(url)
    assert got.status_code == 200, got.text
    digest = hashlib.sha256(got.content).hexdigest()
    assert got.headers["etag"] == f'"{digest}"' and got.headers["helixlab-digest"] == digest
    assert got.headers["helixlab-run"] and got.headers["helixlab-stage"]
    assert got.headers["accept-ranges"] == "bytes"
    assert int(got.headers["content-length"]) == len(got.content)
    # without ?run= the answer follows the newest run: revalidated, never kept as it is
    assert got.headers["cache-control"] == "private, no-cache"
    name, inline = FILES[route]
    prefix = run_prefix(server.client.get(f"/experiments/{experiment_id}").json())
    kind = "inline" if inline else "attachment"
    assert got.headers["content-disposition"] == f'{kind}; filename="{prefix}-{name}"'

    head = server.client.head(url)
    assert head.status_code == 200 and head.content == b""
    assert {k: v for k, v in head.headers.items() if k != "date"} == {
        k: v for k, v in got.headers.items() if k != "date"
    }

    for if_none_match in (got.headers["etag"], f'"other", W/{got.headers["etag"]}', "*"):
        cached = server.client.get(url, headers={"If-None-Match": if_none_match})
        assert cached.status_code == 304 and cached.content == b"", if_none_match
        assert cached.headers["etag"] == got.headers["etag"]
        assert cached.headers["helixlab-run"] == got.headers["helixlab-run"]
    assert server.client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200


@pytest.mark.parametrize("route", ["record.mcap", "meshes/final.glb", "track?format=csv"])
def test_a_range_is_206_and_one_past_the_end_is_416(service, route):
    server, _, experiment_id, _ = service
    url = _url(experiment_id, route)
    whole = server.client.get(url).content
    size = len(whole)
    for asked, start, end in (
        ("bytes=0-99", 0, 99),
        (f"bytes={size - 10}-", size - 10, size - 1),
        ("bytes=-16", size - 16, size - 1),
    ):
        part = server.client.get(url, headers={"Range": asked})
        assert part.status_code == 206, (asked, part.text)
        assert part.headers["content-range"] == f"bytes {start}-{end}/{size}", asked
        assert part.content == whole[start : end + 1], asked
    # If-Range with the digest: the range; with another validator: the whole file
    etag = server.client.head(url).headers["etag"]
    assert (
        server.client.get(url, headers={"Range": "bytes=0-0", "If-Range": etag}).content
        == (whole[:1])
    )
    changed = server.client.get(url, headers={"Range": "bytes=0-0", "If-Range": '"old"'})
    assert changed.status_code == 200 and changed.content == whole

    past = server.client.get(url, headers={"Range": f"bytes={size}-"})
    assert past.status_code == 416
    assert past.headers["content-range"] == f"bytes */{size}"
    assert str(size) in past.json()["detail"]
    malformed = server.client.get(url, headers={"Range": "bytes=z-1"})
    assert malformed.status_code == 400 and "Range" in malformed.json()["detail"]


def test_a_url_naming_its_run_is_immutable_and_names_the_run(service):
    server, _, experiment_id, _ = service
    run = server.client.get(f"/experiments/{experiment_id}/runs").json()[-1]["job_id"]
    prefix = run_prefix(server.client.get(f"/experiments/{experiment_id}").json())
    for route, name in (("meshes/final.stl", "final.stl"), ("fit", "fit.json")):
        got = server.client.get(_url(experiment_id, route, run=run))
        assert got.status_code == 200
        assert got.headers["cache-control"] == "private, max-age=31536000, immutable"
        assert got.headers["content-disposition"].endswith(f'{prefix}-run-{run[:8]}-{name}"')
        latest = server.client.get(_url(experiment_id, route))
        assert latest.headers["etag"] == got.headers["etag"]


@pytest.mark.parametrize(
    "route, name",
    [
        ("comparisons?format=csv", 'attachment; filename="comparisons.csv"'),
        ("comparisons/figure.svg", 'inline; filename="comparisons-double.svg"'),
    ],
)
def test_comparisons_download_like_a_runs_files(service, route, name):
    server, _, _, _ = service
    got = server.client.get(f"/{route}")
    assert got.status_code == 200, got.text
    digest = hashlib.sha256(got.content).hexdigest()
    assert got.headers["etag"] == f'"{digest}"' and got.headers["helixlab-digest"] == digest
    assert got.headers["content-disposition"] == name
    # drawn from the runs there are now: the next run changes it
    assert got.headers["cache-control"] == "private, no-cache"
    assert server.client.head(f"/{route}").headers["etag"] == got.headers["etag"]
    cached = server.client.get(f"/{route}", headers={"If-None-Match": got.headers["etag"]})
    assert cached.status_code == 304
    part = server.client.get(f"/{route}", headers={"Range": "bytes=1-4"})
    assert part.status_code == 206 and part.content == got.content[1:5]


def _cached_bytes(root: Path) -> int:
    files = (root / "data" / "blobs" / "variants" / "sha256").rglob("*")
    return sum(f.stat().st_size for f in files if f.is_file())


def test_mesh_variants_stay_within_the_cache_bound_and_are_rebuilt_identically(service):
    server, _, experiment_id, root = service
    first = {}
    for scale in ("3", "4"):
        for name in ("final.stl", "rest.stl"):
            got = server.client.get(_url(experiment_id, f"meshes/{name}", thickness_scale=scale))
            assert got.status_code == 200, got.text
            first[(scale, name)] = got.content
        assert 0 < _cached_bytes(root) <= VARIANT_CACHE_BYTES
    assert first[("3", "final.stl")] != first[("4", "final.stl")]
    # thickness 3 was evicted by 4; asked again, it is made again: the same bytes
    for name in ("final.stl", "rest.stl"):
        again = server.client.get(_url(experiment_id, f"meshes/{name}", thickness_scale="3"))
        assert again.content == first[("3", name)]
        assert again.headers["etag"] == f'"{hashlib.sha256(first[("3", name)]).hexdigest()}"'
    assert _cached_bytes(root) <= VARIANT_CACHE_BYTES


def _database_bytes(path: Path) -> int:
    """The bytes of the SQLite file's pages in use, its WAL's pages included."""
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as connection:
        pages, free, size = (
            connection.execute(f"PRAGMA {p}").fetchone()[0]
            for p in ("page_count", "freelist_count", "page_size")
        )
    return (pages - free) * size


def test_a_run_grows_the_database_by_at_most_100_kB(service):
    server, _, _, root = service
    database = root / "data" / "helixlab.db"
    before = _database_bytes(database)
    run = synth(root / "another", 17.0, 2.0, "--duration-s", "2")
    posted = server.post_experiment(run).json()
    assert server.wait(posted["job_id"])["status"] == "succeeded"
    # its results made on request too: the record and the figures
    for route in ("record.mcap", "figures/trajectory.png", "meshes/final.stl?links=40"):
        assert server.client.get(_url(posted["experiment_id"], route)).status_code == 200
    grown = _database_bytes(database) - before
    print(f"database growth of one run: {grown / 1000:.1f} kB")
    assert grown <= 100_000
