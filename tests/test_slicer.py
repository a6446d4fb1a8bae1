"""The STL meshes as a 3D-printing workflow takes them: PrusaSlicer slices them, admesh finds
them closed (Debian's ``prusa-slicer`` and ``admesh``; ``.ci/run`` installs both).

Without them the tests skip on a developer's machine and fail under CI.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from pipeline.actuator import Actuator
from pipeline.mesh import MeshOptions
from pipeline.model import ReconstructionDocument, export_meshes
from tests.service import helixlab

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "17mm"


def tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        reason = f"{name} is not on PATH: `apt-get install prusa-slicer admesh`"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="module")
def meshes(tmp_path_factory) -> dict[str, Path]:
    """final.stl as `helixlab model` writes it, and the same shape with thickness_scale 4."""
    out = tmp_path_factory.mktemp("slicer") / "model"
    done = helixlab(
        "model",
        "--actuator",
        EXAMPLE / "actuator.json",
        "--tip",
        EXAMPLE / "tip.csv",
        "--out",
        out,
    )
    assert done.returncode == 0, done.stderr
    document = json.loads((out / "reconstruction.json").read_text())
    read = ReconstructionDocument.from_dict(document)
    reconstruction, t_s = read.reconstruction, read.t_s
    actuator = Actuator.from_dict(document["actuator"])
    # what GET .../meshes/final.stl?thickness_scale=4 serves
    thick = export_meshes(reconstruction, t_s, actuator, MeshOptions(thickness_scale=4.0))
    (out / "thick.stl").write_bytes(thick.files["final.stl"])
    return {"final": out / "final.stl", "thick": out / "thick.stl", "rest": out / "rest.stl"}


def admesh_report(path: Path) -> dict[str, float]:
    # admesh echoes the 80-byte header as a C string, running on into whatever bytes follow
    result = subprocess.run(
        [tool("admesh"), str(path)], capture_output=True, timeout=120, text=True, errors="replace"
    )
    assert result.returncode == 0, result.stderr
    report = {}
    for line in result.stdout.splitlines():
        # "Number of parts       :     1        Volume   :  15.267468" and the facet rows
        for key, value in re.findall(r"([A-Za-z][A-Za-z0-9 ]*?)\s*:\s*(-?[0-9.]+)", line):
            report.setdefault(key.strip(), float(value))
    return report


@pytest.mark.parametrize("name", ["final", "thick", "rest"])
def test_admesh_finds_the_mesh_closed_and_clean(meshes, name):
    report = admesh_report(meshes[name])
    assert report["Number of parts"] == 1
    assert report["Total disconnected facets"] == 0
    for problem in ("Degenerate facets", "Edges fixed", "Facets removed", "Facets added"):
        assert report[problem] == 0, problem
    for problem in ("Facets reversed", "Backwards edges", "Normals fixed"):
        assert report[problem] == 0, problem
    assert report["Volume"] > 0


@pytest.mark.parametrize("name", ["final", "thick"])
def test_prusaslicer_slices_the_mesh(meshes, name, tmp_path):
    gcode = tmp_path / f"{name}.gcode"
    result = subprocess.run(
        [tool("prusa-slicer"), "--export-gcode", str(meshes[name]), "--output", str(gcode)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    text = gcode.read_text()
    layers = text.count(";LAYER_CHANGE")
    extrusions = len(re.findall(r"^G1 [^;\n]*E[0-9.]", text, flags=re.MULTILINE))
    # the strip hangs about 5 mm below its clamp: a printer builds it in many layers
    assert layers >= 10, layers
    assert extrusions > 100, extrusions
