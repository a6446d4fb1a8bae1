"""Fixtures shared by more than one test file, and how the suite splits over processes.

``python3 tasks.py test`` runs the suite on pytest-xdist's workers. The scheduler below hands
out whole test files, so a module's rendered clips and servers are made once, on one worker;
the files that use the shared PostgreSQL and Redis (their text names ``DATABASE_URL``,
``REDIS_URL`` or ``postgres_database``) go together as one unit instead, because
``tests/test_faults.py`` restarts both services: run beside another of those files, the restart
would fail that file's requests instead of the ones the fault test watches. (xdist's own
``--dist loadgroup`` cannot do this under pytest 9: it marks the groups in ``Item._nodeid``,
which pytest 9's ``nodeid`` no longer reads.)
"""

import subprocess
from functools import cache
from pathlib import Path

import pytest

#: a test file naming any of these uses the shared PostgreSQL or Redis
SHARED_SERVICES = ("DATABASE_URL", "REDIS_URL", "postgres_database")


@cache
def _uses_shared_services(path: Path) -> bool:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return False
    return any(name in text for name in SHARED_SERVICES)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """Whole files to a worker, the files on the shared services as one (module docstring);
    for xdist's default ``--dist load`` only, so that another ``--dist`` does what it says."""
    if config.getvalue("dist") != "load":
        return None
    from xdist.scheduler import LoadScopeScheduling

    root = config.rootpath

    class FilesAndSharedServices(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            path = nodeid.split("::", 1)[0]
            if path.endswith(".py") and _uses_shared_services(root / path):
                return "shared-services"
            return path

    return FilesAndSharedServices(config, log)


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
