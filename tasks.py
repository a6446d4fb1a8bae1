"""The project's two commands, with nothing but Python 3.11+ needed to start them.

    python3 tasks.py run    set up, then model the bundled example runs into out/examples/
    python3 tasks.py test   set up with the test tools, then run the whole test suite

Setting up makes a virtualenv in .venv and installs the project into it (again only when
pyproject.toml changed); the tests also install the Khronos glTF validator with npm.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
EXAMPLES = ROOT / "examples"
OUT = ROOT / "out" / "examples"


def sh(*args: str | Path, **kwargs) -> None:
    print("+", " ".join(str(a) for a in args), flush=True)
    subprocess.run([str(a) for a in args], check=True, cwd=ROOT, **kwargs)


def setup(extras: str) -> None:
    """Create .venv and install the project (with ``extras``) unless it already is."""
    if sys.version_info < (3, 11):  # noqa: UP036 (any python3 may run this file)
        sys.exit(f"helixlab needs Python 3.11 or later, this is {sys.version.split()[0]}")
    if not (BIN / "python").exists():
        venv.create(VENV, with_pip=True)
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + extras.encode()).hexdigest()
    stamp = VENV / f".installed-{digest[:16]}"
    if not stamp.exists():
        sh(BIN / "python", "-m", "pip", "install", "--quiet", "--upgrade", "pip")
        target = f".[{extras}]" if extras else "."
        sh(BIN / "python", "-m", "pip", "install", "--quiet", "-e", target)
        for old in VENV.glob(".installed-*"):
            old.unlink()
        stamp.touch()


def run() -> int:
    setup("")
    for case in sorted(p for p in EXAMPLES.iterdir() if (p / "tip.csv").exists()):
        sh(
            BIN / "helixlab",
            "model",
            "--actuator",
            case / "actuator.json",
            "--tip",
            case / "tip.csv",
            "--voltage-v",
            "1.5",
            "--out",
            OUT / case.name,
        )
    print(f"\nmodels of {len(list(OUT.iterdir()))} example runs are in {OUT.relative_to(ROOT)}/")
    return 0


def test() -> int:
    setup("dev")
    if shutil.which("npm"):
        sh("npm", "ci", "--prefix", "tools/gltf", "--no-audit", "--no-fund", "--loglevel=error")
    else:
        print("npm not found: the glTF validator tests will skip (and fail under CI)")
    return subprocess.run([str(BIN / "python"), "-m", "pytest", *sys.argv[2:]], cwd=ROOT).returncode


if __name__ == "__main__":
    commands = {"run": run, "test": test}
    if len(sys.argv) < 2 or sys.argv[1] not in commands:
        sys.exit(f"usage: python3 {Path(__file__).name} {{{'|'.join(commands)}}} [pytest args]")
    sys.exit(commands[sys.argv[1]]())
