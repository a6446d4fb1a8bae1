"""``helixlab synth`` end to end: real MP4s read back, the metadata contract, the truth."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.actuator import Actuator
from pipeline.camera import Camera
from pipeline.footage import NAMES
from pipeline.synthetic import PAPER_ACTUATORS
from services import cli
from services.cli import synth
from services.media.video import read_frames
from tests.pipeline.test_render import marker_centroid

FPS = 30
SPEC_KEYS = {"label", "actuator", "voltage_v", "onset_s", "cameras", "tracking", "reconstruct"}


def run_synth(out: Path, *extra: str, diameter: str = "17", duration: str = "2.5") -> int:
    argv = ["--outer-diameter-mm", diameter, "--voltage-v", "1.5", "--out", str(out)]
    return cli.main(["synth", *argv, "--duration-s", duration, *extra])


def read_video(path: Path) -> tuple[list[np.ndarray], float, int]:
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened(), path
    fps, count = capture.get(cv2.CAP_PROP_FPS), int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames, fps, count


@pytest.fixture(scope="module")
def marker_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "run"
    assert run_synth(out, "--seed", "3") == 0
    return out


def test_videos_have_every_frame_at_the_size_and_rate(marker_run):
    assert sorted(p.name for p in marker_run.iterdir()) == sorted(synth.OUTPUTS)
    for name in ("side.mp4", "iso.mp4"):
        frames, fps, count = read_video(marker_run / name)
        assert len(frames) == count == 75
        assert fps == pytest.approx(FPS)
        assert all(f.shape == (480, 640, 3) for f in frames)


def test_metadata_is_spec_section_5(marker_run):
    meta = json.loads((marker_run / "metadata.json").read_text())
    assert set(meta) == SPEC_KEYS
    assert Actuator.from_dict(meta["actuator"]) == PAPER_ACTUATORS[17.0]
    assert meta["voltage_v"] == 1.5 and meta["onset_s"] is None
    side = Camera.from_dict(meta["cameras"]["side"], "side")
    iso = Camera.from_dict(meta["cameras"]["iso"], "iso")
    assert "offset_s" not in meta["cameras"]["side"] and iso.offset_s == 0.0
    assert side.image_size == iso.image_size == (640, 480)
    assert meta["tracking"] == {
        "method": "marker",
        "marker": {"hsv_low": [0, 120, 80], "hsv_high": [10, 255, 255]},
    }
    assert meta["reconstruct"] == {"model": "fixed-length", "links": 60, "torsion_factor": 0.0}


def test_truth_matches_the_cameras_and_rests_one_second(marker_run):
    meta = json.loads((marker_run / "metadata.json").read_text())
    truth = json.loads((marker_run / "truth.json").read_text())
    side = Camera.from_dict(meta["cameras"]["side"], "side")
    iso = Camera.from_dict(meta["cameras"]["iso"], "iso")
    frames = truth["frames"]
    assert len(frames) == len(truth["iso_frames"]) == truth["frame_count"] == 75
    t = np.array([f["t_s"] for f in frames])
    np.testing.assert_allclose(t, np.arange(75) / FPS, atol=1e-12)
    tip = np.array([f["tip_mm"] for f in frames])
    np.testing.assert_allclose([f["side_px"] for f in frames], side.project(tip), atol=1e-6)
    np.testing.assert_allclose([f["iso_px"] for f in frames], iso.project(tip), atol=1e-6)
    assert truth["onset_s"] == 1.0 and truth["iso_offset_s"] == 0.0
    rest = t < truth["onset_s"]
    assert rest.sum() == FPS
    actuator = PAPER_ACTUATORS[17.0]
    np.testing.assert_allclose(tip[rest], [[actuator.outer_radius_mm, 0, 0]] * FPS, atol=1e-9)
    assert all(f["height_mm"] == 0 and f["coils"] == 3 for f in np.array(frames)[rest])
    # it moves from the first frame after the onset on, downward
    assert np.all(np.diff(tip[~rest][:, 2]) < 0) and tip[FPS + 1, 2] < -1e-4


def test_marker_in_the_decoded_video_is_at_the_true_pixels(marker_run):
    truth = json.loads((marker_run / "truth.json").read_text())
    for view, records in (("side", truth["frames"]), ("iso", truth["iso_frames"])):
        frames, _, _ = read_video(marker_run / f"{view}.mp4")
        found = np.array([marker_centroid(f) for f in frames])
        error = found - [r[f"{view}_px"] for r in records]
        # MPEG-4 Part 2 at OpenCV's settings costs about 0.15 px; a frame out of step with its
        # truth would cost several pixels once the tip moves (3 px a frame at the onset)
        assert np.sqrt(np.mean(np.sum(error**2, axis=1))) < 0.4, view


def test_same_seed_gives_identical_files(marker_run, tmp_path):
    assert run_synth(tmp_path / "again", "--seed", "3") == 0
    for name in synth.OUTPUTS:
        assert (tmp_path / "again" / name).read_bytes() == (marker_run / name).read_bytes(), name


def test_markerless_run_has_no_marker_and_starts_at_the_true_tip(tmp_path):
    out = tmp_path / "markerless"
    assert run_synth(out, "--method", "markerless", diameter="8.5", duration="1.2") == 0
    meta = json.loads((out / "metadata.json").read_text())
    truth = json.loads((out / "truth.json").read_text())
    assert meta["tracking"] == {
        "method": "markerless",
        "initial_tip_px": {
            "side": truth["frames"][0]["side_px"],
            "iso": truth["iso_frames"][0]["iso_px"],
        },
    }
    for view in ("side", "iso"):
        frames, _, _ = read_video(out / f"{view}.mp4")
        assert len(frames) == 36 and all(marker_centroid(f) is None for f in frames)


def test_iso_offset_and_hidden_markers(tmp_path):
    out = tmp_path / "offset"
    extra = ["--iso-offset-s", "0.2", "--omit-iso-offset", "--hide-marker-frames", "40-42,50"]
    assert run_synth(out, *extra, "--record-onset", diameter="10.5", duration="2") == 0
    meta = json.loads((out / "metadata.json").read_text())
    truth = json.loads((out / "truth.json").read_text())
    assert "offset_s" not in meta["cameras"]["iso"] and meta["onset_s"] == 1.0
    assert truth["iso_offset_s"] == 0.2 and truth["marker_hidden_frames"] == [40, 41, 42, 50]
    iso_t = np.array([f["t_s"] for f in truth["iso_frames"]])
    np.testing.assert_allclose(iso_t, np.arange(60) / FPS + 0.2, atol=1e-12)
    # the iso view is 6 frames ahead: its frame k shows the side's frame k + 6
    np.testing.assert_allclose(
        [f["tip_mm"] for f in truth["iso_frames"][:54]],
        [f["tip_mm"] for f in truth["frames"][6:]],
        atol=1e-9,
    )
    for view, records in (("side", truth["frames"]), ("iso", truth["iso_frames"])):
        frames, _, _ = read_video(out / f"{view}.mp4")
        for k, frame in enumerate(frames):
            found = marker_centroid(frame)
            if k in truth["marker_hidden_frames"]:
                assert found is None, (view, k)
            else:
                assert np.linalg.norm(found - records[k][f"{view}_px"]) < 1.0, (view, k)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--outer-diameter-mm", "12"], "not one of the paper's .* give --width-mm"),
        (["--outer-diameter-mm", "8.5", "--width-mm", "1.0"], "overlaps itself at rest"),
        (["--voltage-v", "0"], "--voltage-v must be positive"),
        (["--voltage-v", "nan"], "--voltage-v must be a finite number"),
        (["--voltage-v", "40"], "past the step-response model's reach"),
        (["--duration-s", "0.9"], "longer than the 1 s of rest"),
        (["--fps", "-30"], "--fps must be in"),
        (["--iso-offset-s", "1.5"], "within ±1 s"),
        (["--noise", "-1"], "--noise must be >= 0"),
        (["--size", "641x480"], "even and at least 64x64"),
        (["--size", "big"], "WxH"),
        (["--seed", "-2"], "--seed must be >= 0"),
        (["--hide-marker-frames", "70-80"], "not within frames 0-74"),
        (["--hide-marker-frames", "3-x"], "not a frame number or range"),
        (["--method", "markerless", "--hide-marker-frames", "3"], "needs --method marker"),
        (["--method", "laser"], "invalid choice: 'laser'"),
        (["--voltage-v"], "expected one argument"),
        (["--conditions", "clutter,smoke"], "'smoke' is not a condition; choose from red-lead"),
        (["--conditions", "all,shadow"], "'all' is not a condition"),
        (["--shutter-s", "0.01"], "--shutter-s needs --conditions motion-blur"),
        (["--conditions", "motion-blur", "--shutter-s", "0.05"], r"in \(0, 1/fps = 0.03333 s\]"),
        (["--conditions", "motion-blur", "--shutter-s", "inf"], "--shutter-s must be a finite"),
        (["--conditions", "flicker", "--flicker-hz", "50"], "invalid choice: 50.0"),
        (["--flicker-hz", "120"], "--flicker-hz needs --conditions flicker"),
        (["--conditions", "flicker", "--flicker-depth", "0.9"], r"--flicker-depth must be in"),
        (["--crf", "23"], "--crf needs --codec h264"),
        (["--codec", "h264", "--crf", "60"], "--crf must be in 0-51"),
        (["--codec", "vp9"], "invalid choice: 'vp9'"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_no_folder(tmp_path, capsys, extra, message):
    out = tmp_path / "never"
    argv = ["--outer-diameter-mm", "17", "--voltage-v", "1.5", "--out", str(out)]
    assert cli.main(["synth", *argv, "--duration-s", "2.5", *extra]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("helixlab synth: error: ")
    assert re.search(message, err), err
    assert list(tmp_path.iterdir()) == []


def test_every_footage_condition_in_h264_is_recorded_and_read_at_its_frame_times(tmp_path):
    av = pytest.importorskip("av")
    out = tmp_path / "lab"
    options = ["--conditions", "all", "--codec", "h264", "--size", "320x240", "--seed", "2"]
    assert run_synth(out, *options, "--fps", "60", "--flicker-hz", "120", duration="1.1") == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["conditions"] == {
        "names": list(NAMES),
        "red_lead": True,
        "clutter": True,
        "shadow": True,
        "shutter_s": pytest.approx(1 / 60, abs=1e-12),
        "flicker_hz": 120.0,
        "flicker_depth": 0.06,
        "specular": True,
    }
    assert truth["codec"] == {"name": "h264", "crf": 28}
    for view, records in (("side", truth["frames"]), ("iso", truth["iso_frames"])):
        with av.open(str(out / f"{view}.mp4")) as container:
            assert container.streams.video[0].codec_context.name == "h264"
        read = list(read_frames(out / f"{view}.mp4"))
        assert len(read) == truth["frame_count"] == 66
        np.testing.assert_allclose([f.t_s for f in read], np.arange(66) / 60, atol=1e-9)
        # the marker is drawn over everything, where the truth says
        for k in (0, 40, 65):
            u, v = np.rint(records[k][f"{view}_px"]).astype(int)
            _, g, r = read[k].image[v, u].astype(int)
            assert r > 150 and r - g > 100, (view, k)
    # deterministic for a seed, codec included
    assert (
        run_synth(
            tmp_path / "again", *options, "--fps", "60", "--flicker-hz", "120", duration="1.1"
        )
        == 0
    )
    for name in synth.OUTPUTS:
        assert (tmp_path / "again" / name).read_bytes() == (out / name).read_bytes(), name


def test_without_conditions_truth_says_so(marker_run):
    truth = json.loads((marker_run / "truth.json").read_text())
    assert truth["conditions"]["names"] == [] and truth["codec"] == {"name": "mpeg4", "crf": None}


def test_the_help_lists_every_condition(capsys):
    assert cli.main(["synth", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert all(name in text for name in NAMES) and "--conditions all --codec h264" in text


def test_output_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "taken"
    out.write_text("mine")
    assert run_synth(out) == cli.EXIT_BAD_INPUT
    assert "exists and is not a folder" in capsys.readouterr().err
    assert out.read_text() == "mine" and list(tmp_path.iterdir()) == [out]


def test_a_failure_while_rendering_leaves_nothing(tmp_path, monkeypatch, capsys):
    calls = []

    def failing_write(path, frames, fps, **options):
        calls.append(path.name)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real_write(path, frames, fps, **options)

    real_write = synth.write_video
    monkeypatch.setattr(synth, "write_video", failing_write)
    assert run_synth(tmp_path / "run", duration="1.1") == cli.EXIT_BAD_INPUT
    assert "No space left on device" in capsys.readouterr().err
    assert calls == ["side.mp4", "iso.mp4"] and list(tmp_path.iterdir()) == []


def test_rerun_into_an_existing_folder_replaces_the_outputs(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("kept")
    (out / "truth.json").write_text("stale")
    assert run_synth(out, duration="1.1") == 0
    assert json.loads((out / "truth.json").read_text())["frame_count"] == 33
    assert (out / "notes.txt").read_text() == "kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_add_parsers_registers_the_command():
    parser = argparse.ArgumentParser(prog="helixlab")
    synth.add_parsers(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["synth", "--outer-diameter-mm", "17", "--voltage-v", "1.5", "--out", "x"]
    )
    assert args.run is synth.run and args.method == "marker" and args.seed == 0
