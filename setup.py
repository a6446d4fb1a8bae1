"""setuptools hooks: every wheel and sdist carries the built web assets.

The page's three.js and the API docs' Swagger UI and Redoc are npm packages pinned in
tools/web; ``tools/web/build.py --if-needed`` copies the files the service serves into
``api/static/vendor/`` before the package data is collected. It keeps a vendor folder that is
whole and of the pinned versions (an sdist carries one, so a wheel built from an sdist needs
no Node.js), runs ``npm ci`` when node_modules lacks them, and fails the build naming what is
missing when neither npm nor the built files are there (an editable install only warns: the
checkout's page then says how to build them). Both also write ``services/_commit.txt``, the
commit the package is built from, so that ``helixlab --version`` and every run's provenance
name it where no git checkout is (services/version.py). Everything else is in pyproject.toml.
"""

import subprocess
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

ROOT = Path(__file__).resolve().parent


def vendor_web_assets(*, required: bool = True) -> None:
    build = ROOT / "tools" / "web" / "build.py"
    if subprocess.run([sys.executable, str(build), "--if-needed"], cwd=ROOT).returncode == 0:
        return
    message = "helixlab: the web assets (api/static/vendor/) could not be built; see the line above"
    if required:
        raise SystemExit(message)
    # an editable install serves the checkout's folder, where the page says how to build it
    print(f"{message} (an editable install goes on without them)", file=sys.stderr)


COMMIT_FILE = Path("services") / "_commit.txt"


def checkout_commit() -> str | None:
    """The checkout's commit (``+dirty`` with uncommitted changes), or None outside one."""
    try:
        sha = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
        )
        top = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--show-toplevel"], capture_output=True, text=True
        )
        if sha.returncode or top.returncode or Path(top.stdout.strip()).resolve() != ROOT:
            return None
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return None
    return sha.stdout.strip() + ("+dirty" if dirty else "")


class BuildPy(build_py):
    def run(self) -> None:
        # before the package data is listed
        vendor_web_assets(required=not getattr(self, "editable_mode", False))
        super().run()
        commit = checkout_commit()
        # from an sdist the file came along as package data, written by Sdist below
        if commit is not None and not getattr(self, "editable_mode", False):
            target = Path(self.build_lib) / COMMIT_FILE
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(commit + "\n")


class Sdist(sdist):
    def run(self) -> None:
        vendor_web_assets()
        super().run()

    def make_release_tree(self, base_dir, files) -> None:
        super().make_release_tree(base_dir, files)
        commit = checkout_commit()
        if commit is not None:
            (Path(base_dir) / COMMIT_FILE).write_text(commit + "\n")


setup(cmdclass={"build_py": BuildPy, "sdist": Sdist})
