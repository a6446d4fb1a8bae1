"""Issue 10's accuracy targets on a real lab's footage, rendered by ``helixlab synth``.

Each footage condition alone, and all of them together, for the marker and the markerless
tracker: ``helixlab synth --conditions …`` then ``helixlab track`` (the installed console
script), the triangulated tip against the renderer's truth. Targets: the 3D tip RMS within
0.5 % of the outer diameter with a marker (a lead of the marker's colour in view too), 2 %
markerless; at most 5 % of the frames lost. Short clips (2.5 s at 30 fps, 640×480, the 17 mm
actuator at 1.5 V), each rendered once for the module; one 1280×720, 60 fps H.264 clip for
each method, 3 s.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.jobs.catalogue import stage_params
from services.metadata import parse_metadata, stage_defaults
from tests.test_track import helixlab

TARGET = {"marker": 0.005, "markerless": 0.02}  # of the outer diameter
MAX_LOST = 0.05
DIAMETER = 17.0
CONDITIONS = ("red-lead", "clutter", "shadow", "motion-blur", "flicker", "specular", "all")
#: (method, condition) pairs that do not meet the target yet, and why
OPEN: dict[tuple[str, str], str] = {}


def render(folder, method: str, *extra: str):
    result = helixlab(
        "synth", "--outer-diameter-mm", DIAMETER, "--voltage-v", "1.5", "--out", folder,
        "--duration-s", "2.5", "--noise", "2", "--method", method, *extra,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    out = folder / "tracked"
    result = helixlab(
        "track", "--side", folder / "side.mp4", "--iso", folder / "iso.mp4",
        "--metadata", folder / "metadata.json", "--out", out,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return folder, json.loads((out / "track.json").read_text())


def accuracy(folder, tracked: dict) -> tuple[float, float]:
    """3D tip RMS over the frames with a 3D tip, as a share of the diameter; lost share."""
    truth = json.loads((folder / "truth.json").read_text())["frames"]
    frames = tracked["frames"]
    assert len(frames) == len(truth)
    both = [k for k, f in enumerate(frames) if f["tip_mm"] is not None and None not in f["tip_mm"]]
    got = np.array([frames[k]["tip_mm"] for k in both])
    want = np.array([truth[k]["tip_mm"] for k in both])
    rms = float(np.sqrt(np.mean(np.sum((got - want) ** 2, axis=1))))
    return rms / DIAMETER, 1 - len(both) / len(frames)


def cases():
    for method in ("marker", "markerless"):
        for condition in CONDITIONS:
            if method == "markerless" and condition == "red-lead":
                continue  # a lead of the marker's colour is the marker's test
            marks = ()
            if (method, condition) in OPEN:
                marks = pytest.mark.xfail(reason=OPEN[method, condition], strict=True)
            yield pytest.param(method, condition, id=f"{method}-{condition}", marks=marks)


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """Rendered and tracked clips by (method, condition), each made once."""
    made = {}

    def clip(method: str, condition: str, *extra: str):
        key = (method, condition, *extra)
        if key not in made:
            folder = tmp_path_factory.mktemp(f"{method}-{condition}")
            made[key] = render(folder, method, "--conditions", condition, *extra)
        return made[key]

    return clip


@pytest.mark.parametrize(("method", "condition"), list(cases()))
def test_each_condition_within_the_target(clips, method, condition):
    folder, tracked = clips(method, condition)
    rms, lost = accuracy(folder, tracked)
    assert rms <= TARGET[method], f"3D RMS {100 * rms:.2f} % of OD"
    assert lost <= MAX_LOST, f"{100 * lost:.1f} % of the frames lost"


#: 3 s (the last --duration-s wins): the first 2.5 s of it passed while a pure red's pixels
#: turned to hue 179 by the codec were cut off the dot (6 % lost, 2.9 % of OD over 3 s)
H264 = ("--codec", "h264", "--size", "1280x720", "--fps", "60", "--duration-s", "3")


def test_marker_through_h264_at_720p60_with_everything_within_the_target(clips):
    folder, tracked = clips("marker", "all", *H264)
    rms, _ = accuracy(folder, tracked)
    assert rms <= TARGET["marker"], f"3D RMS {100 * rms:.2f} % of OD"


def test_marker_through_h264_at_720p60_loses_at_most_5_percent(clips):
    folder, tracked = clips("marker", "all", *H264)
    _, lost = accuracy(folder, tracked)
    assert lost <= MAX_LOST, f"{100 * lost:.1f} % of the frames lost"


def test_markerless_through_h264_at_720p60_with_everything_within_the_target(clips):
    # H.264's half-resolution chroma bleeds the bench's colour into the strip's silhouette:
    # unsmoothed, its alignment slid back along the strip (6.6 % of OD)
    folder, tracked = clips("markerless", "all", *H264)
    rms, lost = accuracy(folder, tracked)
    assert rms <= TARGET["markerless"], f"3D RMS {100 * rms:.2f} % of OD"
    assert lost <= MAX_LOST, f"{100 * lost:.1f} % of the frames lost"


def test_a_lead_of_the_marker_colour_does_not_fail_the_quality_gates(clips):
    # before issue 10 the lead captured the marker: tens of per cent of OD off
    _, tracked = clips("marker", "red-lead")
    assert tracked["quality"]["passed"], tracked["quality"]


def test_the_track_params_carry_where_the_tip_rests_in_each_view(clips):
    folder, _ = clips("marker", "red-lead")
    metadata = parse_metadata((folder / "metadata.json").read_bytes())
    track = stage_params(stage_defaults(metadata, metadata.cameras.model_dump()))["track"]
    first = json.loads((folder / "truth.json").read_text())
    assert track.rest_tip_px_side == pytest.approx(first["frames"][0]["side_px"], abs=1e-6)
    assert track.rest_tip_px_iso == pytest.approx(first["iso_frames"][0]["iso_px"], abs=1e-6)


def test_a_roi_outside_the_image_is_one_line_naming_the_field(clips, tmp_path):
    folder, _ = clips("marker", "red-lead")
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["roi_px"] = {"side": [100, 50, 700, 300]}  # the side view is 640 wide
    (tmp_path / "metadata.json").write_text(json.dumps(metadata))
    result = helixlab(
        "track", "--side", folder / "side.mp4", "--iso", folder / "iso.mp4",
        "--metadata", tmp_path / "metadata.json", "--out", tmp_path / "out",
    )  # fmt: skip
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "roi_px.side" in result.stderr and "640x480" in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()
    metadata["roi_px"] = {"side": [300, 120, 600, 400]}  # about the tip's path: tracks
    (tmp_path / "metadata.json").write_text(json.dumps(metadata))
    result = helixlab(
        "track", "--side", folder / "side.mp4", "--iso", folder / "iso.mp4",
        "--metadata", tmp_path / "metadata.json", "--out", tmp_path / "out",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    rms, lost = accuracy(folder, json.loads((tmp_path / "out" / "track.json").read_text()))
    assert rms <= TARGET["marker"] and lost <= MAX_LOST
