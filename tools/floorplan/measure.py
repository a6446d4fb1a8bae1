"""Figures of the code's floor plan: the longest functions, the deepest import chain in services/.

Run from the repository's root: ``python tools/floorplan/measure.py``. The repeated blocks come
from the project's ``duplicates`` tool, which is not part of the repository.
"""

from __future__ import annotations

import ast
import functools
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
PACKAGES = ("api", "services", "pipeline", "helixlab")


def modules() -> dict[str, pathlib.Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def longest_functions(found: dict[str, pathlib.Path], most: int) -> list[tuple[int, str]]:
    lengths = []
    for name, path in found.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lengths.append((node.end_lineno - node.lineno + 1, f"{name}.{node.name}"))
    return sorted(lengths, reverse=True)[:most]


def imports_at_start(found: dict[str, pathlib.Path], name: str) -> set[str]:
    """The modules of ours that ``name`` imports at module level (not inside functions)."""
    tree = ast.parse(found[name].read_text())
    package = name if found[name].name == "__init__.py" else name.rpartition(".")[0]
    targets = set()
    for node in tree.body:
        statements = [node]
        if isinstance(node, ast.If):  # ``if TYPE_CHECKING:`` imports do not run
            continue
        if isinstance(node, ast.Try):
            statements = node.body
        for statement in statements:
            if isinstance(statement, ast.Import):
                targets.update(alias.name for alias in statement.names)
            elif isinstance(statement, ast.ImportFrom):
                base = statement.module or ""
                if statement.level:
                    parent = package.split(".")[: len(package.split(".")) - statement.level + 1]
                    base = ".".join(parent + ([base] if base else []))
                targets.add(base)
                targets.update(f"{base}.{alias.name}" for alias in statement.names)
    return {target for target in targets if target in found and target != name}


def deepest_chain(found: dict[str, pathlib.Path], within: str) -> list[str]:
    inside = {name for name in found if name == within or name.startswith(within + ".")}

    @functools.cache
    def chain(name: str) -> tuple[str, ...]:
        below = [chain(target) for target in imports_at_start(found, name) if target in inside]
        return (name, *max(below, key=len, default=()))

    return list(max((chain(name) for name in sorted(inside)), key=len))


def main() -> None:
    sys.setrecursionlimit(10_000)
    found = modules()
    print("longest functions (lines):")
    for lines, name in longest_functions(found, 5):
        print(f"  {lines:4d}  {name}")
    path = deepest_chain(found, "services")
    print(f"deepest import chain inside services/ ({len(path)} modules):")
    print("  " + " -> ".join(path))


if __name__ == "__main__":
    main()
