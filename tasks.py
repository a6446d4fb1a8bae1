"""The project's two commands, with nothing but Python 3.11+ needed to start them.

    python3 tasks.py run    set up, start the service (./data) and post the demo runs to it
    python3 tasks.py test   set up with the test tools, then run the whole test suite (on one
                            pytest-xdist worker per core; pytest's own arguments may follow)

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


def build_web_page() -> None:
    """Copy the web page's three.js (pinned in tools/web) into api/static/vendor/."""
    if not shutil.which("npm"):
        print("npm not found: the page at / will say how to build it (its tests fail under CI)")
        return
    sh("npm", "ci", "--prefix", "tools/web", "--no-audit", "--no-fund", "--loglevel=error")
    sh(BIN / "python", "tools/web/build.py")


def run() -> int:
    """``helixlab serve`` on the embedded default with the demo runs posted to it."""
    setup("")
    build_web_page()
    port = sys.argv[2] if len(sys.argv) > 2 else "8000"
    url = f"http://127.0.0.1:{port}"
    data = ROOT / "data"
    first_start = _first_start(data)
    server = subprocess.Popen(
        [str(BIN / "helixlab"), "serve", "--port", port, "--data-dir", str(data)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        print(server.stdout.readline(), end="", flush=True)
        first = server.stdout.readline() if first_start else ""
        token = first.split(":", 1)[1].strip() if first.startswith("write token:") else ""
        if not token:
            token = subprocess.run(
                [
                    str(BIN / "helixlab"),
                    "token",
                    "create",
                    "--scope",
                    "write",
                    "--data-dir",
                    str(data),
                ],
                capture_output=True,
                text=True,
                check=True,
            ).stdout.strip()
        sh(BIN / "helixlab", "demo", "--url", url, "--token", token, "--wait", "1800")
        print(f"\nhelixlab is serving {url} with the demo runs done.")
        print(f"Open {url}/ in a browser and paste the token {token}")
        print("For the README's curl walk-through:")
        print(f"  export HELIXLAB_URL={url} TOKEN={token}\nCtrl-C stops it.")
        server.wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.terminate()
        server.wait(30)
    return 0


def _first_start(data: Path) -> bool:
    """Whether serve will make (and print) a first token: no database yet, or no token in it."""
    database = data / "helixlab.db"
    if not database.exists():
        return True
    import sqlite3

    with sqlite3.connect(database) as connection:
        try:
            return connection.execute("SELECT count(*) FROM tokens").fetchone()[0] == 0
        except sqlite3.Error:
            return True


def test() -> int:
    setup("dev")
    build_web_page()
    if shutil.which("npm"):
        sh("npm", "ci", "--prefix", "tools/gltf", "--no-audit", "--no-fund", "--loglevel=error")
    else:
        print("npm not found: the glTF validator tests will skip (and fail under CI)")
    args = sys.argv[2:]
    if any(not a.startswith("-") and (ROOT / a.split("::")[0]).exists() for a in args):
        return _pytest(*_workers(args), *args)  # the tests the caller named, as they are
    # the fault tests restart the shared PostgreSQL and Redis, so they run alone, after the
    # rest has run on the workers
    first = _pytest(*_workers(args), f"--ignore={FAULT_TESTS}", *args)
    then = _pytest("-p", "no:xdist", FAULT_TESTS, *args)
    selected = "-k" in args or "-m" in args  # a selection may leave one part without tests
    codes = [c for c in (first, then) if not (selected and c == NO_TESTS)] or [NO_TESTS]
    return next((c for c in codes if c != 0), 0)


#: the tests that stop and start the shared services (tests/test_faults.py says why)
FAULT_TESTS = "tests/test_faults.py"
#: pytest's exit status when it collected no tests
NO_TESTS = 5


def _pytest(*args: str) -> int:
    return subprocess.run([str(BIN / "python"), "-m", "pytest", *args], cwd=ROOT).returncode


def _workers(args: list[str]) -> list[str]:
    """pytest-xdist's option for one worker per core (at least two, at most four), unless the
    caller chose it; tests/conftest.py says how the files are handed to the workers."""
    if any(a == "-n" or a.startswith(("-n", "--numprocesses", "--dist")) for a in args):
        return []
    if "-p" in args and "no:xdist" in args:
        return []
    return ["-n", str(max(2, min(4, os.cpu_count() or 2)))]


if __name__ == "__main__":
    commands = {"run": run, "test": test}
    if len(sys.argv) < 2 or sys.argv[1] not in commands:
        sys.exit(f"usage: python3 {Path(__file__).name} {{{'|'.join(commands)}}} [pytest args]")
    sys.exit(commands[sys.argv[1]]())
