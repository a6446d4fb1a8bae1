"""Run the Khronos glTF validator (``tools/gltf``, a pinned npm package) on .glb files in tests.

Install it once with ``npm ci --prefix tools/gltf``. Without node or that install a test that
validates is skipped on a developer's machine and fails in CI (where ``CI`` is set), so a
missing validator can never pass unnoticed there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools" / "gltf"
SCRIPT = TOOLS / "validate.mjs"
INSTALL_HINT = "run `npm ci --prefix tools/gltf` to install the glTF validator"


def require_validator() -> str:
    """Path of ``node``; skips the calling test (fails it in CI) when the validator is missing."""
    node = shutil.which("node")
    installed = (TOOLS / "node_modules" / "gltf-validator").is_dir()
    if node is None or not installed:
        missing = (
            "node (Node.js 20) is not on PATH" if node is None else f"{TOOLS} has no node_modules"
        )
        reason = f"{missing}: {INSTALL_HINT}"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return node


def validate_glb(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The validator's report on one .glb file.

    Returns
    -------
    dict
        ``uri``, ``numErrors``, ``numWarnings``, ``numInfos``, ``numHints`` and ``messages``
        (each with ``code``, ``message``, ``severity`` (0 error … 3 hint) and ``pointer``).
    """
    node = require_validator()
    # exit status 1 only means the file has errors; the report says which
    result = subprocess.run(
        [node, str(SCRIPT), os.fspath(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if result.returncode not in (0, 1):
        raise RuntimeError(f"{SCRIPT.name} exited {result.returncode}: {result.stderr.strip()}")
    return json.loads(result.stdout)


def errors(report: dict[str, Any]) -> list[str]:
    """The report's error messages, as ``CODE at POINTER: message`` lines, for assertions."""
    return [
        f"{m['code']} at {m.get('pointer', '')}: {m['message']}"
        for m in report["messages"]
        if m["severity"] == 0
    ]
