"""Run summaries, comparisons and voltage predictions against the synthetic truth."""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import statistics

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize, stats

from pipeline.compare import (
    LENGTHS,
    QUANTITIES,
    GroupComparison,
    RunSummary,
    coefficient_degree,
    compare,
    normalised_name,
    predict,
    rise_time,
    run_summary,
    to_csv_rows,
    voltage_response,
)
from pipeline.fit import FIT_KEYS, TrajectoryFit, fit_trajectory
from pipeline.kinematics import backbone
from pipeline.model import reconstruct, reconstruction_document
from pipeline.serialize import canonical_json
from pipeline.synthetic import PAPER_ACTUATORS, StepResponse, tip_track

FPS = 30.0
FRAME_S = 1.0 / FPS
DIAMETERS = sorted(PAPER_ACTUATORS)
VOLTAGES = (1.0, 1.5)
SEEDS = (0, 1, 2)
NOISE_MM = 0.01
TIP = np.array([1.0])


def json_round_trip(doc: dict) -> dict:
    """What the service reads back from a stored document."""
    return json.loads(canonical_json(doc))


def fit_ok(*args: object, **kwargs: object) -> TrajectoryFit:
    fit = fit_trajectory(*args, **kwargs)
    assert fit, fit.reason
    return fit


@functools.cache
def measured_run(diameter: float, voltage_v: float, seed: int, noise_mm: float = NOISE_MM):
    """A synthetic run's stored fit and reconstruction documents, with its truth."""
    actuator = PAPER_ACTUATORS[diameter]
    response = StepResponse(voltage_v=voltage_v)
    t, tip, truth = tip_track(actuator, response, fps=FPS, noise_mm=noise_mm, seed=seed)
    fit = fit_ok(t, tip, onset_s=response.onset_s, voltage_v=voltage_v)
    rec = reconstruction_document(reconstruct(tip, actuator), t, actuator)
    return json_round_trip(fit.to_dict()), json_round_trip(rec), truth, t


def true_tip(diameter: float, response: StepResponse, t_s: object) -> np.ndarray:
    """The noise-free tip, ``(M, 3)`` mm, at times ``t_s``."""
    helix = response.helix(PAPER_ACTUATORS[diameter], np.atleast_1d(t_s))
    return backbone(helix, TIP)[:, 0]


def true_rise(diameter: float, response: StepResponse, end_s: float) -> tuple[float, float]:
    """|Δp| at ``end_s`` and the time from the onset to 90 % of it, from the forward model.

    Height, radius and rotation all follow σ = 1 − exp(−τ/τc), but the coil count follows the
    fixed length, not σ, so the tip's |Δp| is not σ times its final value: 90 % of it is
    reached a little before τc·ln 10 (and σ(T) < 1 moves the target too).
    """
    rest = true_tip(diameter, response, 0.0)[0]
    final = float(np.linalg.norm(true_tip(diameter, response, end_s)[0] - rest))

    def short_of_90(t: float) -> float:
        return float(np.linalg.norm(true_tip(diameter, response, t)[0] - rest)) - 0.9 * final

    t90 = optimize.brentq(short_of_90, response.onset_s, end_s) - response.onset_s
    return final, t90


# -- run summaries --------------------------------------------------------------------------


@pytest.mark.parametrize("voltage_v", VOLTAGES)
@pytest.mark.parametrize("diameter", DIAMETERS)
def test_summary_matches_the_truth(diameter, voltage_v):
    response = StepResponse(voltage_v=voltage_v)
    for seed in SEEDS:
        fit_doc, rec_doc, truth, t = measured_run(diameter, voltage_v, seed)
        summary = run_summary(fit_doc, rec_doc)
        final, t90 = true_rise(diameter, response, t[-1])

        assert summary.voltage_v == voltage_v and summary.degree == 5
        assert abs(summary.final_height_mm - truth.height_mm[-1]) < 0.05
        # ψ takes the coil count's noise: 2πl′ moves ~3 rad per mm of radius on these spirals
        assert abs(summary.final_rotation_rad - truth.rotation_rad[-1]) < 0.15
        # the quintic's end-of-window error on a first-order step is ~1 % of the displacement
        assert summary.final_displacement_mm == pytest.approx(final, rel=0.015)
        # ... which moves t90 by one or two frames; the noise, at 90 % of a flattening
        # curve, about one more
        assert abs(summary.t90_s - t90) < 3 * FRAME_S
        assert abs(t90 - response.time_constant_s * math.log(10.0)) < 0.04


@pytest.mark.parametrize("diameter", DIAMETERS)
def test_noise_free_summary(diameter):
    response = StepResponse(voltage_v=1.5)
    fit_doc, rec_doc, truth, t = measured_run(diameter, 1.5, 0, noise_mm=0.0)
    summary = run_summary(fit_doc, rec_doc)
    assert summary.final_height_mm == pytest.approx(truth.height_mm[-1], abs=1e-9)
    assert summary.final_rotation_rad == pytest.approx(truth.rotation_rad[-1], abs=1e-9)
    assert abs(summary.t90_s - true_rise(diameter, response, t[-1])[1]) < 2 * FRAME_S


def test_summary_definitions():
    fit_doc, rec_doc, _, _ = measured_run(17.0, 1.5, 0)
    summary = run_summary(fit_doc, rec_doc)
    fit = TrajectoryFit.from_dict(fit_doc)
    # pooled over the samples and the three axes
    assert summary.fit_rmse_mm == pytest.approx(np.sqrt(np.mean(fit.residuals_mm**2)), rel=1e-9)
    np.testing.assert_array_equal(summary.coefficients_u, fit.coefficients_u)
    assert summary.final_displacement_mm == pytest.approx(
        np.linalg.norm(fit.displacement_u(1.0)), rel=1e-12
    )
    tau = np.linspace(0.0, summary.t90_s, 200)
    reached = np.linalg.norm(fit.displacement_u(tau / fit.window_s), axis=1)
    assert np.all(reached[:-1] < 0.9 * summary.final_displacement_mm)
    assert reached[-1] == pytest.approx(0.9 * summary.final_displacement_mm, rel=1e-9)
    assert summary.final_height_mm == rec_doc["frames"][-1]["height_mm"]
    assert json.loads(json.dumps(summary.to_dict(), allow_nan=False))["t90_s"] == summary.t90_s


def test_summary_reads_the_documents_as_made_or_stored():
    actuator = PAPER_ACTUATORS[10.5]
    t, tip, _ = tip_track(actuator, noise_mm=NOISE_MM, seed=4)
    fit = fit_ok(t, tip, voltage_v=1.5)
    rec = reconstruction_document(reconstruct(tip, actuator), t, actuator)
    made = run_summary(fit.to_dict(), rec)
    stored = run_summary(json_round_trip(fit.to_dict()), json_round_trip(rec))
    # canonical JSON keeps 12 significant digits
    np.testing.assert_allclose(made.coefficients_u, stored.coefficients_u, rtol=1e-10)
    for name in QUANTITIES:
        assert getattr(made, name) == pytest.approx(getattr(stored, name), rel=1e-10, abs=1e-12)


def test_fit_from_document_rebuilds_the_fit():
    t, tip, _ = tip_track(PAPER_ACTUATORS[8.5], noise_mm=NOISE_MM, seed=5)
    fit = fit_ok(t, tip, voltage_v=1.5, robust=True)
    loaded = TrajectoryFit.from_dict(json_round_trip(fit.to_dict()))
    for name in ("degree", "onset_s", "onset_detected", "window_s", "voltage_v", "anchored"):
        assert getattr(loaded, name) == pytest.approx(getattr(fit, name), rel=1e-11)
    assert loaded.robust
    for name in ("rest_mm", "coefficients_u", "ci95_u", "rmse_mm", "r2", "residuals_mm"):
        np.testing.assert_allclose(getattr(loaded, name), getattr(fit, name), rtol=1e-11)
    assert loaded.n_samples == fit.n_samples and np.all(np.isnan(loaded.tau_s))
    np.testing.assert_allclose(loaded.evaluate(t), fit.evaluate(t), rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda d: d.pop("coefficients_u"), "missing coefficients_u"),
        (lambda d: d.update(degree=0), "degree"),
        (lambda d: d.update(window_s=[0.0, -1.0]), "window_s"),
        (lambda d: d["coefficients_u"].update(x=[1.0, 2.0]), r"coefficients_u\.x .* shape"),
        (lambda d: d["rmse_mm"].pop("z"), "rmse_mm must be an object with keys x, y, z"),
        (lambda d: d["rest_mm"].__setitem__(0, None), "rest_mm must be finite"),
        (lambda d: d.update(anchored="no"), "anchored must be true or false"),
    ],
)
def test_a_malformed_fit_document_is_named(change, match):
    fit_doc, rec_doc, _, _ = measured_run(8.5, 1.0, 0)
    doc = json_round_trip(fit_doc)
    change(doc)
    with pytest.raises(ValueError, match=match):
        run_summary(doc, rec_doc)


def test_a_malformed_reconstruction_document_is_named():
    fit_doc, rec_doc, _, _ = measured_run(8.5, 1.0, 0)
    with pytest.raises(ValueError, match="frames must be a non-empty list"):
        run_summary(fit_doc, {**rec_doc, "frames": []})
    last = {**rec_doc["frames"][-1], "height_mm": None}
    with pytest.raises(ValueError, match=r"frames\[-1\]\.height_mm"):
        run_summary(fit_doc, {**rec_doc, "frames": [*rec_doc["frames"][:-1], last]})
    with pytest.raises(ValueError, match="fit document must be an object"):
        run_summary([], rec_doc)


# -- t90 on exact curves --------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    power=st.integers(1, 5),
    amplitude_mm=st.floats(0.1, 20.0),
    window_s=st.floats(0.5, 30.0),
    azimuth=st.floats(0.0, 2 * np.pi),
    elevation=st.floats(-1.5, 1.5),
)
def test_t90_of_a_power_law_is_exact(power, amplitude_mm, window_s, azimuth, elevation):
    # Δp = A·d·uᵏ: |Δp| = A·uᵏ reaches 0.9 A at u = 0.9^(1/k)
    across = np.cos(elevation)
    direction = np.array([across * np.cos(azimuth), across * np.sin(azimuth), np.sin(elevation)])
    t = np.linspace(0.0, window_s, 120)
    tip = np.array([8.0, 0.0, 0.0]) + amplitude_mm * np.outer((t / window_s) ** power, direction)
    fit = fit_ok(t, tip, onset_s=0.0)
    final, t90 = rise_time(fit.coefficients_u, fit.window_s)
    assert final == pytest.approx(amplitude_mm, rel=1e-8)
    assert t90 == pytest.approx(window_s * 0.9 ** (1.0 / power), rel=1e-8)


def test_t90_is_the_first_crossing_of_an_overshoot():
    # |Δp| = 3u − 2u² peaks at 9/8 at u = 3/4, ends at 1, and first reaches 0.9 at (3 − √1.8)/4
    coefficients = np.zeros((3, 3))
    coefficients[1] = [0.0, 3.0, -2.0]
    final, t90 = rise_time(coefficients, 4.0)
    assert final == pytest.approx(1.0)
    assert t90 == pytest.approx(4.0 * (3.0 - math.sqrt(1.8)) / 4.0, rel=1e-10)


def test_t90_is_zero_for_a_curve_that_starts_there():
    still = np.array([[2.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert rise_time(still, 3.0) == (2.0, 0.0)
    assert rise_time(np.zeros((3, 6)), 3.0) == (0.0, 0.0)
    with pytest.raises(ValueError, match=r"shape \(3, degree \+ 1\)"):
        rise_time(np.zeros((2, 6)), 3.0)


# -- comparisons ----------------------------------------------------------------------------


@functools.cache
def paper_summaries() -> dict[tuple[float, float], list[RunSummary]]:
    return {
        (d, v): [run_summary(*measured_run(d, v, seed)[:2]) for seed in SEEDS]
        for d in DIAMETERS
        for v in VOLTAGES
    }


def test_comparisons_are_per_diameter_and_voltage_with_mean_sd_and_student_t_interval():
    summaries = paper_summaries()
    comparisons = compare(dict(reversed(list(summaries.items()))))
    assert [(c.outer_diameter_mm, c.voltage_v) for c in comparisons] == [
        (d, v) for d in DIAMETERS for v in VOLTAGES
    ]
    for c in comparisons:
        runs = summaries[(c.outer_diameter_mm, c.voltage_v)]
        assert c.runs == len(SEEDS) and c.degree == 5 and c.coefficient_runs == (0, 1, 2)
        for name in QUANTITIES:
            values = [getattr(r, name) for r in runs]
            s = c.quantities[name]
            assert s.mean == pytest.approx(statistics.mean(values), rel=1e-12)
            assert s.sd == pytest.approx(statistics.stdev(values), rel=1e-9)
            # t(0.975, 2) = 4.302652729911275 (two degrees of freedom: three runs)
            half = 4.302652729911275 * statistics.stdev(values) / math.sqrt(len(values))
            assert s.ci95 == pytest.approx((s.mean - half, s.mean + half), rel=1e-9, abs=1e-12)
        for name in LENGTHS:
            values = [getattr(r, name) / c.outer_diameter_mm for r in runs]
            mean = c.normalised[normalised_name(name)].mean
            assert mean == pytest.approx(statistics.mean(values), rel=1e-12)
        stack = np.stack([r.coefficients_u for r in runs])
        np.testing.assert_allclose(c.coefficients_mean_u, stack.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(c.coefficients_sd_u, stack.std(axis=0, ddof=1), rtol=1e-9)
    # larger spirals move further and bend lower, at the same voltage; more voltage, further
    for v in VOLTAGES:
        at = [c for c in comparisons if c.voltage_v == v]
        displacement = [c.quantities["final_displacement_mm"].mean for c in at]
        height = [c.quantities["final_height_mm"].mean for c in at]
        assert displacement == sorted(displacement) and height == sorted(height, reverse=True)
    for d in DIAMETERS:
        response = voltage_response([c for c in comparisons if c.outer_diameter_mm == d])
        assert response["voltages_v"] == list(VOLTAGES)
        assert response["final_displacement_mm"]["slope_per_v"] > 0


def test_comparison_json_and_csv():
    comparisons = compare(paper_summaries())
    body = json.loads(json.dumps([c.to_dict() for c in comparisons], allow_nan=False))
    first = body[0]
    assert set(first) == {
        "outer_diameter_mm",
        "voltage_v",
        "n",
        *QUANTITIES,
        "normalised_by_diameter",
        "coefficients_u",
    }
    assert set(first["t90_s"]) == {"mean", "sd", "ci95"} and len(first["t90_s"]["ci95"]) == 2
    assert set(first["normalised_by_diameter"]) == {normalised_name(n) for n in LENGTHS}
    assert first["coefficients_u"]["degree"] == 5 and first["coefficients_u"]["runs"] == 3
    assert len(first["coefficients_u"]["mean"]["z"]) == 6

    rows = to_csv_rows(comparisons)
    header = rows[0]
    assert len(rows) == 1 + len(DIAMETERS) * len(VOLTAGES)
    assert all(len(r) == len(header) for r in rows)
    assert header[:3] == ["outer_diameter_mm", "voltage_v", "n"]
    for name in ("final_height_mm_ci95_low", "t90_s_sd", "fit_rmse_per_diameter_mean"):
        assert name in header
    assert header[-3:] == ["coef_z_u5_sd", "excluded_runs", "excluded"]
    assert len(header) == 3 + 4 * 8 + 2 + 2 * 3 * 6 + 2
    row = dict(zip(header, rows[-1], strict=True))
    c = comparisons[-1]
    assert (row["outer_diameter_mm"], row["voltage_v"], row["n"]) == (17.0, 1.5, 3)
    assert row["final_height_mm_sd"] == c.quantities["final_height_mm"].sd
    assert row["final_height_mm_ci95_high"] == c.quantities["final_height_mm"].ci95[1]
    assert row["coef_y_u4_mean"] == c.coefficients_mean_u[1, 4]
    assert (row["excluded_runs"], row["excluded"]) == (0, "")


def one_run(degree: int = 5, value: float = 1.0, voltage_v: float | None = 1.5) -> RunSummary:
    return RunSummary(
        voltage_v=voltage_v,
        degree=degree,
        final_displacement_mm=value,
        final_height_mm=-value,
        final_rotation_rad=0.1 * value,
        t90_s=2.0 * value,
        fit_rmse_mm=0.01 * value,
        coefficients_u=np.full((3, degree + 1), value),
    )


def test_a_single_run_has_no_sd_nor_interval_and_empty_csv_cells():
    comparisons = compare(
        {(10.5, 1.0): [one_run(degree=3, voltage_v=None)], (8.5, 1.5): [one_run(), one_run()]}
    )
    single = comparisons[1]
    assert single.runs == 1 and single.coefficients_sd_u is None
    assert all(s.sd is None and s.ci95 is None for s in single.quantities.values())
    body = single.to_dict()
    assert body["final_height_mm"] == {"mean": -1.0, "sd": None, "ci95": None}
    assert body["coefficients_u"]["sd"] is None
    assert comparisons[0].quantities["t90_s"].sd == 0.0

    rows = to_csv_rows(comparisons)
    text = io.StringIO()
    csv.writer(text).writerows(rows)
    parsed = list(csv.DictReader(io.StringIO(text.getvalue())))
    assert parsed[1]["t90_s_sd"] == "" and parsed[1]["t90_s_ci95_low"] == ""
    assert parsed[1]["coef_x_u3_mean"] == "1.0"
    # a degree-3 group has no u⁴, u⁵ coefficients to show next to a degree-5 one
    assert parsed[1]["coef_x_u4_mean"] == "" and parsed[0]["coef_x_u4_mean"] == "1.0"


def test_voltages_are_never_pooled_and_coefficients_are_of_one_degree():
    comparisons = compare(
        {
            (17.0, 1.0): [one_run(value=1.0)],
            (17.0, 1.5): [one_run(degree=5, value=2.0), one_run(degree=4, value=4.0)],
        }
    )
    low, high = comparisons
    assert (low.voltage_v, low.runs, high.voltage_v, high.runs) == (1.0, 1, 1.5, 2)
    # every run enters the figures, only the degree-5 one the coefficients (5 wins the tie)
    assert high.quantities["final_displacement_mm"].mean == 3.0
    assert (high.degree, high.coefficient_runs) == (5, (0,))
    np.testing.assert_array_equal(high.coefficients_mean_u, np.full((3, 6), 2.0))
    assert high.coefficients_sd_u is None
    assert coefficient_degree([3, 4, 4, 5]) == 4


def test_csv_counts_and_names_the_runs_left_out():
    comparisons = compare({(17.0, 1.5): [one_run(), one_run(value=2.0)]})
    left_out = {
        (17.0, 1.5): ["run 3: reprojection RMS 40 px is over 2 px"],
        (8.5, 1.5): ["a: lost", "b: lost"],
    }
    rows = to_csv_rows(comparisons, left_out)
    header = rows[0]
    assert all(len(r) == len(header) for r in rows)
    # in diameter order, a group of only left-out runs too, with no figures of its own
    small, large = (dict(zip(header, r, strict=True)) for r in rows[1:])
    assert (small["outer_diameter_mm"], small["n"], small["excluded_runs"]) == (8.5, 0, 2)
    assert small["excluded"] == "a: lost | b: lost"
    assert small["t90_s_mean"] is None and small["coef_x_u0_mean"] is None
    assert (large["n"], large["excluded_runs"]) == (2, 1)
    assert large["t90_s_mean"] == pytest.approx(3.0)
    assert large["excluded"] == "run 3: reprojection RMS 40 px is over 2 px"


def test_compare_refuses_what_cannot_be_compared():
    with pytest.raises(ValueError, match=r"no runs for outer_diameter_mm = 8\.5"):
        compare({(8.5, 1.5): []})
    with pytest.raises(ValueError, match="positive and finite"):
        compare({(-1.0, 1.5): [one_run()]})
    with pytest.raises(ValueError, match="voltage_v must be positive"):
        compare({(8.5, 0.0): [one_run()]})
    assert compare({}) == []


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-100.0, 100.0), min_size=1, max_size=8))
def test_mean_sd_and_interval_agree_with_statistics(values):
    (c,) = compare({(17.0, 1.5): [one_run(value=v) for v in values]})
    assert isinstance(c, GroupComparison)
    height = [-v for v in values]
    s = c.quantities["final_height_mm"]
    assert s.mean == pytest.approx(statistics.fmean(height), abs=1e-12)
    if len(values) == 1:
        assert s.sd is None and s.ci95 is None
    else:
        assert s.sd == pytest.approx(statistics.stdev(height), rel=1e-9, abs=1e-12)
        half = stats.t.ppf(0.975, len(values) - 1) * statistics.stdev(height) / len(values) ** 0.5
        assert s.ci95[1] - s.ci95[0] == pytest.approx(2 * half, rel=1e-9, abs=1e-9)
        assert s.ci95[0] <= s.mean <= s.ci95[1]


# -- predictions at new voltages ------------------------------------------------------------


def paper_fit_docs(diameter: float) -> list[tuple[dict, float]]:
    return [(measured_run(diameter, v, seed)[0], v) for v in VOLTAGES for seed in SEEDS]


@pytest.mark.parametrize("diameter", DIAMETERS)
def test_prediction_between_two_voltages(diameter):
    actuator = PAPER_ACTUATORS[diameter]
    docs = paper_fit_docs(diameter)
    body = predict(docs, actuator, 1.25, samples=51)
    assert json.loads(json.dumps(body, allow_nan=False)) == body
    assert not body["extrapolated"] and body["runs"] == 6 and body["voltage_v"] == 1.25

    trajectory = body["trajectory"]
    rest = np.array(trajectory["rest_tip_mm"])
    np.testing.assert_allclose(rest, [actuator.outer_radius_mm, 0.0, 0.0], atol=1e-12)
    tau = np.array(trajectory["tau_s"])
    assert len(tau) == 51 and tau[0] == 0.0 and tau[-1] == trajectory["window_s"][1]
    tip = np.array(trajectory["tip_mm"])
    np.testing.assert_allclose(tip, rest + np.array(trajectory["displacement_mm"]), atol=1e-12)

    # two voltages make every coefficient a line in V, so 1.25 V lies halfway
    finals = {
        v: np.mean(
            [TrajectoryFit.from_dict(d).displacement_u(1.0)[0] for d, dv in docs if dv == v], 0
        )
        for v in VOLTAGES
    }
    low, high = rest + finals[1.0], rest + finals[1.5]
    final_tip = tip[-1]
    assert np.all((np.minimum(low, high) <= final_tip) & (final_tip <= np.maximum(low, high)))
    np.testing.assert_allclose(final_tip, (low + high) / 2, atol=1e-9)

    helix = body["final_helix"]
    assert helix["model"] == "fixed-length" and helix["feasible"]
    assert helix["tip_residual_mm"] == 0.0
    assert helix["arc_length_mm"] == pytest.approx(actuator.rest_length_mm, rel=1e-10)
    chain = np.array(helix["backbone_mm"])
    assert chain.shape == (61, 3)
    np.testing.assert_allclose(chain[-1], final_tip, atol=1e-9)
    np.testing.assert_allclose(helix["tip_mm"], final_tip, atol=0)
    # the tip's height is linear in V, so the prediction keeps to the truth at 1.25 V
    truth = StepResponse(voltage_v=1.25).helix(actuator, np.array([11.0]))
    assert helix["height_mm"] == pytest.approx(truth.height_mm[0], rel=0.02)
    assert helix["rotation_rad"] == pytest.approx(truth.rotation_rad[0], abs=0.1)
    final, t90 = trajectory["final_displacement_mm"], trajectory["t90_s"]
    assert final == pytest.approx(np.linalg.norm(final_tip - rest), rel=1e-12)
    assert 0.0 < t90 < tau[-1]


def test_prediction_outside_the_voltages_is_flagged():
    actuator = PAPER_ACTUATORS[8.5]
    body = predict(paper_fit_docs(8.5), actuator, 2.0, model="fixed-radii")
    assert body["extrapolated"] and body["voltage_model"]["voltage_range_v"] == [1.0, 1.5]
    assert body["final_helix"]["model"] == "fixed-radii"
    assert body["final_helix"]["coils"] == actuator.coils
    assert len(body["trajectory"]["tau_s"]) == 101


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    # a lab's voltages are tenths of a volt apart; voltages a rounding error apart would make
    # the quadratic in V that fit_voltage_model takes for three distinct ones ill-posed
    decivolts=st.lists(st.integers(5, 25), min_size=2, max_size=4, unique=True),
    target_v=st.floats(0.3, 3.0),
)
def test_prediction_is_exact_for_coefficients_linear_in_the_voltage(seed, decivolts, target_v):
    voltages = [d / 10 for d in decivolts]
    rng = np.random.default_rng(seed)
    intercept, slope = rng.normal(0.0, 0.5, (2, 3, 6))
    intercept[:, 0] = slope[:, 0] = 0.0  # the tip starts at rest
    actuator = PAPER_ACTUATORS[17.0]
    t = np.linspace(0.0, 6.0, 90)
    docs = []
    for v in voltages:
        coefficients = intercept + slope * v
        tip = actuator.outer_radius_mm * np.array([1.0, 0.0, 0.0]) + np.stack(
            [np.polynomial.polynomial.polyval(t / 6.0, c) for c in coefficients], axis=1
        )
        docs.append((json_round_trip(fit_ok(t, tip, onset_s=0.0, voltage_v=v).to_dict()), v))
    body = predict(docs, actuator, target_v, samples=11)
    trajectory = body["trajectory"]
    expected = intercept + slope * target_v
    got = np.array([trajectory["coefficients_u"][a] for a in "xyz"])
    np.testing.assert_allclose(got, expected, atol=1e-7)
    assert trajectory["window_s"] == [0.0, pytest.approx(6.0)]
    u = np.linspace(0.0, 1.0, 11)
    exact = np.stack([np.polynomial.polynomial.polyval(u, c) for c in expected], axis=1)
    np.testing.assert_allclose(trajectory["displacement_mm"], exact, atol=1e-6)
    assert body["extrapolated"] == (not min(voltages) <= target_v <= max(voltages))
    helix = body["final_helix"]
    if helix["feasible"]:
        np.testing.assert_allclose(helix["backbone_mm"][-1], helix["tip_mm"], atol=1e-8)


def test_predict_refuses_what_it_cannot_model():
    actuator = PAPER_ACTUATORS[10.5]
    with pytest.raises(ValueError, match="no runs"):
        predict([], actuator, 1.25)
    t, tip, _ = tip_track(actuator, StepResponse(voltage_v=1.0), noise_mm=NOISE_MM)
    cubic = fit_ok(t, tip, onset_s=1.0, degree=3, voltage_v=1.0).to_dict()
    docs = paper_fit_docs(10.5)
    with pytest.raises(ValueError, match=r"degree: runs\[0\] has degree = 5, runs\[6\]"):
        predict([*docs, (cubic, 1.0)], actuator, 1.25)
    anchored = fit_ok(t, tip, onset_s=1.0, anchored=True, voltage_v=1.0).to_dict()
    with pytest.raises(ValueError, match="disagree in anchored"):
        predict([*docs, (anchored, 1.0)], actuator, 1.25)
    with pytest.raises(ValueError, match=r"given at 2 V, but its fit document says 1 V"):
        predict([(docs[0][0], 2.0)], actuator, 1.25)
    with pytest.raises(ValueError, match=r"runs\[1\]: fit document: missing degree"):
        predict([docs[0], ({}, 1.0)], actuator, 1.25)
    with pytest.raises(ValueError, match="samples must be a whole number"):
        predict(docs, actuator, 1.25, samples=1)
    with pytest.raises(ValueError, match="voltage_v must be finite"):
        predict(docs, actuator, math.nan)


def test_fit_keys_are_what_the_fit_document_has():
    fit_doc = measured_run(8.5, 1.0, 0)[0]
    assert set(FIT_KEYS) <= set(fit_doc)
