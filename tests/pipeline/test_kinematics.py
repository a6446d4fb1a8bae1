"""The backbone model against analytic truth, over the physical range of the actuators."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from pipeline.actuator import Actuator, GeometryError
from pipeline.kinematics import (
    Helix,
    arc_length,
    backbone,
    cross_section,
    dh_torsion,
    frames,
    inverse_kinematics,
    link_transforms,
    stations,
    tangents,
)

S = stations(60)
MIRROR = np.diag([1.0, -1.0, 1.0])


@st.composite
def helices(draw, torsion=True):
    """One frame of the physical range: r1 0.5–3 mm, r2 3–12 mm, l 1–5, v −15…15 mm."""
    return Helix(
        inner_radius_mm=draw(st.floats(0.5, 3.0)),
        outer_radius_mm=draw(st.floats(3.0, 12.0)),
        coils=draw(st.floats(1.0, 5.0)),
        height_mm=draw(st.floats(-15.0, 15.0)),
        rotation_rad=draw(st.floats(-np.pi, np.pi)),
        torsion_factor=draw(st.floats(-2.0, 2.0)) if torsion else 0.0,
        q=draw(st.sampled_from([-1, 1])),
    )


def _mirrored(h: Helix) -> Helix:
    return Helix(
        h.inner_radius_mm,
        h.outer_radius_mm,
        h.coils,
        h.height_mm,
        -h.rotation_rad,
        h.torsion_factor,
        q=-h.q,
    )


@given(helices())
def test_frames_are_orthonormal_and_right_handed(h):
    tnb = frames(h, S)
    gram = np.einsum("fmij,fmkj->fmik", tnb, tnb)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(tnb), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(tangents(h, S), axis=-1), 1.0, atol=1e-14)


@given(helices())
def test_tangent_is_the_finite_difference_tangent(h):
    eps = 1e-6
    s = np.linspace(eps, 1 - eps, 41)
    diff = backbone(h, s + eps) - backbone(h, s - eps)
    fd = diff / np.linalg.norm(diff, axis=-1, keepdims=True)
    np.testing.assert_allclose(tangents(h, s), fd, atol=1e-8)
    # oriented clamp -> tip
    assert np.all(np.sum(tangents(h, s) * diff, axis=-1) > 0)


@given(helices(torsion=False))
def test_closed_form_length_matches_quadrature(h):
    r1, r2, l, v = (
        float(x[0]) for x in (h.inner_radius_mm, h.outer_radius_mm, h.coils, h.height_mm)
    )
    m, c = (r2 - r1) / (2 * np.pi * l), v / (2 * np.pi * l)

    def speed(g):
        rho = r1 + m * g
        return np.sqrt(m * m + rho * rho + c * c)

    exact, _ = quad(speed, 0.0, 2 * np.pi * l, epsabs=0.0, epsrel=1e-13, limit=500)
    assert float(arc_length(r1, r2, l, v)) == pytest.approx(exact, rel=1e-9)


@given(st.floats(0.5, 3.0), st.floats(1.0, 5.0), st.floats(-15.0, 15.0))
def test_length_of_a_cylindrical_helix(r, l, v):
    c = v / (2 * np.pi * l)
    assert float(arc_length(r, r, l, v)) == pytest.approx(2 * np.pi * l * np.hypot(r, c), 1e-12)


def test_length_is_continuous_through_equal_radii():
    r2 = 3.0 + np.array([-1e-7, -1e-10, 0.0, 1e-10, 1e-7])
    lengths = arc_length(3.0, r2, 2.0, 1.0)
    np.testing.assert_allclose(lengths, lengths[2], rtol=1e-7)


@given(helices(torsion=False))
def test_at_rest_the_strip_lies_flat(h):
    flat = Helix(h.inner_radius_mm, h.outer_radius_mm, h.coils, 0.0, h.rotation_rad, q=h.q)
    tnb = frames(flat, S)
    n, b = tnb[..., 1, :], tnb[..., 2, :]
    np.testing.assert_allclose(np.abs(n[..., 2]), 1.0, atol=1e-12)  # n = ±z
    radial = backbone(flat, S)
    radial[..., 2] = 0
    radial /= np.linalg.norm(radial, axis=-1, keepdims=True)
    # b lies in the plane, radial but for the spiral's pitch angle atan(m/ρ): it is the
    # curve's in-plane normal, and the spiral's tangent is not quite tangential
    assert np.all(np.abs(b[..., 2]) < 1e-12)
    m = (h.outer_radius_mm - h.inner_radius_mm)[:, None] / (2 * np.pi * h.coils[:, None])
    rho = np.linalg.norm(backbone(flat, S)[..., :2], axis=-1)
    np.testing.assert_allclose(
        np.abs(np.sum(b * radial, axis=-1)), rho / np.hypot(rho, m), atol=1e-12
    )


@given(helices())
def test_right_handed_shape_is_the_mirror_image_of_the_left(h):
    mirror = _mirrored(h)
    np.testing.assert_allclose(backbone(mirror, S), backbone(h, S) @ MIRROR, atol=1e-12)
    np.testing.assert_allclose(tangents(mirror, S), tangents(h, S) @ MIRROR, atol=1e-12)
    corners = cross_section(h, S, 0.8, 0.17) @ MIRROR
    mirror_corners = cross_section(mirror, S, 0.8, 0.17)
    # the same rectangle at every station, its corners in the other order
    for a, b in zip(
        np.sort(corners.round(9), axis=-2), np.sort(mirror_corners.round(9), axis=-2), strict=True
    ):
        np.testing.assert_allclose(a, b, atol=1e-8)


@given(helices(torsion=False))
@settings(max_examples=200)
def test_ik_of_forward_recovers_the_parameters(h):
    truth = h
    length = float(arc_length(h.inner_radius_mm, h.outer_radius_mm, h.coils, h.height_mm)[0])
    tip = backbone(truth, np.array([1.0]))[:, 0]
    rec = inverse_kinematics(
        tip,
        inner_radius_mm=float(h.inner_radius_mm[0]),
        outer_radius_mm=5.0,
        coils=3.0,
        q=h.q,
        rest_length_mm=length,
    )
    assert rec.feasible.all()
    np.testing.assert_allclose(rec.tip_residual_mm, 0.0, atol=1e-9)
    np.testing.assert_allclose(rec.arc_length_mm, length, rtol=1e-12)
    for name in ("outer_radius_mm", "coils", "height_mm"):
        np.testing.assert_allclose(
            getattr(rec.helix, name), getattr(truth, name), rtol=1e-9, atol=1e-9, err_msg=name
        )
    # ψ of a single frame is an angle: equal modulo 2π
    dpsi = np.angle(np.exp(1j * (rec.helix.rotation_rad - truth.rotation_rad)))
    np.testing.assert_allclose(dpsi, 0.0, atol=1e-9)


def test_rotation_is_unwrapped_over_time_and_zero_at_rest():
    a = Actuator(outer_diameter_mm=17.0, width_mm=1.0)
    psi = np.linspace(0.0, 3 * np.pi, 200)  # turns more than half a revolution
    shape = Helix(
        a.inner_radius_mm, a.outer_radius_mm, a.coils, np.linspace(0, -3, 200), psi, q=a.q
    )
    tip = backbone(shape, np.array([1.0]))[:, 0]
    rec = inverse_kinematics(
        tip,
        inner_radius_mm=a.inner_radius_mm,
        outer_radius_mm=a.outer_radius_mm,
        coils=a.coils,
        q=a.q,
        model="fixed-radii",
    )
    np.testing.assert_allclose(rec.helix.rotation_rad, psi, atol=1e-9)
    assert rec.helix.rotation_rad[0] == pytest.approx(0.0, abs=1e-12)


def test_fixed_radii_reports_the_radial_residual():
    a = Actuator(outer_diameter_mm=10.5, width_mm=0.8)
    tip = np.array([[a.outer_radius_mm + 0.3, 0.0, -1.0], [0.0, -(a.outer_radius_mm - 0.2), -2.0]])
    rec = inverse_kinematics(
        tip,
        inner_radius_mm=a.inner_radius_mm,
        outer_radius_mm=a.outer_radius_mm,
        coils=a.coils,
        q=a.q,
        model="fixed-radii",
    )
    np.testing.assert_allclose(rec.tip_residual_mm, [0.3, 0.2], atol=1e-12)
    np.testing.assert_allclose(rec.helix.height_mm, [-1.0, -2.0])
    np.testing.assert_allclose(rec.helix.coils, a.coils)


def test_unreachable_tip_gives_the_nearest_straight_strip_and_its_residual():
    a = Actuator(outer_diameter_mm=8.5, width_mm=0.6)
    far = a.rest_length_mm + 5.0
    tip = np.array([[a.outer_radius_mm, 0.0, 0.0], [a.inner_radius_mm, 0.0, -far]])
    rec = inverse_kinematics(
        tip,
        inner_radius_mm=a.inner_radius_mm,
        outer_radius_mm=a.outer_radius_mm,
        coils=a.coils,
        q=a.q,
    )
    assert rec.feasible.tolist() == [True, False]
    assert rec.tip_residual_mm[1] == pytest.approx(5.0, abs=1e-4)
    assert rec.arc_length_mm[1] == pytest.approx(a.rest_length_mm, rel=1e-6)
    assert np.all(np.isfinite(rec.helix.rotation_rad))


def test_ik_is_vectorised_over_many_frames():
    a = Actuator(outer_diameter_mm=17.0, width_mm=1.0)
    v = np.linspace(0.0, -8.0, 10_000)
    shape = Helix(a.inner_radius_mm, a.outer_radius_mm, a.coils, v, 0.0, q=a.q)
    tip = backbone(shape, np.array([1.0]))[:, 0]
    rec = inverse_kinematics(
        tip,
        inner_radius_mm=a.inner_radius_mm,
        outer_radius_mm=a.outer_radius_mm,
        coils=a.coils,
        q=a.q,
    )
    np.testing.assert_allclose(rec.arc_length_mm, a.rest_length_mm, rtol=1e-12)
    np.testing.assert_allclose(backbone(rec.helix, np.array([1.0]))[:, 0], tip, atol=1e-9)


def test_bad_inputs_are_refused_with_the_expected_shape():
    with pytest.raises(ValueError, match=r"tip_mm must have shape \(F, 3\), got \(4, 2\)"):
        inverse_kinematics(
            np.zeros((4, 2)), inner_radius_mm=1.5, outer_radius_mm=8.0, coils=3.0, q=-1
        )
    with pytest.raises(ValueError, match="model must be one of"):
        inverse_kinematics(
            np.zeros((1, 3)),
            inner_radius_mm=1.5,
            outer_radius_mm=8.0,
            coils=3.0,
            q=-1,
            model="stretchy",
        )
    with pytest.raises(ValueError, match="finite"):
        inverse_kinematics(
            np.full((1, 3), np.nan), inner_radius_mm=1.5, outer_radius_mm=8.0, coils=3.0, q=-1
        )
    with pytest.raises(ValueError, match="q must be"):
        Helix(1.5, 8.0, 3.0, q=0)


def test_torsion_matrices_are_rotations_about_their_axes():
    phi = np.linspace(-3, 3, 7)
    for axis, fixed in (("t", 0), ("b", 1), ("n", 2)):
        for q in (-1, 1):
            T = dh_torsion(phi, q, axis)
            R = T[..., :3, :3]
            np.testing.assert_allclose(
                R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
            )
            np.testing.assert_allclose(np.linalg.det(R), 1.0)
            np.testing.assert_allclose(R[..., fixed, fixed], 1.0)


@given(helices())
def test_cross_section_is_the_rectangle_turned_by_the_torsion(h):
    w, th = 0.8, 0.17
    corners = cross_section(h, S, w, th)
    centre = backbone(h, S)
    np.testing.assert_allclose(corners.mean(axis=2), centre, atol=1e-12)
    edges = np.linalg.norm(np.roll(corners, -1, axis=2) - corners, axis=-1)
    np.testing.assert_allclose(edges[..., 0], th, atol=1e-12)
    np.testing.assert_allclose(edges[..., 1], w, atol=1e-12)
    t = tangents(h, S)
    assert np.abs(np.einsum("fmcj,fmj->fmc", corners - centre[:, :, None], t)).max() < 1e-12
    # the width direction is b turned by q·kγ towards n (Eq. 14)
    tnb = frames(h, S)
    theta = h.q * h.torsion_factor[:, None] * 2 * np.pi * h.coils[:, None] * S
    across = (corners[:, :, 0] - corners[:, :, 3]) / w
    expected = np.cos(theta)[..., None] * tnb[..., 2, :] + np.sin(theta)[..., None] * tnb[..., 1, :]
    np.testing.assert_allclose(across, expected, atol=1e-12)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"outer_diameter_mm": 8.5, "width_mm": 1.0}, "overlaps itself at rest.*0.75 mm.*1 mm"),
        ({"outer_diameter_mm": 17.0, "width_mm": -1.0}, "width_mm must be positive"),
        ({"outer_diameter_mm": 17.0, "width_mm": 1.0, "coils": 0}, "coils must be positive"),
        (
            {"outer_diameter_mm": 17.0, "width_mm": 1.0, "thickness_mm": 0.0},
            "thickness_mm must be positive",
        ),
        ({"outer_diameter_mm": 3.0, "width_mm": 0.5}, "must be smaller than"),
        ({"outer_diameter_mm": 17.0, "width_mm": 1.0, "handedness": "up"}, "handedness"),
        ({"outer_diameter_mm": "17", "width_mm": 1.0}, "outer_diameter_mm must be a number"),
        ({"width_mm": 1.0}, "outer_diameter_mm is required"),
        ({"outer_diameter_mm": 17.0, "width_mm": 1.0, "colour": "red"}, "unknown.*colour"),
    ],
)
def test_impossible_actuators_are_refused(fields, message):
    with pytest.raises(GeometryError, match=message):
        Actuator.from_dict(fields)


def test_tip_at_rest_lies_on_plus_x():
    a = Actuator(outer_diameter_mm=17.0, width_mm=1.0)
    h = Helix(a.inner_radius_mm, a.outer_radius_mm, a.coils, q=a.q)
    np.testing.assert_allclose(
        backbone(h, np.array([0.0, 1.0]))[0], [[1.5, 0, 0], [8.0, 0, 0]], atol=1e-12
    )


@given(helices())
@settings(max_examples=30)
def test_cross_section_is_eq_17_r_times_tx_times_m(h):
    """The component form equals the paper's matrix product p = r·Tx(φ)·M(γ)."""
    w, th = 0.8, 0.17
    local = np.array([[0, w, th, 2], [0, w, -th, 2], [0, -w, -th, 2], [0, -w, th, 2]]) / 2
    gamma = 2 * np.pi * h.coils[:, None] * S
    tx = dh_torsion(h.torsion_factor[:, None] * gamma, h.q, "t")
    literal = np.einsum("cj,fmjk,fmkl->fmcl", local, tx, link_transforms(h, S))[..., :3]
    np.testing.assert_allclose(cross_section(h, S, w, th), literal, atol=1e-12)
