"""Copy the web page's 3D library (three.js) and the API docs' pages (Swagger UI, Redoc), all
pinned in package.json, into api/static/vendor/.

    npm ci --prefix tools/web
    python3 tools/web/build.py [--out DIR] [--if-needed]

Only the files the service serves are copied. Of three, the modules the page imports, with
every module they import by a relative path, keeping three's own layout (``build/``,
``examples/jsm/``) so those imports resolve; the page's import map names ``three`` and
``three/addons/``. Of ``swagger-ui-dist`` and ``redoc``, their browser bundles. Each package's
licence travels with its code. A ``manifest.json`` listing the files and the versions is
written last: the service serves the page and the docs only when it and every file it lists
are there. The copy is made beside the target and renamed into place, so a failed build leaves
the old one whole.

``--if-needed`` (what ``setup.py`` runs when a wheel or an sdist is built) keeps a vendor
folder that is whole and made from the pinned versions (an sdist carries one, so building
from it needs no Node.js); otherwise it builds, running ``npm ci`` first when node_modules
does not hold the pinned versions. Needs nothing but Python (and npm when it must install);
exit status 2 with one line on stderr when it cannot.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path, PurePosixPath

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
OUT = ROOT / "api" / "static" / "vendor"

#: the modules the page imports, relative to the three package
ENTRIES = (
    "build/three.module.js",
    "examples/jsm/loaders/GLTFLoader.js",
    "examples/jsm/controls/OrbitControls.js",
)
#: per package, what is copied as it is (the licence travels with the code); three also gets
#: the closure of ENTRIES
FILES = {
    "three": ("LICENSE", "package.json"),
    # /docs: the bundle carries every plugin; the standalone preset (a top bar that loads
    # other URLs) is left out on purpose
    "swagger-ui-dist": (
        "swagger-ui-bundle.js",
        "swagger-ui.css",
        "LICENSE",
        "NOTICE",
        "package.json",
    ),
    # /redoc: the standalone bundle has React and the rest inside
    "redoc": (
        "bundles/redoc.standalone.js",
        "bundles/redoc.standalone.js.LICENSE.txt",
        "LICENSE",
        "package.json",
    ),
}

# static imports and re-exports by a relative path: `from './x.js'`, `import '../y.js'`
RELATIVE_IMPORT = re.compile(r"""\b(?:from|import)\s*['"](\.{1,2}/[^'"]+)['"]""")


class BuildError(Exception):
    pass


def pinned_versions(package_json: Path) -> dict[str, str]:
    """The exact version of each vendored package that ``package_json`` pins."""
    dependencies = json.loads(package_json.read_text())["dependencies"]
    pins = {}
    for name in FILES:
        version = dependencies.get(name, "")
        if not re.fullmatch(r"\d+\.\d+\.\d+", version):
            raise BuildError(
                f"{package_json.name} must pin {name} to an exact version, not {version!r}"
            )
        pins[name] = version
    return pins


def module_closure(package: Path, entries: tuple[str, ...]) -> list[str]:
    """``entries`` and every module they reach through relative imports, as paths relative to
    ``package`` (POSIX form), sorted."""
    seen: set[str] = set()
    todo = list(entries)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        source = package / name
        if not source.is_file():
            raise BuildError(f"three has no {name} (imported by the page or one of its modules)")
        seen.add(name)
        here = PurePosixPath(name).parent
        for target in RELATIVE_IMPORT.findall(source.read_text(encoding="utf-8")):
            todo.append(_normalise(here / target))
    return sorted(seen)


def _normalise(path: PurePosixPath) -> str:
    parts: list[str] = []
    for part in path.parts:
        if part == "..":
            if not parts:
                raise BuildError(f"an import leaves the three package: {path}")
            parts.pop()
        elif part != ".":
            parts.append(part)
    return "/".join(parts)


def installed_version(modules: Path, name: str) -> str | None:
    """The version of ``name`` in the node_modules folder ``modules``, or None."""
    try:
        return json.loads((modules / name / "package.json").read_text())["version"]
    except (OSError, ValueError, KeyError):
        return None


def build(modules: Path, out: Path, versions: dict[str, str]) -> list[str]:
    """Copy the served files of the packages in ``modules`` into ``out/<package>/``.

    Parameters
    ----------
    modules : Path
        The node_modules folder.
    out : Path
        The vendor folder; replaced whole.
    versions : dict of str to str
        The versions package.json pins; the installed ones must be them.

    Returns
    -------
    list of str
        The files written, relative to ``out``.
    """
    files = []
    for name, version in versions.items():
        installed = installed_version(modules, name)
        if installed is None:
            raise BuildError(f"{name} is not installed: run npm ci --prefix tools/web first")
        if installed != version:
            raise BuildError(
                f"node_modules has {name} {installed}, package.json pins {version}: "
                "run npm ci --prefix tools/web"
            )
        names = FILES[name]
        if name == "three":
            names = (*module_closure(modules / name, ENTRIES), *names)
        files += [f"{name}/{file}" for file in names]
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".vendor-", dir=out.parent))
    try:
        for name in files:
            source, target = modules / name, staging / name
            if not source.is_file():
                raise BuildError(f"{name} is not in node_modules")
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
        manifest = {**versions, "files": files}
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
        old = out.with_name(f".{out.name}-old")
        shutil.rmtree(old, ignore_errors=True)
        if out.exists():
            out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return files


def stale(out: Path, versions: dict[str, str]) -> str | None:
    """Why the vendor folder ``out`` is not a whole build of ``versions``, or None when it is."""
    try:
        manifest = json.loads((out / "manifest.json").read_text())
        files = manifest["files"]
    except FileNotFoundError:
        return f"no {out.name}/manifest.json"
    except (OSError, ValueError, KeyError, TypeError):
        return f"{out.name}/manifest.json is unreadable"
    built = {name: manifest.get(name) for name in versions}
    if built != versions:
        return f"{out.name} holds {built}, package.json pins {versions}"
    absent = [name for name in files if not (out / name).is_file()]
    return f"{out.name} lacks {', '.join(absent)}" if absent else None


def npm_ci() -> None:
    """``npm ci`` in tools/web: the pinned packages, as package-lock.json records them."""
    npm = shutil.which("npm")
    if npm is None:
        raise BuildError(
            "the web page's assets are not built and npm is not on PATH: install Node.js >= 20 "
            "(or build from helixlab's sdist, which carries them)"
        )
    command = [npm, "ci", "--prefix", str(HERE), "--no-audit", "--no-fund", "--loglevel=error"]
    print("tools/web/build.py: " + " ".join(command[1:]), file=sys.stderr)
    if subprocess.run(command, stdout=sys.stderr).returncode != 0:
        raise BuildError("npm ci --prefix tools/web failed (see above)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help="the vendor folder to (re)write")
    parser.add_argument(
        "--if-needed",
        action="store_true",
        help="keep a whole vendor folder of the pinned versions; npm ci if node_modules lacks them",
    )
    args = parser.parse_args(argv)
    modules = HERE / "node_modules"
    try:
        versions = pinned_versions(HERE / "package.json")
        if args.if_needed:
            if stale(args.out, versions) is None:
                print(f"tools/web/build.py: {args.out} is up to date")
                return 0
            if any(installed_version(modules, n) != v for n, v in versions.items()):
                npm_ci()
        files = build(modules, args.out, versions)
    except (BuildError, OSError, ValueError, KeyError) as e:
        print(f"tools/web/build.py: {e}", file=sys.stderr)
        return 2
    print(f"tools/web/build.py: {len(files)} files of {', '.join(versions)} in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
