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
from scipy import optimize

from pipeline.actuator import Actuator
from pipeline.fit import AXES, TrajectoryFit, fit_voltage_model
from pipeline.kinematics import Model, backbone, stations
from pipeline.model import reconstruct, rest_helix

#: the fraction of the final displacement that t90 measures the time to
RISE_FRACTION = 0.9

#: points on [0, 1] at which the fitted |Δp(u)| is scanned for its first crossing of the 90 %
#: level, which is then refined to float resolution between the two points that bracket it.
#: |Δp|² of a degree-5 fit is a polynomial of degree 10, with at most 9 turns, so a crossing is
#: missed only if |Δp| rises above the level and back below it within a thousandth of the
#: window.
T90_GRID = 1001

#: the figures of a run, each compared as mean ± sd; the names carry the unit
QUANTITIES = (
    "final_displacement_mm",
    "final_height_mm",
    "final_rotation_rad",
    "t90_s",
    "fit_rmse_mm",
)

#: keys of a fit document that :func:`fit_from_document` reads
FIT_KEYS = (
    "degree",
    "onset_s",
    "onset_detected",
    "window_s",
    "voltage_v",
    "anchored",
    "robust",
    "rest_mm",
    "coefficients_u",
    "ci95_u",
    "rmse_mm",
    "r2",
    "n_samples",
    "residuals_mm",
)


# -- documents ------------------------------------------------------------------------------


def _array(value: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"fit document: {name} must be numbers of shape {shape}") from None
    if a.shape != shape:
        raise ValueError(f"fit document: {name} must have shape {shape}, got {a.shape}")
    # JSON has no NaN: canonical JSON writes it as null, which numpy reads back as NaN
    if not np.all(np.isfinite(a)):
        raise ValueError(f"fit document: {name} must be finite numbers, got {value!r}")
    a = a.copy()
    a.setflags(write=False)
    return a


def _per_axis(doc: Mapping[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    value = doc[key]
    if not isinstance(value, Mapping) or set(value) != set(AXES):
        raise ValueError(f"fit document: {key} must be an object with keys x, y, z")
    return np.stack([_array(value[axis], shape, f"{key}.{axis}") for axis in AXES])


def fit_from_document(doc: Mapping[str, Any]) -> TrajectoryFit:
    """Rebuild a :class:`~pipeline.fit.TrajectoryFit` from its fit document.

    Parameters
    ----------
    doc : mapping
        What :meth:`TrajectoryFit.to_dict` made, as made or after a JSON round trip.

    Returns
    -------
    TrajectoryFit
        Equal to the original in every field but ``tau_s``: the document does not carry the
        sample times, so they are NaN, ``(n_samples,)``. Evaluating the curve does not need
        them; neither does :func:`~pipeline.fit.fit_voltage_model`.

    Raises
    ------
    ValueError
        If ``doc`` is not a mapping, misses a key of :data:`FIT_KEYS`, or a value has the
        wrong type or shape; the message names the key.
    """
    if not isinstance(doc, Mapping):
        raise ValueError(f"fit document must be an object, got {type(doc).__name__}")
    missing = [key for key in FIT_KEYS if key not in doc]
    if missing:
        raise ValueError(f"fit document: missing {', '.join(missing)}")
    degree = doc["degree"]
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 1:
        raise ValueError(f"fit document: degree must be a whole number ≥ 1, got {degree!r}")
    n_samples = doc["n_samples"]
    if isinstance(n_samples, bool) or not isinstance(n_samples, int) or n_samples < 0:
        raise ValueError(f"fit document: n_samples must be a whole number, got {n_samples!r}")
    window = _array(doc["window_s"], (2,), "window_s")
    if window[0] != 0 or not window[1] > 0:
        raise ValueError(f"fit document: window_s must be [0, T] with T > 0, got {window}")
    onset = _array(doc["onset_s"], (), "onset_s")
    voltage = doc["voltage_v"]
    if voltage is not None:
        voltage = float(_array(voltage, (), "voltage_v"))
    for key in ("anchored", "robust", "onset_detected"):
        if not isinstance(doc[key], bool):
            raise ValueError(f"fit document: {key} must be true or false, got {doc[key]!r}")
    tau = np.full(n_samples, np.nan)
    tau.setflags(write=False)
    return TrajectoryFit(
        degree=degree,
        onset_s=float(onset),
        onset_detected=doc["onset_detected"],
        window_s=float(window[1]),
        voltage_v=voltage,
        anchored=doc["anchored"],
        robust=doc["robust"],
        rest_mm=_array(doc["rest_mm"], (3,), "rest_mm"),
        coefficients_u=_per_axis(doc, "coefficients_u", (degree + 1,)),
        ci95_u=_per_axis(doc, "ci95_u", (degree + 1, 2)),
        rmse_mm=_per_axis(doc, "rmse_mm", ()),
        r2=_per_axis(doc, "r2", ()),
        tau_s=tau,
        residuals_mm=_per_axis(doc, "residuals_mm", (n_samples,)).T.copy(),
    )


def _last_frame(reconstruction_doc: Mapping[str, Any]) -> tuple[float, float]:
    """``height_mm`` and ``rotation_rad`` of the last frame of a reconstruction document."""
    if not isinstance(reconstruction_doc, Mapping):
        raise ValueError(
            f"reconstruction document must be an object, got {type(reconstruction_doc).__name__}"
        )
    frames = reconstruction_doc.get("frames")
    if not isinstance(frames, Sequence) or not frames:
        raise ValueError("reconstruction document: frames must be a non-empty list")
    last = frames[-1]
    values = []
    for key in ("height_mm", "rotation_rad"):
        value = last.get(key) if isinstance(last, Mapping) else None
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not (number and math.isfinite(value)):
            raise ValueError(
                f"reconstruction document: frames[-1].{key} must be a finite number, got {value!r}"
            )
        values.append(float(value))
    return values[0], values[1]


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
    fit = fit_from_document(fit_doc)
    height, rotation = _last_frame(reconstruction_doc)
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


# -- across diameters -----------------------------------------------------------------------


class Spread(NamedTuple):
    """Mean and sample standard deviation (ddof = 1; None for a single run)."""

    mean: float
    sd: float | None


@dataclass(frozen=True, eq=False)
class DiameterComparison:
    """One diameter's runs, as mean ± sd of each figure and coefficient.

    Attributes
    ----------
    outer_diameter_mm : float, mm
    runs : int
        Number of runs, at least 1.
    voltages_v : tuple of float, V
        The distinct voltages of the runs that carry one, ascending.
    degree : int
        Degree of every run's polynomials.
    quantities : dict of str to Spread
        Keyed by the names of :data:`QUANTITIES`, units as their names say.
    coefficients_mean_u : (3, degree + 1) float, mm
    coefficients_sd_u : (3, degree + 1) float, mm, or None for a single run
    """

    outer_diameter_mm: float
    runs: int
    voltages_v: tuple[float, ...]
    degree: int
    quantities: dict[str, Spread]
    coefficients_mean_u: np.ndarray
    coefficients_sd_u: np.ndarray | None

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form: each figure as ``{"mean", "sd"}``, the coefficients likewise with
        one list per axis (``sd`` null for a single run)."""

        def per_axis(a: np.ndarray | None) -> dict[str, list[float]] | None:
            return None if a is None else {x: a[i].tolist() for i, x in enumerate(AXES)}

        return {
            "outer_diameter_mm": self.outer_diameter_mm,
            "runs": self.runs,
            "voltages_v": list(self.voltages_v),
            "degree": self.degree,
            **{name: s._asdict() for name, s in self.quantities.items()},
            "coefficients_u": {
                "mean": per_axis(self.coefficients_mean_u),
                "sd": per_axis(self.coefficients_sd_u),
            },
        }


def _spread(values: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Mean and sample sd over the leading axis of ``(n, ...)`` values; no sd for n = 1."""
    return values.mean(axis=0), values.std(axis=0, ddof=1) if len(values) > 1 else None


def compare(runs_by_diameter: Mapping[float, Sequence[RunSummary]]) -> list[DiameterComparison]:
    """Mean ± sd of every figure and coefficient per diameter, ordered by diameter.

    Parameters
    ----------
    runs_by_diameter : mapping of float to sequence of RunSummary
        Outer diameter (mm) → its runs, in any order.

    Returns
    -------
    list of DiameterComparison
        Ascending in diameter.

    Raises
    ------
    ValueError
        If a diameter is not a positive finite number, has no runs (the caller decides what a
        diameter without runs answers), or its runs differ in degree (their coefficients do
        not line up).
    """
    out = []
    for diameter, runs in sorted(runs_by_diameter.items()):
        d = float(diameter)
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"outer_diameter_mm must be positive and finite, got {diameter}")
        if not runs:
            raise ValueError(f"no runs for outer_diameter_mm = {d:g}")
        degrees = sorted({run.degree for run in runs})
        if len(degrees) > 1:
            raise ValueError(
                f"the runs of outer_diameter_mm = {d:g} differ in degree ({degrees}): "
                "their coefficients cannot be averaged"
            )
        quantities = {}
        for name in QUANTITIES:
            mean, sd = _spread(np.array([getattr(run, name) for run in runs], dtype=np.float64))
            quantities[name] = Spread(float(mean), None if sd is None else float(sd))
        mean, sd = _spread(np.stack([run.coefficients_u for run in runs]))
        for a in (mean, sd):
            if a is not None:
                a.setflags(write=False)
        out.append(
            DiameterComparison(
                outer_diameter_mm=d,
                runs=len(runs),
                voltages_v=tuple(sorted({r.voltage_v for r in runs if r.voltage_v is not None})),
                degree=degrees[0],
                quantities=quantities,
                coefficients_mean_u=mean,
                coefficients_sd_u=sd,
            )
        )
    return out


def to_csv_rows(
    comparisons: Sequence[DiameterComparison],
    excluded: Mapping[float, Sequence[str]] | None = None,
) -> list[list[Any]]:
    """A header and one row per diameter, for ``GET /comparisons?format=csv``.

    Columns: ``outer_diameter_mm``, ``runs``, then ``<figure>_mean`` and ``<figure>_sd`` for
    each of :data:`QUANTITIES` (``final_height_mm_mean``, …), then ``coef_<axis>_u<n>_mean``
    and ``coef_<axis>_u<n>_sd`` (mm) for each axis and power up to the largest degree, then
    ``excluded_runs`` and ``excluded``: how many of the diameter's runs were left out of it and
    why, one description per run joined by `` | ``. Cells without a value — an sd of a single
    run, a power beyond a diameter's degree — are None, which ``csv.writer`` writes as an empty
    cell. A diameter whose runs were all left out has a row of its own with 0 runs and only
    those two cells filled.

    Parameters
    ----------
    comparisons : sequence of DiameterComparison
        Ascending in diameter, as :func:`compare` makes them.
    excluded : mapping of float to sequence of str, optional
        Outer diameter (mm) → a description of each of its runs left out.

    Examples
    --------
    >>> to_csv_rows([])[0][:4]
    ['outer_diameter_mm', 'runs', 'final_displacement_mm_mean', 'final_displacement_mm_sd']
    >>> to_csv_rows([], {8.5: ["run 3: reprojection RMS 40 px is over 2 px"]})[1][-3:]
    [None, 1, 'run 3: reprojection RMS 40 px is over 2 px']
    """
    excluded = {float(d): list(runs) for d, runs in (excluded or {}).items()}
    degree = max((c.degree for c in comparisons), default=0)
    header = ["outer_diameter_mm", "runs"]
    header += [f"{name}_{stat}" for name in QUANTITIES for stat in ("mean", "sd")]
    header += [
        f"coef_{axis}_u{n}_{stat}"
        for axis in AXES
        for n in range(degree + 1)
        for stat in ("mean", "sd")
    ]
    header += ["excluded_runs", "excluded"]
    by_diameter = {c.outer_diameter_mm: c for c in comparisons}
    rows: list[list[Any]] = [header]
    for d in sorted(by_diameter.keys() | excluded.keys()):
        c = by_diameter.get(d)
        left_out = excluded.get(d, [])
        if c is None:
            rows.append([d, 0] + [None] * (len(header) - 4) + [len(left_out), " | ".join(left_out)])
            continue
        row: list[Any] = [c.outer_diameter_mm, c.runs]
        for name in QUANTITIES:
            row += [c.quantities[name].mean, c.quantities[name].sd]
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
            fit = fit_from_document(doc)
        except ValueError as error:
            raise ValueError(f"runs[{i}]: {error}") from None
        v = float(volt)
        if fit.voltage_v is not None and not math.isclose(fit.voltage_v, v, rel_tol=1e-9):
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
