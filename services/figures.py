"""The comparison figure of stored runs (``GET /comparisons/figure.png``); services only read."""

from __future__ import annotations

import dataclasses
import json
from collections import defaultdict
from typing import TYPE_CHECKING, Any

from sqlalchemy.orm import Session

from pipeline import figures
from pipeline.stages import media_type
from services.errors import Invalid, NotFound
from services.experiments import (
    Result,
    _document,
    comparison_selection,
    comparisons,
    run_of,
    run_result,
    variant_key,
)

if TYPE_CHECKING:  # handed in by the route
    from services.jobs.run import RunnerContext
    from services.storage.variants import VariantCache

#: runs the figure's footnote names one by one; the rest are counted
FOOTNOTE_RUNS = figures.FOOTNOTE_MAX_LINES - 2
#: characters of a footnote line: about the double column's width at its font size (the
#: figure wraps longer lines, a single column's too)
FOOTNOTE_LINE_CHARS = 125


def _line(text: str) -> str:
    return text if len(text) <= FOOTNOTE_LINE_CHARS else text[: FOOTNOTE_LINE_CHARS - 1] + "…"


def excluded_footnote(excluded: list[dict[str, Any]]) -> list[str]:
    """The figure's lines naming the runs left out for failing the quality gates, and why."""
    if not excluded:
        return []
    n = len(excluded)
    runs = "1 run" if n == 1 else f"{n} runs"
    lines = [f"Left out, failed the quality gates: {runs} (include_failed=true draws them)"]
    for run in excluded[:FOOTNOTE_RUNS]:
        where = f"{run['outer_diameter_mm']:g} mm, {run['voltage_v']:g} V"
        lines.append(_line(f"{run['label']} ({where}): {'; '.join(run['reasons'])}"))
    if len(excluded) > FOOTNOTE_RUNS:
        lines.append(f"… and {len(excluded) - FOOTNOTE_RUNS} more (GET /comparisons lists them)")
    return lines


def experiment_figure(
    session: Session,
    experiment_id: str,
    file_name: str,
    variants: VariantCache,
    width: str = figures.DEFAULT_WIDTH,
    run: str | None = None,
    ctx: RunnerContext | None = None,
) -> Result:
    """A figure of the experiment's newest run, or of ``run`` (``trajectory.png`` …) at a
    column ``width``.

    The default width is the export stage's deferred output, drawn on its first request and
    stored (``ctx``, ``services.jobs.run.deferred_output``); another is drawn from the run's
    documents and kept in ``variants`` by their digests and the width.
    """
    job_id = run_of(session, experiment_id, run).id
    if width == figures.DEFAULT_WIDTH:
        return run_result(session, experiment_id, file_name, job_id, ctx)
    documents = {
        key: run_result(session, experiment_id, f"{key}.json", job_id)
        for key in ("track", "fit", "reconstruction")
    }
    key = variant_key(
        "figure", name=file_name, width=width, **{k: d.digest for k, d in documents.items()}
    )
    name, fmt = file_name.rsplit(".", 1)

    def draw() -> dict[str, bytes]:
        drawn_from = {k: json.loads(d.read()) for k, d in documents.items()}
        try:
            return figures.experiment_figures(
                **drawn_from, formats=(fmt,), width=width, names=(name,)
            )
        except ValueError as e:
            raise Invalid(str(e)) from None

    made = variants.get_or_make(key, draw)[file_name]
    return Result(variants.path(made), made.digest, media_type(file_name), job_id, "export")


def comparison_figure_bytes(
    session: Session,
    diameters: list[float],
    fmt: str = "png",
    include_failed: bool = False,
    width: str = figures.DEFAULT_WIDTH,
    voltages: list[float] | None = None,
) -> bytes:
    """The comparison figure of each diameter's runs, as ``GET /comparisons`` chooses them.

    Every experiment counts once, with its newest succeeded run's parameter set; ``diameters``
    (and ``voltages``) empty means every one there is. The groups' intervals are those of
    :func:`services.experiments.comparisons`. Runs whose track failed the quality gates are left out
    unless ``include_failed``, and named in a footnote. Each run is drawn from its fit and
    reconstruction documents: the fitted |Δp| over time and the final shape (its measured
    points are not drawn: a parameter set does not name its track).

    Raises
    ------
    Invalid
        If ``fmt`` is not one of :data:`pipeline.figures.FORMATS` (422).
    NotFound
        If a diameter asked for has no fitted runs or only failed ones, or none asked for and
        there are no runs to draw at all (404).
    """
    if fmt not in figures.FORMATS:
        raise Invalid(f"format must be one of {', '.join(figures.FORMATS)}, got {fmt!r}")
    chosen = comparison_selection(session, diameters, include_failed, voltages or ())
    by_diameter: dict[float, list[figures.ComparisonRun]] = defaultdict(list)
    for r in chosen.runs:
        run = figures.ComparisonRun.from_documents(
            _document(session, r.fit_digest), _document(session, r.reconstruction_digest)
        )
        # the experiment's voltage, as the groups of /comparisons have it
        by_diameter[r.outer_diameter_mm].append(dataclasses.replace(run, voltage_v=r.voltage_v))
    groups = {}
    if chosen.runs:
        answer = comparisons(session, diameters, include_failed, voltages or ())
        for g in answer["comparisons"]:
            final = g["final_displacement_mm"]
            ci95 = None if final["ci95"] is None else tuple(final["ci95"])
            groups[(g["outer_diameter_mm"], g["voltage_v"])] = figures.GroupInterval(
                g["n"], final["mean"], ci95
            )
    if not by_diameter and chosen.excluded:
        raise chosen.none_left()
    if not by_diameter:
        raise NotFound("no fitted runs to compare yet")
    footnote = excluded_footnote(chosen.excluded)
    try:
        return figures.comparison_figure(by_diameter, fmt, footnote, width, groups)
    except ValueError as e:  # a width the route let through
        raise Invalid(str(e)) from None
