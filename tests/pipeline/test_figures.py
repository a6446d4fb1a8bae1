"""The paper's figures: images of the stated size, drawn from the data, the same bytes each time."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import struct
import subprocess
import sys
import threading
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest

from pipeline.actuator import Actuator
from pipeline.compare import run_summary
from pipeline.figures import (
    AXIS_COLOURS,
    DIAMETER_COLOURS,
    DPI,
    FIGURE_NAMES,
    FIGURE_SIZES_IN,
    FIGURE_SIZES_PT,
    FIGURE_SIZES_PX,
    FINAL_COLOUR,
    FORMATS,
    MEASURED_COLOUR,
    MIN_FONT_PT,
    OKABE_ITO,
    REST_COLOUR,
    WIDTHS,
    WIDTHS_IN,
    ComparisonRun,
    comparison_figure,
    experiment_figures,
)
from pipeline.fit import fit_trajectory
from pipeline.model import reconstruct, reconstruction_document
from pipeline.serialize import canonical_json

ROOT = Path(__file__).resolve().parents[2]
SVG = "{http://www.w3.org/2000/svg}"
EXAMPLES = ("17mm", "10.5mm", "8.5mm")

#: a frame the tracker lost and a side-only frame (no y), as track.json has them
LOST_FRAME, SIDE_ONLY_FRAME = 40, 41


def json_round_trip(doc: dict) -> dict:
    """What the export stage and the service read back from a stored document."""
    return json.loads(canonical_json(doc))


@functools.cache
def example(folder: str, frames: int | None = None) -> tuple[dict, dict, dict]:
    """Track, fit and reconstruction documents of a bundled example, as the stages make them.

    The tip track comes from ``examples/<folder>/tip.csv``; ``frames`` keeps only the first
    ones for the reconstruction (the fit keeps the whole run).
    """
    actuator = Actuator.from_dict(
        json.loads((ROOT / "examples" / folder / "actuator.json").read_text())
    )
    table = np.loadtxt(ROOT / "examples" / folder / "tip.csv", delimiter=",", skiprows=1)
    t_s, tip = table[:, 0], table[:, 1:]
    fit = fit_trajectory(t_s, tip, voltage_v=1.5)
    assert fit, fit.reason
    kept = slice(None, frames)
    rec = reconstruction_document(reconstruct(tip[kept], actuator), t_s[kept], actuator)
    track = {
        "frames": [
            {"t_s": t, "tip_mm": p, "lost": False}
            for t, p in zip(t_s.tolist(), tip.tolist(), strict=True)
        ]
    }
    track["frames"][LOST_FRAME].update(tip_mm=None, lost=True)
    track["frames"][SIDE_ONLY_FRAME]["tip_mm"][1] = None
    return json_round_trip(track), json_round_trip(fit.to_dict()), json_round_trip(rec)


@functools.cache
def figures_of(folder: str, width: str = "double") -> dict[str, bytes]:
    track, fit, rec = example(folder)
    return experiment_figures(track=track, fit=fit, reconstruction=rec, width=width)


def png_pixels(data: bytes) -> np.ndarray:
    """``(H, W, 3)`` uint8, RGB."""
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a PNG cv2 can decode"
    return image[..., ::-1]


def pixels_of(image: np.ndarray, colour: str) -> int:
    """How many pixels are exactly ``colour`` (a matplotlib colour)."""
    rgb = np.round(np.array(matplotlib.colors.to_rgb(colour)) * 255).astype(np.uint8)
    return int(np.count_nonzero(np.all(image == rgb, axis=-1)))


def colour_count(image: np.ndarray) -> int:
    """How many distinct colours an ``(H, W, 3)`` uint8 image has."""
    packed = image.astype(np.uint32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.uint32)
    return len(np.unique(packed))


def svg_axis_labels(data: bytes) -> list[tuple[list[str], list[str]]]:
    """Per axis of an SVG figure: its tick labels and its label texts."""
    root = ET.fromstring(data)
    out = []
    for group in root.iter(f"{SVG}g"):
        if not group.get("id", "").startswith("matplotlib.axis"):
            continue
        ticks, labels = [], []
        for child in group:
            texts = ["".join(t.itertext()) for t in child.iter(f"{SVG}text")]
            is_tick = child.get("id", "").startswith(("xtick", "ytick"))
            (ticks if is_tick else labels).extend(texts)
        out.append((ticks, labels))
    return out


def svg_texts(data: bytes) -> list[str]:
    return ["".join(t.itertext()) for t in ET.fromstring(data).iter(f"{SVG}text")]


@pytest.fixture(scope="module")
def comparison_runs() -> dict[float, list[ComparisonRun]]:
    runs = {}
    for folder in EXAMPLES:
        track, fit, rec = example(folder)
        diameter = rec["actuator"]["outer_diameter_mm"]
        runs[diameter] = [ComparisonRun.from_documents(fit, rec, track)]
    return runs


# -- one run --------------------------------------------------------------------------------


def test_every_figure_in_every_format():
    assert sorted(figures_of("17mm")) == sorted(
        f"{name}.{fmt}" for name in FIGURE_NAMES for fmt in FORMATS
    )


def png_dpi(data: bytes) -> tuple[float, float]:
    """The dots per inch a PNG's ``pHYs`` chunk says (it must have one, in metres)."""
    position = 8
    while position < len(data):
        (length,) = struct.unpack(">I", data[position : position + 4])
        kind = data[position + 4 : position + 8]
        body = data[position + 8 : position + 8 + length]
        if kind == b"pHYs":
            x, y, unit = struct.unpack(">IIB", body)
            assert unit == 1, "pHYs not in metres"
            crc = struct.unpack(">I", data[position + 8 + length : position + 12 + length])[0]
            assert crc == zlib.crc32(kind + body)
            return x * 0.0254, y * 0.0254
        if kind == b"IDAT":
            break  # pHYs must come before the image data
        position += 12 + length
    raise AssertionError("no pHYs chunk before IDAT")


@pytest.mark.parametrize("width", WIDTHS)
@pytest.mark.parametrize("name", FIGURE_NAMES)
def test_png_is_an_image_of_the_stated_size_at_300_dpi(name, width):
    data = figures_of("17mm", width)[f"{name}.png"]
    w_px, h_px = FIGURE_SIZES_PX[width][name]
    assert png_pixels(data).shape == (h_px, w_px, 3)
    assert w_px == round(WIDTHS_IN[width] * 300)
    assert png_dpi(data) == pytest.approx((300, 300), abs=0.01)
    assert (w_px / DPI, h_px / DPI) == pytest.approx(FIGURE_SIZES_IN[width][name])


@pytest.mark.parametrize("width", WIDTHS)
@pytest.mark.parametrize("name", FIGURE_NAMES)
def test_svg_is_xml_of_the_stated_print_size(name, width):
    root = ET.fromstring(figures_of("17mm", width)[f"{name}.svg"])
    w_pt, h_pt = FIGURE_SIZES_PT[width][name]
    assert root.tag == f"{SVG}svg"
    assert (root.get("width"), root.get("height")) == (f"{w_pt:g}pt", f"{h_pt:g}pt")
    assert w_pt == pytest.approx(72 * WIDTHS_IN[width])


def font_sizes_pt(svg: bytes) -> list[float]:
    """Every text's size in an SVG figure: its user unit is the point (its viewBox is in pt)."""
    root = ET.fromstring(svg)
    assert root.get("viewBox").split()[2:] == [
        f"{float(v):g}" for v in (root.get("width")[:-2], root.get("height")[:-2])
    ]
    sizes = []
    for text in root.iter(f"{SVG}text"):
        style = text.get("style", "")
        match = re.search(r"font-size:\s*([\d.]+)px", style)
        assert match, style
        sizes.append(float(match[1]))
    return sizes


@pytest.mark.parametrize("width", WIDTHS)
def test_every_text_is_7_pt_or_more_at_print_size(width, comparison_runs):
    svgs = {name: figures_of("17mm", width)[f"{name}.svg"] for name in FIGURE_NAMES}
    svgs["comparison"] = comparison_figure(comparison_runs, "svg", width)
    for name, svg in svgs.items():
        sizes = font_sizes_pt(svg)
        assert len(sizes) > 10, name
        assert min(sizes) >= MIN_FONT_PT >= 7, (name, min(sizes))


def svg_colours(svg: bytes) -> set[str]:
    """Every stroke and fill colour an SVG figure draws with, lower-case ``#rrggbb``."""
    return {c.decode().lower() for c in re.findall(rb"(?:stroke|fill):\s*(#[0-9a-fA-F]{6})", svg)}


def grey(colour: str) -> bool:
    return colour[1:3] == colour[3:5] == colour[5:7]


@pytest.mark.parametrize("width", WIDTHS)
def test_colours_are_okabe_ito_or_greys(width, comparison_runs):
    safe = {c.lower() for c in OKABE_ITO.values()}
    svgs = {name: figures_of("17mm", width)[f"{name}.svg"] for name in ("trajectory", "shape")}
    svgs["comparison"] = comparison_figure(comparison_runs, "svg", width)
    for name, svg in svgs.items():
        colours = {c for c in svg_colours(svg) if not grey(c)}
        assert colours and colours <= safe, (name, colours - safe)
    # the sequence's times: shades of viridis, a colour-blind-safe sequential map
    viridis = matplotlib.colormaps["viridis"](np.linspace(0, 1, 256))[:, :3]
    for colour in svg_colours(figures_of("17mm", width)["sequence.svg"]):
        if not grey(colour):
            rgb = np.array(matplotlib.colors.to_rgb(colour))
            assert np.abs(viridis - rgb).max(axis=1).min() < 2.5 / 255, colour


@pytest.mark.parametrize("name", FIGURE_NAMES)
def test_figure_is_not_blank(name):
    image = png_pixels(figures_of("17mm")[f"{name}.png"])
    inked = np.any(image < 250, axis=-1).mean()
    colours = colour_count(image)
    assert 0.02 < inked < 0.5, inked
    assert colours > 100, colours


def test_trajectory_draws_each_axis_in_its_colour():
    image = png_pixels(figures_of("17mm")["trajectory.png"])
    for axis, colour in AXIS_COLOURS.items():
        assert pixels_of(image, colour) > 1000, axis


def test_shape_draws_rest_final_and_tips_each_in_its_colour():
    image = png_pixels(figures_of("17mm")["shape.png"])
    for colour in (REST_COLOUR, FINAL_COLOUR, MEASURED_COLOUR):
        assert pixels_of(image, colour) > 500, colour


def test_figures_change_with_the_track_and_only_where_it_is_drawn():
    track, fit, rec = example("17mm")
    moved = json_round_trip(track)
    for frame in moved["frames"]:
        if frame["tip_mm"] is not None:
            frame["tip_mm"][2] -= 1.0
    before = figures_of("17mm")
    after = experiment_figures(track=moved, fit=fit, reconstruction=rec, formats="png")
    assert sorted(after) == [f"{name}.png" for name in sorted(FIGURE_NAMES)]
    for name in ("trajectory", "shape"):
        assert not np.array_equal(
            png_pixels(after[f"{name}.png"]), png_pixels(before[f"{name}.png"])
        )
    # the sequence is the reconstruction's alone
    assert after["sequence.png"] == before["sequence.png"]


def test_figures_change_with_the_run():
    smaller = figures_of("8.5mm")
    for name in FIGURE_NAMES:
        assert not np.array_equal(
            png_pixels(smaller[f"{name}.png"]), png_pixels(figures_of("17mm")[f"{name}.png"])
        ), name


def test_same_documents_same_bytes_whatever_the_callers_style():
    track, fit, rec = example("17mm")
    # a caller's (or a matplotlibrc's) settings do not reach the figures
    style = {"axes.facecolor": "yellow", "xtick.labelsize": 20.0, "svg.hashsalt": None}
    with matplotlib.rc_context(style):
        again = experiment_figures(
            track=json_round_trip(track),
            fit=json_round_trip(fit),
            reconstruction=json_round_trip(rec),
        )
        # and the figures leave the caller's settings as they were
        assert matplotlib.rcParams["axes.facecolor"] == "yellow"
    assert again == figures_of("17mm")


def test_a_figure_drawn_alone_is_the_file_drawn_with_the_others():
    # the export stage draws each figure file on its own first request (Stage.deferred)
    track, fit, rec = example("17mm")
    for name in FIGURE_NAMES:
        for fmt in ("png", "svg"):
            alone = experiment_figures(
                track=track, fit=fit, reconstruction=rec, formats=(fmt,), names=(name,)
            )
            assert alone == {f"{name}.{fmt}": figures_of("17mm")[f"{name}.{fmt}"]}, (name, fmt)


def test_same_bytes_in_another_process():
    script = (
        "import hashlib, json, sys\n"
        "from tests.pipeline.test_figures import figures_of\n"
        "files = figures_of('17mm')\n"
        "json.dump({k: hashlib.sha256(v).hexdigest() for k, v in files.items()}, sys.stdout)\n"
    )
    # another hash seed: nothing may depend on the order of a set or a dict of strings
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    here = {k: hashlib.sha256(v).hexdigest() for k, v in figures_of("17mm").items()}
    assert json.loads(out.stdout) == here


def test_threads_draw_the_same_figures_as_one_thread(comparison_runs):
    # rcParams are global: without the lock, the first thread to finish restores the settings
    # it found under the others still drawing (no hash salt: random SVG ids), and the last
    # one leaves the style it found behind
    salt = matplotlib.rcParams["svg.hashsalt"]
    expected = comparison_figure(comparison_runs, "svg")
    results: dict[int, bytes] = {}

    def comparison(k: int) -> None:
        results[k] = comparison_figure(comparison_runs, "svg")

    threads = [threading.Thread(target=comparison, args=(k,)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert results == dict.fromkeys(range(4), expected)
    assert matplotlib.rcParams["svg.hashsalt"] == salt


@pytest.mark.parametrize("name", FIGURE_NAMES)
def test_every_numbered_axis_is_labelled_with_its_unit(name):
    axes = svg_axis_labels(figures_of("17mm")[f"{name}.svg"])
    numbered = [labels for ticks, labels in axes if any(ticks)]
    assert len(numbered) >= 3
    for labels in numbered:
        assert len(labels) == 1 and re.search(r"\((mm|s)\)$", labels[0]), labels


def test_labels_name_what_is_drawn():
    texts = {name: svg_texts(figures_of("17mm")[f"{name}.svg"]) for name in FIGURE_NAMES}
    assert {"tip x (mm)", "tip y (mm)", "tip z (mm)", "time t (s)"} <= set(texts["trajectory"])
    assert {"front view (x–z)", "top view (x–y)", "rest shape", "measured tip"} <= set(
        texts["shape"]
    )
    assert "final shape, t = 11.00 s" in texts["shape"]
    instants = [t for t in texts["sequence"] if re.fullmatch(r"t = \d+\.\d\d s", t)]
    assert instants[0] == "t = 0.00 s" and instants[-1] == "t = 11.00 s" and len(instants) == 8


def test_a_short_reconstruction_draws_every_frame_it_has():
    track, fit, rec = example("17mm", frames=3)
    files = experiment_figures(track=track, fit=fit, reconstruction=rec, formats=("svg",))
    assert sorted(files) == [f"{name}.svg" for name in sorted(FIGURE_NAMES)]
    instants = [t for t in svg_texts(files["sequence.svg"]) if re.fullmatch(r"t = .* s", t)]
    assert instants == ["t = 0.00 s", "t = 0.03 s", "t = 0.07 s"]


def test_bad_documents_are_refused_naming_the_problem():
    track, fit, rec = example("17mm")
    bad_tip = json_round_trip(track)
    bad_tip["frames"][3]["tip_mm"] = [1.0, 2.0]
    cases = [
        ({"track": {"frames": "none"}}, "track document: frames must be a list"),
        ({"track": bad_tip}, r"frames\[3\]\.tip_mm must be \[x, y, z\]"),
        ({"fit": {k: v for k, v in fit.items() if k != "rest_mm"}}, "missing rest_mm"),
        ({"reconstruction": {**rec, "frames": []}}, "frames must be a non-empty list"),
        ({"reconstruction": {**rec, "frames": [{"t_s": 0.0}]}}, "malformed frames"),
        ({"formats": ("png", "gif")}, "formats must be distinct names out of png, svg"),
    ]
    for change, message in cases:
        arguments = {"track": track, "fit": fit, "reconstruction": rec, **change}
        with pytest.raises(ValueError, match=message):
            experiment_figures(**arguments)


# -- across diameters -----------------------------------------------------------------------


def test_comparison_run_is_the_fit_and_the_reconstruction(comparison_runs):
    track, fit, rec = example("17mm")
    run = comparison_runs[17.0][0]
    assert run.voltage_v == 1.5
    assert run.tau_s[0] == 0.0 and run.tau_s[-1] == pytest.approx(fit["window_s"][1])
    # |Δp(T)| is the final displacement GET /comparisons reports
    assert run.displacement_mm[-1] == pytest.approx(
        run_summary(fit, rec).final_displacement_mm, rel=1e-12
    )
    np.testing.assert_allclose(run.final_backbone_mm[-1], rec["final_backbone_mm"][-1], atol=1e-9)
    np.testing.assert_allclose(
        run.rest_backbone_mm[[0, -1]], [[1.5, 0, 0], [8.0, 0, 0]], atol=1e-12
    )
    # measured: frames in the window with a full 3D tip (not the lost or the side-only one)
    onset, window = fit["onset_s"], fit["window_s"][1]
    times = [f["t_s"] - onset for f in track["frames"] if f["tip_mm"] and None not in f["tip_mm"]]
    inside = [tau for tau in times if 0 <= tau <= window]
    np.testing.assert_allclose(run.measured_tau_s, inside)
    assert not run.measured_tau_s.flags.writeable


def test_comparison_run_checks_its_shapes():
    with pytest.raises(ValueError, match=r"final_backbone_mm must have shape \(M, 3\)"):
        ComparisonRun(1.5, [0.0, 1.0], [0.0, 2.0], np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="displacement_mm must have one value per entry"):
        ComparisonRun(1.5, [0.0, 1.0], [0.0], np.zeros((4, 3)), np.zeros((4, 3)))


def test_comparison_figure_of_the_stated_size_in_both_formats(comparison_runs):
    width, height = FIGURE_SIZES_PX["double"]["comparison"]
    image = png_pixels(comparison_figure(comparison_runs))
    assert image.shape == (height, width, 3)
    assert colour_count(image) > 100
    svg = comparison_figure(comparison_runs, "svg")
    root = ET.fromstring(svg)
    assert (root.get("width"), root.get("height")) == tuple(
        f"{v:g}pt" for v in FIGURE_SIZES_PT["double"]["comparison"]
    )
    texts = svg_texts(svg)
    # the key: diameters by colour, voltages by line style and marker; n beside each group
    assert {"8.5 mm", "10.5 mm", "17 mm", "1.5 V", "n=1"} <= set(texts)
    numbered = [labels for ticks, labels in svg_axis_labels(svg) if any(ticks)]
    # the trend, the voltage response and one view per diameter
    assert len(numbered) == 2 * (2 + len(comparison_runs))
    for labels in numbered:
        assert len(labels) == 1 and re.search(r"\((mm|s|V)\)$", labels[0]), labels


def test_comparison_figure_colours_by_diameter_and_changes_with_the_runs(comparison_runs):
    image = png_pixels(comparison_figure(comparison_runs))
    for k in range(len(comparison_runs)):
        assert pixels_of(image, DIAMETER_COLOURS[k]) > 500, k
    fewer = {d: runs for d, runs in comparison_runs.items() if d != 10.5}
    assert not np.array_equal(png_pixels(comparison_figure(fewer)), image)
    assert comparison_figure(comparison_runs) == comparison_figure(
        dict(reversed(comparison_runs.items()))
    )


def test_comparison_figure_refuses_what_it_cannot_draw(comparison_runs):
    run = comparison_runs[17.0][0]
    with pytest.raises(ValueError, match="no diameters to compare"):
        comparison_figure({})
    with pytest.raises(ValueError, match="no runs for outer_diameter_mm = 17"):
        comparison_figure({17.0: []})
    with pytest.raises(ValueError, match="positive and finite"):
        comparison_figure({-1.0: [run]})
    with pytest.raises(ValueError, match="fmt must be one of png, svg"):
        comparison_figure({17.0: [run]}, fmt="pdf")


def test_comparison_figure_draws_the_groups_intervals(comparison_runs):
    from pipeline.figures import GroupInterval

    means = {(d, 1.5): float(rs[0].displacement_mm[-1]) for d, rs in comparison_runs.items()}
    bare = comparison_figure(
        comparison_runs, groups={k: GroupInterval(1, m, None) for k, m in means.items()}
    )
    wide = comparison_figure(
        comparison_runs,
        groups={k: GroupInterval(3, m, (0.5 * m, 1.5 * m)) for k, m in means.items()},
    )
    assert bare != wide
    # each interval's whisker, in its diameter's colour, reaches half the mean below it
    image = png_pixels(wide)
    for k in range(len(comparison_runs)):
        assert pixels_of(image, DIAMETER_COLOURS[k]) > pixels_of(
            png_pixels(bare), DIAMETER_COLOURS[k]
        )
    assert "n=3" in svg_texts(
        comparison_figure(
            comparison_runs,
            "svg",
            groups={k: GroupInterval(3, m, (0.5 * m, 1.5 * m)) for k, m in means.items()},
        )
    )
