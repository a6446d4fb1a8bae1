"""setuptools hooks: every wheel and sdist carries the built web assets.

The page's three.js and the API docs' Swagger UI and Redoc are npm packages pinned in
tools/web; ``tools/web/build.py --if-needed`` copies the files the service serves into
``api/static/vendor/`` before the package data is collected. It keeps a vendor folder that is
whole and of the pinned versions (an sdist carries one, so a wheel built from an sdist needs
no Node.js), runs ``npm ci`` when node_modules lacks them, and fails the build naming what is
missing when neither npm nor the built files are there (an editable install only warns: the
checkout's page then says how to build them). Everything else is in pyproject.toml.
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


class BuildPy(build_py):
    def run(self) -> None:
        # before the package data is listed
        vendor_web_assets(required=not getattr(self, "editable_mode", False))
        super().run()


class Sdist(sdist):
    def run(self) -> None:
        vendor_web_assets()
        super().run()


setup(cmdclass={"build_py": BuildPy, "sdist": Sdist})
