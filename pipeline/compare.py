"""Runs summarised, compared across diameters, and predicted at new voltages (docs/model.md).

The science behind ``GET /comparisons`` and ``GET /models/predict``. Everything here works on
the stored documents of a run: the fit document (:meth:`pipeline.fit.TrajectoryFit.to_dict`,
the ``fit.json`` of ``helixlab model``) and the reconstruction document
(:func:`pipeline.model.reconstruction_document`, ``reconstruction.json``), either as made or
after a JSON round trip (lists where the fit had arrays). Callers read and write the files.

A run is summarised by five figures and its coefficients:

``final_displacement_mm``
    |Δp(T)|, the fitted displacement's magnitude at the end of the fitted window (u = 1).
``final_height_mm``, ``final_rotation_rad``
    v and ψ of the last reconstructed frame.
``t90_s``
    Time from the onset until the fitted |Δp(τ)| first reaches 90 % of ``final_displacement_mm``.
``fit_rmse_mm``
    √(mean of the three per-axis RMSEs squared): the RMS of every residual component, pooled
    over the samples and the axes.
``coefficients_u``
    The u-coefficients of Eq. 18, ``(3, degree + 1)`` mm, per axis, constant term first.

The displacement and t90 both come from the fitted curve, not from single measured frames, so
they are as free of the tracking noise as the fit is, and t90's 90 % is 90 % of the
displacement reported next to it; height and rotation are the reconstruction's own, as
``GET .../reconstruction`` reports them. On a first-order step response the quintic's own
model error, largest at the window's ends (about 1 % of the displacement over eight time
constants), carries into both: noise-free, t90 lands within two frames of the true rise time;
tracking noise, read where the curve has flattened to a tenth of its first slope, adds about
one more.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from pipeline.actuator import Actuator
from pipeline.fit import AXES, TrajectoryFit, fit_voltage_model
from pipeline.kinematics import Model, backbone, stations
from pipeline.lazy import lazy
from pipeline.model import final_shape, reconstruct, rest_helix
from pipeline.tolerances import TOL

optimize = lazy("scipy.optimize")
stats = lazy("scipy.stats")

#: the fraction of the final displacement that t90 measures the time to
RISE_FRACTION = 0.9

#: points on [0, 1] at which the fitted |Δp(u)| is scanned for its first crossing of the 90 %
#: level, which is then refined to float resolution between the two points that bracket it.
#: |Δp|² of a degree-5 fit is a polynomial of degree 10, with at most 9 turns, so a crossing is
#: missed only if |Δp| rises above the level and back below it within a thousandth of the
#: window.
T90_GRID = 1001

#: the figures of a run, each compared as mean, sd and 95 % interval; the names carry the unit
QUANTITIES = (
    "final_displacement_mm",
    "final_height_mm",
    "final_rotation_rad",
    "t90_s",
    "fit_rmse_mm",
)

# -- one run --------------------------------------------------------------------------------


def _magnitude(coefficients_u: np.ndarray, u: np.ndarray) -> np.ndarray:
    """|Δp(u)|, ``(M,)`` mm, of ``(3, P)`` u-coefficients at ``(M,)`` points."""
    return np.linalg.norm(np.polynomial.polynomial.polyval(u, coefficients_u.T), axis=0)


def rise_time(coefficients_u: np.ndarray, window_s: float) -> tuple[float, float]:
    """Final displacement and t90 of the curve Δp(u) = Σ cₙuⁿ on the window [0, T].

    Parameters
    ----------
    coefficients_u : (3, degree + 1) float, mm
        Per axis, constant term first.
    window_s : float, s
        T.

    Returns
    -------
    final_displacement_mm : float, mm
        |Δp(1)|.
    t90_s : float, s
        The first τ = uT at which |Δp| reaches ``RISE_FRACTION`` of it: 0 when it starts
        there already (a curve that never moves has t90 = 0).

    Examples
    --------
    A tip moving as Δp = (3u², 0, −4u²), |Δp| = 5u², reaches 90 % at u = √0.9:

    >>> final, t90 = rise_time(np.array([[0, 0, 3.0], [0, 0, 0], [0, 0, -4.0]]), 2.0)
    >>> round(final, 12), round(t90, 12) == round(2.0 * 0.9**0.5, 12)
    (5.0, True)
    """
    c = np.asarray(coefficients_u, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != 3:
        raise ValueError(f"coefficients_u must have shape (3, degree + 1), got {c.shape}")
    u = np.linspace(0.0, 1.0, T90_GRID)
    magnitude = _magnitude(c, u)
    final = float(magnitude[-1])
    level = RISE_FRACTION * final
    first = int(np.argmax(magnitude >= level))  # the last point qualifies, so one does
    if first == 0:
        return final, 0.0
    crossing = optimize.brentq(
        lambda x: float(_magnitude(c, np.array([x]))[0]) - level, u[first - 1], u[first]
    )
    return final, float(crossing) * float(window_s)


@dataclass(frozen=True, eq=False)
class RunSummary:
    """The figures of one run that :func:`compare` compares (definitions in the module notes).

    Attributes
    ----------
    voltage_v : float or None, V
        The step voltage, as the fit document carries it.
    degree : int
        Degree of the fitted polynomials.
    final_displacement_mm : float, mm
    final_height_mm : float, mm
    final_rotation_rad : float, rad
    t90_s : float, s
    fit_rmse_mm : float, mm
    coefficients_u : (3, degree + 1) float, mm
    """

    voltage_v: float | None
    degree: int
    final_displacement_mm: float
    final_height_mm: float
    final_rotation_rad: float
    t90_s: float
    fit_rmse_mm: float
    coefficients_u: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form; coefficients per axis, constant term first."""
        return {
            "voltage_v": self.voltage_v,
            "degree": self.degree,
            **{name: getattr(self, name) for name in QUANTITIES},
            "coefficients_u": {a: self.coefficients_u[i].tolist() for i, a in enumerate(AXES)},
        }


def run_summary(fit_doc: Mapping[str, Any], reconstruction_doc: Mapping[str, Any]) -> RunSummary:
    """Summarise one run from its fit and reconstruction documents.

    Parameters
    ----------
    fit_doc : mapping
        The run's fit document (:meth:`TrajectoryFit.to_dict`).
    reconstruction_doc : mapping
        The run's reconstruction document (:func:`pipeline.model.reconstruction_document`);
        only the last frame's ``height_mm`` and ``rotation_rad`` are read.

    Returns
    -------
    RunSummary

    Raises
    ------
    ValueError
        If either document is malformed (the message names the key).
    """
    fit = TrajectoryFit.from_dict(fit_doc)
    height, rotation = final_shape(reconstruction_doc)
    final, t90 = rise_time(fit.coefficients_u, fit.window_s)
    coefficients = fit.coefficients_u.copy()
    coefficients.setflags(write=False)
    return RunSummary(
        voltage_v=fit.voltage_v,
        degree=fit.degree,
        final_displacement_mm=final,
        final_height_mm=height,
        final_rotation_rad=rotation,
        t90_s=t90,
        fit_rmse_mm=float(np.sqrt(np.mean(fit.rmse_mm**2))),
        coefficients_u=coefficients,
    )


# -- per diameter and voltage --------------------------------------------------------------

#: the level of the confidence intervals
CONFIDENCE = 0.95

#: the quantities that are lengths, compared across diameters as fractions of the diameter
#: (``<name without _mm>_per_diameter``); rotation and t90 do not scale with size by units
LENGTHS = ("final_displacement_mm", "final_height_mm", "fit_rmse_mm")

#: the degree that wins a tie for the coefficients: Eq. 18's quintic
PREFERRED_DEGREE = 5


def normalised_name(name: str) -> str:
    """``final_height_mm`` → ``final_height_per_diameter``.

    >>> normalised_name("fit_rmse_mm")
    'fit_rmse_per_diameter'
    """
    return name.removesuffix("_mm") + "_per_diameter"


class Spread(NamedTuple):
    """Mean, sample standard deviation (ddof = 1) and the 95 % confidence interval of the
    mean (Student t with n − 1 degrees of freedom); sd and interval are None for n = 1."""

    mean: float
    sd: float | None
    ci95: tuple[float, float] | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "sd": self.sd,
            "ci95": None if self.ci95 is None else list(self.ci95),
        }


def spread(values: Sequence[float]) -> Spread:
    """The :class:`Spread` of one or more values.

    Examples
    --------
    >>> s = spread([1.0, 2.0, 3.0])
    >>> s.mean, s.sd, [round(x, 4) for x in s.ci95]
    (2.0, 1.0, [-0.4841, 4.4841])
    >>> spread([4.0])
    Spread(mean=4.0, sd=None, ci95=None)
    """
    a = np.asarray(values, dtype=np.float64)
    if a.ndim != 1 or len(a) == 0:
        raise ValueError("spread needs one or more values")
    mean = float(a.mean())
    if len(a) == 1:
        return Spread(mean, None, None)
    sd = float(a.std(ddof=1))
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, len(a) - 1)) * sd / math.sqrt(len(a))
    return Spread(mean, sd, (mean - half, mean + half))


def coefficient_degree(degrees: Sequence[int]) -> int:
    """The degree whose runs' coefficients are averaged: the one most runs have; on a tie the
    one nearest :data:`PREFERRED_DEGREE`, then the lower.

    >>> coefficient_degree([5, 4]), coefficient_degree([3, 3, 5]), coefficient_degree([4, 6])
    (5, 3, 4)
    """
    if not degrees:
        raise ValueError("no runs to choose a degree from")
    counts: dict[int, int] = {}
    for d in degrees:
        counts[d] = counts.get(d, 0) + 1
    return max(counts, key=lambda d: (counts[d], -abs(d - PREFERRED_DEGREE), -d))


@dataclass(frozen=True, eq=False)
class GroupComparison:
    """The runs of one (outer diameter, voltage), as mean, sd and 95 % interval of each figure;
    the coefficients averaged over the runs of one degree.

    Attributes
    ----------
    outer_diameter_mm : float, mm
    voltage_v : float, V
    runs : int
        n, at least 1.
    quantities : dict of str to Spread
        Keyed by the names of :data:`QUANTITIES`, units as their names say.
    normalised : dict of str to Spread
        The :data:`LENGTHS` divided by the diameter, keyed by :func:`normalised_name`.
    degree : int
        The degree of the runs whose coefficients are averaged (:func:`coefficient_degree`).
    coefficient_runs : tuple of int
        Positions (in the runs given) of those runs.
    coefficients_mean_u : (3, degree + 1) float, mm
    coefficients_sd_u : (3, degree + 1) float, mm, or None for a single run of that degree
    """

    outer_diameter_mm: float
    voltage_v: float
    runs: int
    quantities: dict[str, Spread]
    normalised: dict[str, Spread]
    degree: int
    coefficient_runs: tuple[int, ...]
    coefficients_mean_u: np.ndarray
    coefficients_sd_u: np.ndarray | None

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form: each figure as ``{"mean", "sd", "ci95"}``, the coefficients as
        ``{"degree", "runs", "mean", "sd"}`` with one list per axis (``sd`` null for one run)."""

        def per_axis(a: np.ndarray | None) -> dict[str, list[float]] | None:
            return None if a is None else {x: a[i].tolist() for i, x in enumerate(AXES)}

        return {
            "outer_diameter_mm": self.outer_diameter_mm,
            "voltage_v": self.voltage_v,
            "n": self.runs,
            **{name: s.to_dict() for name, s in self.quantities.items()},
            "normalised_by_diameter": {name: s.to_dict() for name, s in self.normalised.items()},
            "coefficients_u": {
                "degree": self.degree,
                "runs": len(self.coefficient_runs),
                "mean": per_axis(self.coefficients_mean_u),
                "sd": per_axis(self.coefficients_sd_u),
            },
        }


def _positive(value: float, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite, got {value}")
    return v


def compare(
    runs_by_group: Mapping[tuple[float, float], Sequence[RunSummary]],
) -> list[GroupComparison]:
    """Mean, sd and 95 % interval of every figure per (outer diameter, voltage), ordered by
    diameter, then voltage; voltages are never pooled.

    Parameters
    ----------
    runs_by_group : mapping of (float, float) to sequence of RunSummary
        (outer diameter mm, voltage V) → its runs, in any order.

    Returns
    -------
    list of GroupComparison

    Raises
    ------
    ValueError
        If a diameter or voltage is not a positive finite number, or a group has no runs (the
        caller decides what a group without runs answers).
    """
    out = []
    for (diameter, voltage), runs in sorted(runs_by_group.items()):
        d = _positive(diameter, "outer_diameter_mm")
        v = _positive(voltage, "voltage_v")
        if not runs:
            raise ValueError(f"no runs for outer_diameter_mm = {d:g}, voltage_v = {v:g}")
        quantities = {name: spread([getattr(r, name) for r in runs]) for name in QUANTITIES}
        normalised = {
            normalised_name(name): spread([getattr(r, name) / d for r in runs]) for name in LENGTHS
        }
        degree = coefficient_degree([r.degree for r in runs])
        chosen = tuple(i for i, r in enumerate(runs) if r.degree == degree)
        stack = np.stack([runs[i].coefficients_u for i in chosen])
        mean = stack.mean(axis=0)
        sd = stack.std(axis=0, ddof=1) if len(chosen) > 1 else None
        for a in (mean, sd):
            if a is not None:
                a.setflags(write=False)
        out.append(
            GroupComparison(
                outer_diameter_mm=d,
                voltage_v=v,
                runs=len(runs),
                quantities=quantities,
                normalised=normalised,
                degree=degree,
                coefficient_runs=chosen,
                coefficients_mean_u=mean,
                coefficients_sd_u=sd,
            )
        )
    return out


def voltage_response(groups: Sequence[GroupComparison]) -> dict[str, Any]:
    """How one diameter's figures change with the voltage, across its groups.

    Per figure (:data:`QUANTITIES` and the normalised lengths), the group means in voltage
    order and, with two voltages or more, the least-squares slope of the means against the
    voltage (per V; None with one voltage).

    >>> runs = {(8.5, v): [RunSummary(v, 5, v, -v, 0.1, 2.0, 0.01, np.zeros((3, 6)))]
    ...         for v in (1.0, 1.5)}
    >>> round(voltage_response(compare(runs))["final_displacement_mm"]["slope_per_v"], 12)
    1.0
    """
    groups = sorted(groups, key=lambda g: g.voltage_v)
    if len({g.outer_diameter_mm for g in groups}) > 1:
        raise ValueError("voltage_response takes the groups of one diameter")
    volts = np.array([g.voltage_v for g in groups])
    out: dict[str, Any] = {"voltages_v": volts.tolist()}
    for name in (*QUANTITIES, *(normalised_name(n) for n in LENGTHS)):
        means = np.array(
            [(g.quantities.get(name) or g.normalised[name]).mean for g in groups], dtype=float
        )
        slope = float(np.polyfit(volts, means, 1)[0]) if len(volts) > 1 else None
        out[name] = {"means": means.tolist(), "slope_per_v": slope}
    return out


def to_csv_rows(
    comparisons: Sequence[GroupComparison],
    excluded: Mapping[tuple[float, float], Sequence[str]] | None = None,
) -> list[list[Any]]:
    """A header and one row per (diameter, voltage), for ``GET /comparisons?format=csv``.

    Columns: ``outer_diameter_mm``, ``voltage_v``, ``n``, then ``<figure>_mean``,
    ``<figure>_sd``, ``<figure>_ci95_low`` and ``<figure>_ci95_high`` for each of
    :data:`QUANTITIES` and each normalised length (``final_height_per_diameter_mean``, …), then
    ``coef_degree``, ``coef_runs`` and ``coef_<axis>_u<n>_mean`` and ``coef_<axis>_u<n>_sd``
    (mm) for each axis and power up to the largest degree, then ``excluded_runs`` and
    ``excluded``: how many runs were left out of the group (or of its coefficients) and why,
    one description per run joined by `` | ``. Cells without a value — an sd or interval of a
    single run, a power beyond a group's degree — are None, which ``csv.writer`` writes as an
    empty cell. A group whose runs were all left out has a row of its own with n = 0 and only
    the exclusion cells filled.

    Examples
    --------
    >>> to_csv_rows([])[0][:5]
    ['outer_diameter_mm', 'voltage_v', 'n', 'final_displacement_mm_mean', \
'final_displacement_mm_sd']
    >>> to_csv_rows([], {(8.5, 1.5): ["run 3: reprojection RMS 40 px is over 2 px"]})[1][-3:]
    [None, 1, 'run 3: reprojection RMS 40 px is over 2 px']
    """
    excluded = {(float(d), float(v)): list(r) for (d, v), r in (excluded or {}).items()}
    degree = max((c.degree for c in comparisons), default=0)
    figures = (*QUANTITIES, *(normalised_name(n) for n in LENGTHS))
    stats_ = ("mean", "sd", "ci95_low", "ci95_high")
    header = ["outer_diameter_mm", "voltage_v", "n"]
    header += [f"{name}_{stat}" for name in figures for stat in stats_]
    header += ["coef_degree", "coef_runs"]
    header += [
        f"coef_{axis}_u{n}_{stat}"
        for axis in AXES
        for n in range(degree + 1)
        for stat in ("mean", "sd")
    ]
    header += ["excluded_runs", "excluded"]
    by_group = {(c.outer_diameter_mm, c.voltage_v): c for c in comparisons}
    rows: list[list[Any]] = [header]
    for key in sorted(by_group.keys() | excluded.keys()):
        c = by_group.get(key)
        left_out = excluded.get(key, [])
        if c is None:
            rows.append(
                [*key, 0] + [None] * (len(header) - 5) + [len(left_out), " | ".join(left_out)]
            )
            continue
        row: list[Any] = [c.outer_diameter_mm, c.voltage_v, c.runs]
        for name in figures:
            s = c.quantities.get(name) or c.normalised[name]
            row += [s.mean, s.sd, *(s.ci95 if s.ci95 is not None else (None, None))]
        row += [c.degree, len(c.coefficient_runs)]
        for i in range(3):
            for n in range(degree + 1):
                if n > c.degree:
                    row += [None, None]
                    continue
                sd = None if c.coefficients_sd_u is None else float(c.coefficients_sd_u[i, n])
                row += [float(c.coefficients_mean_u[i, n]), sd]
        row += [len(left_out), " | ".join(left_out)]
        rows.append(row)
    return rows


# -- prediction at a new voltage ------------------------------------------------------------


def predict(
    fit_docs_with_voltages: Sequence[tuple[Mapping[str, Any], float]],
    actuator: Actuator,
    voltage_v: float,
    *,
    samples: int = 101,
    model: Model = "fixed-length",
    links: int = 60,
) -> dict[str, Any]:
    """The tip trajectory and final helix of one diameter at ``voltage_v`` (docs/model.md, A_n(V)).

    Every u-coefficient and the window T are modelled as polynomials in V over the runs
    (:func:`~pipeline.fit.fit_voltage_model`) and evaluated at ``voltage_v``. The predicted
    displacement is added to the actuator's rest tip — the tip of its flat spiral,
    ``(r2, 0, 0)`` for whole coils — not to the runs' measured rest positions: the inverse
    kinematics is posed in the actuator's base frame, where the rest shape is exactly that
    spiral, so the prediction starts from it and a run's tracking offset does not bend it.
    The whole predicted trajectory is reconstructed, so that ψ is unwrapped from rest to the
    final frame as in a measured run; the final helix is its last frame.

    Parameters
    ----------
    fit_docs_with_voltages : sequence of (mapping, float)
        Each run's fit document and its step voltage (V). A document that carries a voltage
        must carry this one.
    actuator : Actuator
        The diameter's actuator.
    voltage_v : float, V
        Where to predict; outside the runs' voltages the result is extrapolated and flagged.
    samples : int
        Number of times τ in [0, T] at which the trajectory is given, at least 2.
    model : {"fixed-length", "fixed-radii"}
        The inverse-kinematics model of docs/model.md.
    links : int
        The final backbone is given at the ``links + 1`` stations of this chain.

    Returns
    -------
    dict
        Plain JSON: ``outer_diameter_mm``, ``voltage_v``, ``extrapolated``, ``runs``,
        ``voltage_model`` (:meth:`VoltageModel.to_dict`); ``trajectory``: the predicted Eq. 18
        (:meth:`PredictedTrajectory.to_dict`) with ``rest_tip_mm`` (3,), ``tau_s`` (samples,),
        ``displacement_mm`` and ``tip_mm`` (samples, 3), ``final_displacement_mm`` and
        ``t90_s`` as in :class:`RunSummary`; ``final_helix``: ``model``, ``inner_radius_mm``,
        ``height_mm``, ``rotation_rad``, ``outer_radius_mm``, ``coils``, ``arc_length_mm``,
        ``tip_residual_mm``, ``feasible``, ``tip_mm`` (3,), ``links`` and ``backbone_mm``
        (links + 1, 3).

    Raises
    ------
    ValueError
        If there are no runs, a document is malformed or its voltage disagrees, the runs
        differ in degree or anchoring, ``samples`` is below 2, or the voltage model gives no
        positive window at ``voltage_v``.
    """
    if not fit_docs_with_voltages:
        raise ValueError("no runs to predict from: the voltage model needs at least one fit")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
        raise ValueError(f"samples must be a whole number ≥ 2, got {samples!r}")
    fits, volts = [], []
    for i, (doc, volt) in enumerate(fit_docs_with_voltages):
        try:
            fit = TrajectoryFit.from_dict(doc)
        except ValueError as error:
            raise ValueError(f"runs[{i}]: {error}") from None
        v = float(volt)
        if fit.voltage_v is not None and not math.isclose(
            fit.voltage_v, v, rel_tol=TOL.voltage_match_rtol
        ):
            raise ValueError(
                f"runs[{i}] is given at {v:g} V, but its fit document says {fit.voltage_v:g} V"
            )
        fits.append(fit)
        volts.append(v)
    # checked here too, to name the runs as the caller gave them, not the fits
    for name in ("degree", "anchored"):
        for i, fit in enumerate(fits):
            if getattr(fit, name) != getattr(fits[0], name):
                raise ValueError(
                    f"the runs disagree in {name}: runs[0] has {name} = "
                    f"{getattr(fits[0], name)}, runs[{i}] has {name} = {getattr(fit, name)}"
                )

    voltage_model = fit_voltage_model(fits, volts)
    predicted = voltage_model.predict(voltage_v)
    rest_tip = backbone(rest_helix(actuator), np.array([1.0]))[0, 0]
    tau = np.linspace(0.0, predicted.window_s, samples)
    displacement = predicted.evaluate_displacement(tau)
    tip = rest_tip + displacement
    final_displacement, t90 = rise_time(predicted.coefficients_u, predicted.window_s)

    rec = reconstruct(tip, actuator, model=model)
    final = rec.helix[-1]
    return {
        "outer_diameter_mm": actuator.outer_diameter_mm,
        "voltage_v": predicted.voltage_v,
        "extrapolated": predicted.extrapolated,
        "runs": len(fits),
        "voltage_model": voltage_model.to_dict(),
        "trajectory": {
            **predicted.to_dict(),
            "rest_tip_mm": rest_tip.tolist(),
            "tau_s": tau.tolist(),
            "displacement_mm": displacement.tolist(),
            "tip_mm": tip.tolist(),
            "final_displacement_mm": final_displacement,
            "t90_s": t90,
        },
        "final_helix": {
            "model": rec.model,
            "inner_radius_mm": float(final.inner_radius_mm[0]),
            "height_mm": float(final.height_mm[0]),
            "rotation_rad": float(final.rotation_rad[0]),
            "outer_radius_mm": float(final.outer_radius_mm[0]),
            "coils": float(final.coils[0]),
            "arc_length_mm": float(rec.arc_length_mm[-1]),
            "tip_residual_mm": float(rec.tip_residual_mm[-1]),
            "feasible": bool(rec.feasible[-1]),
            "tip_mm": tip[-1].tolist(),
            "links": int(links),
            "backbone_mm": backbone(final, stations(links))[0].tolist(),
        },
    }
