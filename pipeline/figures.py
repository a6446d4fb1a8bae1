"""The paper's figures of a run, and of runs across diameters, as PNG and SVG bytes.

One run (:func:`experiment_figures`), from its stored documents — the track document
(docs/rest.md ``GET .../track``), the fit document (:meth:`pipeline.fit.TrajectoryFit.to_dict`) and
the reconstruction document (:func:`pipeline.model.reconstruction_document`), as made or after
a JSON round trip:

``trajectory`` (Fig. 12)
    The measured tip x, y, z (mm) against time (s) as markers and the fitted polynomial of
    Eq. 18 as a line, one stacked panel and one colour per axis; the onset marked.
``shape`` (Fig. 14, 16, 18)
    Front view (x–z) and top view (x–y) of the backbone at rest (black, solid) and in the last
    reconstructed frame (red, dotted), with the measured tips as blue stars; equal aspect.
``sequence`` (Appendix A)
    The backbone at :data:`SEQUENCE_INSTANTS` evenly spaced times over the run, one colour per
    time, in the same two views.

Across diameters (:func:`comparison_figure`, ``GET /comparisons/figure.png``): the fitted tip
displacement |Δp| (mm) against the time since the onset (s), one line per run and one colour
per diameter, over the final shapes of each diameter's runs in front view, side by side on
one scale; a footnote under them may list the runs left out (the caller's lines).

The figures are drawn on :class:`matplotlib.figure.Figure` with an explicit
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`, never through pyplot. matplotlib's
rcParams are global to the process all the same, so each figure is built and saved under one
lock, inside an ``rc_context`` that starts from matplotlib's own defaults (a matplotlibrc on the
host must not change the bytes) and fixes ``svg.hashsalt`` (without it the SVG's ids are
random). PNGs carry no ``Software`` entry and SVGs no ``Creator`` or ``Date``: the same inputs
give the same bytes, as ``POST /reproduce`` checks. SVG text stays text (``svg.fonttype``
``none``), so labels can be searched and read.

Print-ready: each figure comes in two widths (:data:`WIDTHS_IN`), a journal's single column
(3.5 in) and its double column (7.16 in), drawn at that size, so its text is 7 pt or more
on paper; PNGs are :data:`DPI` (300) dots per inch and say so (a ``pHYs`` chunk), SVGs are
sized in points. Colours are Okabe and Ito's palette (:data:`OKABE_ITO`), told apart with
every common colour-vision deficiency; the ``sequence`` figure's times are viridis shades, a
sequential map made to stay readable for them too.

>>> FIGURE_SIZES_PX["double"]["trajectory"], FIGURE_SIZES_PT["single"]["trajectory"]
((2148, 1440), (252.0, 345.6))
"""

from __future__ import annotations

import io
import math
import struct
import textwrap
import threading
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from pipeline.actuator import Actuator
from pipeline.checks import as_points, check_finite
from pipeline.fit import AXES, TrajectoryFit
from pipeline.kinematics import Reconstruction, backbone, stations
from pipeline.lazy import lazy
from pipeline.model import ReconstructionDocument, rest_helix
from pipeline.stereo import TrackDocument

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.gridspec import GridSpec
    from matplotlib.lines import Line2D

cv2 = lazy("cv2")

#: the figures of one run, each written as ``<name>.<format>``
FIGURE_NAMES = ("trajectory", "shape", "sequence")

#: the formats a figure is written in
FORMATS = ("png", "svg")

#: dots per inch of the PNGs: what journals ask of line art with text, at print size
DPI = 300

#: a journal's column widths, inches (Elsevier, IEEE, Springer: 3.5 and 7.16 or close)
WIDTHS_IN = {"single": 3.5, "double": 7.16}
WIDTHS = tuple(WIDTHS_IN)
#: the width the export stage draws and the routes answer unless asked
DEFAULT_WIDTH = "double"

#: width and height of each figure at each width, inches (heights a whole number of dots);
#: a single column stacks the two views the double column sets side by side
FIGURE_SIZES_IN = {
    "double": {
        "trajectory": (7.16, 4.8),
        "shape": (7.16, 3.6),
        "sequence": (7.16, 3.4),
        "comparison": (7.16, 4.8),
    },
    "single": {
        "trajectory": (3.5, 4.8),
        "shape": (3.5, 5.6),
        "sequence": (3.5, 5.8),
        "comparison": (3.5, 4.4),
    },
}

#: width and height of each figure's PNG, pixels
FIGURE_SIZES_PX = {
    width: {name: (round(w * DPI), round(h * DPI)) for name, (w, h) in sizes.items()}
    for width, sizes in FIGURE_SIZES_IN.items()
}

#: the comparison figure's footnote: its most lines, their font size and the height each
#: line takes (points), and a character's mean width (em) to wrap them by; eight lines keep
#: more than half of the double-column figure for the plots
FOOTNOTE_MAX_LINES = 8
FOOTNOTE_FONT_SIZE = 7.0
FOOTNOTE_LINE_PT = 8.5
FOOTNOTE_CHAR_EM = 0.55

#: width and height of each figure's SVG, points (1/72 inch)
FIGURE_SIZES_PT = {
    width: {name: (round(w * 72, 3), round(h * 72, 3)) for name, (w, h) in sizes.items()}
    for width, sizes in FIGURE_SIZES_IN.items()
}

#: the smallest text, points at print size (journals ask for 6–8 pt at least)
MIN_FONT_PT = 7.0

#: most intervals between the numbered ticks of an axis; fewer ticks are fewer texts to draw
TICKS = 6
#: the tick spacings allowed, times a power of ten: matplotlib's default choice
TICK_STEPS = (1, 2, 2.5, 5, 10)

#: instants of the run the ``sequence`` figure draws the backbone at (fewer for a shorter run)
SEQUENCE_INSTANTS = 8

#: most markers drawn per measured series; longer tracks are thinned by a constant stride, so
#: a 600-frame run draws every fourth frame and its markers stay apart
MAX_MARKERS = 150

#: points at which a fitted curve is drawn over its window
FIT_SAMPLES = 300

#: links of the chain a backbone is drawn with: 120 per coil of a three-coil spiral, where the
#: chords are shorter than a line is wide
CURVE_LINKS = 360

#: Okabe & Ito (2008), "Color Universal Design": eight colours told apart with protanopia,
#: deuteranopia and tritanopia
OKABE_ITO = {
    "black": "#000000",
    "orange": "#E69F00",
    "sky blue": "#56B4E9",
    "bluish green": "#009E73",
    "yellow": "#F0E442",
    "blue": "#0072B2",
    "vermillion": "#D55E00",
    "reddish purple": "#CC79A7",
}
AXIS_COLOURS = {
    "x": OKABE_ITO["blue"],
    "y": OKABE_ITO["vermillion"],
    "z": OKABE_ITO["bluish green"],
}
REST_COLOUR = OKABE_ITO["black"]
FINAL_COLOUR = OKABE_ITO["vermillion"]
MEASURED_COLOUR = OKABE_ITO["blue"]
#: marks that are not data (the onset line, legend keys standing for every axis)
NEUTRAL_COLOUR = "#666666"
#: one colour per diameter in the comparison, in this order (black is the rest shape's;
#: yellow is too faint on white for a thin line)
DIAMETER_COLOURS = tuple(
    OKABE_ITO[name]
    for name in ("blue", "orange", "bluish green", "vermillion", "reddish purple", "sky blue")
)

# matplotlib's defaults, then these; "none" writes SVG text as <text>, not as glyph outlines
_STYLE = (
    "default",
    {
        "svg.hashsalt": "helixlab",
        "svg.fonttype": "none",
        "font.size": 8.0,
        "axes.titlesize": 8.0,
        "axes.labelsize": 8.0,
        "xtick.labelsize": MIN_FONT_PT,
        "ytick.labelsize": MIN_FONT_PT,
        "legend.fontsize": MIN_FONT_PT,
        "legend.title_fontsize": MIN_FONT_PT,
        "figure.titlesize": 8.5,
        "axes.linewidth": 0.6,
        "xtick.major.width": 0.6,
        "ytick.major.width": 0.6,
        "xtick.major.size": 2.5,
        "ytick.major.size": 2.5,
        "lines.linewidth": 1.0,
        "lines.markersize": 3.0,
        "axes.grid": True,
        "grid.alpha": 0.35,
        "grid.linewidth": 0.5,
        "legend.frameon": False,
        "legend.handlelength": 1.6,
        "legend.columnspacing": 1.0,
        "figure.dpi": DPI,
        "savefig.dpi": DPI,
    },
)

# Creator carries matplotlib's version, Date the time of saving
_SVG_METADATA = {"Creator": None, "Date": None}

#: zlib level of the PNGs (0-9); the figures are flat colours, which compress well fast
PNG_COMPRESSION = 3

# rcParams are process-global: one figure at a time is built and saved under its rc_context
_RENDER_LOCK = threading.Lock()


# -- documents ------------------------------------------------------------------------------


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _reconstruction(document: Mapping[str, Any]) -> tuple[Reconstruction, np.ndarray, Actuator]:
    """The reconstruction, frame times ``(F,)`` s and actuator of a reconstruction document."""
    read = ReconstructionDocument.from_dict(document)
    return read.reconstruction, read.t_s, read.actuator


def _curve(reconstruction: Reconstruction, index: int | np.ndarray) -> np.ndarray:
    """Backbone ``(F', CURVE_LINKS + 1, 3)`` mm of some frames, fine enough to draw."""
    return backbone(reconstruction.helix[index], stations(CURVE_LINKS))


def _rest_curve(actuator: Actuator) -> np.ndarray:
    """The flat spiral's backbone ``(CURVE_LINKS + 1, 3)`` mm."""
    return backbone(rest_helix(actuator), stations(CURVE_LINKS))[0]


def _thin(count: int) -> np.ndarray:
    """Indices of at most :data:`MAX_MARKERS` of ``count`` points, by a constant stride."""
    return np.arange(0, count, max(1, math.ceil(count / MAX_MARKERS)))


def _formats(formats: str | Sequence[str]) -> tuple[str, ...]:
    chosen = (formats,) if isinstance(formats, str) else tuple(formats)
    unknown = [f for f in chosen if f not in FORMATS]
    if unknown or not chosen or len(set(chosen)) != len(chosen):
        raise ValueError(
            f"formats must be distinct names out of {', '.join(FORMATS)}, got {list(chosen)}"
        )
    return chosen


# -- rendering ------------------------------------------------------------------------------


def _grid(
    figure: Figure,
    rows: int,
    columns: int,
    *,
    margins_pt: tuple[float, float, float, float],
    gaps_pt: tuple[float, float] = (0.0, 0.0),
    **ratios: Sequence[float],
) -> GridSpec:
    """A grid of axes placed by fixed margins and gaps in points, not by measuring texts.

    ``margins_pt`` is (left, right, top, bottom), ``gaps_pt`` (between columns, between
    rows). Every figure has fixed sizes and fixed fonts, so the room its labels, titles and
    legends need is known; a layout engine would measure every text again for each format,
    and cost more than drawing does.
    """
    width, height = _size_pt(figure)
    left, right, top, bottom = margins_pt
    column_gap, row_gap = gaps_pt
    column = (width - left - right - (columns - 1) * column_gap) / columns
    row = (height - top - bottom - (rows - 1) * row_gap) / rows
    return figure.add_gridspec(
        rows,
        columns,
        left=left / width,
        right=1.0 - right / width,
        top=1.0 - top / height,
        bottom=bottom / height,
        wspace=column_gap / column,
        hspace=row_gap / row,
        **ratios,
    )


def _size_pt(figure: Figure) -> tuple[float, float]:
    width_in, height_in = figure.get_size_inches()
    return width_in * 72.0, height_in * 72.0


def _png(figure: Figure) -> bytes:
    """The figure drawn by Agg, as PNG bytes: RGB, its dpi in a ``pHYs`` chunk, no text chunks
    (no software, no date)."""
    canvas = figure.canvas
    canvas.draw()
    bgr = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
    ok, encoded = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:  # pragma: no cover - cv2 fails to encode only without memory
        raise RuntimeError("cv2 could not encode the figure as PNG")
    return with_dpi(encoded.tobytes(), DPI)


def with_dpi(png: bytes, dpi: float) -> bytes:
    """``png`` with a ``pHYs`` chunk saying ``dpi`` (cv2 writes none), right after ``IHDR``.

    >>> import cv2, numpy as np
    >>> data = with_dpi(cv2.imencode(".png", np.zeros((2, 2, 3), np.uint8))[1].tobytes(), 300)
    >>> data[33:54].hex()  # length 9, "pHYs", 11811 dots per metre twice, unit metre, CRC
    '000000097048597300002e2300002e230178a53f76'
    """
    # the signature (8 bytes), then IHDR: length (4), type (4), 13 bytes of data, CRC (4)
    ihdr_end = 8 + 4 + 4 + 13 + 4
    if png[12:16] != b"IHDR" or b"pHYs" in png[: ihdr_end + 8]:
        raise ValueError("not a PNG without pHYs")
    per_metre = round(dpi / 0.0254)
    body = b"pHYs" + struct.pack(">IIB", per_metre, per_metre, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body))
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def _svg(figure: Figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="svg", dpi=DPI, metadata=_SVG_METADATA)
    return buffer.getvalue()


def _render(
    name: str, draw: Callable[[Figure], None], formats: tuple[str, ...], width: str
) -> dict:
    """``{"<name>.<format>": bytes}`` of the figure ``draw`` makes on a blank one of its size."""
    # here, not at the module's top: an API that never draws does not hold matplotlib
    import matplotlib.style
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    write = {"png": _png, "svg": _svg}
    with _RENDER_LOCK, matplotlib.rc_context():
        matplotlib.style.use(_STYLE)
        figure = Figure(figsize=FIGURE_SIZES_IN[width][name], dpi=DPI)
        FigureCanvasAgg(figure)
        draw(figure)
        for axes in figure.axes:
            for axis in (axes.xaxis, axes.yaxis):
                axis.set_major_locator(MaxNLocator(TICKS, steps=TICK_STEPS))
        return {f"{name}.{fmt}": write[fmt](figure) for fmt in formats}


def _title(figure: Figure, text: str) -> None:
    """The figure's title, in the top margin every figure keeps for it."""
    figure.suptitle(text, y=1.0 - 5 / _size_pt(figure)[1], verticalalignment="top")


def _single(figure: Figure) -> bool:
    """Whether ``figure`` is a single column's (views stacked, not side by side)."""
    return _size_pt(figure)[0] < 72 * WIDTHS_IN["double"] - 1


def _views(figure: Figure, margins_pt: tuple[float, float, float, float]) -> list[Axes]:
    """The front and the top view: side by side on a double column, stacked on a single."""
    if _single(figure):
        return list(_grid(figure, 2, 1, margins_pt=margins_pt, gaps_pt=(0, 46)).subplots())
    return list(_grid(figure, 1, 2, margins_pt=margins_pt, gaps_pt=(42, 0)).subplots())


def _view(axes: Axes, j: int, title: str) -> None:
    """Label a view of the x axis against coordinate ``j``, at equal scale."""
    axes.set_xlabel("x (mm)")
    axes.set_ylabel(f"{AXES[j]} (mm)")
    axes.set_title(title)
    axes.set_aspect("equal", adjustable="datalim")


def _draw_trajectory(
    figure: Figure, t_s: np.ndarray, tip_mm: np.ndarray, fit: TrajectoryFit
) -> None:
    from matplotlib.lines import Line2D

    grid = _grid(figure, 3, 1, margins_pt=(40, 8, 40, 28), gaps_pt=(0, 8))
    panels = grid.subplots(sharex=True)
    t_fit = fit.onset_s + np.linspace(0.0, fit.window_s, FIT_SAMPLES)
    p_fit = fit.evaluate(t_fit)
    for i, (axes, axis) in enumerate(zip(panels, AXES, strict=True)):
        colour = AXIS_COLOURS[axis]
        seen = np.isfinite(tip_mm[:, i])
        t, p = t_s[seen], tip_mm[seen, i]
        keep = _thin(len(t))
        axes.plot(
            t[keep],
            p[keep],
            linestyle="none",
            marker="o",
            markersize=2.5,
            markeredgewidth=0.6,
            markerfacecolor="none",
            color=colour,
        )
        axes.plot(t_fit, p_fit[:, i], color=colour, linewidth=1.2)
        axes.axvline(fit.onset_s, color=NEUTRAL_COLOUR, linestyle="--", linewidth=0.8)
        # on a white box in a corner the motion rarely reaches: it leaves the rest value
        axes.text(
            0.99,
            0.94,
            f"RMSE {fit.rmse_mm[i]:.3g} mm",
            transform=axes.transAxes,
            horizontalalignment="right",
            verticalalignment="top",
            fontsize=MIN_FONT_PT,
            bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.85, "pad": 1.5},
        )
        axes.set_ylabel(f"tip {axis} (mm)")
    panels[-1].set_xlabel("time t (s)")
    # one key for the three panels, in grey: each panel's colour is its axis
    keys = [
        Line2D(
            [],
            [],
            linestyle="none",
            marker="o",
            markerfacecolor="none",
            markersize=2.5,
            markeredgewidth=0.6,
            color=NEUTRAL_COLOUR,
        ),
        Line2D([], [], color=NEUTRAL_COLOUR, linewidth=1.2),
        Line2D([], [], color=NEUTRAL_COLOUR, linestyle="--", linewidth=0.8),
    ]
    figure.legend(
        keys,
        ["measured", "fitted", f"onset, {fit.onset_s:.2f} s"],
        loc="upper center",
        ncols=3,
        bbox_to_anchor=(0.5, 1.0 - 17 / _size_pt(figure)[1]),
    )
    voltage = "" if fit.voltage_v is None else f", {fit.voltage_v:g} V step"
    _title(figure, f"Tip: measured and fitted, Eq. 18 (degree {fit.degree}){voltage}")


def _draw_shape(
    figure: Figure,
    rest_mm: np.ndarray,
    final_mm: np.ndarray,
    final_t_s: float,
    tip_mm: np.ndarray,
    outer_diameter_mm: float,
) -> None:
    single = _single(figure)
    front, top = _views(figure, (40, 8, 30, 56 if single else 48))
    for axes, j, title in ((front, 2, "front view (x–z)"), (top, 1, "top view (x–y)")):
        axes.plot(
            rest_mm[:, 0], rest_mm[:, j], color=REST_COLOUR, linewidth=1.0, label="rest shape"
        )
        axes.plot(
            final_mm[:, 0],
            final_mm[:, j],
            color=FINAL_COLOUR,
            linestyle=":",
            linewidth=1.4,
            label=f"final shape, t = {final_t_s:.2f} s",
        )
        seen = np.isfinite(tip_mm[:, 0]) & np.isfinite(tip_mm[:, j])
        tips = tip_mm[seen][_thin(int(seen.sum()))]
        axes.plot(
            tips[:, 0],
            tips[:, j],
            linestyle="none",
            marker="*",
            markersize=4,
            color=MEASURED_COLOUR,
            label="measured tip",
        )
        _view(axes, j, title)
    figure.legend(
        *front.get_legend_handles_labels(),
        loc="lower center",
        ncols=2 if single else 3,
        bbox_to_anchor=(0.5, 2 / _size_pt(figure)[1]),
    )
    _title(figure, f"Backbone at rest and in the last frame, {outer_diameter_mm:g} mm")


def _draw_sequence(
    figure: Figure, reconstruction: Reconstruction, t_s: np.ndarray, outer_diameter_mm: float
) -> None:
    count = min(SEQUENCE_INSTANTS, len(t_s))
    index = np.unique(np.round(np.linspace(0, len(t_s) - 1, count)).astype(int))
    curves = _curve(reconstruction, index)
    import matplotlib

    # viridis without its last tenth, whose yellow is faint on white
    shades = matplotlib.colormaps["viridis"](np.linspace(0.0, 0.9, len(index)))
    single = _single(figure)
    front, top = _views(figure, (40, 8, 30, 62) if single else (40, 64, 30, 30))
    for axes, j, title in ((front, 2, "front view (x–z)"), (top, 1, "top view (x–y)")):
        for curve, k, shade in zip(curves, index, shades, strict=True):
            axes.plot(
                curve[:, 0], curve[:, j], color=shade, linewidth=1.0, label=f"t = {t_s[k]:.2f} s"
            )
        _view(axes, j, title)
    if single:
        figure.legend(
            *top.get_legend_handles_labels(),
            loc="lower center",
            ncols=4,
            bbox_to_anchor=(0.5, 2 / _size_pt(figure)[1]),
        )
    else:
        top.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), title="time")
    _title(
        figure,
        f"Backbone at {len(index)} instants, t = {t_s[index[0]]:.2f}–{t_s[index[-1]]:.2f} s, "
        f"{outer_diameter_mm:g} mm",
    )


def experiment_figures(
    *,
    track: Mapping[str, Any],
    fit: Mapping[str, Any],
    reconstruction: Mapping[str, Any],
    formats: str | Sequence[str] = FORMATS,
    width: str = DEFAULT_WIDTH,
    names: Sequence[str] = FIGURE_NAMES,
) -> dict[str, bytes]:
    """The figures ``names`` (all of :data:`FIGURE_NAMES`) of one run, in each of ``formats``.

    Parameters
    ----------
    track : mapping
        The track document (docs/rest.md); its frames with a tip are the measured points.
    fit : mapping
        The fit document (:meth:`~pipeline.fit.TrajectoryFit.to_dict`).
    reconstruction : mapping
        The reconstruction document (:func:`~pipeline.model.reconstruction_document`); its
        last frame is the final shape.
    formats : str or sequence of str
        Out of :data:`FORMATS`.
    width : {"double", "single"}
        The column width drawn for (:data:`WIDTHS_IN`).
    names : sequence of str
        Out of :data:`FIGURE_NAMES`.

    Returns
    -------
    dict of str to bytes
        ``{"trajectory.png": ..., "trajectory.svg": ..., "shape.png": ..., ...}``: each figure
        of ``names`` in each format, of the size :data:`FIGURE_SIZES_PX` gives.

    Raises
    ------
    ValueError
        If a document is malformed (the message names the document and the key) or a format
        is unknown.
    """
    chosen = _formats(formats)
    _check_width(width)
    unknown = [n for n in names if n not in FIGURE_NAMES]
    if unknown or not names:
        raise ValueError(f"names must be out of {', '.join(FIGURE_NAMES)}, got {list(names)}")
    trajectory = TrajectoryFit.from_dict(fit)
    t_measured, tip_measured = TrackDocument.from_dict(track).tips()
    rec, t_s, actuator = _reconstruction(reconstruction)
    rest = _rest_curve(actuator)
    final = _curve(rec, -1)[0]
    diameter = actuator.outer_diameter_mm

    files: dict[str, bytes] = {}
    draws = {
        "trajectory": lambda f: _draw_trajectory(f, t_measured, tip_measured, trajectory),
        "shape": lambda f: _draw_shape(f, rest, final, t_s[-1], tip_measured, diameter),
        "sequence": lambda f: _draw_sequence(f, rec, t_s, diameter),
    }
    for name in FIGURE_NAMES:
        if name in names:
            files.update(_render(name, draws[name], chosen, width))
    return files


def _check_width(width: str) -> None:
    if width not in WIDTHS_IN:
        raise ValueError(f"width must be one of {', '.join(WIDTHS)}, got {width!r}")


# -- across diameters -----------------------------------------------------------------------


#: no measured points: a run made without its track
_NO_POINTS = np.empty(0)
_NO_POINTS.setflags(write=False)


def _array(value: object, name: str, columns: int | None) -> np.ndarray:
    """``value`` as a read-only float array of shape ``(M,)``, or ``(M, columns)``."""
    if columns is None:
        a = np.array(value, dtype=np.float64)
        if a.ndim != 1:
            raise ValueError(f"{name} must have shape (M,), got {a.shape}")
        a = check_finite(a, name)
    else:
        a = np.array(as_points(value, columns, name, rows="M"))
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ComparisonRun:
    """What the comparison figure draws of one run.

    Attributes
    ----------
    voltage_v : float or None, V
        The step voltage, as the fit document carries it.
    tau_s : (M,) float, s
        Times since the onset, over the fitted window [0, T].
    displacement_mm : (M,) float, mm
        The fitted tip displacement |Δp(τ)| at those times.
    final_backbone_mm : (S, 3) float, mm
        The backbone of the last reconstructed frame.
    rest_backbone_mm : (S, 3) float, mm
        The backbone of the flat spiral as cut.
    measured_tau_s : (K,) float, s
        Times since the onset of the measured frames in the window with a full 3D tip; empty
        when the run was made without its track.
    measured_displacement_mm : (K,) float, mm
        |p − p_rest| of those frames, p_rest the fit's rest position.
    """

    voltage_v: float | None
    tau_s: np.ndarray
    displacement_mm: np.ndarray
    final_backbone_mm: np.ndarray
    rest_backbone_mm: np.ndarray
    measured_tau_s: np.ndarray = field(default_factory=lambda: _NO_POINTS)
    measured_displacement_mm: np.ndarray = field(default_factory=lambda: _NO_POINTS)

    def __post_init__(self) -> None:
        if self.voltage_v is not None:
            if not _number(self.voltage_v):
                raise ValueError(
                    f"voltage_v must be a finite number or None, got {self.voltage_v!r}"
                )
            object.__setattr__(self, "voltage_v", float(self.voltage_v))
        for f in fields(self):
            if f.name != "voltage_v":
                columns = 3 if f.name.endswith("backbone_mm") else None
                value = _array(getattr(self, f.name), f.name, columns)
                object.__setattr__(self, f.name, value)
        for times, values in (
            ("tau_s", "displacement_mm"),
            ("measured_tau_s", "measured_displacement_mm"),
        ):
            if len(getattr(self, times)) != len(getattr(self, values)):
                raise ValueError(f"{values} must have one value per entry of {times}")
        if len(self.tau_s) < 2:
            raise ValueError(f"tau_s must have at least 2 times, got {len(self.tau_s)}")

    @classmethod
    def from_documents(
        cls,
        fit: Mapping[str, Any],
        reconstruction: Mapping[str, Any],
        track: Mapping[str, Any] | None = None,
    ) -> ComparisonRun:
        """The run as its fit, reconstruction and (optionally) track documents give it.

        Parameters
        ----------
        fit : mapping
            The fit document; |Δp| is its curve at :data:`FIT_SAMPLES` times over [0, T].
        reconstruction : mapping
            The reconstruction document; its last frame is the final shape.
        track : mapping, optional
            The track document, for the measured displacements.

        Raises
        ------
        ValueError
            If a document is malformed; the message names the document and the key.
        """
        trajectory = TrajectoryFit.from_dict(fit)
        rec, _, actuator = _reconstruction(reconstruction)
        tau = np.linspace(0.0, trajectory.window_s, FIT_SAMPLES)
        displacement = trajectory.displacement_u(tau / trajectory.window_s)
        measured_tau, measured = np.empty(0), np.empty(0)
        if track is not None:
            t_s, tip_mm = TrackDocument.from_dict(track).tips()
            tau_k = t_s - trajectory.onset_s
            inside = np.isfinite(tip_mm).all(axis=1) & (tau_k >= 0) & (tau_k <= trajectory.window_s)
            measured_tau = tau_k[inside]
            measured = np.linalg.norm(tip_mm[inside] - trajectory.rest_mm, axis=1)
        return cls(
            voltage_v=trajectory.voltage_v,
            tau_s=tau,
            displacement_mm=np.linalg.norm(displacement, axis=1),
            final_backbone_mm=_curve(rec, -1)[0],
            rest_backbone_mm=_rest_curve(actuator),
            measured_tau_s=measured_tau,
            measured_displacement_mm=measured,
        )


#: per voltage of the comparison, in ascending order: the line style of its runs and the
#: marker of its group (told apart in print without colour)
VOLTAGE_LINESTYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)))
VOLTAGE_MARKERS = ("o", "s", "^", "D", "v")


def _voltage_styles(runs: list[tuple[float, Sequence[ComparisonRun]]]) -> dict[Any, int]:
    volts = sorted({r.voltage_v for _, rs in runs for r in rs if r.voltage_v is not None})
    styles: dict[Any, int] = {v: k for k, v in enumerate(volts)}
    styles[None] = len(volts)
    return styles


def _draw_comparison(
    figure: Figure,
    runs: list[tuple[float, Sequence[ComparisonRun]]],
    footnote: Sequence[str],
    groups: Mapping[tuple[float, float], GroupInterval],
) -> None:
    styles = _voltage_styles(runs)
    grid = _comparison_frame(figure, _comparison_key(runs, styles), footnote, len(runs))
    top = grid[0, :].subgridspec(1, 2, wspace=0.3, width_ratios=(1.5, 1.0))
    trend = figure.add_subplot(top[0, 0])
    response = figure.add_subplot(top[0, 1])
    views = [figure.add_subplot(grid[1, k]) for k in range(len(runs))]
    for k, (diameter, diameter_runs) in enumerate(runs):
        colour = DIAMETER_COLOURS[k % len(DIAMETER_COLOURS)]
        _draw_diameter_runs(trend, views[k], diameter, diameter_runs, colour, styles)
        _draw_voltage_response(response, diameter, groups, colour, styles)
    trend.set_xlabel("time since onset τ (s)")
    trend.set_ylabel("tip displacement |Δp| (mm)")
    measured = any(len(r.measured_tau_s) for _, rs in runs for r in rs)
    trend.set_title("Fitted per run" + (", measured as dots" if measured else ""))
    response.set_xlabel("voltage (V)")
    response.set_ylabel("final |Δp| (mm)")
    response.set_title("Mean, 95 % CI")
    if groups:
        volts = sorted({v for _, v in groups})
        pad = 0.15 * (volts[-1] - volts[0]) if len(volts) > 1 else 0.25
        # room on the right for the last voltage's n
        response.set_xlim(volts[0] - pad, volts[-1] + (3 if _single(figure) else 2) * pad)
    _one_scale(figure, views, runs)
    _title(figure, "Runs across diameters (rest shapes in black)")


def _comparison_key(
    runs: list[tuple[float, Sequence[ComparisonRun]]], styles: Mapping[Any, int]
) -> list[Line2D]:
    """The key: the diameters' colours, then the voltages' line styles and markers (in grey:
    they mean no diameter)."""
    from matplotlib.lines import Line2D

    keys = [
        Line2D([], [], color=DIAMETER_COLOURS[k % len(DIAMETER_COLOURS)], label=f"{d:g} mm")
        for k, (d, _) in enumerate(runs)
    ]
    keys += [
        Line2D(
            [],
            [],
            color=NEUTRAL_COLOUR,
            linestyle=VOLTAGE_LINESTYLES[i % len(VOLTAGE_LINESTYLES)],
            marker=VOLTAGE_MARKERS[i % len(VOLTAGE_MARKERS)],
            markersize=4,
            label=f"{v:g} V" if v is not None else "no voltage",
        )
        for v, i in sorted(styles.items(), key=lambda item: item[1])
        if v is not None or any(r.voltage_v is None for _, rs in runs for r in rs)
    ]
    return keys


def _comparison_frame(
    figure: Figure, keys: list[Line2D], footnote: Sequence[str], diameters: int
) -> GridSpec:
    """The plots' grid with the key under the title and over the plots, where it hides no
    data, and the footnote at the bottom."""
    # the footnote's lines, wrapped to the figure's width, take room from the plots below the
    # x axis' label
    width_pt, height_pt = _size_pt(figure)
    columns = int((width_pt - 16) / (FOOTNOTE_CHAR_EM * FOOTNOTE_FONT_SIZE))
    lines = [part for line in footnote for part in textwrap.wrap(line, columns) or [""]]
    note_pt = FOOTNOTE_LINE_PT * len(lines) + (6 if lines else 0)
    per_row = 4 if _single(figure) else 8
    key_rows = math.ceil(len(keys) / per_row)
    grid = _grid(
        figure,
        2,
        diameters,
        margins_pt=(40, 8, 36 + 13 * key_rows, 28 + note_pt),
        gaps_pt=(34 if _single(figure) else 44, 44),
        height_ratios=(1.2, 1.0),
    )
    figure.legend(
        handles=keys,
        loc="upper center",
        bbox_to_anchor=(0.5, 1.0 - 20 / height_pt),
        ncol=min(len(keys), per_row),
        frameon=False,
        handlelength=2.6,
        borderaxespad=0.0,
    )
    if lines:
        figure.text(
            8 / width_pt,
            4 / height_pt,
            "\n".join(lines),
            fontsize=FOOTNOTE_FONT_SIZE,
            linespacing=1.2,
            color=NEUTRAL_COLOUR,
            verticalalignment="bottom",
        )
    return grid


def _draw_diameter_runs(
    trend: Axes,
    view: Axes,
    diameter: float,
    diameter_runs: Sequence[ComparisonRun],
    colour: str,
    styles: Mapping[Any, int],
) -> None:
    """One diameter's runs: fitted and measured displacements on the trend, final shapes
    over the rest shape in its view."""
    for run in diameter_runs:
        style = VOLTAGE_LINESTYLES[styles[run.voltage_v] % len(VOLTAGE_LINESTYLES)]
        trend.plot(run.tau_s, run.displacement_mm, color=colour, linestyle=style, linewidth=1.0)
        keep = _thin(len(run.measured_tau_s))
        trend.plot(
            run.measured_tau_s[keep],
            run.measured_displacement_mm[keep],
            linestyle="none",
            marker=".",
            markersize=2,
            color=colour,
            alpha=0.5,
            label="_nolegend_",
        )
        view.plot(
            run.final_backbone_mm[:, 0],
            run.final_backbone_mm[:, 2],
            color=colour,
            linestyle=style,
            linewidth=1.0,
        )
    rest = diameter_runs[0].rest_backbone_mm
    view.plot(rest[:, 0], rest[:, 2], color=REST_COLOUR, linewidth=0.7)
    view.set_title(f"{diameter:g} mm")
    view.set_xlabel("x (mm)")
    view.set_ylabel("z (mm)")


def _draw_voltage_response(
    response: Axes,
    diameter: float,
    groups: Mapping[tuple[float, float], GroupInterval],
    colour: str,
    styles: Mapping[Any, int],
) -> None:
    """The voltage response: each group's mean final displacement with its 95 % interval."""
    mine = sorted((v, g) for (d, v), g in groups.items() if d == diameter)
    if mine:
        response.plot(
            [v for v, _ in mine],
            [g.mean for _, g in mine],
            color=colour,
            linewidth=0.8,
            label=f"{diameter:g} mm",
        )
    for v, g in mine:
        marker = VOLTAGE_MARKERS[styles.get(v, len(styles)) % len(VOLTAGE_MARKERS)]
        low, high = g.ci95 if g.ci95 is not None else (g.mean, g.mean)
        response.errorbar(
            [v],
            [g.mean],
            yerr=[[g.mean - low], [high - g.mean]],
            color=colour,
            marker=marker,
            markersize=4,
            capsize=2.5,
            linewidth=0.8,
        )
        response.annotate(
            f"n={g.runs}",
            (v, g.mean),
            xytext=(4, -3),
            textcoords="offset points",
            fontsize=MIN_FONT_PT,
            color=colour,
            verticalalignment="top",
        )


def _one_scale(
    figure: Figure, views: list[Axes], runs: list[tuple[float, Sequence[ComparisonRun]]]
) -> None:
    """One scale for every diameter's view, so that their sizes compare: limits that span
    every shape, widened to the boxes' proportions so that x and z are at equal scale."""
    points = np.concatenate(
        [np.concatenate([r.final_backbone_mm, r.rest_backbone_mm]) for _, rs in runs for r in rs]
    )
    low, high = points.min(axis=0)[[0, 2]], points.max(axis=0)[[0, 2]]
    centre, span = (low + high) / 2, 1.1 * np.maximum(high - low, 1e-3)
    box = views[0].get_position().transformed(figure.transFigure)
    span = np.maximum(span, span[::-1] * np.array([box.width / box.height, box.height / box.width]))
    for axes in views:
        axes.set_xlim(centre[0] - span[0] / 2, centre[0] + span[0] / 2)
        axes.set_ylim(centre[1] - span[1] / 2, centre[1] + span[1] / 2)
        axes.set_aspect("equal", adjustable="box")


class GroupInterval(NamedTuple):
    """A (diameter, voltage) group's number of runs, mean final displacement (mm) and its
    95 % interval (None for a single run), as ``GET /comparisons`` reports them."""

    runs: int
    mean: float
    ci95: tuple[float, float] | None


def comparison_figure(
    runs_by_diameter: Mapping[float, Sequence[ComparisonRun]],
    fmt: str = "png",
    footnote: Sequence[str] = (),
    width: str = DEFAULT_WIDTH,
    groups: Mapping[tuple[float, float], GroupInterval] | None = None,
) -> bytes:
    """The comparison figure of ``GET /comparisons/figure.png``, of size
    ``FIGURE_SIZES_PX[width]["comparison"]``.

    Parameters
    ----------
    runs_by_diameter : mapping of float to sequence of ComparisonRun
        Outer diameter (mm) → its runs; drawn in ascending diameter, coloured in the order of
        :data:`DIAMETER_COLOURS`.
    fmt : {"png", "svg"}
    footnote : sequence of str
        Lines written under the plots (the runs left out, say), at most
        :data:`FOOTNOTE_MAX_LINES`, wrapped to the width; the plots give up the room they take.
    width : {"double", "single"}
    groups : mapping of (float, float) to GroupInterval, optional
        (diameter, voltage) → the group's mean final displacement and interval, drawn against
        the voltage; without it, each group's mean of its runs' fitted final displacement
        (no interval).

    Returns
    -------
    bytes

    Raises
    ------
    ValueError
        If there are no diameters, a diameter is not positive and finite or has no runs, the
        format is unknown, or the footnote is not a sequence of at most
        :data:`FOOTNOTE_MAX_LINES` strings.
    """
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {', '.join(FORMATS)}, got {fmt!r}")
    _check_width(width)
    footnote = list(footnote)
    if len(footnote) > FOOTNOTE_MAX_LINES or not all(isinstance(x, str) for x in footnote):
        raise ValueError(f"footnote must be at most {FOOTNOTE_MAX_LINES} strings")
    if not runs_by_diameter:
        raise ValueError("no diameters to compare")
    runs = []
    for diameter, diameter_runs in sorted(runs_by_diameter.items()):
        d = float(diameter)
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"outer_diameter_mm must be positive and finite, got {diameter}")
        if not diameter_runs:
            raise ValueError(f"no runs for outer_diameter_mm = {d:g}")
        runs.append((d, list(diameter_runs)))
    if groups is None:
        finals: dict[tuple[float, float], list[float]] = {}
        for d, rs in runs:
            for r in rs:
                if r.voltage_v is not None:
                    finals.setdefault((d, r.voltage_v), []).append(float(r.displacement_mm[-1]))
        groups = {k: GroupInterval(len(v), float(np.mean(v)), None) for k, v in finals.items()}
    files = _render(
        "comparison", lambda f: _draw_comparison(f, runs, footnote, groups), (fmt,), width
    )
    return files[f"comparison.{fmt}"]
