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

Sizes are fixed: :data:`FIGURE_SIZES_PX` at :data:`DPI`. The SVG's width and height are in
points (:data:`FIGURE_SIZES_PT`); at 96 dpi a browser, which shows 96 CSS pixels per inch,
draws the SVG at the PNG's pixel size.

>>> FIGURE_SIZES_PX["trajectory"], FIGURE_SIZES_PT["trajectory"]
((1200, 800), (900.0, 600.0))
"""

from __future__ import annotations

import io
import math
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import cv2
import matplotlib
import matplotlib.style
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.gridspec import GridSpec
from matplotlib.ticker import MaxNLocator

from pipeline.actuator import Actuator
from pipeline.compare import fit_from_document
from pipeline.fit import AXES, TrajectoryFit
from pipeline.kinematics import Reconstruction, backbone, stations
from pipeline.model import reconstruction_from_document, rest_helix

#: the figures of one run, each written as ``<name>.<format>``
FIGURE_NAMES = ("trajectory", "shape", "sequence")

#: the formats a figure is written in
FORMATS = ("png", "svg")

#: pixels per inch of the PNGs; 96 makes an SVG's points come out at the PNG's size in a browser
DPI = 96

#: width and height of each figure's PNG, pixels
FIGURE_SIZES_PX = {
    "trajectory": (1200, 800),
    "shape": (1200, 600),
    "sequence": (1200, 600),
    "comparison": (1400, 800),
}

#: the comparison figure's footnote: its most lines, their font size (points) and the height
#: each line takes (px); eight lines keep more than half of the figure for the plots
FOOTNOTE_MAX_LINES = 8
FOOTNOTE_FONT_SIZE = 9.0
FOOTNOTE_LINE_PX = 16

#: width and height of each figure's SVG, points (1/72 inch)
FIGURE_SIZES_PT = {name: (w * 72 / DPI, h * 72 / DPI) for name, (w, h) in FIGURE_SIZES_PX.items()}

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

AXIS_COLOURS = {"x": "#1f77b4", "y": "#2ca02c", "z": "#9467bd"}
REST_COLOUR = "black"
FINAL_COLOUR = "red"
MEASURED_COLOUR = "blue"

# matplotlib's defaults, then these; "none" writes SVG text as <text>, not as glyph outlines
_STYLE = (
    "default",
    {
        "svg.hashsalt": "helixlab",
        "svg.fonttype": "none",
        "font.size": 11.0,
        "axes.grid": True,
        "grid.alpha": 0.35,
        "legend.fontsize": 10.0,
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


def measured_tips(track: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Times and tips of the frames of a track document that have a tip.

    Parameters
    ----------
    track : mapping
        The docs/rest.md track document: ``frames``, each with ``t_s`` and ``tip_mm`` (``[x, y, z]``
        or null; y is null in a side-only frame), and ``lost``.

    Returns
    -------
    t_s : (K,) float, s
        Times of the frames that are not lost and have a tip.
    tip_mm : (K, 3) float, mm
        Their tips; NaN where a coordinate is null.

    Raises
    ------
    ValueError
        If the document has no list of frames, or a frame with a tip has no finite ``t_s`` or
        a ``tip_mm`` that is not three numbers or nulls; the message names the frame.

    Examples
    --------
    >>> t, tip = measured_tips({"frames": [
    ...     {"t_s": 0.0, "tip_mm": [8.0, 0.0, 0.0], "lost": False},
    ...     {"t_s": 0.1, "tip_mm": None, "lost": True},
    ...     {"t_s": 0.2, "tip_mm": [7.9, None, -0.1], "lost": False}]})
    >>> t, tip
    (array([0. , 0.2]), array([[ 8. ,  0. ,  0. ],
           [ 7.9,  nan, -0.1]]))
    """
    frames = track.get("frames") if isinstance(track, Mapping) else None
    if not isinstance(frames, Sequence) or isinstance(frames, str):
        raise ValueError("track document: frames must be a list")
    times, tips = [], []
    for i, frame in enumerate(frames):
        if not isinstance(frame, Mapping):
            raise ValueError(f"track document: frames[{i}] must be an object")
        tip = frame.get("tip_mm")
        if frame.get("lost") or tip is None:
            continue
        t = frame.get("t_s")
        if not _number(t):
            raise ValueError(f"track document: frames[{i}].t_s must be a finite number, got {t!r}")
        if not isinstance(tip, Sequence) or isinstance(tip, str) or len(tip) != 3:
            raise ValueError(f"track document: frames[{i}].tip_mm must be [x, y, z], got {tip!r}")
        if not all(c is None or _number(c) for c in tip):
            raise ValueError(
                f"track document: frames[{i}].tip_mm must hold finite numbers or nulls, got {tip!r}"
            )
        times.append(float(t))
        tips.append([math.nan if c is None else float(c) for c in tip])
    return np.array(times, dtype=np.float64), np.array(tips, dtype=np.float64).reshape(-1, 3)


def _reconstruction(document: Mapping[str, Any]) -> tuple[Reconstruction, np.ndarray, Actuator]:
    """The reconstruction, frame times ``(F,)`` s and actuator of a reconstruction document."""
    if not isinstance(document, Mapping):
        raise ValueError(
            f"reconstruction document must be an object, got {type(document).__name__}"
        )
    frames = document.get("frames")
    if not isinstance(frames, Sequence) or isinstance(frames, str) or not frames:
        raise ValueError("reconstruction document: frames must be a non-empty list")
    if not isinstance(document.get("actuator"), Mapping):
        raise ValueError("reconstruction document: actuator must be an object")
    try:
        reconstruction, t_s = reconstruction_from_document(document)
    except (KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"reconstruction document: malformed frames ({e!r})") from None
    if not np.all(np.isfinite(t_s)):
        raise ValueError("reconstruction document: frames[].t_s must be finite numbers")
    return reconstruction, t_s, Actuator.from_dict(document["actuator"])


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
    margins_px: tuple[float, float, float, float],
    gaps_px: tuple[float, float] = (0.0, 0.0),
    **ratios: Sequence[float],
) -> GridSpec:
    """A grid of axes placed by fixed margins and gaps in pixels, not by measuring texts.

    ``margins_px`` is (left, right, top, bottom), ``gaps_px`` (between columns, between
    rows). Every figure has one fixed size and fixed fonts, so the room its labels, titles and
    legends need is known; a layout engine would measure every text again for each format,
    and cost more than drawing does.
    """
    width, height = figure.bbox.width, figure.bbox.height
    left, right, top, bottom = margins_px
    column_gap, row_gap = gaps_px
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


def _png(figure: Figure) -> bytes:
    """The figure drawn by Agg, as PNG bytes: RGB, no text chunks (no software, no date)."""
    canvas = figure.canvas
    canvas.draw()
    bgr = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
    ok, encoded = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:  # pragma: no cover - cv2 fails to encode only without memory
        raise RuntimeError("cv2 could not encode the figure as PNG")
    return encoded.tobytes()


def _svg(figure: Figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="svg", dpi=DPI, metadata=_SVG_METADATA)
    return buffer.getvalue()


def _render(name: str, draw: Callable[[Figure], None], formats: tuple[str, ...]) -> dict:
    """``{"<name>.<format>": bytes}`` of the figure ``draw`` makes on a blank one of its size."""
    width, height = FIGURE_SIZES_PX[name]
    write = {"png": _png, "svg": _svg}
    with _RENDER_LOCK, matplotlib.rc_context():
        matplotlib.style.use(_STYLE)
        figure = Figure(figsize=(width / DPI, height / DPI), dpi=DPI)
        FigureCanvasAgg(figure)
        draw(figure)
        for axes in figure.axes:
            for axis in (axes.xaxis, axes.yaxis):
                axis.set_major_locator(MaxNLocator(TICKS, steps=TICK_STEPS))
        return {f"{name}.{fmt}": write[fmt](figure) for fmt in formats}


def _title(figure: Figure, text: str) -> None:
    """The figure's title, in the top margin every figure keeps for it."""
    figure.suptitle(text, y=1.0 - 10 / figure.bbox.height, verticalalignment="top")


def _view(axes: Axes, j: int, title: str) -> None:
    """Label a view of the x axis against coordinate ``j``, at equal scale."""
    axes.set_xlabel("x (mm)")
    axes.set_ylabel(f"{AXES[j]} (mm)")
    axes.set_title(title)
    axes.set_aspect("equal", adjustable="datalim")


def _draw_trajectory(
    figure: Figure, t_s: np.ndarray, tip_mm: np.ndarray, fit: TrajectoryFit
) -> None:
    grid = _grid(figure, 3, 1, margins_px=(80, 260, 45, 55), gaps_px=(0, 18))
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
            markersize=4,
            markerfacecolor="none",
            color=colour,
            label=f"measured {axis}",
        )
        axes.plot(
            t_fit,
            p_fit[:, i],
            color=colour,
            linewidth=2.0,
            label=f"fitted {axis}, RMSE {fit.rmse_mm[i]:.3g} mm",
        )
        axes.axvline(
            fit.onset_s,
            color="0.45",
            linestyle="--",
            linewidth=1.0,
            label=f"onset, {fit.onset_s:.2f} s",
        )
        axes.set_ylabel(f"tip {axis} (mm)")
        axes.legend(loc="center left", bbox_to_anchor=(1.01, 0.5))
    panels[-1].set_xlabel("time t (s)")
    voltage = "" if fit.voltage_v is None else f", {fit.voltage_v:g} V step"
    _title(
        figure,
        f"Tip position: measured and fitted (degree-{fit.degree} polynomial, Eq. 18){voltage}",
    )


def _draw_shape(
    figure: Figure,
    rest_mm: np.ndarray,
    final_mm: np.ndarray,
    final_t_s: float,
    tip_mm: np.ndarray,
    outer_diameter_mm: float,
) -> None:
    grid = _grid(figure, 1, 2, margins_px=(75, 20, 65, 100), gaps_px=(90, 0))
    front, top = grid.subplots()
    for axes, j, title in ((front, 2, "front view (x–z)"), (top, 1, "top view (x–y)")):
        axes.plot(
            rest_mm[:, 0], rest_mm[:, j], color=REST_COLOUR, linewidth=1.5, label="rest shape"
        )
        axes.plot(
            final_mm[:, 0],
            final_mm[:, j],
            color=FINAL_COLOUR,
            linestyle=":",
            linewidth=2.0,
            label=f"final shape, t = {final_t_s:.2f} s",
        )
        seen = np.isfinite(tip_mm[:, 0]) & np.isfinite(tip_mm[:, j])
        tips = tip_mm[seen][_thin(int(seen.sum()))]
        axes.plot(
            tips[:, 0],
            tips[:, j],
            linestyle="none",
            marker="*",
            markersize=7,
            color=MEASURED_COLOUR,
            label="measured tip",
        )
        _view(axes, j, title)
    figure.legend(
        *front.get_legend_handles_labels(),
        loc="lower center",
        ncols=3,
        bbox_to_anchor=(0.5, 8 / figure.bbox.height),
    )
    _title(
        figure,
        f"Backbone at rest and in the final frame, {outer_diameter_mm:g} mm actuator",
    )


def _draw_sequence(
    figure: Figure, reconstruction: Reconstruction, t_s: np.ndarray, outer_diameter_mm: float
) -> None:
    count = min(SEQUENCE_INSTANTS, len(t_s))
    index = np.unique(np.round(np.linspace(0, len(t_s) - 1, count)).astype(int))
    curves = _curve(reconstruction, index)
    # viridis without its last tenth, whose yellow is faint on white
    shades = matplotlib.colormaps["viridis"](np.linspace(0.0, 0.9, len(index)))
    grid = _grid(figure, 1, 2, margins_px=(75, 150, 65, 55), gaps_px=(90, 0))
    front, top = grid.subplots()
    for axes, j, title in ((front, 2, "front view (x–z)"), (top, 1, "top view (x–y)")):
        for curve, k, shade in zip(curves, index, shades, strict=True):
            axes.plot(
                curve[:, 0], curve[:, j], color=shade, linewidth=1.6, label=f"t = {t_s[k]:.2f} s"
            )
        _view(axes, j, title)
    top.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), title="time")
    _title(
        figure,
        f"Backbone sequence at {len(index)} instants from t = {t_s[index[0]]:.2f} s to "
        f"{t_s[index[-1]]:.2f} s, {outer_diameter_mm:g} mm actuator",
    )


def experiment_figures(
    *,
    track: Mapping[str, Any],
    fit: Mapping[str, Any],
    reconstruction: Mapping[str, Any],
    formats: str | Sequence[str] = FORMATS,
) -> dict[str, bytes]:
    """The figures of :data:`FIGURE_NAMES` of one run, in each of ``formats``.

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

    Returns
    -------
    dict of str to bytes
        ``{"trajectory.png": ..., "trajectory.svg": ..., "shape.png": ..., ...}``: each figure
        of :data:`FIGURE_NAMES` in each format, of the size :data:`FIGURE_SIZES_PX` gives.

    Raises
    ------
    ValueError
        If a document is malformed (the message names the document and the key) or a format
        is unknown.
    """
    chosen = _formats(formats)
    trajectory = fit_from_document(fit)
    t_measured, tip_measured = measured_tips(track)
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
        files.update(_render(name, draws[name], chosen))
    return files


# -- across diameters -----------------------------------------------------------------------


#: no measured points: a run made without its track
_NO_POINTS = np.empty(0)
_NO_POINTS.setflags(write=False)


def _array(value: object, name: str, columns: int | None) -> np.ndarray:
    """``value`` as a read-only float array of shape ``(M,)``, or ``(M, columns)``."""
    a = np.array(value, dtype=np.float64)
    expected = "(M,)" if columns is None else f"(M, {columns})"
    if a.ndim != (1 if columns is None else 2) or (columns is not None and a.shape[1] != columns):
        raise ValueError(f"{name} must have shape {expected}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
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
        trajectory = fit_from_document(fit)
        rec, _, actuator = _reconstruction(reconstruction)
        tau = np.linspace(0.0, trajectory.window_s, FIT_SAMPLES)
        displacement = trajectory.displacement_u(tau / trajectory.window_s)
        measured_tau, measured = np.empty(0), np.empty(0)
        if track is not None:
            t_s, tip_mm = measured_tips(track)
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


def _draw_comparison(
    figure: Figure, runs: list[tuple[float, Sequence[ComparisonRun]]], footnote: Sequence[str]
) -> None:
    # the footnote's lines take room from the plots, below the x axis' label
    note_px = FOOTNOTE_LINE_PX * len(footnote) + (8 if footnote else 0)
    grid = _grid(
        figure,
        2,
        len(runs),
        margins_px=(75, 20, 65, 55 + note_px),
        gaps_px=(80, 85),
        height_ratios=(1.2, 1.0),
    )
    if footnote:
        figure.text(
            10 / figure.bbox.width,
            8 / figure.bbox.height,
            "\n".join(footnote),
            fontsize=FOOTNOTE_FONT_SIZE,
            linespacing=1.2,
            color="#5b6470",
            verticalalignment="bottom",
        )
    trend = figure.add_subplot(grid[0, :])
    views = [figure.add_subplot(grid[1, k]) for k in range(len(runs))]
    palette = matplotlib.colormaps["tab10"]
    for k, (diameter, diameter_runs) in enumerate(runs):
        colour = palette(k % 10)
        volts = sorted({r.voltage_v for r in diameter_runs if r.voltage_v is not None})
        at = f" at {', '.join(f'{v:g}' for v in volts)} V" if volts else ""
        plural = "s" if len(diameter_runs) > 1 else ""
        for j, run in enumerate(diameter_runs):
            label = f"{diameter:g} mm, {len(diameter_runs)} run{plural}{at}"
            trend.plot(
                run.tau_s,
                run.displacement_mm,
                color=colour,
                linewidth=1.6,
                label=label if j == 0 else "_nolegend_",
            )
            keep = _thin(len(run.measured_tau_s))
            trend.plot(
                run.measured_tau_s[keep],
                run.measured_displacement_mm[keep],
                linestyle="none",
                marker=".",
                markersize=3,
                color=colour,
                alpha=0.5,
                label="_nolegend_",
            )
            views[k].plot(
                run.final_backbone_mm[:, 0],
                run.final_backbone_mm[:, 2],
                color=colour,
                linewidth=1.4,
            )
        rest = diameter_runs[0].rest_backbone_mm
        views[k].plot(rest[:, 0], rest[:, 2], color=REST_COLOUR, linewidth=1.0)
        views[k].set_title(f"{diameter:g} mm: final shape{plural}, rest in black")
        views[k].set_xlabel("x (mm)")
        views[k].set_ylabel("z (mm)")
    trend.set_xlabel("time since onset τ (s)")
    trend.set_ylabel("tip displacement |Δp| (mm)")
    measured = any(len(r.measured_tau_s) for _, rs in runs for r in rs)
    trend.set_title("Fitted tip displacement per run" + (" (measured as dots)" if measured else ""))
    trend.legend(loc="lower right")

    # one scale for every diameter's view, so that their sizes compare: limits that span
    # every shape, widened to the boxes' proportions so that x and z are at equal scale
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
    _title(
        figure,
        "Runs across diameters: tip displacement, and final shapes in front view (x–z)",
    )


def comparison_figure(
    runs_by_diameter: Mapping[float, Sequence[ComparisonRun]],
    fmt: str = "png",
    footnote: Sequence[str] = (),
) -> bytes:
    """The comparison figure of ``GET /comparisons/figure.png``, of size
    ``FIGURE_SIZES_PX["comparison"]``.

    Parameters
    ----------
    runs_by_diameter : mapping of float to sequence of ComparisonRun
        Outer diameter (mm) → its runs; drawn in ascending diameter, coloured in the order of
        matplotlib's ``tab10`` palette.
    fmt : {"png", "svg"}
    footnote : sequence of str
        Lines written under the plots (the runs left out, say), at most
        :data:`FOOTNOTE_MAX_LINES`; the plots give up the room they take.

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
    files = _render("comparison", lambda f: _draw_comparison(f, runs, footnote), (fmt,))
    return files[f"comparison.{fmt}"]
