"""Inputs that look fine and are not: raw elementary streams (timed by the rate they state,
or refused), calibrations in metres, through ``helixlab track`` on real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.metadata import cameras_in_base_frame, parse_metadata

HELIXLAB = Path(sys.executable).with_name("helixlab")
FPS = 20


def helixlab(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(HELIXLAB), *map(str, args)], capture_output=True, text=True, timeout=600
    )


def decoded(path: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    images = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        images.append(image)
    capture.release()
    return images


def raw_h264(source: Path, path: Path, fps: int) -> Path:
    """``source``'s frames as a raw H.264 stream (no container) stating ``fps`` in its SPS."""
    av = pytest.importorskip("av")
    images = decoded(source)
    with av.open(str(path), "w", format="h264") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = images[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "12"}
        for image in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="bgr24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def raw_mjpeg(source: Path, path: Path) -> Path:
    images = decoded(source)
    height, width = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (width, height))
    for image in images:
        writer.write(image)
    writer.release()
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    # 640×480: smaller frames at 20 fps lose the tip in more frames than the gate allows
    root = tmp_path_factory.mktemp("inputs")
    result = helixlab(
        "synth",
        "--outer-diameter-mm",
        "17",
        "--voltage-v",
        "1.5",
        "--out",
        root / "run",
        "--duration-s",
        "2",
        "--fps",
        FPS,
    )
    assert result.returncode == 0, result.stderr
    return root / "run"


def track(run: Path, side: Path, iso: Path, out: Path, metadata: Path | None = None):
    return helixlab(
        "track",
        "--side",
        side,
        "--iso",
        iso,
        "--metadata",
        metadata or run / "metadata.json",
        "--out",
        out,
    )


def test_raw_h264_streams_are_timed_at_the_rate_they_state(run, tmp_path):
    # FFmpeg would read them at 25 fps: times 20 % short, and every quality gate passed
    side = raw_h264(run / "side.mp4", tmp_path / "side.h264", FPS)
    iso = raw_h264(run / "iso.mp4", tmp_path / "iso.h264", FPS)
    result = track(run, side, iso, tmp_path / "out")
    assert result.returncode == 0, result.stderr
    document = json.loads((tmp_path / "out" / "track.json").read_text())
    t_s = [frame["t_s"] for frame in document["frames"]]
    np.testing.assert_allclose(t_s, np.arange(len(t_s)) / FPS, atol=1e-9)
    truth = json.loads((run / "truth.json").read_text())["frames"]
    assert len(t_s) == len(truth)
    np.testing.assert_allclose(t_s, [f["t_s"] for f in truth], atol=1e-9)


def test_a_raw_stream_stating_no_rate_is_one_line_asking_for_a_container(run, tmp_path):
    side = raw_mjpeg(run / "side.mp4", tmp_path / "side.mjpeg")
    result = track(run, side, run / "iso.mp4", tmp_path / "out")
    assert result.returncode == 2
    (line,) = result.stderr.splitlines()
    assert "side video: a raw MJPEG stream states no frame rate" in line
    assert "container" in line and not (tmp_path / "out").exists()


def placed(text: bytes) -> dict:
    """The metadata's cameras in the base frame, as a run takes them (and checks them)."""
    metadata = parse_metadata(text)
    return cameras_in_base_frame(metadata, metadata.cameras.model_dump())[0]


def metres(metadata: dict) -> dict:
    """The metadata as an anipose calibration in metres would give it."""
    for camera in metadata["cameras"].values():
        camera["t"] = [v / 1000 for v in camera["t"]]
    return metadata


def test_cameras_in_metres_are_refused_asking_for_millimetres(run, tmp_path):
    metadata = metres(json.loads((run / "metadata.json").read_text()))
    with pytest.raises(ValueError, match=r"cameras\.side: 0\.0\d+ mm from the actuator"):
        placed(json.dumps(metadata).encode())
    (tmp_path / "metres.json").write_text(json.dumps(metadata))
    result = track(
        run, run / "side.mp4", run / "iso.mp4", tmp_path / "out", tmp_path / "metres.json"
    )
    assert result.returncode == 2
    (line,) = result.stderr.splitlines()
    assert "give t in millimetres" in line


@pytest.mark.parametrize("distance_mm, refused", [(9.0, True), (12.0, False), (11_000.0, True)])
def test_the_distance_bounds(run, distance_mm, refused):
    metadata = json.loads((run / "metadata.json").read_text())
    for camera in metadata["cameras"].values():
        t = np.array(camera["t"])
        camera["t"] = (t * distance_mm / np.linalg.norm(t)).tolist()
    text = json.dumps(metadata).encode()
    if refused:
        with pytest.raises(ValueError, match="give t in millimetres"):
            placed(text)
    else:
        placed(text)
