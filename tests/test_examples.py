"""The bundled examples are what their generator writes, and the README's commands exist."""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

import generate  # noqa: E402  (examples/ is not a package)


def test_committed_examples_are_what_the_generator_writes():
    for relative, data in generate.example_files().items():
        assert (ROOT / "examples" / relative).read_bytes() == data, relative


def test_readme_first_screen_gives_the_two_commands_ci_runs():
    readme = (ROOT / "README.md").read_text()
    first_screen = "\n".join(readme.splitlines()[:30])
    commands = re.findall(r"^python3 tasks\.py \w+$", first_screen, flags=re.MULTILINE)
    assert commands == ["python3 tasks.py run", "python3 tasks.py test"]
    assert "python3 tasks.py test" in (ROOT / ".ci" / "run").read_text()
