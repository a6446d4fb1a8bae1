"""The comparison figure of stored runs (``GET /comparisons/figure.png``); services only read."""

from __future__ import annotations

import json
from collections import defaultdict

from sqlalchemy.orm import Session

from pipeline import figures
from services.experiments import Invalid, NotFound, _document, _latest_parameter_sets, result


def experiment_figure(
    session: Session, experiment_id: str, file_name: str, width: str = figures.DEFAULT_WIDTH
) -> bytes:
    """A figure of the experiment's newest run (``trajectory.png`` …) at a column ``width``.

    The export stage stored the default width; another is drawn from the run's documents when
    asked (a second or two: figures are not worth a cache of their own).
    """
    if width == figures.DEFAULT_WIDTH:
        return result(session, experiment_id, file_name).data
    name, fmt = file_name.rsplit(".", 1)
    documents = {
        key: json.loads(result(session, experiment_id, f"{key}.json").data)
        for key in ("track", "fit", "reconstruction")
    }
    try:
        drawn = figures.experiment_figures(**documents, formats=(fmt,), width=width, names=(name,))
    except ValueError as e:
        raise Invalid(str(e)) from None
    return drawn[file_name]


def comparison_figure_bytes(
    session: Session, diameters: list[float], fmt: str = "png", width: str = "double"
) -> bytes:
    """The comparison figure of each diameter's runs, as ``GET /comparisons`` chooses them.

    Every experiment counts once, with its newest run's parameter set; ``diameters`` empty
    means every diameter there is. Each run is drawn from its fit and reconstruction
    documents: the fitted |Δp| over time and the final shape (its measured points are not
    drawn: a parameter set does not name its track).

    Raises
    ------
    Invalid
        If ``fmt`` is not one of :data:`pipeline.figures.FORMATS` (422).
    NotFound
        If a diameter asked for has no fitted runs, or none asked for and there are no fitted
        runs at all (404).
    """
    if fmt not in figures.FORMATS:
        raise Invalid(f"format must be one of {', '.join(figures.FORMATS)}, got {fmt!r}")
    by_diameter: dict[float, list[figures.ComparisonRun]] = defaultdict(list)
    for r in _latest_parameter_sets(session):
        if diameters and r.outer_diameter_mm not in diameters:
            continue
        by_diameter[r.outer_diameter_mm].append(
            figures.ComparisonRun.from_documents(
                _document(session, r.fit_digest), _document(session, r.reconstruction_digest)
            )
        )
    missing = [d for d in diameters if d not in by_diameter]
    if missing:
        raise NotFound(f"no fitted runs of {', '.join(f'{d:g}' for d in missing)} mm actuators")
    if not by_diameter:
        raise NotFound("no fitted runs to compare yet")
    try:
        return figures.comparison_figure(by_diameter, fmt, width)
    except ValueError as e:  # a width the route let through
        raise Invalid(str(e)) from None
