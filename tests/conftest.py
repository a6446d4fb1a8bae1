"""Fixtures shared by more than one test file, and how the suite splits over processes.

``python3 tasks.py test`` runs the suite on pytest-xdist's workers with ``--dist loadgroup``:
each test file is one group, so a module's rendered clips and servers are made once, on one
worker. The files that use the shared PostgreSQL and Redis (their module names
``DATABASE_URL``, ``REDIS_URL`` or ``postgres_database``) form a single group instead, because
``tests/test_faults.py`` restarts both services: run beside another of those files, the restart
would fail that file's requests instead of the ones the fault test watches.
"""

import subprocess

import pytest

#: a module naming any of these uses the shared PostgreSQL or Redis
SHARED_SERVICES = {"DATABASE_URL", "REDIS_URL", "postgres_database"}


@pytest.hookimpl(tryfirst=True)  # before xdist's own, which reads the groups
def pytest_collection_modifyitems(config, items):
    """One xdist group per test file, one for every file on the shared services."""
    for item in items:
        module = getattr(item, "module", None)
        if module is None:  # a doctest: its file is its group
            group = item.path.name
        elif SHARED_SERVICES & vars(module).keys():
            group = "shared-services"
        else:
            group = module.__name__
        item.add_marker(pytest.mark.xdist_group(group))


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
