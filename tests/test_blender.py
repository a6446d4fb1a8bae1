"""The meshes as Blender imports them: its own glTF importer (``bpy`` from PyPI), not ours.

Blender's Python module pins its own numpy, so it lives in a virtualenv of its own
(``tools/blender/requirements.txt``; ``.ci/run`` makes it as ``.venv-blender``, or name one with
``HELIXLAB_BLENDER_PYTHON``). Without it the tests skip on a developer's machine and fail
under CI, so a missing Blender can never pass unnoticed there.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.actuator import Actuator
from pipeline.mesh import MeshOptions, mesh_stations, strip_vertices
from pipeline.model import ReconstructionDocument, rest_helix
from tests.service import helixlab

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "17mm"
INSPECT = ROOT / "tools" / "blender" / "inspect_glb.py"
#: what the README promises for the animated .glb, mm
MAX_ERROR_MM = 0.01


def blender_python() -> Path:
    named = os.environ.get("HELIXLAB_BLENDER_PYTHON")
    python = Path(named) if named else ROOT / ".venv-blender" / "bin" / "python"
    if not python.exists():
        reason = (
            f"no Blender Python at {python}: make one with `python3 -m venv .venv-blender && "
            ".venv-blender/bin/pip install -r tools/blender/requirements.txt`"
        )
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return python


def blender_import(path: Path, out: Path, times=()) -> dict[str, np.ndarray]:
    result = subprocess.run(
        [str(blender_python()), str(INSPECT), str(path), str(out), *map(repr, times)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    with np.load(out) as data:
        return dict(data)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("blender") / "model"
    helixlab(
        "model",
        "--actuator",
        str(EXAMPLE / "actuator.json"),
        "--tip",
        str(EXAMPLE / "tip.csv"),
        "--out",
        str(out),
    )
    return out


def test_final_glb_comes_in_upright_at_its_size(run, tmp_path):
    imported = blender_import(run / "final.glb", tmp_path / "final.npz")
    # Blender's world is z up, as the base frame: the same box as the STL's, in metres
    stl = trimesh.load(run / "final.stl")
    np.testing.assert_allclose(imported["bbox_min"] * 1000, stl.bounds[0], atol=1e-4)
    np.testing.assert_allclose(imported["bbox_max"] * 1000, stl.bounds[1], atol=1e-4)
    # the strip hangs below the clamp: z spans most of its height, not its width
    height = stl.bounds[1, 2] - stl.bounds[0, 2]
    assert height > 3.0


def test_animated_glb_plays_every_frame_within_its_tolerance(run, tmp_path):
    document = json.loads((run / "reconstruction.json").read_text())
    read = ReconstructionDocument.from_dict(document)
    reconstruction, t_s = read.reconstruction, read.t_s
    actuator = Actuator.from_dict(document["actuator"])
    # the stations and vertices pipeline.model.export_meshes animates
    options = MeshOptions()
    rest = rest_helix(actuator)
    s = max(mesh_stations(reconstruction.helix, options), mesh_stations(rest, options), key=len)
    thickness = options.thickness(actuator.thickness_mm)
    expected = strip_vertices(reconstruction.helix, s, actuator.width_mm, thickness)
    expected_rest = strip_vertices(rest, s, actuator.width_mm, thickness)[0]

    imported = blender_import(run / "animated.glb", tmp_path / "animated.npz", t_s.tolist())
    assert imported["vertices"].shape == expected.shape
    # before the first key Blender shows the base mesh: the rest shape, upright
    np.testing.assert_allclose(imported["rest"] * 1000, expected_rest, atol=1e-4)
    error = np.linalg.norm(imported["vertices"] * 1000 - expected, axis=-1)
    # Blender clamps shape-key values to [0, 1]: negative morph weights would show here
    assert error.max() <= MAX_ERROR_MM, (error.max(), np.unravel_index(error.argmax(), error.shape))
