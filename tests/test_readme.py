"""The README's curl walk-through, run as written against a real ``helixlab serve``."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
from pathlib import Path

import trimesh

from tests.service import serve

ROOT = Path(__file__).resolve().parents[1]


def walkthrough() -> str:
    text = (ROOT / "README.md").read_text()
    match = re.search(r"<!-- walkthrough -->\n```sh\n(.*?)```", text, flags=re.DOTALL)
    assert match, "the README has no walk-through block"
    return match.group(1)


def test_the_walkthrough_runs_as_written(tmp_path):
    # the commands are written from the repository's root: .venv/bin/helixlab
    (tmp_path / ".venv").symlink_to(Path(sys.executable).parents[1])
    with serve(tmp_path / "data") as server:
        env = {**server.env, "HELIXLAB_URL": server.url, "TOKEN": server.token}
        result = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", walkthrough()],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert "t_s,x_mm,y_mm,z_mm,side_u_px,side_v_px,iso_u_px,iso_v_px," in result.stdout
    # the CSV's group of 17 mm at 1.5 V: the run and its imported track
    assert any(line.startswith("17.0,1.5,2,") for line in lines), result.stdout
    assert "first run: degree 5" in result.stdout and "n 2 imported 1" in result.stdout
    assert lines[-2:] == ["204", "404"], result.stdout
    final = trimesh.load(io.BytesIO((tmp_path / "final.stl").read_bytes()), file_type="stl")
    thick = trimesh.load(io.BytesIO((tmp_path / "thick.stl").read_bytes()), file_type="stl")
    assert final.is_watertight and thick.volume / final.volume > 3.9
    for name in ("fit.json", "reconstruction.json", "models.json"):
        assert (tmp_path / name).stat().st_size > 100
    # the run opens in Foxglove (an MCAP with a summary) and as the paper's figures
    assert (tmp_path / "record.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert (tmp_path / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert b"<svg" in (tmp_path / "shape.svg").read_bytes()[:2000]


def test_the_run_command_is_the_one_tasks_py_knows():
    text = (ROOT / "tasks.py").read_text()
    assert '"run": run' in text and '"test": test' in text
    assert os.access(ROOT / ".ci" / "run", os.R_OK)
