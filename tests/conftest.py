"""Fixtures shared by more than one test file, and how the suite splits over processes.

``python3 tasks.py test`` runs the suite on pytest-xdist's workers, and then
``tests/test_faults.py`` alone: it restarts the shared PostgreSQL and Redis, which would fail
the requests of any other test on them. The scheduler below hands out whole test files, so a
module's rendered clips and servers are made once, on one worker; the slowest files go first,
so that no worker is left running one of them while the other has finished. (xdist's own
``--dist loadfile`` hands the files out in order of their number of tests, which is not their
cost.)
"""

import subprocess

import pytest

#: the files that take longest, slowest first (seconds of one run on 2 cores, under load:
#: a ranking, not a budget); the others follow in the order pytest collects them
SLOWEST_FIRST = (
    "tests/test_footage_tracking.py",  # 660
    "tests/test_track.py",  # 540
    "tests/test_scale_out.py",  # 310
    "tests/test_service.py",  # 245
    "tests/test_deletion.py",  # 230
    "tests/test_fuzz.py",  # 225
    "tests/test_walkthrough.py",  # 205
    "tests/test_limits.py",  # 205
    "tests/pipeline/test_figures.py",  # 200
    "tests/test_quality_science.py",  # 185
    "tests/test_refine.py",  # 175
    "tests/test_soak.py",  # 150
)


def _file_of(nodeid: str) -> str:
    return nodeid.split("::", 1)[0]


def pytest_collection_modifyitems(config, items):
    """The slowest files first (module docstring); the same order on every worker."""
    rank = {path: i for i, path in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(_file_of(item.nodeid), len(rank)))


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """Whole files to a worker, in the order collected (module docstring); for xdist's default
    ``--dist load`` only, so that another ``--dist`` does what it says."""
    if config.getvalue("dist") != "load":
        return None
    from xdist.scheduler import LoadScopeScheduling

    class Files(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return _file_of(nodeid)

    config.option.loadscopereorder = False  # keep the order above, not one by test count
    return Files(config, log)


@pytest.fixture
def tiny_disk(tmp_path):
    """A 1 MiB tmpfs; skipped where this process may not mount."""
    mountpoint = tmp_path / "tiny"
    mountpoint.mkdir()
    try:
        mounted = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mountpoint)],
            capture_output=True,
        )
    except FileNotFoundError:
        pytest.skip("no mount command")
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield mountpoint
    finally:
        subprocess.run(["umount", str(mountpoint)], check=True)
