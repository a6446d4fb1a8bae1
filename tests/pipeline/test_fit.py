"""The parametric model against analytic truth: Eq. 19, step responses, exact polynomials."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.fit import (
    FailedFit,
    OnsetNotFoundError,
    TrajectoryFit,
    detect_onset,
    fit_trajectory,
    fit_voltage_model,
)

# Eq. 19 (SPEC §4: 17 mm, 1.5 V), per axis, constant term first, in u = τ/T
EQ19_U = np.array(
    [
        [0.0, 0.0012, 0.0014, -0.2249, -0.0176, 9.1819],
        [0.0, -0.0007, 0.0199, 0.0108, -2.0228, 0.5776],
        [0.0, 0.0, 0.0, -0.0051, -0.4866, -4.0],
    ]
)
T = 10.0
T_S = np.linspace(0.0, T, 300)
DENSE_S = np.linspace(0.0, T, 2001)


def polynomial(coefficients: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.stack([np.polynomial.polynomial.polyval(x, c) for c in coefficients], axis=1)


def eq19(t_s: np.ndarray) -> np.ndarray:
    return polynomial(EQ19_U, t_s / T)


def noisy_eq19(seed: int, noise_mm: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return eq19(T_S) + rng.normal(scale=noise_mm, size=(len(T_S), 3))


def fit_ok(*args: object, **kwargs: object) -> TrajectoryFit:
    fit = fit_trajectory(*args, **kwargs)
    assert fit, fit.reason
    return fit


# -- Eq. 19 ---------------------------------------------------------------------------------


def test_eq19_noise_free_recovers_the_coefficients():
    fit = fit_ok(T_S, eq19(T_S), onset_s=0.0, window_s=T)
    np.testing.assert_allclose(fit.coefficients_u, EQ19_U, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fit.coefficients_s * T ** np.arange(6), fit.coefficients_u)
    np.testing.assert_allclose(fit.rmse_mm, 0.0, atol=1e-9)
    np.testing.assert_allclose(fit.r2, 1.0)
    assert fit.n_samples == 300 and not fit.onset_detected


def test_eq19_noisy_fit_stays_within_noise_of_the_curve():
    fit = fit_ok(T_S, noisy_eq19(seed=0), onset_s=0.0)
    assert np.abs(fit.evaluate(DENSE_S) - eq19(DENSE_S)).max() < 0.05
    np.testing.assert_allclose(fit.rmse_mm, 0.05, rtol=0.15)


def test_confidence_intervals_cover_the_truth():
    covered_u = np.zeros((3, 6))
    covered_s = np.zeros((3, 6))
    trials = 200
    for seed in range(trials):
        fit = fit_ok(T_S, noisy_eq19(seed), onset_s=0.0)
        # the displacement is measured from the estimated rest, which shifts the constant
        truth_u = EQ19_U.copy()
        truth_u[:, 0] = eq19(np.zeros(1))[0] - fit.rest_mm
        truth_s = truth_u / T ** np.arange(6)
        covered_u += (fit.ci95_u[..., 0] <= truth_u) & (truth_u <= fit.ci95_u[..., 1])
        covered_s += (fit.ci95_s[..., 0] <= truth_s) & (truth_s <= fit.ci95_s[..., 1])
    assert (covered_u / trials).min() >= 0.90, covered_u / trials
    assert (covered_s / trials).min() >= 0.90, covered_s / trials


def test_anchored_fit_has_an_exact_zero_constant():
    fit = fit_ok(T_S, noisy_eq19(seed=1), onset_s=0.0, anchored=True)
    assert fit.anchored
    assert np.all(fit.coefficients_u[:, 0] == 0.0) and np.all(fit.coefficients_s[:, 0] == 0.0)
    assert np.all(fit.ci95_u[:, 0] == 0.0) and np.all(fit.ci95_s[:, 0] == 0.0)
    assert np.abs(fit.evaluate(DENSE_S) - eq19(DENSE_S)).max() < 0.1


def test_anchored_fit_of_noise_free_eq19_is_exact():
    fit = fit_ok(T_S, eq19(T_S), onset_s=0.0, anchored=True)
    np.testing.assert_allclose(fit.coefficients_u, EQ19_U, rtol=0, atol=1e-9)


def test_robust_fit_ignores_gross_outliers():
    rng = np.random.default_rng(2)
    tip = eq19(T_S) + rng.normal(scale=0.02, size=(len(T_S), 3))
    spikes = rng.choice(len(T_S), size=15, replace=False)
    tip[spikes] += rng.choice([-3.0, 3.0], size=(15, 3))

    robust = fit_ok(T_S, tip, onset_s=0.0, robust=True)
    ordinary = fit_ok(T_S, tip, onset_s=0.0)
    assert robust.robust and not ordinary.robust
    assert np.abs(robust.evaluate(DENSE_S) - eq19(DENSE_S)).max() < 0.05
    assert np.abs(ordinary.evaluate(DENSE_S) - eq19(DENSE_S)).max() > 0.05
    assert np.all(robust.ci95_u[:, 1:, 1] > robust.ci95_u[:, 1:, 0])


def test_window_limits_the_fitted_samples():
    fit = fit_ok(T_S, eq19(T_S), onset_s=2.0, window_s=5.0)
    assert fit.tau_s.min() >= 0.0 and fit.tau_s.max() <= 5.0
    assert fit.n_samples == np.count_nonzero((T_S >= 2.0) & (T_S <= 7.0))
    np.testing.assert_allclose(fit.evaluate(T_S[50:200]), eq19(T_S[50:200]), atol=1e-9)


def test_rest_is_the_median_before_the_onset():
    t = np.linspace(-1.0, 2.0, 121)
    rest = np.array([3.0, -1.0, 0.5])
    tip = rest + np.where(t[:, None] > 0, np.outer(t, [1.0, 2.0, 0.0]), 0.0)
    tip[5] += 10.0  # one outlier at rest moves a median not at all
    fit = fit_ok(t, tip, onset_s=0.0, degree=1)
    np.testing.assert_allclose(fit.rest_mm, rest)
    np.testing.assert_allclose(fit.coefficients_s, [[0, 1], [0, 2], [0, 0]], atol=1e-12)


def test_flat_axis_r2_is_defined():
    t = np.linspace(-1.0, 2.0, 61)
    tip = np.zeros((61, 3))
    tip[:, 0] = np.where(t > 0, t, 0.0)
    tip[t > 0, 2] = 1.0  # a jump at the onset, then flat: an anchored fit cannot follow it
    free = fit_ok(t, tip, onset_s=0.025, degree=2)
    anchored = fit_ok(t, tip, onset_s=0.025, degree=2, anchored=True)
    assert free.r2[1] == 1.0
    assert anchored.r2[2] == 0.0
    assert np.all(np.isfinite(free.r2)) and np.all(np.isfinite(anchored.r2))


def test_to_dict_has_the_fit_response_shape():
    fit = fit_ok(T_S, noisy_eq19(seed=3), onset_s=0.0, voltage_v=1.5, robust=True)
    body = fit.to_dict()
    assert set(body) == {
        "degree", "onset_s", "window_s", "voltage_v", "anchored", "robust",
        "coefficients_s", "coefficients_u", "ci95_s", "rmse_mm", "r2",
        "ci95_u", "rest_mm", "n_samples", "residuals_mm", "onset_detected",
    }  # fmt: skip
    assert body["window_s"] == [0.0, T] and body["voltage_v"] == 1.5 and body["degree"] == 5
    for key in ("coefficients_s", "coefficients_u", "ci95_s", "ci95_u", "rmse_mm", "r2"):
        assert set(body[key]) == {"x", "y", "z"}
    assert len(body["coefficients_s"]["x"]) == 6
    assert len(body["ci95_s"]["y"]) == 6 and len(body["ci95_s"]["y"][0]) == 2
    assert len(body["residuals_mm"]["z"]) == body["n_samples"] == 300

    def plain(value: object) -> bool:
        if isinstance(value, dict):
            return all(isinstance(k, str) and plain(v) for k, v in value.items())
        if isinstance(value, list):
            return all(plain(v) for v in value)
        return value is None or type(value) in (bool, int, float)

    assert plain(body)
    assert json.loads(json.dumps(body)) == body


def test_evaluate_and_displacement_agree_with_the_residuals():
    t = T_S + 100.0  # a clock that does not start at the onset
    tip = noisy_eq19(seed=4) + np.array([1.0, 2.0, 3.0])
    fit = fit_ok(t, tip, onset_s=100.0)
    np.testing.assert_allclose(fit.evaluate(t), tip - fit.residuals_mm, atol=1e-12)
    np.testing.assert_allclose(
        fit.displacement_u(T_S / T), fit.evaluate(t) - fit.rest_mm, atol=1e-12
    )
    assert fit.evaluate(100.0).shape == (1, 3)


# -- failures and bad input -----------------------------------------------------------------


def test_too_few_samples_is_a_failed_fit():
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    fit = fit_trajectory(t, np.zeros((5, 3)), onset_s=0.5)
    assert isinstance(fit, FailedFit) and not fit
    assert fit.reason == "4 samples in the window [0, 1.5] s, a degree-5 fit needs at least 7"
    anchored = fit_trajectory(t, np.zeros((5, 3)), onset_s=0.5, anchored=True)
    assert "an anchored degree-5 fit needs at least 6" in anchored.reason


def test_rank_deficient_basis_is_a_failed_fit():
    # the samples span a millionth of the window: u**5 vanishes beside u
    fit = fit_trajectory(T_S, eq19(T_S), onset_s=0.0, window_s=1e7)
    assert not fit and "rank-deficient" in fit.reason


def test_onset_after_the_data_is_a_failed_fit():
    fit = fit_trajectory(T_S, eq19(T_S), onset_s=T)
    assert not fit and "at or after the last sample" in fit.reason


def test_a_tip_that_never_moves_gives_a_failed_fit():
    rng = np.random.default_rng(5)
    fit = fit_trajectory(T_S, rng.normal(scale=0.03, size=(300, 3)))
    assert not fit and "never leaves its rest position" in fit.reason


def with_nan(a: np.ndarray, index: tuple[int, ...]) -> np.ndarray:
    a = a.copy()
    a[index] = np.nan
    return a


def with_repeat(t: np.ndarray) -> np.ndarray:
    t = t.copy()
    t[12] = t[11]
    return t


@pytest.mark.parametrize(
    ("t_s", "tip_mm", "kwargs", "match"),
    [
        (T_S, with_nan(eq19(T_S), (7, 1)), {}, r"tip_mm must be finite: tip_mm\[7, 1\]=nan"),
        (with_nan(T_S, (3,)), eq19(T_S), {}, r"t_s must be finite: t_s\[3\]=nan"),
        (with_repeat(T_S), eq19(T_S), {}, r"strictly increasing: t_s\[12\]=.* <= t_s\[11\]="),
        (T_S[::-1], eq19(T_S), {}, r"strictly increasing: t_s\[1\]="),
        (T_S, eq19(T_S)[:, :2], {}, r"tip_mm must have shape \(N, 3\), got \(300, 2\)"),
        (T_S, eq19(T_S)[:-1], {}, r"N = len\(t_s\) = 300, got \(299, 3\)"),
        (T_S[:, None], eq19(T_S), {}, r"t_s must have shape \(N,\), got \(300, 1\)"),
        (T_S, eq19(T_S), {"degree": 0}, "degree must be at least 1, got 0"),
        (T_S, eq19(T_S), {"window_s": -1.0}, "window_s must be positive and finite"),
        (T_S, eq19(T_S), {"onset_s": np.inf}, "onset_s must be finite"),
    ],
)
def test_bad_input_raises(t_s, tip_mm, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fit_trajectory(t_s, tip_mm, **{"onset_s": 0.0, **kwargs})


def test_detect_onset_checks_its_input_too():
    with pytest.raises(ValueError, match=r"tip_mm must have shape \(N, D\), got \(5,\)"):
        detect_onset(np.arange(5.0), np.zeros(5))
    with pytest.raises(ValueError, match=r"with N = len\(t_s\) = 5"):
        detect_onset(np.arange(5.0), np.zeros((4, 2)))


def test_displacement_u_wants_a_vector():
    fit = fit_ok(T_S, eq19(T_S), onset_s=0.0)
    with pytest.raises(ValueError, match=r"u must be a scalar or have shape \(M,\)"):
        fit.displacement_u(np.zeros((2, 2)))


# -- the onset ------------------------------------------------------------------------------

FPS = 30.0


def step_response(
    seed: int, onset_s: float, time_constant_s: float, amplitude_mm: float, noise_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """A first-order step response seen at FPS, at rest somewhere, moving some direction."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(5 * FPS)) / FPS
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    tau = np.maximum(t - onset_s, 0.0)
    response = amplitude_mm * (1.0 - np.exp(-tau / time_constant_s))
    rest = rng.uniform(-10.0, 10.0, size=3)
    tip = rest + np.outer(response, direction) + rng.normal(scale=noise_mm, size=(len(t), 3))
    return t, tip


# (time constant s, amplitude mm, noise mm): from fast and noisy to slow and clean, each
# leaving rest at three or more noise σ per frame
STEPS = [(0.5, 3.0, 0.05), (1.0, 5.0, 0.05), (1.5, 4.0, 0.03), (2.0, 5.0, 0.02), (1.0, 2.0, 0.02)]


@pytest.mark.parametrize(("time_constant_s", "amplitude_mm", "noise_mm"), STEPS)
@pytest.mark.parametrize(("seed", "onset_s"), [(0, 1.0123), (1, 1.05), (2, 1.3871), (3, 2.0159)])
def test_detect_onset_within_one_frame(seed, onset_s, time_constant_s, amplitude_mm, noise_mm):
    t, tip = step_response(seed, onset_s, time_constant_s, amplitude_mm, noise_mm)
    assert abs(detect_onset(t, tip) - onset_s) <= 1.0 / FPS


def test_detect_onset_ignores_a_single_outlier_at_rest():
    t, tip = step_response(6, 1.5123, 1.0, 3.0, 0.03)
    tip[40] += [1.0, -1.0, 0.5]
    assert abs(detect_onset(t, tip) - 1.5123) <= 1.0 / FPS


def test_detect_onset_of_a_still_tip_raises_with_the_threshold():
    rng = np.random.default_rng(7)
    still = rng.normal(scale=0.03, size=(150, 3))
    with pytest.raises(OnsetNotFoundError, match=r"never leaves its rest position.*5σ = 0\.\d+ mm"):
        detect_onset(np.arange(150) / FPS, still)


def test_detect_onset_needs_a_rest_window():
    with pytest.raises(ValueError, match="too few to tell rest from motion"):
        detect_onset(np.arange(8.0), np.zeros((8, 3)))


def test_fit_detects_the_onset():
    t, tip = step_response(8, 1.2345, 1.0, 4.0, 0.03)
    fit = fit_ok(t, tip)
    assert fit.onset_detected and abs(fit.onset_s - 1.2345) <= 1.0 / FPS
    assert fit.window_s == pytest.approx(t[-1] - fit.onset_s)
    assert fit.rmse_mm.max() < 0.05


# -- the voltage model ----------------------------------------------------------------------


def coefficients_at(volts: float) -> tuple[np.ndarray, float]:
    """Exact quadratics in V for every u-coefficient and for the window."""
    c = EQ19_U * (1.0 + 0.3 * (volts - 1.5) - 0.2 * (volts - 1.5) ** 2)
    c[:, 1] += 0.05 * volts**2
    return c, 8.0 + 2.0 * volts - 0.5 * volts**2


def exact_fit(volts: float) -> TrajectoryFit:
    coefficients, window = coefficients_at(volts)
    t = np.linspace(0.0, window, 200)
    return fit_ok(t, polynomial(coefficients, t / window), onset_s=0.0, voltage_v=volts)


def test_voltage_model_is_quadratic_from_three_voltages():
    volts = [1.0, 1.5, 2.5]
    model = fit_voltage_model([exact_fit(v) for v in volts], volts)
    assert model.voltage_degree == 2
    prediction = model.predict(2.0)
    coefficients, window = coefficients_at(2.0)
    np.testing.assert_allclose(prediction.coefficients_u, coefficients, rtol=0, atol=1e-9)
    assert prediction.window_s == pytest.approx(window, abs=1e-9)
    assert not prediction.extrapolated
    tau = np.linspace(0.0, window, 50)
    np.testing.assert_allclose(
        prediction.evaluate_displacement(tau), polynomial(coefficients, tau / window), atol=1e-9
    )
    np.testing.assert_allclose(
        prediction.evaluate_displacement(tau), polynomial(prediction.coefficients_s, tau)
    )


def test_voltage_model_is_linear_from_two_voltages():
    fits = [exact_fit(1.0), exact_fit(2.0), exact_fit(2.0)]
    model = fit_voltage_model(fits, [1.0, 2.0, 2.0])
    assert model.voltage_degree == 1
    middle = model.predict(1.5)
    halfway = (fits[0].coefficients_u + fits[1].coefficients_u) / 2
    np.testing.assert_allclose(middle.coefficients_u, halfway, atol=1e-9)
    assert middle.window_s == pytest.approx((fits[0].window_s + fits[1].window_s) / 2)


def test_voltage_model_flags_extrapolation():
    volts = [1.0, 1.5, 2.5]
    model = fit_voltage_model([exact_fit(v) for v in volts], volts)
    assert model.predict(3.0).extrapolated and model.predict(0.5).extrapolated
    assert not model.predict(1.0).extrapolated and not model.predict(2.5).extrapolated
    body = model.predict(3.0).to_dict()
    assert body["extrapolated"] is True and body["window_s"][0] == 0.0
    assert json.loads(json.dumps(model.to_dict()))["voltage_range_v"] == [1.0, 2.5]
    assert len(model.to_dict()["coefficients_u_of_v"]["x"]) == 6


def test_voltage_model_from_one_voltage_is_constant():
    fit = exact_fit(1.5)
    prediction = fit_voltage_model([fit], [1.5]).predict(2.0)
    np.testing.assert_allclose(prediction.coefficients_u, fit.coefficients_u)
    assert prediction.extrapolated


def test_voltage_model_refuses_mixed_fits():
    t = np.linspace(0.0, 2.0, 40)
    tip = polynomial(EQ19_U, t / 2.0)
    quintic = fit_ok(t, tip, onset_s=0.0)
    cubic = fit_ok(t, tip, onset_s=0.0, degree=3)
    anchored = fit_ok(t, tip, onset_s=0.0, anchored=True)
    with pytest.raises(ValueError, match=r"fits\[0\] has degree 5, fits\[1\] has degree 3"):
        fit_voltage_model([quintic, cubic], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"anchored=False, fits\[1\] has anchored=True"):
        fit_voltage_model([quintic, anchored], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"fits\[1\] is a failed fit: 3 samples"):
        fit_voltage_model([quintic, fit_trajectory(t[:3], tip[:3], onset_s=0.0)], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"len\(fits\) = 2"):
        fit_voltage_model([quintic, quintic], [1.0])


# -- properties -----------------------------------------------------------------------------

coefficient = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    degree=st.integers(1, 5),
    data=st.data(),
    window_s=st.floats(0.5, 50.0),
    onset_s=st.floats(-5.0, 5.0),
    extra_samples=st.integers(1, 100),
    anchored=st.booleans(),
)
def test_any_polynomial_is_recovered(degree, data, window_s, onset_s, extra_samples, anchored):
    shape = (3, degree + 1)
    truth = np.array(
        data.draw(st.lists(coefficient, min_size=3 * (degree + 1), max_size=3 * (degree + 1)))
    ).reshape(shape)
    truth[:, 0] = 0.0  # the sample at the onset is the rest
    rest = np.array([1.0, -2.0, 3.0])
    u = np.linspace(0.0, 1.0, degree + 1 + extra_samples)
    t = onset_s + window_s * u
    fit = fit_ok(t, rest + polynomial(truth, u), onset_s=onset_s, degree=degree, anchored=anchored)

    np.testing.assert_allclose(fit.coefficients_u, truth, rtol=0, atol=1e-7)
    tau = np.linspace(0.0, fit.window_s, 25)
    np.testing.assert_allclose(
        polynomial(fit.coefficients_s, tau), fit.displacement_u(tau / fit.window_s), atol=1e-9
    )
    assert np.all(fit.ci95_u[..., 0] <= fit.coefficients_u + 1e-9)
    assert np.all(fit.coefficients_u <= fit.ci95_u[..., 1] + 1e-9)


@settings(max_examples=30, deadline=None)
@given(
    onset_s=st.floats(0.6, 2.5),
    time_constant_s=st.floats(0.2, 3.0),
    amplitude_mm=st.floats(0.5, 6.0),
)
def test_noise_free_onset_is_within_a_fraction_of_a_frame(onset_s, time_constant_s, amplitude_mm):
    t = np.arange(int(5 * FPS)) / FPS
    response = amplitude_mm * (1.0 - np.exp(-np.maximum(t - onset_s, 0.0) / time_constant_s))
    tip = np.outer(response, [0.6, 0.0, -0.8])
    # what is left is the hinge's model error: a quadratic is not quite an exponential
    assert abs(detect_onset(t, tip) - onset_s) <= 0.15 / FPS
