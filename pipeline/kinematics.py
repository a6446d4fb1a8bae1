"""Backbone kinematics of the helix-forming actuator (paper Eq. 7–17, SPEC §3).

The backbone is a conical helix with ``l`` coils from radius ``r1`` (the clamp) to ``r2`` (the
tip), of height ``v``, turned rigidly by ``ψ`` about z. Positions along it are given by the
normalised station parameter ``s ∈ [0, 1]`` (γ = 2πl·s), shared by every frame so that shapes
of one run have the same topology. Every function is vectorised over a leading frame axis:
parameters are ``(F,)`` arrays, positions ``(F, M, 3)`` for ``M`` stations.

Frames are stored as rows ``(t, n, b)`` of a ``(…, 3, 3)`` array: tangent, cone normal and
binormal, a right-handed orthonormal triple (b = t × n).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

from pipeline.tolerances import TOL

TWO_PI = 2.0 * np.pi


def _as_frames(x: object, name: str) -> np.ndarray:
    a = np.atleast_1d(np.asarray(x, dtype=np.float64))
    if a.ndim != 1:
        raise ValueError(f"{name} must be a scalar or have shape (F,), got {a.shape}")
    return a


@dataclass(frozen=True)
class Helix:
    """Shape parameters of the backbone for ``F`` frames (SPEC §3), each an ``(F,)`` array.

    Scalars are accepted and broadcast against the other parameters.

    Parameters
    ----------
    inner_radius_mm : (F,) float, mm
        ``r1``, the backbone radius at the clamp.
    outer_radius_mm : (F,) float, mm
        ``r2``, the backbone radius at the tip.
    coils : (F,) float
        ``l``, the number of turns.
    height_mm : (F,) float, mm
        ``v``, signed height of the tip above the clamp.
    rotation_rad : (F,) float, rad
        ``ψ``, rigid rotation about z.
    torsion_factor : (F,) float
        ``k`` of φ = kγ (Eq. 14–16).
    q : int
        Handedness, −1 left (the paper's) or +1 right.
    """

    inner_radius_mm: np.ndarray
    outer_radius_mm: np.ndarray
    coils: np.ndarray
    height_mm: np.ndarray = 0.0  # type: ignore[assignment]
    rotation_rad: np.ndarray = 0.0  # type: ignore[assignment]
    torsion_factor: np.ndarray = 0.0  # type: ignore[assignment]
    q: int = -1

    def __post_init__(self) -> None:
        if self.q not in (-1, 1):
            raise ValueError(f"q must be -1 (left) or +1 (right), got {self.q!r}")
        names = [f.name for f in fields(self) if f.name != "q"]
        arrays = np.broadcast_arrays(*(_as_frames(getattr(self, n), n) for n in names))
        for name, value in zip(names, arrays, strict=True):
            value = np.array(value)  # own, writable-free copy of the broadcast view
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.coils <= 0):
            raise ValueError(f"coils must be positive, got min {self.coils.min():g}")

    @property
    def frames(self) -> int:
        return self.coils.shape[0]

    def __getitem__(self, index: int | slice | np.ndarray) -> Helix:
        """The same helix restricted to some frames."""
        take = np.arange(self.frames)[index]
        params = (getattr(self, f.name)[np.atleast_1d(take)] for f in fields(self)[:-1])
        return Helix(*params, q=self.q)


def stations(links: int) -> np.ndarray:
    """Normalised stations ``s_i = i/N``, i = 0…N, of an N-link chain.

    >>> stations(4)
    array([0.  , 0.25, 0.5 , 0.75, 1.  ])
    """
    if int(links) != links or links < 1:
        raise ValueError(f"links must be a positive whole number, got {links!r}")
    return np.linspace(0.0, 1.0, int(links) + 1)


def _station_grid(helix: Helix, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """γ, ρ and the rest-frame trigonometry on an ``(F, M)`` grid."""
    s = np.asarray(s, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"s must have shape (M,), got {s.shape}")
    r1 = helix.inner_radius_mm[:, None]
    gamma = TWO_PI * helix.coils[:, None] * s
    rho = r1 + s * (helix.outer_radius_mm[:, None] - r1)
    return gamma, rho, np.cos(gamma), np.sin(gamma)


def _rotate_z(v: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Rotate ``(F, M, 3)`` vectors by ψ ``(F,)`` about z."""
    c = np.cos(psi)[:, None]
    sn = np.sin(psi)[:, None]
    x, y = v[..., 0], v[..., 1]
    return np.stack((c * x - sn * y, sn * x + c * y, v[..., 2]), axis=-1)


def backbone(helix: Helix, s: np.ndarray) -> np.ndarray:
    """Backbone positions R(γ) of Eq. 7–10 at stations ``s``.

    R(γ) = Rz(ψ)·(ρ cos γ, q ρ sin γ, v γ/(2πl)), ρ = r1 + γ(r2 − r1)/(2πl).

    Parameters
    ----------
    helix : Helix
        ``F`` frames of shape parameters.
    s : (M,) float
        Normalised stations in [0, 1]; 0 is the clamp, 1 the tip.

    Returns
    -------
    positions : (F, M, 3) float, mm

    Examples
    --------
    >>> h = Helix(inner_radius_mm=1.5, outer_radius_mm=8.0, coils=3)
    >>> backbone(h, np.array([0.0, 1.0])).round(12)
    array([[[1.5, 0. , 0. ],
            [8. , 0. , 0. ]]])
    """
    _, rho, cos_g, sin_g = _station_grid(helix, s)
    z = helix.height_mm[:, None] * np.asarray(s)
    local = np.stack((rho * cos_g, helix.q * rho * sin_g, z), axis=-1)
    return _rotate_z(local, helix.rotation_rad)


def _derivative(helix: Helix, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R′(γ) (before ψ) and the grid trigonometry, ``(F, M, 3)``."""
    _, rho, cos_g, sin_g = _station_grid(helix, s)
    two_pi_l = TWO_PI * helix.coils[:, None]
    m = (helix.outer_radius_mm - helix.inner_radius_mm)[:, None] / two_pi_l
    c = helix.height_mm[:, None] / two_pi_l
    d = np.stack(
        (
            m * cos_g - rho * sin_g,
            helix.q * (m * sin_g + rho * cos_g),
            np.broadcast_to(c, rho.shape),
        ),
        axis=-1,
    )
    return d, np.stack((cos_g, sin_g), axis=-1)


def tangents(helix: Helix, s: np.ndarray) -> np.ndarray:
    """Unit tangent t = R′/|R′|, clamp → tip (Eq. 11 as corrected by SPEC §7.2).

    Returns
    -------
    t : (F, M, 3) float, unit
    """
    d, _ = _derivative(helix, s)
    t = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return _rotate_z(t, helix.rotation_rad)


def frames(helix: Helix, s: np.ndarray) -> np.ndarray:
    """Cone-adapted frames (t, n, b) of Eq. 11–13 at stations ``s``.

    n = normalise(t_r × t) with t_r = ((r2 − r1) cos γ, q(r2 − r1) sin γ, v) the cone's
    generator, so n is the cone's surface normal; b = t × n lies in the cone across the strip.
    Where t_r vanishes (r1 = r2 at rest: a flat circle) the radial direction, the flat cone's
    generator, stands in for it.

    Returns
    -------
    frames : (F, M, 3, 3) float
        Rows t, n, b; each a right-handed orthonormal triple.
    """
    d, trig = _derivative(helix, s)
    t = d / np.linalg.norm(d, axis=-1, keepdims=True)
    dr = (helix.outer_radius_mm - helix.inner_radius_mm)[:, None]
    cos_g, sin_g = trig[..., 0], trig[..., 1]
    height = np.broadcast_to(helix.height_mm[:, None], cos_g.shape)
    t_r = np.stack((dr * cos_g, helix.q * dr * sin_g, height), axis=-1)
    radial = np.stack((cos_g, helix.q * sin_g, np.zeros_like(cos_g)), axis=-1)
    cross = np.cross(t_r, t)
    norm = np.linalg.norm(cross, axis=-1, keepdims=True)
    degenerate = norm < TOL.degenerate_cross
    if np.any(degenerate):
        cross = np.where(degenerate, np.cross(radial, t), cross)
        norm = np.linalg.norm(cross, axis=-1, keepdims=True)
    n = cross / norm
    b = np.cross(t, n)
    tnb = np.stack((t, n, b), axis=-2)
    psi = helix.rotation_rad
    c, sn = np.cos(psi)[:, None, None], np.sin(psi)[:, None, None]
    x, y = tnb[..., 0], tnb[..., 1]
    return np.stack((c * x - sn * y, sn * x + c * y, tnb[..., 2]), axis=-1)


def arc_length(r1: object, r2: object, coils: object, height: object) -> np.ndarray:
    """Closed-form arc length of the conical-helix backbone, mm (SPEC §3).

    SPEC gives L = (F(r2) − F(r1))/m with F(ρ) = ½(ρ√(ρ²+B²) + B² asinh(ρ/B)),
    m = (r2 − r1)/(2πl), c = v/(2πl), B² = m² + c². Both differences are rewritten here without
    the division by m, so the same expression holds without cancellation as r2 → r1 (where it
    becomes 2πl√(r1² + c²)) and as l → 0 (where it becomes the chord √((r2 − r1)² + v²)):

        L = πl (r1 + r2) [ (r1² + r2² + B²)/(r1 S1 + r2 S2) + B² asinhc(D)/(r2 S1 + r1 S2) ]

    with S_i = √(r_i² + B²), D = (r2² − r1²)/(r2 S1 + r1 S2) and asinhc(D) = asinh(D)/D.

    Parameters
    ----------
    r1, r2 : float or (F,) float, mm
    coils : float or (F,) float
    height : float or (F,) float, mm

    Returns
    -------
    length : (F,) float, mm (shape of the broadcast inputs)

    Examples
    --------
    >>> float(arc_length(2.0, 2.0, 1.0, 0.0)) == 2 * np.pi * 2.0
    True
    >>> round(float(arc_length(1.5, 8.0, 1e-9, 3.0)), 9)  # no coils left: the chord
    7.158910532
    """
    r1, r2, coils, height = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (r1, r2, coils, height))
    )
    two_pi_l = TWO_PI * coils
    b2 = ((r2 - r1) / two_pi_l) ** 2 + (height / two_pi_l) ** 2
    s1 = np.sqrt(r1 * r1 + b2)
    s2 = np.sqrt(r2 * r2 + b2)
    cross = r2 * s1 + r1 * s2
    d = (r2 - r1) * (r2 + r1) / cross
    with np.errstate(invalid="ignore", divide="ignore"):
        asinhc = np.where(d == 0, 1.0, np.arcsinh(d) / d)
    return (
        np.pi
        * coils
        * (r1 + r2)
        * ((r1 * r1 + r2 * r2 + b2) / (r1 * s1 + r2 * s2) + b2 * asinhc / cross)
    )


def dh_torsion(phi: object, q: int, axis: Literal["t", "b", "n"] = "t") -> np.ndarray:
    """Denavit–Hartenberg torsion matrices of Eq. 14–16, for row vectors (p = r·T·M).

    ``axis`` ``t`` is Tx (Eq. 14, the lateral torsion of the strip), ``b`` is Ty (Eq. 15) and
    ``n`` is Tz (Eq. 16), in the local coordinates (t, b, n) of Eq. 17.

    Parameters
    ----------
    phi : (...) float, rad
        Torsion angle φ = kγ.
    q : int
        Handedness sign.

    Returns
    -------
    T : (..., 4, 4) float

    Examples
    --------
    >>> dh_torsion(np.pi / 2, q=1).round(12)
    array([[ 1.,  0.,  0.,  0.],
           [ 0.,  0.,  1.,  0.],
           [ 0., -1.,  0.,  0.],
           [ 0.,  0.,  0.,  1.]])
    """
    phi = np.asarray(phi, dtype=np.float64)
    c, s = np.cos(phi), q * np.sin(phi)
    i, j = {"t": (1, 2), "b": (0, 2), "n": (0, 1)}[axis]
    out = np.broadcast_to(np.eye(4), (*phi.shape, 4, 4)).copy()
    out[..., i, i] = c
    out[..., i, j] = s
    out[..., j, i] = -s
    out[..., j, j] = c
    return out


def link_transforms(helix: Helix, s: np.ndarray) -> np.ndarray:
    """M(γ) of Eq. 17: rows t, b, n and the position R, for row vectors.

    Returns
    -------
    M : (F, M, 4, 4) float
    """
    tnb = frames(helix, s)
    position = backbone(helix, s)
    out = np.zeros((*position.shape[:2], 4, 4))
    out[..., 0, :3] = tnb[..., 0, :]  # t
    out[..., 1, :3] = tnb[..., 2, :]  # b
    out[..., 2, :3] = tnb[..., 1, :]  # n
    out[..., 3, :3] = position
    out[..., 3, 3] = 1.0
    return out


def cross_section(helix: Helix, s: np.ndarray, width_mm: float, thickness_mm: float) -> np.ndarray:
    """Corners of the strip's rectangular cross-section at stations ``s`` (Eq. 17).

    The corners (0, ±w/2, ±h/2) in local (t, b, n) coordinates are turned by the lateral
    torsion Tx(φ), φ = kγ, and placed by M(γ): p = r·Tx(φ)·M(γ). They are ordered
    counter-clockwise about +t, so a prism swept through them winds outward.

    Returns
    -------
    corners : (F, M, 4, 3) float, mm
    """
    if not (width_mm > 0 and thickness_mm > 0):
        raise ValueError(f"width and thickness must be positive, got {width_mm}, {thickness_mm}")
    w, h = width_mm / 2, thickness_mm / 2
    # (b, n) = (+,+), (+,-), (-,-), (-,+): counter-clockwise about t = n x b
    local = np.array([[0, w, h, 1], [0, w, -h, 1], [0, -w, -h, 1], [0, -w, h, 1]], dtype=float)
    gamma = TWO_PI * helix.coils[:, None] * np.asarray(s, dtype=np.float64)
    twist = dh_torsion(helix.torsion_factor[:, None] * gamma, helix.q, "t")
    placed = np.einsum("cj,fmjk,fmkl->fmcl", local, twist, link_transforms(helix, s))
    return placed[..., :3]


def turning_rate(helix: Helix, samples_per_coil: int = 128) -> np.ndarray:
    """Largest rate at which the strip's cross-section turns along the backbone, rad per unit s.

    The larger of the tangent's turn and the cross-section's turn about the tangent (its
    binormal after torsion), measured between neighbouring samples of a fine grid. A mesh with
    ``ceil(rate/θ)`` segments turns at most θ from one station to the next.

    Returns
    -------
    rate : (F,) float, rad
    """
    n = int(np.ceil(samples_per_coil * float(helix.coils.max()))) + 1
    s = np.linspace(0.0, 1.0, max(n, 65))
    tnb = frames(helix, s)
    t = tnb[..., 0, :]
    gamma = TWO_PI * helix.coils[:, None] * s
    theta = helix.q * helix.torsion_factor[:, None] * gamma
    # the strip's width direction: b turned by the lateral torsion towards n
    across = np.cos(theta)[..., None] * tnb[..., 2, :] + np.sin(theta)[..., None] * tnb[..., 1, :]

    def angle(v: np.ndarray) -> np.ndarray:
        # clip to make sure rounding doesn't push the cosine past 1.0
        return np.arccos(np.clip(np.sum(v[:, 1:] * v[:, :-1], axis=-1), -1.0, 1.0))

    ds = s[1] - s[0]
    return np.maximum(angle(t), angle(across)).max(axis=1) / ds


# ------------------------------------------------------------------------------------------
# Inverse kinematics (SPEC §3)

Model = Literal["fixed-length", "fixed-radii"]
MODELS: tuple[Model, ...] = ("fixed-length", "fixed-radii")


@dataclass(frozen=True)
class Reconstruction:
    """Per-frame helix parameters recovered from tip positions; every field is ``(F,)``.

    ``tip_residual_mm`` is the distance from the measured tip to the model's tip; ``feasible``
    is False where no shape of the model reaches the tip and the nearest one was taken.
    """

    model: Model
    helix: Helix
    arc_length_mm: np.ndarray
    tip_residual_mm: np.ndarray
    feasible: np.ndarray

    def frame_records(self, t_s: np.ndarray) -> list[dict[str, float]]:
        """Per-frame parameters in the SPEC §6 ``reconstruction`` shape."""
        h = self.helix
        columns = {
            "t_s": np.asarray(t_s, dtype=np.float64),
            "height_mm": h.height_mm,
            "rotation_rad": h.rotation_rad,
            "outer_radius_mm": h.outer_radius_mm,
            "coils": h.coils,
            "torsion_factor": h.torsion_factor,
            "arc_length_mm": self.arc_length_mm,
            "tip_residual_mm": self.tip_residual_mm,
        }
        rows = np.column_stack(list(columns.values())).tolist()
        return [dict(zip(columns, row, strict=True)) for row in rows]


def _tip_angle_to_rotation(tip: np.ndarray, coils: np.ndarray, q: int) -> np.ndarray:
    """ψ = atan2(p_y, p_x) − q·2πl, wrapped to (−π, π] at the first frame, unwrapped after."""
    psi = np.arctan2(tip[:, 1], tip[:, 0]) - q * TWO_PI * coils
    psi = np.angle(np.exp(1j * psi))
    return np.unwrap(psi)


def coils_for_length(r1: float, r2: np.ndarray, height: np.ndarray, length: float) -> np.ndarray:
    """The coil count l′ with L(r1, r2, l′, v) = length, by vectorised bisection.

    ``r2`` and ``height`` are ``(F,)`` mm; a shape whose chord is not shorter than ``length``
    has no root and gets ``TOL.min_coils``.

    L grows monotonically with l, from the chord √((r2 − r1)² + v²) at l → 0; and since a turn
    of the backbone is no shorter than its horizontal projection, L ≥ πl(r1 + r2), which bounds
    the root from above.
    """
    r2 = np.asarray(r2, dtype=np.float64)
    lo = np.full_like(r2, TOL.min_coils)
    hi = np.maximum(length / (np.pi * (r1 + r2)), 2 * TOL.min_coils)
    for _ in range(TOL.coil_root_iterations):
        mid = 0.5 * (lo + hi)
        short = arc_length(r1, r2, mid, height) < length
        lo = np.where(short, mid, lo)
        hi = np.where(short, hi, mid)
        if np.all(hi - lo <= TOL.coil_root_rtol * hi):
            break
    return 0.5 * (lo + hi)


def inverse_kinematics(
    tip_mm: np.ndarray,
    *,
    inner_radius_mm: float,
    outer_radius_mm: float,
    coils: float,
    q: int,
    model: Model = "fixed-length",
    torsion_factor: float = 0.0,
    rest_length_mm: float | None = None,
) -> Reconstruction:
    """Recover the helix of every frame from its measured tip (SPEC §3, inverse kinematics).

    ``fixed-length`` (the inextensible strip): v = p_z, r2′ = √(p_x² + p_y²), l′ solves
    L(r1, r2′, l′, v) = L_rest, ψ = atan2(p_y, p_x) − q·2πl′. A tip farther from the clamp than
    the strip is long cannot be reached; its nearest feasible shape is the straight strip
    (l′ → 0) pointing at it, and the distance left is reported.

    ``fixed-radii`` (the paper's variables): r2 and l stay, v = p_z, ψ as above; the residual
    is |√(p_x² + p_y²) − r2|.

    Parameters
    ----------
    tip_mm : (F, 3) float, mm
        Measured tip in the base frame, in time order (ψ is unwrapped along it).
    inner_radius_mm, outer_radius_mm, coils : float
        The actuator at rest: r1, r2 and l.
    q : int
        Handedness, −1 left, +1 right.
    model : {"fixed-length", "fixed-radii"}
    torsion_factor : float
        k, carried into the returned helix.
    rest_length_mm : float, optional
        The strip's length; by default the rest spiral's.

    Returns
    -------
    Reconstruction
    """
    tip = np.asarray(tip_mm, dtype=np.float64)
    if tip.ndim != 2 or tip.shape[1] != 3:
        raise ValueError(f"tip_mm must have shape (F, 3), got {tip.shape}")
    if not np.all(np.isfinite(tip)):
        raise ValueError("tip_mm must be finite (a lost frame has no tip to reconstruct)")
    if model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    r1 = float(inner_radius_mm)
    length = (
        float(arc_length(r1, outer_radius_mm, coils, 0.0))
        if rest_length_mm is None
        else float(rest_length_mm)
    )
    height = tip[:, 2].copy()
    radius = np.hypot(tip[:, 0], tip[:, 1])
    feasible = np.ones(len(tip), dtype=bool)
    if model == "fixed-radii":
        r2 = np.full_like(height, outer_radius_mm)
        turns = np.full_like(height, coils)
        residual = np.abs(radius - outer_radius_mm)
    else:
        r2 = radius.copy()
        chord = np.hypot(r2 - r1, height)
        # at l -> 0 the length tends to the chord; no coil count reaches a tip beyond it
        feasible = chord < length
        if not np.all(feasible):
            scale = length / chord[~feasible]
            r2[~feasible] = r1 + (r2[~feasible] - r1) * scale
            height[~feasible] *= scale
        turns = coils_for_length(r1, r2, height, length)
        turns[~feasible] = TOL.min_coils
        residual = np.zeros_like(height)
    helix = Helix(
        inner_radius_mm=r1,
        outer_radius_mm=r2,
        coils=turns,
        height_mm=height,
        rotation_rad=_tip_angle_to_rotation(tip, turns, q),
        torsion_factor=torsion_factor,
        q=q,
    )
    if not np.all(feasible):
        model_tip = backbone(helix[~feasible], np.array([1.0]))[:, 0]
        residual[~feasible] = np.linalg.norm(model_tip - tip[~feasible], axis=-1)
    return Reconstruction(
        model=model,
        helix=helix,
        arc_length_mm=arc_length(r1, r2, turns, height),
        tip_residual_mm=residual,
        feasible=feasible,
    )
