"""``helixlab model`` end to end: the installed console script on real files."""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from helixlab.names import MESH_NAMES
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
HELIXLAB = Path(sys.executable).with_name("helixlab")
OUTPUTS = {"fit.json", "reconstruction.json", *MESH_NAMES}


def helixlab(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(HELIXLAB), *map(str, args)], capture_output=True, text=True, timeout=300
    )


def model(case: Path, out: Path) -> None:
    """``helixlab model`` on one bundled example, as the README gives it."""
    result = helixlab(
        "model",
        "--actuator",
        case / "actuator.json",
        "--tip",
        case / "tip.csv",
        "--voltage-v",
        "1.5",
        "--out",
        out,
    )
    assert result.returncode == 0, result.stderr


@pytest.fixture(scope="module", params=sorted(p.name for p in EXAMPLES.glob("*mm")))
def example(request, tmp_path_factory):
    case = EXAMPLES / request.param
    out = tmp_path_factory.mktemp("model") / request.param
    model(case, out)
    return case, out


def test_model_writes_every_output(example):
    _, out = example
    assert {p.name for p in out.iterdir()} == OUTPUTS


def test_fit_and_reconstruction_match_the_truth_the_example_was_made_from(example):
    case, out = example
    actuator = PAPER_ACTUATORS[float(case.name.removesuffix("mm"))]
    response = StepResponse()
    fit = json.loads((out / "fit.json").read_text())
    assert fit["degree"] == 5 and fit["voltage_v"] == 1.5
    assert fit["onset_s"] == pytest.approx(response.onset_s, abs=1 / 30)
    assert max(fit["rmse_mm"].values()) < 0.1  # a quintic through a first-order rise
    rec = json.loads((out / "reconstruction.json").read_text())
    assert rec["model"] == "fixed-length" and rec["links"] == 60
    # the last second, averaged: 0.02 mm of tracking noise on each tip moves each frame's shape
    last = rec["frames"][-30:]
    truth = response.helix(actuator, np.array([f["t_s"] for f in last]))
    for name, tolerance in (("height_mm", 0.01), ("outer_radius_mm", 0.01), ("coils", 0.005)):
        measured = np.mean([f[name] for f in last])
        assert measured == pytest.approx(np.mean(getattr(truth, name)), abs=tolerance), name
    assert all(f["arc_length_mm"] == pytest.approx(actuator.rest_length_mm, rel=1e-9) for f in last)
    assert len(rec["final_backbone_mm"]) == 61


def test_meshes_are_printable(example):
    case, out = example
    actuator = PAPER_ACTUATORS[float(case.name.removesuffix("mm"))]
    volume = actuator.width_mm * actuator.thickness_mm * actuator.rest_length_mm
    for name in ("final.stl", "rest.stl"):
        mesh = trimesh.load(out / name)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume == pytest.approx(volume, rel=0.005)
    glb = trimesh.load(io.BytesIO((out / "final.glb").read_bytes()), file_type="glb", force="mesh")
    assert glb.is_watertight


def test_model_is_byte_identical_when_run_again(example, tmp_path):
    case, out = example
    again = tmp_path / "again"
    model(case, again)
    for name in OUTPUTS:
        assert (again / name).read_bytes() == (out / name).read_bytes(), name


def _good_inputs(tmp_path: Path) -> tuple[Path, Path]:
    actuator = tmp_path / "actuator.json"
    tip = tmp_path / "tip.csv"
    shutil.copy(EXAMPLES / "17mm" / "actuator.json", actuator)
    shutil.copy(EXAMPLES / "17mm" / "tip.csv", tip)
    return actuator, tip


def _edit_csv(path: Path, line: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line] = text
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("break_it", "extra", "message"),
    [
        (lambda a, t: t.write_text("t_s,x_mm,y_mm\n0,1,2\n"), [], "missing column.*z_mm"),
        (lambda a, t: _edit_csv(t, 5, "0.133333,8.0,abc,0.0"), [], "line 6: y_mm is not a number"),
        (lambda a, t: _edit_csv(t, 5, "0.0,8.0,0.0,0.0"), [], "strictly increasing"),
        (lambda a, t: _edit_csv(t, 5, "0.133333,8.0,nan,0.0"), [], "y_mm is not finite"),
        (lambda a, t: None, ["--model", "stretchy"], "invalid choice: 'stretchy'"),
        (lambda a, t: None, ["--links", "0"], "must be at least 1"),
        (
            lambda a, t: a.write_text(json.dumps({"outer_diameter_mm": 17, "width_mm": -1})),
            [],
            "width_mm must be positive",
        ),
        (
            lambda a, t: a.write_text(json.dumps({"outer_diameter_mm": 8.5, "width_mm": 1.0})),
            [],
            "overlaps itself at rest",
        ),
        (lambda a, t: a.write_text("{not json"), [], "actuator .* is not valid JSON"),
        (lambda a, t: t.write_text("t_s,x_mm,y_mm,z_mm\n0,8,0,0\n"), [], "at least 2 needed"),
        (lambda a, t: t.unlink(), [], "cannot read tip track"),
    ],
    ids=[
        "missing-column",
        "non-numeric",
        "time-back",
        "nan",
        "unknown-model",
        "links",
        "negative-width",
        "overlapping-spiral",
        "bad-json",
        "one-frame",
        "no-file",
    ],
)
def test_bad_input_is_one_line_exit_2_and_no_output(tmp_path, break_it, extra, message):
    actuator, tip = _good_inputs(tmp_path)
    break_it(actuator, tip)
    out = tmp_path / "out"
    result = helixlab("model", "--actuator", actuator, "--tip", tip, "--out", out, *extra)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert re.search(message, lines[0]), lines[0]
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_a_failed_run_leaves_an_earlier_output_folder_as_it_was(tmp_path):
    actuator, tip = _good_inputs(tmp_path)
    out = tmp_path / "out"
    assert helixlab("model", "--actuator", actuator, "--tip", tip, "--out", out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    _edit_csv(tip, 3, "0.1,8.0,oops,0.0")
    assert helixlab("model", "--actuator", actuator, "--tip", tip, "--out", out).returncode == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_lost_frames_are_left_out_and_extra_columns_ignored(tmp_path):
    actuator, tip = _good_inputs(tmp_path)
    lines = tip.read_text().splitlines()
    header = lines[0] + ",confidence"
    rows = [row + ",1.0" for row in lines[1:]]
    rows[50] = rows[50].split(",")[0] + ",,,,0.0"  # a lost frame, as helixlab track writes it
    tip.write_text("\n".join([header, *rows]) + "\n")
    out = tmp_path / "out"
    result = helixlab(
        "model", "--actuator", actuator, "--tip", tip, "--out", out, "--onset-s", "1.0"
    )
    assert result.returncode == 0, result.stderr
    rec = json.loads((out / "reconstruction.json").read_text())
    assert len(rec["frames"]) == len(rows) - 1
    assert json.loads((out / "fit.json").read_text())["onset_s"] == 1.0
