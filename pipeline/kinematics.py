"""Backbone kinematics of the helix-forming actuator (paper Eq. 7–17, docs/model.md).

The backbone is a conical helix with ``l`` coils from radius ``r1`` (the clamp) to ``r2`` (the
tip), of height ``v``, turned rigidly by ``ψ`` about z. Positions along it are given by the
normalised station parameter ``s ∈ [0, 1]`` (γ = 2πl·s), shared by every frame so that shapes
of one run have the same topology. Every function is vectorised over a leading frame axis:
parameters are ``(F,)`` arrays, positions ``(F, M, 3)`` for ``M`` stations.

Frames are stored as rows ``(t, n, b)`` of a ``(…, 3, 3)`` array: tangent, cone normal and
binormal, a right-handed orthonormal triple (b = t × n).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

from pipeline.checks import as_points, as_vector
from pipeline.tolerances import TOL

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Helix:
    """Shape parameters of the backbone for ``F`` frames (docs/model.md), each an ``(F,)`` array.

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
        arrays = np.broadcast_arrays(*(as_vector(getattr(self, n), n, rows="F") for n in names))
        for name, value in zip(names, arrays, strict=True):
            value = np.array(value)  # own, writable-free copy of the broadcast view
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.coils <= 0):
            raise ValueError(f"coils must be positive, got min {self.coils.min():g}")

    @property
    def frames(self) -> int:
        return self.coils.shape[0]

    def _rows(self, part: slice) -> Helix:
        """The frames ``part``, as views, without validating again what already was valid."""
        rows = object.__new__(Helix)
        for f in fields(self):
            value = getattr(self, f.name)
            object.__setattr__(rows, f.name, value if f.name == "q" else value[part])
        return rows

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


Vec = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class _Chain:
    """Positions and frames at stations, as ``(M, F)`` component arrays (x, y, z).

    Worked out in the cylindrical basis of each station: with α = ψ + qγ the station's polar
    angle, Rz(ψ)·(ρ cos γ, qρ sin γ, ·) = ρ·e_r(α), and R′ = m·e_r + qρ·e_φ + c·z. In the
    orthonormal, right-handed basis (e_r, e_φ, z) the cone generator is t_r = (r2 − r1, 0, v),
    and t_r × R′ = qρ·(−v, 0, r2 − r1) (its e_φ part, v·m − (r2 − r1)·c, vanishes): the cone
    normal n is one vector per frame in that basis. Only t and b vary along the chain.
    """

    position: Vec
    t: Vec
    n: Vec
    b: Vec


def _polar_trig(start: np.ndarray, rate: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """cos α and sin α, α = start + rate·s, on the ``(M, F)`` grid.

    Stations are evenly spaced from 0 (``stations`` and the mesh's always are): then e^{iα}
    is a running product of one phasor per frame, a complex multiply per point in place of
    two transcendental calls, the largest cost of the chain. The product's rounding grows by
    one ulp a station (3e-13 over 3,000 stations), far below a nanometre.
    """
    if len(s) > 2 and s[0] == 0.0 and np.all(np.abs(np.diff(s) - s[1]) <= TOL.even_stations_atol):
        z = np.empty((len(s), len(start)), dtype=np.complex128)
        z[0] = np.exp(1j * start)
        z[1:] = np.exp(1j * rate * s[1])
        np.cumprod(z, axis=0, out=z)
        return np.ascontiguousarray(z.real), np.ascontiguousarray(z.imag)
    alpha = start + s[:, None] * rate
    return np.cos(alpha), np.sin(alpha)


def _chain(helix: Helix, s: np.ndarray) -> _Chain:
    # computed as (M, F), frames along the inner axis: broadcasting a per-frame parameter
    # over stations is then one long loop, not F loops of M
    s = s[:, None]
    q = helix.q
    r1 = helix.inner_radius_mm
    dr = helix.outer_radius_mm - r1
    height = helix.height_mm
    two_pi_l = TWO_PI * helix.coils
    cos_a, sin_a = _polar_trig(helix.rotation_rad, q * two_pi_l, s[:, 0])
    rho = r1 + s * dr
    m, c = dr / two_pi_l, height / two_pi_l

    x, y = rho * cos_a, rho * sin_a
    # n = normalise(t_r x t) = q(-v, 0, r2 - r1)/|.|, the same at every station
    generator = np.hypot(dr, height)
    flat = generator < TOL.degenerate_cross
    with np.errstate(invalid="ignore", divide="ignore"):
        n_r, n_z = -q * height / generator, q * dr / generator
    if np.any(flat):
        # a flat circle (r1 = r2, v = 0) has no cone; the plane's normal, the limit of the
        # radial generator's e_r x t there, stands in
        n_r, n_z = np.where(flat, 0.0, n_r), np.where(flat, float(q), n_z)

    # t = R'/|R'| = (m·e_r + qρ·e_phi + c·z)/|R'|, with ρ·e_r = (x, y) and ρ·e_phi = (-y, x)
    inv = 1.0 / np.sqrt(rho * rho + (m * m + c * c))
    t = ((m * cos_a - q * y) * inv, (m * sin_a + q * x) * inv, c * inv)
    # b = t x n = (qρ n_z·e_r + (c n_r - m n_z)·e_phi - qρ n_r·z)/|R'|
    across = c * n_r - m * n_z
    b = (
        (q * n_z * x - across * sin_a) * inv,
        (q * n_z * y + across * cos_a) * inv,
        (-q * n_r) * rho * inv,
    )
    n = (n_r * cos_a, n_r * sin_a, np.broadcast_to(n_z, cos_a.shape))
    return _Chain((x, y, s * height), t, n, b)


#: points (frames × stations) evaluated at a time, so that each temporary of the chain stays
#: in cache instead of being a fresh multi-megabyte allocation
CHUNK_POINTS = 8192


def _evaluate(
    helix: Helix, s: np.ndarray, vectors: Callable[[Helix, np.ndarray], tuple[Vec, ...]]
) -> np.ndarray:
    """``(F, M, V, 3)`` of the V vectors ``vectors(helix, s)`` gives as ``(M, F)`` components,
    computed a chunk of frames at a time; one vector gives ``(F, M, 3)``."""
    s = np.asarray(s, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"s must have shape (M,), got {s.shape}")
    step = max(1, CHUNK_POINTS // len(s))
    out = None
    for start in range(0, helix.frames, step):
        part = vectors(helix._rows(slice(start, start + step)), s)
        if out is None:
            out = np.empty((helix.frames, len(s), len(part), 3))
        for i, v in enumerate(part):
            for k in range(3):
                out[start : start + step, :, i, k] = v[k].T
    return out[:, :, 0, :] if out.shape[2] == 1 else out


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
    return _evaluate(helix, s, lambda h, s: (_chain(h, s).position,))


def tangents(helix: Helix, s: np.ndarray) -> np.ndarray:
    """Unit tangent t = R′/|R′|, clamp → tip (Eq. 11 as corrected in docs/model.md).

    Returns
    -------
    t : (F, M, 3) float, unit
    """
    return _evaluate(helix, s, lambda h, s: (_chain(h, s).t,))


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

    def tnb(h: Helix, s: np.ndarray) -> tuple[Vec, ...]:
        chain = _chain(h, s)
        return chain.t, chain.n, chain.b

    return _evaluate(helix, s, tnb)


def link_poses(helix: Helix, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and frames of the chain's links together, in one pass over the stations.

    Returns
    -------
    positions : (F, M, 3) float, mm
        As ``backbone``.
    frames : (F, M, 3, 3) float
        As ``frames``: rows t, n, b.
    """

    def poses(h: Helix, s: np.ndarray) -> tuple[Vec, ...]:
        chain = _chain(h, s)
        return chain.position, chain.t, chain.n, chain.b

    out = _evaluate(helix, s, poses)
    return out[:, :, 0, :], out[:, :, 1:, :]


def arc_length(r1: object, r2: object, coils: object, height: object) -> np.ndarray:
    """Closed-form arc length of the conical-helix backbone, mm (docs/model.md).

    docs/model.md gives L = (F(r2) − F(r1))/m with F(ρ) = ½(ρ√(ρ²+B²) + B² asinh(ρ/B)),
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
    return _length_and_slope(r1, r2, coils, height)[0]


def _length_and_slope(
    r1: object, r2: object, coils: object, height: object
) -> tuple[np.ndarray, np.ndarray]:
    """L and dL/dl, from one set of the closed form's terms.

    With A = (2πl)² and K = (r2 − r1)² + v², L = ∫₀¹ √(Aρ² + K) ds, so
    dL/dl = (L − K·J)/l where J = ∫₀¹ ds/√(Aρ² + K) = asinhc(D)(r1 + r2)/(2πl (r2 S1 + r1 S2)).
    """
    r1, r2, coils, height = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (r1, r2, coils, height))
    )
    two_pi_l = TWO_PI * coils
    k = (r2 - r1) ** 2 + height**2
    b2 = k / two_pi_l**2
    s1 = np.sqrt(r1 * r1 + b2)
    s2 = np.sqrt(r2 * r2 + b2)
    cross = r2 * s1 + r1 * s2
    d = (r2 - r1) * (r2 + r1) / cross
    with np.errstate(invalid="ignore", divide="ignore"):
        asinhc = np.where(d == 0, 1.0, np.arcsinh(d) / d)
    length = (
        np.pi
        * coils
        * (r1 + r2)
        * ((r1 * r1 + r2 * r2 + b2) / (r1 * s1 + r2 * s2) + b2 * asinhc / cross)
    )
    j = asinhc * (r1 + r2) / (two_pi_l * cross)
    return length, (length - k * j) / coils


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
    torsion Tx(φ), φ = kγ, and placed by M(γ): p = r·Tx(φ)·M(γ). Written out, Tx turns the
    width direction from b towards n by qφ, which is what is computed here, by components
    (``link_transforms`` and ``dh_torsion`` give the matrices themselves). The corners are
    ordered counter-clockwise about +t, so a prism swept through them winds outward.

    Returns
    -------
    corners : (F, M, 4, 3) float, mm
    """
    if not (width_mm > 0 and thickness_mm > 0):
        raise ValueError(f"width and thickness must be positive, got {width_mm}, {thickness_mm}")
    w, h = width_mm / 2, thickness_mm / 2

    def corners(helix: Helix, s: np.ndarray) -> tuple[Vec, ...]:
        chain = _chain(helix, s)
        position, n, b = chain.position, chain.n, chain.b
        if np.any(helix.torsion_factor != 0):
            theta = s[:, None] * (helix.q * helix.torsion_factor * TWO_PI * helix.coils)
            cos_t, sin_t = np.cos(theta), np.sin(theta)
            across = tuple(cos_t * bk + sin_t * nk for bk, nk in zip(b, n, strict=True))
            through = tuple(cos_t * nk - sin_t * bk for bk, nk in zip(b, n, strict=True))
        else:
            across, through = b, n
        # (b, n) = (+,+), (+,-), (-,-), (-,+): counter-clockwise about t = n x b
        return tuple(
            tuple(p + dw * a + dh * c for p, a, c in zip(position, across, through, strict=True))
            for dw, dh in ((w, h), (w, -h), (-w, -h), (-w, h))
        )

    return _evaluate(helix, s, corners)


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
# Inverse kinematics (docs/model.md)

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
        """Per-frame parameters in the docs/rest.md ``reconstruction`` shape."""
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
    """The coil count l′ with L(r1, r2, l′, v) = length, by vectorised Newton iteration.

    ``r2`` and ``height`` are ``(F,)`` mm; a shape whose chord is not shorter than ``length``
    has no root and gets ``TOL.min_coils``.

    L(l) = ∫₀¹ √((2πlρ)² + K) ds is increasing and convex in l (the norm of an affine function
    of l), from the chord √K at l → 0. Newton's tangent lies under a convex function, so after
    the first step every iterate is at or above the root and falls monotonically onto it.
    The start takes the mean radius: L ≈ √((πl(r1 + r2))² + K).
    """
    r2 = np.asarray(r2, dtype=np.float64)
    height = np.asarray(height, dtype=np.float64)
    chord2 = (r2 - r1) ** 2 + height**2
    coils = np.sqrt(np.maximum(length**2 - chord2, 0.0)) / (np.pi * (r1 + r2))
    coils = np.maximum(coils, TOL.min_coils)
    for _ in range(TOL.coil_root_iterations):
        value, slope = _length_and_slope(r1, r2, coils, height)
        step = (value - length) / slope
        coils = np.maximum(coils - step, TOL.min_coils)
        # a shape already at its fewest coils and still too long has no root to approach
        stuck = (coils == TOL.min_coils) & (value >= length)
        if np.all((np.abs(step) <= TOL.coil_root_rtol * coils) | stuck):
            break
    return coils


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
    """Recover the helix of every frame from its measured tip (docs/model.md, inverse kinematics).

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
    tip = as_points(tip_mm, 3, "tip_mm", rows="F", finite=False)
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
