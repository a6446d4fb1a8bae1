"""The parametric tip-trajectory model (paper Eq. 18–19, docs/model.md).

The tip's displacement from rest, Δp(τ) = p(t_onset + τ) − p_rest, is fitted per axis with a
polynomial of ``degree`` (the paper's quintic by default) over the window τ ∈ [0, T]. The fit is
made in normalised time u = τ/T, the form of Eq. 19, where the basis ``1, u, …, u^degree`` on
[0, 1] is well conditioned; the coefficients in seconds follow exactly as c_s[n] = c_u[n] / T**n.

Coefficient arrays are ``(3, degree + 1)``: one row per axis (x, y, z), constant term first.

A fit that cannot be made from the data is a falsy :class:`FailedFit` carrying its reason, as
scikit-image's ``FailedEstimation``; malformed input raises ``ValueError``.

>>> t = np.linspace(0.0, 2.0, 50)
>>> tip = np.stack([t**2, 1.0 - t, np.zeros_like(t)], axis=1)
>>> fit = fit_trajectory(t, tip, onset_s=0.0, degree=2)
>>> np.round(fit.coefficients_s, 9) + 0.0
array([[ 0.,  0.,  1.],
       [ 0., -1.,  0.],
       [ 0.,  0.,  0.]])
>>> np.round(fit.coefficients_u, 9) + 0.0
array([[ 0.,  0.,  4.],
       [ 0., -2.,  0.],
       [ 0.,  0.,  0.]])
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from pipeline.checks import as_array, as_points, as_vector, check_finite
from pipeline.lazy import lazy
from pipeline.tolerances import TOL

optimize = lazy("scipy.optimize")
stats = lazy("scipy.stats")

AXES = ("x", "y", "z")

#: σ of a normal distribution per unit of its median absolute deviation, 1/Φ⁻¹(3/4)
MAD_TO_SIGMA = 1.482602218505602


class OnsetNotFoundError(ValueError):
    """The motion shows no onset: the tip never leaves its rest, or the run is too short."""


@dataclass(frozen=True)
class FailedFit:
    """A fit that could not be made; falsy, with the reason in figures.

    >>> failed = FailedFit("4 samples in the window [0, 2] s, a degree-5 fit needs at least 7")
    >>> bool(failed)
    False
    """

    reason: str

    def __bool__(self) -> bool:
        return False


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _per_axis(a: np.ndarray) -> dict[str, Any]:
    return {axis: a[i].tolist() for i, axis in enumerate(AXES)}


def _polynomial(coefficients: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``(3, P)`` coefficients, constant first, evaluated at ``(M,)`` points: ``(M, 3)``."""
    return (x[:, None] ** np.arange(coefficients.shape[1])) @ coefficients.T


def check_track(
    t_s: object, tip_mm: object, *, columns: int | None = 3, name: str = "tip_mm"
) -> tuple[np.ndarray, np.ndarray]:
    """Validate a track: ``t_s (N,)`` finite, strictly increasing; ``tip_mm (N, columns)``
    finite (any number of columns when ``columns`` is None).

    Returns both as float64 arrays; a bad one raises ValueError naming the first bad entry.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"t_s must have shape (N,), got {t.shape}")
    p = as_points(tip_mm, columns, name, finite=False)
    if len(p) != len(t):
        shape = f"(N, {columns if columns is not None else 'D'})"
        raise ValueError(
            f"{name} must have shape {shape} with N = len(t_s) = {len(t)}, got {p.shape}"
        )
    check_finite(t, "t_s")
    check_finite(p, name)
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = back[0] + 1
        raise ValueError(
            f"t_s must be strictly increasing: t_s[{i}]={t[i]} <= t_s[{i - 1}]={t[i - 1]}"
        )
    return t, p


# -- the fitted trajectory ------------------------------------------------------------------

#: keys of a fit document that :meth:`TrajectoryFit.from_dict` reads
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


def _read_array(value: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    # JSON has no NaN: canonical JSON writes it as null, which numpy reads back as NaN, so
    # a null where a number belongs is refused as not finite
    a = as_array(value, shape, f"fit document: {name}").copy()
    a.setflags(write=False)
    return a


def _read_per_axis(doc: Mapping[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    value = doc[key]
    if not isinstance(value, Mapping) or set(value) != set(AXES):
        raise ValueError(f"fit document: {key} must be an object with keys x, y, z")
    return np.stack([_read_array(value[axis], shape, f"{key}.{axis}") for axis in AXES])


@dataclass(frozen=True, eq=False)
class TrajectoryFit:
    """Eq. 18 fitted to one run: per-axis polynomials of the tip displacement since the onset.

    Attributes
    ----------
    degree : int
        Polynomial degree (5 is the paper's).
    onset_s : float, s
        The voltage step, on the clock of the input times.
    onset_detected : bool
        True when ``onset_s`` came from :func:`detect_onset`, False when it was given.
    window_s : float, s
        ``T``: the fit covers τ = t − onset_s in [0, T], and u = τ/T.
    voltage_v : float or None, V
        The step voltage of the run, carried for the voltage model.
    anchored, robust : bool
        Whether the constant term was fixed at 0, and whether a soft-L1 loss was used.
    rest_mm : (3,) float, mm
        ``p_rest``, the position displacements are measured from.
    coefficients_u : (3, degree + 1) float, mm
        Coefficients of Δp in u, constant term first (the form of Eq. 19).
    ci95_u : (3, degree + 1, 2) float, mm
        Their confidence intervals ``[lo, hi]`` at ``TOL.ci_level``.
    rmse_mm : (3,) float, mm
        Root mean square of the residuals per axis (over the samples, not the dof).
    r2 : (3,) float
        Coefficient of determination per axis. An axis whose data is flat (RMS deviation from
        its mean below ``TOL.flat_axis_mm``) has R² = 1 if the fit is as close, else 0. An
        anchored fit can score below 0.
    tau_s : (n,) float, s
        Time since the onset of each fitted sample.
    residuals_mm : (n, 3) float, mm
        Measured minus fitted displacement at those samples.
    """

    degree: int
    onset_s: float
    onset_detected: bool
    window_s: float
    voltage_v: float | None
    anchored: bool
    robust: bool
    rest_mm: np.ndarray
    coefficients_u: np.ndarray
    ci95_u: np.ndarray
    rmse_mm: np.ndarray
    r2: np.ndarray
    tau_s: np.ndarray
    residuals_mm: np.ndarray

    @property
    def n_samples(self) -> int:
        """Number of samples in the window."""
        return len(self.tau_s)

    @property
    def _to_seconds(self) -> np.ndarray:
        return self.window_s ** -np.arange(self.degree + 1, dtype=np.float64)

    @property
    def coefficients_s(self) -> np.ndarray:
        """``(3, degree + 1)`` coefficients of Δp in τ (mm/sⁿ), constant term first."""
        return self.coefficients_u * self._to_seconds

    @property
    def ci95_s(self) -> np.ndarray:
        """``(3, degree + 1, 2)`` confidence intervals of :attr:`coefficients_s`.

        The map from u to s coefficients is a positive scale, so it carries the intervals over.
        """
        return self.ci95_u * self._to_seconds[:, None]

    def displacement_u(self, u: object) -> np.ndarray:
        """Fitted displacement Δp, ``(M, 3)`` mm, at normalised times ``u`` ``(M,)``.

        The polynomial is extrapolated outside [0, 1], where it was not fitted.
        """
        return _polynomial(self.coefficients_u, as_vector(u, "u"))

    def evaluate(self, t_s: object) -> np.ndarray:
        """Fitted tip position ``p_rest + Δp``, ``(M, 3)`` mm, at times ``t_s`` ``(M,)`` s.

        Times are on the input's clock; outside [onset_s, onset_s + T] the polynomial is
        extrapolated, where it was not fitted.
        """
        tau = as_vector(t_s, "t_s") - self.onset_s
        return self.rest_mm + self.displacement_u(tau / self.window_s)

    def to_dict(self) -> dict[str, Any]:
        """The docs/rest.md ``GET .../fit`` body, plus ``ci95_u``, ``rest_mm``, ``n_samples``,
        ``residuals_mm`` and ``onset_detected``; plain Python values only."""
        return {
            "degree": self.degree,
            "onset_s": self.onset_s,
            "window_s": [0.0, self.window_s],
            "voltage_v": self.voltage_v,
            "anchored": self.anchored,
            "robust": self.robust,
            "coefficients_s": _per_axis(self.coefficients_s),
            "coefficients_u": _per_axis(self.coefficients_u),
            "ci95_s": _per_axis(self.ci95_s),
            "ci95_u": _per_axis(self.ci95_u),
            "rmse_mm": dict(zip(AXES, self.rmse_mm.tolist(), strict=True)),
            "r2": dict(zip(AXES, self.r2.tolist(), strict=True)),
            "rest_mm": self.rest_mm.tolist(),
            "n_samples": self.n_samples,
            "residuals_mm": _per_axis(self.residuals_mm.T),
            "onset_detected": self.onset_detected,
        }

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> TrajectoryFit:
        """Rebuild a fit from its fit document (``fit.json``, :meth:`to_dict`).

        Parameters
        ----------
        doc : mapping
            What :meth:`to_dict` made, as made or after a JSON round trip.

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
        window = _read_array(doc["window_s"], (2,), "window_s")
        if window[0] != 0 or not window[1] > 0:
            raise ValueError(f"fit document: window_s must be [0, T] with T > 0, got {window}")
        onset = _read_array(doc["onset_s"], (), "onset_s")
        voltage = doc["voltage_v"]
        if voltage is not None:
            voltage = float(_read_array(voltage, (), "voltage_v"))
        for key in ("anchored", "robust", "onset_detected"):
            if not isinstance(doc[key], bool):
                raise ValueError(f"fit document: {key} must be true or false, got {doc[key]!r}")
        tau = np.full(n_samples, np.nan)
        tau.setflags(write=False)
        return cls(
            degree=degree,
            onset_s=float(onset),
            onset_detected=doc["onset_detected"],
            window_s=float(window[1]),
            voltage_v=voltage,
            anchored=doc["anchored"],
            robust=doc["robust"],
            rest_mm=_read_array(doc["rest_mm"], (3,), "rest_mm"),
            coefficients_u=_read_per_axis(doc, "coefficients_u", (degree + 1,)),
            ci95_u=_read_per_axis(doc, "ci95_u", (degree + 1, 2)),
            rmse_mm=_read_per_axis(doc, "rmse_mm", ()),
            r2=_read_per_axis(doc, "r2", ()),
            tau_s=tau,
            residuals_mm=_read_per_axis(doc, "residuals_mm", (n_samples,)).T.copy(),
        )


def _soft_l1(
    basis: np.ndarray, y: np.ndarray, start: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Soft-L1 fit of one axis: coefficients ``(P,)``, residuals ``(n,)``, variances ``(P,)``.

    ``start`` is the ordinary fit; the loss scale and the variances are as in the Notes of
    :func:`fit_trajectory`.
    """
    coefficients = start
    for _ in range(2):
        r = y - basis @ coefficients
        # exactly fitting data has no residual scale; any tiny one keeps the loss defined
        f_scale = max(MAD_TO_SIGMA * float(np.median(np.abs(r - np.median(r)))), TOL.flat_axis_mm)
        coefficients = optimize.least_squares(
            lambda c: basis @ c - y,
            coefficients,
            jac=lambda c: basis,
            loss="soft_l1",
            f_scale=f_scale,
        ).x
    residuals = y - basis @ coefficients
    weights = 1.0 / np.sqrt(1.0 + (residuals / f_scale) ** 2)
    jac = np.sqrt(weights)[:, None] * basis
    n, p = basis.shape
    s2 = float(np.sum(weights * residuals**2)) / (n - p)
    return coefficients, residuals, s2 * np.diag(np.linalg.inv(jac.T @ jac))


def fit_trajectory(
    t_s: object,
    tip_mm: object,
    *,
    onset_s: float | None = None,
    window_s: float | None = None,
    degree: int = 5,
    anchored: bool = False,
    robust: bool = False,
    voltage_v: float | None = None,
) -> TrajectoryFit | FailedFit:
    """Fit Eq. 18 to one run's tip track.

    Parameters
    ----------
    t_s : (N,) float, s
        Sample times, finite and strictly increasing.
    tip_mm : (N, 3) float, mm
        Tip positions in the base frame, finite.
    onset_s : float, s, optional
        Time of the voltage step; by default :func:`detect_onset` finds it in the motion.
    window_s : float, s, optional
        ``T``, the length of the fitted window [0, T] after the onset; by default up to the
        last sample.
    degree : int
        Polynomial degree, at least 1.
    anchored : bool
        Fix the constant term at 0 (reported as exactly 0 with interval [0, 0]).
    robust : bool
        Fit with a soft-L1 loss (``scipy.optimize.least_squares``), for outliers.
    voltage_v : float, V, optional
        The step voltage, carried into the result for :func:`fit_voltage_model`.

    Returns
    -------
    TrajectoryFit or FailedFit
        A :class:`FailedFit` when no onset is found, when the window holds too few samples to
        leave a degree of freedom, or when the basis is rank-deficient on them.

    Raises
    ------
    ValueError
        On malformed input: wrong shapes, non-finite values, non-increasing times, a degree
        below 1, a non-finite onset or voltage, a window that is not positive.

    Notes
    -----
    The rest position is the per-axis median of the samples at or before the onset (robust to
    a stray sample), or the first sample if the onset precedes them all. Confidence intervals
    are Student-t at ``TOL.ci_level`` with n − P degrees of freedom for P fitted coefficients,
    from σ²(XᵀX)⁻¹ with σ² the residual variance (robust: see the weighted form below).

    With ``robust``, the loss scale f is the robust σ (1.4826·MAD) of the ordinary fit's
    residuals, then once more of the soft-L1 fit's own, since outliers pull the ordinary fit
    and inflate its residuals. The intervals are those of the equivalent weighted least
    squares at the solution: s²(JᵀJ)⁻¹, with J = √w·X the Jacobian of the weighted residuals,
    w = 1/√(1 + (r/f)²) the soft-L1 weights and s² = Σwr²/(n − P).
    """
    t, p = check_track(t_s, tip_mm)
    degree = _check_fit_arguments(degree, onset_s, window_s, voltage_v)
    onset_detected = onset_s is None
    found = _onset_and_window(t, p, onset_s, window_s)
    if isinstance(found, FailedFit):
        return found
    onset, window = found
    tau = t - onset

    before = tau <= 0
    rest = np.median(p[before], axis=0) if before.any() else p[0].copy()

    inside = (tau >= 0) & (tau <= window)
    tau, y = tau[inside], p[inside] - rest
    powers = np.arange(1 if anchored else 0, degree + 1)
    kind = f"an anchored degree-{degree}" if anchored else f"a degree-{degree}"
    basis = _basis(tau, window, powers, kind)
    if isinstance(basis, FailedFit):
        return basis
    fitted, residuals, variance = _least_squares(basis, y, robust)
    dof = len(tau) - len(powers)
    half = stats.t.ppf(0.5 + TOL.ci_level / 2, dof) * np.sqrt(variance)

    coefficients = np.zeros((3, degree + 1))
    coefficients[:, powers] = fitted.T
    ci = np.zeros((3, degree + 1, 2))
    ci[:, powers, 0] = (fitted - half).T
    ci[:, powers, 1] = (fitted + half).T
    rmse, r2 = _goodness(y, residuals)

    return TrajectoryFit(
        degree=degree,
        onset_s=onset,
        onset_detected=onset_detected,
        window_s=window,
        voltage_v=None if voltage_v is None else float(voltage_v),
        anchored=bool(anchored),
        robust=bool(robust),
        rest_mm=_readonly(rest),
        coefficients_u=_readonly(coefficients),
        ci95_u=_readonly(ci),
        rmse_mm=_readonly(rmse),
        r2=_readonly(r2),
        tau_s=_readonly(tau),
        residuals_mm=_readonly(residuals),
    )


def _check_fit_arguments(
    degree: int, onset_s: float | None, window_s: float | None, voltage_v: float | None
) -> int:
    """The degree as an int; ValueError for a degree below 1, a non-finite onset or voltage,
    a window that is not positive."""
    degree = operator.index(degree)
    if degree < 1:
        raise ValueError(f"degree must be at least 1, got {degree}")
    if onset_s is not None and not math.isfinite(onset_s):
        raise ValueError(f"onset_s must be finite, got {onset_s}")
    if window_s is not None and not (math.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window_s must be positive and finite, got {window_s}")
    if voltage_v is not None and not math.isfinite(voltage_v):
        raise ValueError(f"voltage_v must be finite, got {voltage_v}")
    return degree


def _onset_and_window(
    t: np.ndarray, p: np.ndarray, onset_s: float | None, window_s: float | None
) -> tuple[float, float] | FailedFit:
    """The onset (given, or :func:`detect_onset` of the motion) and the window T, s: by
    default up to the last sample."""
    if onset_s is None:
        try:
            onset_s = detect_onset(t, p)
        except OnsetNotFoundError as error:
            return FailedFit(f"no onset: {error}")
    onset = float(onset_s)
    window = float(window_s) if window_s is not None else float(t[-1] - onset)
    if window <= 0:
        return FailedFit(f"the onset {onset:g} s is at or after the last sample {t[-1]:g} s")
    return onset, window


def _basis(tau: np.ndarray, window: float, powers: np.ndarray, kind: str) -> _SvdBasis | FailedFit:
    """The basis (τ/T)^k of the window's samples with its SVD; a FailedFit when too few
    samples leave no degree of freedom or the basis is rank-deficient on them."""
    n, n_coef = len(tau), len(powers)
    if n < n_coef + 1:
        return FailedFit(
            f"{n} samples in the window [0, {window:g}] s, {kind} fit needs at least {n_coef + 1}"
        )
    basis = (tau / window)[:, None] ** powers
    u_svd, singular, vt = np.linalg.svd(basis, full_matrices=False)
    if singular[-1] < TOL.fit_rcond * singular[0]:
        return FailedFit(
            f"{kind} basis is rank-deficient on the {n} samples in the window "
            f"[0, {window:g}] s: condition number {singular[0] / singular[-1]:.3g} "
            f"exceeds {1 / TOL.fit_rcond:.3g}"
        )
    return _SvdBasis(basis, u_svd, singular, vt)


class _SvdBasis(NamedTuple):
    basis: np.ndarray
    u: np.ndarray
    singular: np.ndarray
    vt: np.ndarray


def _least_squares(
    svd: _SvdBasis, y: np.ndarray, robust: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coefficients ``(P, 3)``, residuals ``(n, 3)`` and the coefficients' variances
    ``(P, 3)``: ordinary least squares, or soft-L1 from it (Notes of :func:`fit_trajectory`)."""
    basis, u_svd, singular, vt = svd
    fitted = vt.T @ ((u_svd.T @ y) / singular[:, None])
    residuals = y - basis @ fitted
    if robust:
        axes = [_soft_l1(basis, y[:, a], fitted[:, a]) for a in range(3)]
        fitted = np.stack([c for c, _, _ in axes], axis=1)
        residuals = np.stack([r for _, r, _ in axes], axis=1)
        variance = np.stack([v for _, _, v in axes], axis=1)
    else:
        dof = len(y) - basis.shape[1]
        inverse_gram_diag = np.sum((vt.T / singular) ** 2, axis=1)
        variance = inverse_gram_diag[:, None] * (np.sum(residuals**2, axis=0) / dof)
    return fitted, residuals, variance


def _goodness(y: np.ndarray, residuals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis RMSE, mm, and R²; a flat axis's R² is 1 when the fit matches it as closely,
    else 0 (``TOL.flat_axis_mm``)."""
    rmse = np.sqrt(np.mean(residuals**2, axis=0))
    spread = np.sqrt(np.mean((y - y.mean(axis=0)) ** 2, axis=0))
    flat = spread < TOL.flat_axis_mm
    r2 = np.where(
        flat,
        (rmse < TOL.flat_axis_mm).astype(float),
        1.0 - (rmse / np.where(flat, 1.0, spread)) ** 2,
    )
    return rmse, r2


# -- the onset ------------------------------------------------------------------------------


def _hinge_rss(t: np.ndarray, s: np.ndarray, onsets: np.ndarray) -> np.ndarray:
    """Residual sum of squares ``(G,)`` of the hinge s ≈ c + a·h + b·h², h = max(t − t0, 0).

    One least-squares fit per candidate onset t0 in ``onsets`` ``(G,)``. A step response
    leaves rest at its fastest, so a convex start (b > 0) is refused for the straight hinge
    (b = 0): it would let the onset slide early behind a vanishing slope.
    """
    h = np.maximum(t - onsets[:, None], 0.0) / (t[-1] - t[0])
    basis = np.stack([np.ones_like(h), h, h * h], axis=-1)

    def fit(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gram = np.einsum("gnk,gnl->gkl", b, b)
        c = np.linalg.solve(gram, np.einsum("gnk,n->gk", b, s)[..., None])[..., 0]
        r = s - np.einsum("gnk,gk->gn", b, c)
        return c, np.sum(r * r, axis=1)

    quadratic, rss_quadratic = fit(basis)
    _, rss_line = fit(basis[..., :2])
    return np.where(quadratic[:, 2] <= 0, rss_quadratic, rss_line)


def detect_onset(t_s: object, tip_mm: object, *, unit: str = "mm") -> float:
    """Time the tip leaves its rest position, s (docs/model.md).

    Rest and noise come from an early window: the first ``TOL.onset_rest_min_samples``
    samples or ``TOL.onset_rest_window_s`` seconds, whichever is more, but at most a quarter
    of the run. Rest is the per-axis median; the noise σ is 1.4826·MAD/√2 of the first
    differences, pooled over the axes (a per-axis MAD of a dozen differences is too unsteady
    to scale a threshold) and centred per axis, so a slow drift does not count as noise.

    The motion is first seen where the distance from rest stays above
    ``TOL.onset_threshold_sigma``·σ for ``TOL.onset_persist_samples`` samples in a row (a
    single outlier is not motion). By then the tip has been moving for a while; the onset is
    the corner t0 of a hinge — rest, then a concave quadratic — fitted by least squares to
    the displacement along the direction of motion, from two rest windows before the crossing
    to where the tip has covered ``TOL.onset_fit_reach`` of its largest displacement. t0 is
    searched at every sample of that stretch, then on ``TOL.onset_grid_per_frame`` points per
    frame interval around the best, so it lies between samples of the stretch.

    On a first-order step response this lands within one frame of the true onset when the
    tip leaves rest at three noise σ per frame or faster (the tests); slower, the error grows
    as σ over that speed. Noise-free, the hinge's model error leaves about a tenth of a frame.

    Parameters
    ----------
    t_s : (N,) float, s
        Sample times, finite and strictly increasing.
    tip_mm : (N, D) float
        Tip positions, finite: 3D in mm, or a camera's pixel track (N, 2).
    unit : str
        The positions' unit, for the messages.

    Returns
    -------
    float, s
        The onset, on the clock of ``t_s``.

    Raises
    ------
    OnsetNotFoundError
        (a ``ValueError``) when the tip never leaves its rest position, or the run has too few
        samples for a rest window.
    ValueError
        On malformed input, as :func:`fit_trajectory`.

    Examples
    --------
    >>> t = np.arange(90) / 30.0
    >>> step = np.clip(t - 1.01, 0.0, None)
    >>> tip = np.stack([step, np.zeros_like(t), -2.0 * step], axis=1)
    >>> round(detect_onset(t, tip), 2)
    1.01
    """
    t, p = check_track(t_s, tip_mm, columns=None)
    n = len(t)
    # the rest window, at most a quarter of the run, needs three samples for two differences
    if n < 12:
        raise OnsetNotFoundError(
            f"{n} samples are too few to tell rest from motion; detect_onset needs at least 12"
        )
    early = int(np.count_nonzero(t - t[0] <= TOL.onset_rest_window_s))
    n_rest = min(max(TOL.onset_rest_min_samples, early), n // 4)
    rest = np.median(p[:n_rest], axis=0)
    steps = np.diff(p[:n_rest], axis=0)
    mad = float(np.median(np.abs(steps - np.median(steps, axis=0))))
    sigma = max(MAD_TO_SIGMA * mad / math.sqrt(2.0), TOL.onset_noise_floor_mm)
    threshold = TOL.onset_threshold_sigma * sigma

    distance = np.linalg.norm(p - rest, axis=1)
    persist = TOL.onset_persist_samples
    runs = np.convolve(distance > threshold, np.ones(persist, dtype=int), "valid") == persist
    if not runs.any():
        raise OnsetNotFoundError(
            f"the tip never leaves its rest position: no {persist} consecutive samples are "
            f"more than {TOL.onset_threshold_sigma:g}σ = {threshold:.3g} {unit} from it "
            f"(σ = {sigma:.3g} {unit}, from the first {n_rest} samples)"
        )
    crossing = int(np.argmax(runs))

    # spikes aside, the largest displacement of the motion
    largest = float(np.quantile(distance[crossing:], 0.9))
    reached = np.flatnonzero(distance[crossing:] >= TOL.onset_fit_reach * largest)
    last = crossing + int(reached[0]) if reached.size else n - 1
    last = min(max(last, crossing + persist - 1, crossing + 2), n - 1)
    first = max(0, crossing - 2 * n_rest)

    moved = p[first : last + 1] - rest
    direction = moved[crossing - first :].mean(axis=0)
    along = moved @ (direction / np.linalg.norm(direction))
    times = t[first : last + 1]

    # the hinge needs two samples past its corner to fit a slope and a curvature
    candidates = times[:-2]
    best = int(np.argmin(_hinge_rss(times, along, candidates)))
    lo, hi = candidates[max(best - 1, 0)], candidates[min(best + 1, len(candidates) - 1)]
    frame = float(np.median(np.diff(times)))
    fine = np.linspace(lo, hi, max(2, math.ceil((hi - lo) / frame * TOL.onset_grid_per_frame)) + 1)
    return float(fine[np.argmin(_hinge_rss(times, along, fine))])


# -- the voltage model A_n(V) ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PredictedTrajectory:
    """Eq. 18 at one voltage, as :class:`VoltageModel` predicts it.

    Attributes
    ----------
    voltage_v : float, V
    degree : int
    anchored : bool
    window_s : float, s
        Predicted ``T``.
    coefficients_u : (3, degree + 1) float, mm
        Predicted coefficients of Δp in u = τ/T, constant term first.
    extrapolated : bool
        True when ``voltage_v`` lies outside the measured voltages.
    """

    voltage_v: float
    degree: int
    anchored: bool
    window_s: float
    coefficients_u: np.ndarray
    extrapolated: bool

    @property
    def coefficients_s(self) -> np.ndarray:
        """``(3, degree + 1)`` coefficients of Δp in τ (mm/sⁿ), constant term first."""
        return self.coefficients_u * self.window_s ** -np.arange(self.degree + 1.0)

    def evaluate_displacement(self, tau_s: object) -> np.ndarray:
        """Predicted displacement Δp, ``(M, 3)`` mm, at times ``tau_s`` ``(M,)`` s since the
        onset (extrapolated outside [0, T])."""
        return _polynomial(self.coefficients_u, as_vector(tau_s, "tau_s") / self.window_s)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {
            "voltage_v": self.voltage_v,
            "degree": self.degree,
            "anchored": self.anchored,
            "window_s": [0.0, self.window_s],
            "coefficients_u": _per_axis(self.coefficients_u),
            "coefficients_s": _per_axis(self.coefficients_s),
            "extrapolated": self.extrapolated,
        }


@dataclass(frozen=True, eq=False)
class VoltageModel:
    """A_n(V): every u-coefficient of Eq. 18 and the window T as polynomials in the voltage.

    Attributes
    ----------
    degree : int
        Degree of the trajectory polynomials.
    anchored : bool
        Whether the trajectory fits were anchored.
    voltages_v : (K,) float, V
        The voltage of each fit the model was made from.
    coefficients_v : (3, degree + 1, D + 1) float
        For each axis and power n of u, the polynomial in V (constant term first, mm/Vᵏ) of
        the u-coefficient; D is the voltage degree.
    window_coefficients_v : (D + 1,) float
        The polynomial in V (s/Vᵏ) of the window T.

    Examples
    --------
    >>> fits = [
    ...     fit_trajectory(t, np.outer(t, [v, 0.0, -v]), onset_s=0.0, degree=1)
    ...     for v in (1.0, 2.0)
    ...     for t in [np.linspace(0.0, 2.0, 9)]
    ... ]
    >>> prediction = fit_voltage_model(fits, [1.0, 2.0]).predict(3.0)
    >>> round(prediction.window_s, 9), prediction.extrapolated
    (2.0, True)
    >>> np.round(prediction.coefficients_s[:, 1], 9) + 0.0
    array([ 3.,  0., -3.])
    """

    degree: int
    anchored: bool
    voltages_v: np.ndarray
    coefficients_v: np.ndarray
    window_coefficients_v: np.ndarray

    @property
    def voltage_degree(self) -> int:
        """D, the degree of the polynomials in V."""
        return len(self.window_coefficients_v) - 1

    def predict(self, voltage_v: float) -> PredictedTrajectory:
        """The trajectory at ``voltage_v`` (V); outside the measured range it is extrapolated
        and flagged so.

        Raises
        ------
        ValueError
            If ``voltage_v`` is not finite, or the window model gives T ≤ 0 there.
        """
        v = float(voltage_v)
        if not math.isfinite(v):
            raise ValueError(f"voltage_v must be finite, got {voltage_v}")
        powers = v ** np.arange(self.voltage_degree + 1.0)
        window = float(self.window_coefficients_v @ powers)
        if window <= 0:
            raise ValueError(
                f"the window model gives T = {window:.3g} s at {v:g} V: no trajectory there "
                f"(measured {self.voltages_v.min():g}–{self.voltages_v.max():g} V)"
            )
        return PredictedTrajectory(
            voltage_v=v,
            degree=self.degree,
            anchored=self.anchored,
            window_s=window,
            coefficients_u=_readonly(self.coefficients_v @ powers),
            extrapolated=not (self.voltages_v.min() <= v <= self.voltages_v.max()),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form: per axis, one list of V-polynomial coefficients per power of u."""
        return {
            "degree": self.degree,
            "anchored": self.anchored,
            "voltage_degree": self.voltage_degree,
            "voltages_v": self.voltages_v.tolist(),
            "voltage_range_v": [float(self.voltages_v.min()), float(self.voltages_v.max())],
            "coefficients_u_of_v": _per_axis(self.coefficients_v),
            "window_s_of_v": self.window_coefficients_v.tolist(),
        }


def fit_voltage_model(fits: Sequence[TrajectoryFit], voltages_v: Sequence[float]) -> VoltageModel:
    """Model the trajectory's voltage dependence A_n(V) from fits of one diameter (docs/model.md).

    Each u-coefficient (per axis and power) and the window T is fitted by least squares with
    a polynomial in V of degree min(2, distinct voltages − 1): a constant from one voltage, a
    line from two, a parabola from three or more. Repeated voltages are averaged by the fit.

    Parameters
    ----------
    fits : sequence of K TrajectoryFit
        All of the same degree and anchoring.
    voltages_v : sequence of K float, V
        The step voltage of each fit.

    Raises
    ------
    ValueError
        If there are no fits, the lengths differ, a voltage is not finite, a fit failed, or
        two fits differ in degree or anchoring (naming both).
    """
    volts = np.asarray(voltages_v, dtype=np.float64)
    if volts.shape != (len(fits),):
        raise ValueError(
            f"voltages_v must have shape (K,) with K = len(fits) = {len(fits)}, got {volts.shape}"
        )
    if not fits:
        raise ValueError("fit_voltage_model needs at least one fit")
    check_finite(volts, "voltages_v")
    for i, fit in enumerate(fits):
        if isinstance(fit, FailedFit):
            raise ValueError(f"fits[{i}] is a failed fit: {fit.reason}")
        if not isinstance(fit, TrajectoryFit):
            raise TypeError(f"fits[{i}] must be a TrajectoryFit, got {type(fit).__name__}")
    first = fits[0]
    for i, fit in enumerate(fits[1:], start=1):
        if fit.degree != first.degree:
            raise ValueError(
                f"all fits must have the same degree: fits[0] has degree {first.degree}, "
                f"fits[{i}] has degree {fit.degree}"
            )
        if fit.anchored != first.anchored:
            raise ValueError(
                f"all fits must have the same anchoring: fits[0] has anchored={first.anchored}, "
                f"fits[{i}] has anchored={fit.anchored}"
            )

    # voltages a rounding error apart are one voltage (a near-singular fit otherwise)
    distinct = np.unique(np.round(volts, TOL.voltage_decimals))
    voltage_degree = min(2, len(distinct) - 1)
    design = volts[:, None] ** np.arange(voltage_degree + 1.0)
    targets = np.column_stack(
        [np.stack([fit.coefficients_u.ravel() for fit in fits]), [fit.window_s for fit in fits]]
    )
    solution = np.linalg.lstsq(design, targets, rcond=None)[0]
    return VoltageModel(
        degree=first.degree,
        anchored=first.anchored,
        voltages_v=_readonly(volts.copy()),
        coefficients_v=_readonly(solution[:, :-1].T.reshape(3, first.degree + 1, -1).copy()),
        window_coefficients_v=_readonly(solution[:, -1].copy()),
    )
