"""Which code this is: the package version and the git commit it was built from.

``helixlab --version`` prints it and every run's provenance records it (``library_versions``).
The commit comes from the checkout the code runs from (``git``), or else from
``services/_commit.txt`` when a build wrote one there; ``unknown`` without either.
"""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

SOURCE = Path(__file__).resolve().parent.parent
COMMIT_FILE = Path(__file__).with_name("_commit.txt")


def package_version() -> str:
    try:
        return metadata.version("helixlab")
    except metadata.PackageNotFoundError:
        return "not installed"


@functools.cache
def commit() -> str:
    """The commit (40 hex digits, ``+dirty`` with uncommitted changes), or ``unknown``."""
    try:
        head = subprocess.run(
            ["git", "-C", str(SOURCE), "rev-parse", "--show-toplevel", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
        )
        top, sha = head.stdout.split()
        # only the checkout this code lives in, not one the installed package happens to sit in
        if head.returncode == 0 and Path(top).resolve() == SOURCE:
            dirty = subprocess.run(
                ["git", "-C", str(SOURCE), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout.strip()
            return sha + ("+dirty" if dirty else "")
    except (OSError, ValueError, subprocess.SubprocessError):
        pass
    try:
        return COMMIT_FILE.read_text().strip() or "unknown"
    except OSError:
        return "unknown"


def version_line() -> str:
    """``helixlab 0.1.0 (commit 99f9fd8…)``."""
    return f"helixlab {package_version()} (commit {commit()})"
