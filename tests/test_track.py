"""``helixlab synth`` then ``helixlab track``: the tracked tip against the renderer's truth.

Issue 3's accuracy figures, on real MP4 files through the installed console script, for all
three paper diameters at 640×480.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.media.video import read_frames, write_video

HELIXLAB = Path(sys.executable).with_name("helixlab")
DIAMETERS = (8.5, 10.5, 17.0)
DURATION_S = "4"


def helixlab(*args) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [str(HELIXLAB), *map(str, args)], capture_output=True, text=True, timeout=600
    )
    return result


def synth(folder: Path, diameter: float, *extra: str) -> Path:
    result = helixlab(
        "synth",
        "--outer-diameter-mm",
        diameter,
        "--voltage-v",
        "1.5",
        "--out",
        folder,
        "--duration-s",
        DURATION_S,
        *extra,
    )
    assert result.returncode == 0, result.stderr
    return folder


def track(folder: Path, side: str = "side.mp4", iso: str = "iso.mp4") -> dict:
    out = folder / "tracked"
    result = helixlab(
        "track",
        "--side",
        folder / side,
        "--iso",
        folder / iso,
        "--metadata",
        folder / "metadata.json",
        "--out",
        out,
    )
    # 3: written, but the quality gates failed; the tests that need them passed say so
    assert result.returncode in (0, 3), result.stderr
    quality = json.loads((out / "track.json").read_text())["quality"]
    assert (result.returncode == 0) == quality["passed"], quality
    return json.loads((out / "track.json").read_text())


def errors(folder: Path, tracked: dict) -> dict[str, np.ndarray]:
    """Per-frame 2D errors in each view and 3D errors, over the frames tracked in both."""
    truth = json.loads((folder / "truth.json").read_text())["frames"]
    frames = tracked["frames"]
    assert len(frames) == len(truth)
    both = [k for k, f in enumerate(frames) if f["tip_mm"] is not None and None not in f["tip_mm"]]
    out = {}
    for view in ("side_px", "iso_px"):
        got = np.array([frames[k][view] for k in both])
        want = np.array([truth[k][view] for k in both])
        out[view] = np.linalg.norm(got - want, axis=1)
    got = np.array([frames[k]["tip_mm"] for k in both])
    want = np.array([truth[k]["tip_mm"] for k in both])
    out["tip_mm"] = np.linalg.norm(got - want, axis=1)
    out["tracked"] = np.array(both)
    return out


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2)))


@pytest.fixture(scope="module", params=DIAMETERS, ids=lambda d: f"{d:g}mm")
def clean(request, tmp_path_factory):
    folder = synth(tmp_path_factory.mktemp("clean"), request.param)
    return request.param, folder, track(folder)


@pytest.fixture(scope="module", params=DIAMETERS, ids=lambda d: f"{d:g}mm")
def noisy(request, tmp_path_factory):
    folder = synth(tmp_path_factory.mktemp("noisy"), request.param, "--noise", "3", "--seed", "1")
    return request.param, folder, track(folder)


def test_marker_noise_free_within_a_third_of_a_pixel_and_half_a_percent(clean):
    diameter, folder, tracked = clean
    e = errors(folder, tracked)
    assert len(e["tracked"]) == len(tracked["frames"])  # nothing lost
    assert rms(e["side_px"]) <= 0.3 and rms(e["iso_px"]) <= 0.3
    assert rms(e["tip_mm"]) <= 0.005 * diameter
    assert tracked["quality"]["passed"], tracked["quality"]


def test_marker_with_noise_within_0_6_px_and_half_a_percent(noisy):
    diameter, folder, tracked = noisy
    e = errors(folder, tracked)
    assert rms(e["side_px"]) <= 0.6 and rms(e["iso_px"]) <= 0.6
    assert rms(e["tip_mm"]) <= 0.005 * diameter


@pytest.mark.parametrize("diameter", DIAMETERS, ids=lambda d: f"{d:g}mm")
def test_markerless_within_two_percent(diameter, tmp_path):
    folder = synth(tmp_path, diameter, "--method", "markerless", "--noise", "2")
    e = errors(folder, track(folder))
    assert rms(e["tip_mm"]) <= 0.02 * diameter


def test_hidden_marker_frames_are_exactly_the_lost_ones(tmp_path):
    folder = synth(tmp_path, 17.0, "--hide-marker-frames", "40-49")
    tracked = track(folder)
    lost = [k for k, f in enumerate(tracked["frames"]) if f["lost"]]
    assert lost == list(range(40, 50))
    assert all(tracked["frames"][k]["side_px"] is None for k in lost)
    e = errors(folder, tracked)
    assert rms(e["side_px"]) <= 0.3 and rms(e["tip_mm"]) <= 0.005 * 17.0


def test_iso_offset_left_out_is_estimated_within_a_frame(tmp_path):
    folder = synth(tmp_path, 10.5, "--iso-offset-s", "0.2", "--omit-iso-offset", "--noise", "2")
    assert "offset_s" not in json.loads((folder / "metadata.json").read_text())["cameras"]["iso"]
    tracked = track(folder)
    assert tracked["iso_offset_estimated"]
    assert tracked["iso_offset_s"] == pytest.approx(0.2, abs=1 / 30)
    assert rms(errors(folder, tracked)["tip_mm"]) <= 0.005 * 10.5


def test_a_clip_recorded_differently_still_tracks(tmp_path):
    """Both videos re-encoded as Motion-JPEG with a brightness drift of +30 grey levels."""
    folder = synth(tmp_path, 8.5, "--noise", "2")
    for view in ("side", "iso"):
        frames = (
            np.clip(frame.image.astype(np.int16) + int(30 * frame.index / 120), 0, 255).astype(
                np.uint8
            )
            for frame in read_frames(folder / f"{view}.mp4")
        )
        fourcc = cv2.VideoWriter_fourcc(*"MJPG")
        writer = cv2.VideoWriter(str(folder / f"{view}.avi"), fourcc, 30.0, (640, 480))
        for image in frames:
            writer.write(image)
        writer.release()
    tracked = track(folder, "side.avi", "iso.avi")
    e = errors(folder, tracked)
    assert len(e["tracked"]) == len(tracked["frames"])
    assert rms(e["side_px"]) <= 0.6 and rms(e["iso_px"]) <= 0.6
    assert rms(e["tip_mm"]) <= 0.005 * 8.5


def test_track_csv_has_the_spec_columns_and_empty_cells_for_lost_frames(tmp_path):
    folder = synth(tmp_path, 17.0, "--hide-marker-frames", "10-11", "--duration-s", "2")
    track(folder)
    lines = (folder / "tracked" / "track.csv").read_text().splitlines()
    assert lines[0] == (
        "t_s,x_mm,y_mm,z_mm,side_u_px,side_v_px,iso_u_px,iso_v_px,reprojection_error_px,confidence"
    )
    assert lines[11].split(",")[1:8] == [""] * 7


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda f: (f / "side.mp4").write_text("not a video"), "side video.*not a video"),
        (lambda f: (f / "metadata.json").write_text("{}"), "actuator: Field required"),
        (
            lambda f: (f / "metadata.json").write_text(
                (f / "metadata.json").read_text().replace('"width_mm":1.0', '"width_mm":-1')
            ),
            "actuator.width_mm",
        ),
        (
            # the clamp half a metre behind the side camera
            lambda f: (f / "metadata.json").write_text(
                json.dumps(
                    json.loads((f / "metadata.json").read_text())
                    | {"base_frame": {"R": np.eye(3).tolist(), "t_mm": [0, -500, 0]}}
                )
            ),
            "base_frame: placed by it, cameras.side: the base frame's origin is at depth",
        ),
    ],
    ids=["not-a-video", "empty-metadata", "bad-width", "base-frame-behind"],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, setup, message):
    import re

    folder = synth(tmp_path, 17.0, "--duration-s", "2")
    setup(folder)
    result = helixlab(
        "track",
        "--side",
        folder / "side.mp4",
        "--iso",
        folder / "iso.mp4",
        "--metadata",
        folder / "metadata.json",
        "--out",
        folder / "out",
    )
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert re.search(message, result.stderr), result.stderr
    assert not (folder / "out").exists()


def test_write_video_round_trip_is_what_the_tests_stand_on(tmp_path):
    frames = [np.full((48, 64, 3), 10 * k, np.uint8) for k in range(5)]
    write_video(tmp_path / "v.mp4", iter(frames), 30.0)
    assert [f.index for f in read_frames(tmp_path / "v.mp4")] == list(range(5))
