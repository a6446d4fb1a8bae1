"""The package as a user installs it: the sdist and the wheel built from the checkout, a
wheel built again from the sdist with no npm on PATH, and that wheel installed in a fresh
virtualenv outside the checkout, where ``helixlab serve`` migrates, runs a synthetic
experiment, and serves the web page and the API docs to headless Chromium.

Offline and quick: the builds use this virtualenv's setuptools (``--no-build-isolation``:
nothing is downloaded), and the fresh virtualenv gets no copies of the dependencies, only a
``.pth`` file naming this virtualenv's site-packages, appended after its own. Its own
site-packages holds the wheel's packages, which come first; the editable install of the
checkout that this virtualenv may have stays inert (a ``.pth`` file is read only in a
site-packages folder itself, not in a folder another ``.pth`` names).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

import httpx
import pytest

from api.routes import web
from tests.service import API, Server, free_port, wait_healthy
from tests.test_web import CHROMIUM, CHROMIUM_ARGS, required

ROOT = Path(__file__).resolve().parents[1]
#: what the service needs at run time, besides the Python modules
RUNTIME_FILES = {
    "migrations/env.py",
    "migrations/script.py.mako",
    "migrations/versions/0001_initial_schema.py",
    "api/static/index.html",
    "api/static/vendor/manifest.json",
    "api/static/vendor/three/build/three.module.js",
    "api/static/vendor/swagger-ui-dist/swagger-ui-bundle.js",
    "api/static/vendor/redoc/bundles/redoc.standalone.js",
    "api/py.typed",
    "services/py.typed",
    "pipeline/py.typed",
}
#: every module of the checkout's packages: a subpackage the package list misses (services'
#: storage/, media/, jobs/, cli/) would be left out of the wheel without a word
MODULES = {
    path.relative_to(ROOT).as_posix()
    for package in ("api", "services", "pipeline", "helixlab", "migrations")
    for path in (ROOT / package).rglob("*.py")
}


def run(*args, **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [str(a) for a in args], capture_output=True, text=True, timeout=300, **kwargs
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    return result


def pip_wheel(source: Path, out: Path, **kwargs) -> Path:
    run(
        sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
        "-q", "-w", out, source, **kwargs,
    )  # fmt: skip
    (wheel,) = out.glob("helixlab-*.whl")
    return wheel


def clean_env(**extra: str) -> dict[str, str]:
    """This process's environment without what would point a child back at the checkout or
    at the test's PostgreSQL and Redis."""
    drop = {"PYTHONPATH", "DATABASE_URL", "REDIS_URL", "VIRTUAL_ENV"}
    env = {k: v for k, v in os.environ.items() if k not in drop and not k.startswith("HELIXLAB_")}
    return {**env, **extra}


@pytest.fixture(scope="module")
def dist(tmp_path_factory) -> dict[str, Path]:
    """The sdist and the wheel of the checkout, and the wheel built from the sdist."""
    for module in ("setuptools", "wheel"):
        try:
            __import__(module)
        except ImportError:
            required(f"{module} in this virtualenv (the dev extras)", False)
    required(
        "the web assets (tools/web/build.py) or npm to build them",
        web.vendor_missing() is None or bool(shutil.which("npm")),
    )
    out = tmp_path_factory.mktemp("dist")
    wheel = pip_wheel(ROOT, out / "wheel")
    sdist_dir = out / "sdist"
    built = run(
        sys.executable, "-c",
        "import sys; from setuptools import build_meta; print(build_meta.build_sdist(sys.argv[1]))",
        sdist_dir, cwd=ROOT,
    )  # fmt: skip
    sdist = sdist_dir / built.stdout.strip().splitlines()[-1]
    with tarfile.open(sdist) as archive:
        archive.extractall(out / "unpacked", filter="data")
    (unpacked,) = (out / "unpacked").iterdir()
    # no npm, no node: an sdist builds from the assets it carries
    bare = out / "bare-bin"
    bare.mkdir()
    (bare / "python").symlink_to(sys.executable)
    from_sdist = pip_wheel(unpacked, out / "from-sdist", env=clean_env(PATH=str(bare)))
    return {"wheel": wheel, "sdist": sdist, "from_sdist": from_sdist}


def wheel_files(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as archive:
        return {n for n in archive.namelist() if ".dist-info/" not in n}


def test_the_wheel_and_the_sdist_carry_what_the_service_needs(dist):
    files = wheel_files(dist["wheel"])
    assert files >= RUNTIME_FILES, sorted(RUNTIME_FILES - files)
    assert files >= MODULES, sorted(MODULES - files)
    # every file the vendor manifest lists, and nothing of node_modules or tests
    vendored = {f for f in files if f.startswith("api/static/vendor/")}
    with zipfile.ZipFile(dist["wheel"]) as archive:
        manifest = json.loads(archive.read("api/static/vendor/manifest.json"))
        metadata = archive.read(f"helixlab-{_version(dist['wheel'])}.dist-info/METADATA").decode()
        licence = [n for n in archive.namelist() if ".dist-info/" in n and n.endswith("LICENSE")]
    assert vendored == {f"api/static/vendor/{f}" for f in [*manifest["files"], "manifest.json"]}
    assert not [f for f in files if "node_modules" in f or f.startswith("tests/")]
    assert "License: MIT" in metadata and licence
    # the sdist holds every file of the wheel, and the script that checks the assets
    with tarfile.open(dist["sdist"]) as archive:
        names = archive.getnames()
    prefix = names[0].split("/")[0]
    in_sdist = {n.removeprefix(prefix + "/") for n in names}
    assert files <= in_sdist, sorted(files - in_sdist)
    assert {"tools/web/build.py", "tools/web/package-lock.json", "LICENSE", "setup.py"} <= in_sdist
    # and the wheel built from it, without npm, is the same files
    assert wheel_files(dist["from_sdist"]) == files


def _version(wheel: Path) -> str:
    return wheel.name.split("-")[1]


@pytest.fixture(scope="module")
def installed(dist, tmp_path_factory) -> Path:
    """A fresh virtualenv outside the checkout with the wheel built from the sdist; its bin/."""
    venv = tmp_path_factory.mktemp("venv") / "env"
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    python = venv / "bin" / "python"
    site = Path(
        run(python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))").stdout.strip()
    )
    ours = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "zz-helixlab-test-dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")
    run(
        sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index",
        "-q", dist["from_sdist"], env=clean_env(),
    )  # fmt: skip
    where = run(
        python, "-c", "import api, migrations, services; print(services.__file__)",
        cwd=venv.parent, env=clean_env(),
    ).stdout.strip()  # fmt: skip
    assert Path(where).is_relative_to(site), where  # the wheel's, not the checkout's
    return venv / "bin"


@pytest.fixture(scope="module")
def server(installed, tmp_path_factory):
    """``helixlab serve`` of the installed wheel, run from an empty folder outside the
    checkout."""
    home = tmp_path_factory.mktemp("home")
    env = clean_env(HELIXLAB_DATA_DIR=str(home / "data"))
    port = free_port()
    with open(home / "serve.log", "w+") as log:
        process = subprocess.Popen(
            [str(installed / "helixlab"), "serve", "--port", str(port)],
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            env=env,
            cwd=home,
        )
        url = f"http://127.0.0.1:{port}"
        token = ""
        for _ in range(2):
            line = process.stdout.readline()
            if line.startswith("write token:"):
                token = line.split(":", 1)[1].strip()
        try:
            wait_healthy(url, process)
        except (RuntimeError, TimeoutError):
            log.seek(0)
            pytest.fail(f"the installed helixlab does not serve:\n{log.read()[-3000:]}")
        running = Server(process, url, token, env)
        try:
            yield running
        finally:
            running.stop()


def test_the_installed_wheel_names_the_commit_it_was_built_from(installed, tmp_path):
    """Outside any checkout, --version (and so the provenance) still names the commit: the
    sdist carries it in services/_commit.txt, and the wheel built from it too."""
    from services.version import commit

    shown = run(installed / "helixlab", "--version", cwd=tmp_path).stdout.strip()
    assert commit() != "unknown"
    assert shown.endswith(f"(commit {commit()})"), shown


def test_the_installed_wheel_serves_a_run_the_page_and_the_docs(installed, server, tmp_path):
    run(
        installed / "helixlab", "synth", "--outer-diameter-mm", "17", "--voltage-v", "1.5",
        "--out", tmp_path / "run", "--duration-s", "3", cwd=tmp_path, env=server.env,
    )  # fmt: skip
    posted = server.post_experiment(tmp_path / "run")
    assert posted.status_code == 202, posted.text
    job = server.wait(posted.json()["job_id"], timeout=240)
    assert job["status"] == "succeeded", job
    mesh = server.client.get(f"/experiments/{posted.json()['experiment_id']}/meshes/final.glb")
    assert mesh.status_code == 200 and mesh.content.startswith(b"glTF")
    schema = httpx.get(server.url + API + "/schemas/metadata.json")
    assert schema.status_code == 200 and schema.json()["examples"]

    required(str(CHROMIUM), CHROMIUM.exists())
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True
        )
        try:
            page = browser.new_page()
            page.set_default_timeout(60_000)
            urls, problems = [], []
            page.on("request", lambda r: urls.append(r.url))
            page.on("pageerror", lambda e: problems.append(str(e)))
            response = page.goto(server.url + "/")
            assert response.status == 200, response.text()[:500]
            page.wait_for_selector("#token-form input[name=token]")
            # the import map's three.js loads from the wheel's vendor folder
            revision = page.evaluate("async () => (await import('three')).REVISION")
            assert revision and revision.isdigit(), revision
            page.fill("#token-form input[name=token]", server.token)
            page.click("#token-form button[type=submit]")
            page.wait_for_selector("#experiments tr[data-status=succeeded]")

            response = page.goto(server.url + "/docs")
            assert response.status == 200
            page.wait_for_selector(".opblock")
            assert page.locator(".opblock").count() > 20
            assert problems == []
            assert all(u.startswith((server.url, "blob:", "data:")) for u in urls), set(urls)
        finally:
            browser.close()


def test_without_the_assets_or_npm_the_build_says_what_to_install(tmp_path):
    # build.py as setup.py runs it, in a tools/web of its own: pins, no node_modules, no npm
    web_dir = tmp_path / "tools" / "web"
    web_dir.mkdir(parents=True)
    (web_dir / "build.py").write_text((ROOT / "tools" / "web" / "build.py").read_text())
    (web_dir / "package.json").write_text((ROOT / "tools" / "web" / "package.json").read_text())
    bare = tmp_path / "bin"
    bare.mkdir()
    result = subprocess.run(
        [sys.executable, str(web_dir / "build.py"), "--if-needed"],
        capture_output=True,
        text=True,
        env=clean_env(PATH=str(bare)),
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.count("\n") == 1, result.stderr
    assert "npm is not on PATH" in result.stderr and "Node.js" in result.stderr
    assert not (tmp_path / "api" / "static" / "vendor").exists()
