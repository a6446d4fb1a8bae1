"""Copy the web page's 3D library (three.js, pinned in package.json) into api/static/vendor/.

    npm ci --prefix tools/web
    python3 tools/web/build.py [--out DIR]

Only the modules the page imports are copied, with every module they import by a relative
path, keeping three's own layout (``build/``, ``examples/jsm/``) so those imports resolve; the
page's import map names ``three`` and ``three/addons/``. A ``manifest.json`` listing the files
is written last: the service serves the page only when it and every file it lists are there.
The copy is made beside the target and renamed into place, so a failed build leaves the old
one whole. Needs nothing but Python; exit status 2 with one line on stderr when it cannot.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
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
#: copied as they are (the licence travels with the code)
EXTRAS = ("LICENSE", "package.json")

# static imports and re-exports by a relative path: `from './x.js'`, `import '../y.js'`
RELATIVE_IMPORT = re.compile(r"""\b(?:from|import)\s*['"](\.{1,2}/[^'"]+)['"]""")


class BuildError(Exception):
    pass


def pinned_version(package_json: Path) -> str:
    """The exact version of three that ``package_json`` pins."""
    version = json.loads(package_json.read_text())["dependencies"]["three"]
    if not re.fullmatch(r"\d+\.\d+\.\d+", version):
        raise BuildError(f"{package_json.name} must pin three to an exact version, not {version}")
    return version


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


def build(package: Path, out: Path, version: str) -> list[str]:
    """Copy the page's modules of the three package at ``package`` into ``out/three/``.

    Parameters
    ----------
    package : Path
        The installed package (``node_modules/three``).
    out : Path
        The vendor folder; replaced whole.
    version : str
        The version package.json pins; the installed one must be it.

    Returns
    -------
    list of str
        The files written, relative to ``out``.
    """
    installed = json.loads((package / "package.json").read_text())["version"]
    if installed != version:
        raise BuildError(
            f"node_modules has three {installed}, package.json pins {version}: "
            "run npm ci --prefix tools/web"
        )
    files = [f"three/{name}" for name in (*module_closure(package, ENTRIES), *EXTRAS)]
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".vendor-", dir=out.parent))
    try:
        for name in files:
            target = staging / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(package / name.removeprefix("three/"), target)
        manifest = {"three": version, "files": files}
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help="the vendor folder to (re)write")
    args = parser.parse_args(argv)
    package = HERE / "node_modules" / "three"
    try:
        if not (package / "package.json").is_file():
            raise BuildError("three is not installed: run npm ci --prefix tools/web first")
        files = build(package, args.out, pinned_version(HERE / "package.json"))
    except (BuildError, OSError, ValueError, KeyError) as e:
        print(f"tools/web/build.py: {e}", file=sys.stderr)
        return 2
    print(f"tools/web/build.py: {len(files)} files of three in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
