"""Refining a slightly wrong stereo calibration from the run itself (issue 10).

A checkerboard calibration a lab trusts is still off by tenths of a degree, tenths of a
millimetre and tenths of a per cent of focal length; through two cameras 2.5 diameters away
that is a tip off by a couple of per cent of the diameter and rays that miss each other by
ten pixels. The run itself says how to fix most of it: every frame's two tip pixels are one
3D point seen twice, and the rest geometry says where that point is before the voltage step.

:func:`refine_cameras` is a small bundle adjustment. Its unknowns are each camera's pose
(a Rodrigues increment, a translation increment) and, where the run determines it, its focal
length (fx and fy scaled together); every frame's 3D tip is triangulated inside the residual
with the cameras of the moment (variable projection), so the Jacobian is a dozen columns,
exact, from OpenCV's projection derivatives, all frames at once. Its residuals, each divided
by its σ so that they are alike:

- every frame's reprojection error in both views, px, through a robust loss (a frame the
  tracker got wrong does not pull the cameras);
- the tip at rest (the frames before the motion's onset), whose mean should triangulate to
  :func:`pipeline.rig.rest_tip_mm` — tight in x and y, loose in z, since a real strip sags
  under its own weight at rest, mostly in z;
- where clicked clamp pixels are given (docs/rig-and-metadata.md ``base_points_px``), the clamp,
seen in both
  views, at the origin;
- a weak prior holding each camera parameter near its given value. Reprojection cannot see
  the whole rig turned, shifted or scaled, and a narrow view of a small motion hardly tells
  a turn of one camera from a shift of it: in the directions of the parameters that the run
  and the rest geometry do not determine (information under ``TOL.refine_min_information``
  times the prior's), the prior is made firm, so that the trackers' small biases cannot move
  the cameras there. The rest tip alone leaves the rig's z and its turn about the tip to the
  given cameras; the clicked clamp fixes them.

It is solved by bounded least squares (``scipy.optimize.least_squares``, trust region
reflective, bounds on the changes), and applied only when it improves the fit meaningfully,
stays inside its bounds and explains the whole track; otherwise the cameras stay exactly as
given, and the report says why.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.actuator import Actuator
from pipeline.camera import Camera
from pipeline.fit import OnsetNotFoundError, detect_onset
from pipeline.lazy import lazy
from pipeline.rig import rest_tip_mm
from pipeline.tolerances import TOL
from pipeline.triangulate import triangulate

cv2 = lazy("cv2")
optimize = lazy("scipy.optimize")

VIEWS = ("side", "iso")
#: per camera: Rodrigues increment (3, rad), translation increment (3, mm), focal (1, relative)
POSE = 6
PER_CAMERA = POSE + 1


@dataclass(frozen=True)
class CameraChange:
    """How much the refinement moved one camera.

    Attributes
    ----------
    rotation_deg : float, degrees
        Angle of the rotation from the given R to the refined one.
    translation_mm : (3,) float, mm
        Change of t (world → camera translation).
    focal_percent : float, %
        Change of the focal length, 0 when it was held.
    focal_freed : bool
        Whether the run determined the focal length well enough to refine it.
    focal_sigma_percent : float, %
        1σ of the focal length as the run alone (with the pose priors) determines it.
    """

    rotation_deg: float
    translation_mm: np.ndarray
    focal_percent: float
    focal_freed: bool
    focal_sigma_percent: float

    def to_dict(self) -> dict[str, Any]:
        sigma = self.focal_sigma_percent
        return {
            "rotation_deg": self.rotation_deg,
            "translation_mm": [float(v) for v in self.translation_mm],
            "translation_norm_mm": float(np.linalg.norm(self.translation_mm)),
            "focal_percent": self.focal_percent,
            "focal_freed": self.focal_freed,
            "focal_sigma_percent": sigma if math.isfinite(sigma) else None,
        }


@dataclass(frozen=True, eq=False)
class Refinement:
    """What the refinement did, and the cameras to triangulate with.

    Attributes
    ----------
    applied : bool
        Whether ``cameras`` are the refined ones; when False they are the given ones, exactly.
    reason : str
        One sentence: why it was applied, or why not.
    rms_before_px, rms_after_px : float, px
        Reprojection RMS over the frames seen in both views, with the given and with the
        refined cameras (NaN when nothing was solved).
    changes : dict
        ``{view: CameraChange}`` of the solution, applied or not (empty when nothing was solved).
    determined : int
        How many directions of the cameras' parameters the run determines (information at
        least ``TOL.refine_min_information`` times the prior's).
    rest_frames, frames : int
        Frames taken as the rest, and frames used.
    cameras : dict
        ``{"side": Camera, "iso": Camera}`` to triangulate with.
    proposed : dict
        The solution's cameras, applied or not (the given ones when nothing was solved).
    """

    applied: bool
    reason: str
    rms_before_px: float
    rms_after_px: float
    changes: dict[str, CameraChange]
    determined: int
    rest_frames: int
    frames: int
    cameras: dict[str, Camera]
    proposed: dict[str, Camera]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON; the refined cameras only when applied; NaN as None."""

        def number(value: float) -> float | None:
            return value if math.isfinite(value) else None

        out = {
            "applied": self.applied,
            "reason": self.reason,
            "rms_before_px": number(self.rms_before_px),
            "rms_after_px": number(self.rms_after_px),
            "changes": {view: change.to_dict() for view, change in self.changes.items()},
            "determined_directions": self.determined,
            "rest_frames": self.rest_frames,
            "frames": self.frames,
        }
        if self.applied:
            out["cameras"] = {view: self.cameras[view].to_dict() for view in VIEWS}
            del out["cameras"]["side"]["offset_s"]  # the side camera is the reference clock
        return out


# -- the model ------------------------------------------------------------------------------


def _prior_sigma() -> np.ndarray:
    """σ of the parameter prior, per camera parameter (PER_CAMERA,)."""
    rotation = math.radians(TOL.refine_prior_rotation_deg)
    translation = TOL.refine_prior_translation_mm
    return np.array([rotation] * 3 + [translation] * 3 + [TOL.refine_prior_focal])


def _bounds() -> np.ndarray:
    rotation = math.radians(TOL.refine_max_rotation_deg)
    translation = TOL.refine_max_translation_mm
    return np.array([rotation] * 3 + [translation] * 3 + [TOL.refine_max_focal])


def _moved(camera: Camera, delta: np.ndarray) -> Camera:
    """``camera`` with the increments ``delta`` (PER_CAMERA,) applied."""
    R = cv2.Rodrigues(camera.rvec + delta[:3])[0]
    K = camera.K.copy()
    K[0, 0] *= 1 + delta[6]
    K[1, 1] *= 1 + delta[6]
    return dataclasses.replace(camera, K=K, R=R, t=camera.t + delta[3:6])


def _change(given: Camera, refined: Camera, freed: bool, sigma: float) -> CameraChange:
    turn = cv2.Rodrigues(refined.R @ given.R.T)[0].ravel()
    return CameraChange(
        rotation_deg=math.degrees(float(np.linalg.norm(turn))),
        translation_mm=refined.t - given.t,
        focal_percent=100 * float(refined.K[0, 0] / given.K[0, 0] - 1),
        focal_freed=freed,
        focal_sigma_percent=100 * sigma,
    )


def _robust(residual: np.ndarray, jacobian: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel residuals (in σ) through the robust loss, and their Jacobian.

    The loss is on the pixels alone, not on the priors (scipy's ``loss`` would flatten a
    prior pulled far too, and let the cameras run to their bounds around a tracker's bad
    stretch): each residual r becomes sign(r)·√ρ(r²), whose square is the loss, with
    ρ(z) = c²·ln(1 + z/c²) (Cauchy) or 2c²·(√(1 + z/c²) − 1) (soft L1), c =
    ``TOL.refine_loss_scale``; its derivative is ρ'(r²)·r/√ρ(r²).
    """
    c2 = TOL.refine_loss_scale**2
    z = residual**2 / c2
    if TOL.refine_loss == "cauchy":
        rho, slope = c2 * np.log1p(z), 1.0 / (1.0 + z)
    else:
        rho, slope = 2 * c2 * (np.sqrt(1.0 + z) - 1.0), 1.0 / np.sqrt(1.0 + z)
    root = np.sqrt(rho)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(root > 0, slope * np.abs(residual) / root, 1.0)
    return np.sign(residual) * root, jacobian * scale[:, :, None]


def _rest_sigma() -> np.ndarray:
    xy, z = TOL.refine_rest_sigma_xy_mm, TOL.refine_rest_sigma_z_mm
    return np.array([xy, xy, z])


def _projection(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (P, 2) of points (P, 3), and their Jacobians in the camera's increments
    (P, 2, PER_CAMERA) and in the points (P, 2, 3)."""
    px, J = cv2.projectPoints(points, camera.rvec, camera.t, camera.K, camera.dist)
    J = J.reshape(len(points), 2, -1)
    # the Rodrigues increment is added to the rotation vector, so OpenCV's rvec columns are
    # its own; the focal increment scales fx and fy by (1 + δ)
    focal = J[:, :, 6] * camera.K[0, 0] + J[:, :, 7] * camera.K[1, 1]
    d_camera = np.concatenate([J[:, :, 0:6], focal[:, :, None]], axis=2)
    return px.reshape(-1, 2), d_camera, J[:, :, 3:6] @ camera.R


@dataclass(frozen=True)
class _Problem:
    """The refinement's residuals as functions of the cameras' increments alone.

    Each evaluation triangulates every frame with the cameras it is given (the points are
    the cameras' function: variable projection), so the unknowns are a dozen numbers, and
    the Jacobian is exact: a point's own change is its least-squares response,
    dX = −(J_Xᵀ J_X)⁻¹ J_Xᵀ J_θ dθ, all frames at once.
    """

    cameras: tuple[Camera, Camera]
    observed: np.ndarray  # (M, 2, 2) px: frame, view, axis
    sigma_px: np.ndarray  # (M,) px
    rest: np.ndarray  # (R,) rows of the rest frames among the M
    rest_tip: np.ndarray  # (3,) mm
    clamp: int | None  # the row of the clamp's clicked pixels, held at the origin
    #: the parameter prior's square root, in units of the prior σ (2·PER_CAMERA, 2·PER_CAMERA)
    prior_root: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(2 * PER_CAMERA))

    def evaluate(
        self, deltas: np.ndarray, *, prior: bool = True, robust: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (K,) and their Jacobian (K, 2·PER_CAMERA) at the increments (2, PER_CAMERA)."""
        moved = [_moved(c, d) for c, d in zip(self.cameras, deltas, strict=True)]
        X = triangulate(moved[0], moved[1], self.observed[:, 0], self.observed[:, 1]).tip_mm
        m = len(X)
        good = np.all(np.isfinite(X), axis=1)
        X = np.where(good[:, None], X, 0.0)  # a point behind a camera says nothing here
        residual = np.zeros((m, 4))
        d_theta = np.zeros((m, 4, 2 * PER_CAMERA))
        d_point = np.zeros((m, 4, 3))
        for k, camera in enumerate(moved):
            px, d_camera, d_x = _projection(camera, X)
            residual[:, 2 * k : 2 * k + 2] = px - self.observed[:, k]
            d_theta[:, 2 * k : 2 * k + 2, k * PER_CAMERA : (k + 1) * PER_CAMERA] = d_camera
            d_point[:, 2 * k : 2 * k + 2] = d_x
        weight = np.where(good, 1.0 / self.sigma_px, 0.0)[:, None]
        residual *= weight
        d_theta *= weight[:, :, None]
        d_point *= weight[:, :, None]
        # each point's least-squares response to the cameras' change
        normal = np.einsum("mri,mrj->mij", d_point, d_point)
        dX = -np.linalg.solve(normal, np.einsum("mri,mrj->mij", d_point, d_theta))
        J = d_theta + d_point @ dX
        if robust:
            residual, J = _robust(residual, J)
        residuals, jacobian = [residual.ravel()], [J.reshape(-1, 2 * PER_CAMERA)]
        sigma = _rest_sigma()[:, None]
        residuals.append((X[self.rest].mean(axis=0) - self.rest_tip) / sigma[:, 0])
        jacobian.append(dX[self.rest].mean(axis=0) / sigma)
        if self.clamp is not None:
            residuals.append(X[self.clamp] / TOL.refine_clamp_sigma_mm)
            jacobian.append(dX[self.clamp] / TOL.refine_clamp_sigma_mm)
        if prior:
            scale = np.tile(_prior_sigma(), 2)
            residuals.append(self.prior_root @ (deltas.ravel() / scale))
            jacobian.append(self.prior_root / scale)
        return np.concatenate(residuals), np.concatenate(jacobian)


# -- the refinement -------------------------------------------------------------------------


def _not_solved(
    reason: str, cameras: Mapping[str, Camera], before: float, rest: int, frames: int
) -> Refinement:
    return Refinement(
        applied=False,
        reason=reason,
        rms_before_px=before,
        rms_after_px=math.nan,
        changes={},
        determined=0,
        rest_frames=rest,
        frames=frames,
        cameras={view: cameras[view] for view in VIEWS},
        proposed={view: cameras[view] for view in VIEWS},
    )


def refine_cameras(
    cameras: Mapping[str, Camera],
    t_s: Any,
    side_px: Any,
    iso_px: Any,
    actuator: Actuator,
    *,
    base_points_px: Mapping[str, Any] | None = None,
) -> Refinement:
    """Refine both cameras' poses (and focal lengths where determined) from the run itself.

    Parameters
    ----------
    cameras : mapping
        ``{"side": Camera, "iso": Camera}`` in the base frame, as given.
    t_s : (N,) float, s
        Frame times on the side clock, strictly increasing.
    side_px, iso_px : (N, 2) float, px
        The tip in each view at those times (iso already on the side clock), NaN where lost.
    actuator : Actuator
        Its rest geometry places the tip before the motion.
    base_points_px : mapping, optional
        the clicked (docs/rig-and-metadata.md) points, ``{"side": {"clamp": [u, v], ...}, "iso":
        {...}}``: the
        clamp centre, seen in both views, is held at the origin.

    Returns
    -------
    Refinement
        ``cameras`` are the given ones, exactly, unless ``applied``.
    """
    given = {view: cameras[view] for view in VIEWS}
    t = np.asarray(t_s, dtype=np.float64)
    side_px = np.asarray(side_px, dtype=np.float64)
    iso_px = np.asarray(iso_px, dtype=np.float64)
    if t.shape != (len(side_px),):
        raise ValueError(f"t_s must have shape ({len(side_px)},), got {t.shape}")
    tri = triangulate(given["side"], given["iso"], side_px, iso_px)
    before = tri.reprojection_rms_px
    both = np.flatnonzero(tri.valid)
    if len(both) < TOL.refine_min_frames:
        return _not_solved(
            f"{len(both)} frames seen in both views, fewer than the "
            f"{TOL.refine_min_frames} a refinement needs",
            given,
            before,
            0,
            len(both),
        )
    seen = np.all(np.isfinite(side_px), axis=1)
    try:
        onset = detect_onset(t[seen], side_px[seen], unit="px")
    except OnsetNotFoundError as error:
        return _not_solved(
            f"no rest to anchor the cameras to: {error}", given, before, 0, len(both)
        )
    # long runs: frames evenly spaced over the motion are as good as all of them
    rest_rows = both[t[both] < onset]
    moving = both[t[both] >= onset]
    budget = max(TOL.refine_max_frames - len(rest_rows), 1)
    if len(moving) > budget:
        moving = moving[np.linspace(0, len(moving) - 1, budget).round().astype(int)]
    used = np.concatenate([rest_rows, moving])
    if len(rest_rows) < TOL.refine_min_rest_frames:
        return _not_solved(
            f"{len(rest_rows)} frames at rest before the onset at {onset:.3g} s, fewer than "
            f"the {TOL.refine_min_rest_frames} the rest geometry needs",
            given,
            before,
            len(rest_rows),
            len(used),
        )

    problem = _problem(given, side_px[used], iso_px[used], len(rest_rows), actuator, base_points_px)
    directions = _directions(problem)
    problem = dataclasses.replace(problem, prior_root=directions.root)
    solution, refined = _solve(problem, directions.free, given)
    tri_after = triangulate(refined["side"], refined["iso"], side_px, iso_px)
    after = tri_after.reprojection_rms_px
    changes = {
        view: _change(
            given[view], refined[view], bool(directions.freed_focal[k]), directions.focal_sigma[k]
        )
        for k, view in enumerate(VIEWS)
    }
    applied, reason = _verdict(solution, directions, tri_after, before, problem.clamp is not None)
    return Refinement(
        applied=applied,
        reason=reason,
        rms_before_px=before,
        rms_after_px=after,
        changes=changes,
        determined=directions.determined,
        rest_frames=len(rest_rows),
        frames=len(used),
        cameras=refined if applied else given,
        proposed=refined,
    )


def _problem(
    given: Mapping[str, Camera],
    side_px: np.ndarray,
    iso_px: np.ndarray,
    rest: int,
    actuator: Actuator,
    base_points_px: Mapping[str, Any] | None,
) -> _Problem:
    """The residuals of the frames used (the ``rest`` first of them at rest), with the
    clicked clamp as one more observation when its rays meet in front of both cameras."""
    observed = np.stack([side_px, iso_px], axis=1)
    sigma_px = np.full(len(observed), TOL.refine_pixel_sigma_px)
    clamp = None
    if base_points_px is not None:
        clicked = np.array([base_points_px[view]["clamp"] for view in VIEWS], dtype=np.float64)
        if triangulate(given["side"], given["iso"], clicked[:1], clicked[1:]).valid[0]:
            # (rays that do not meet in front of both cameras say nothing)
            clamp = len(observed)
            observed = np.concatenate([observed, clicked[None]])
            sigma_px = np.append(sigma_px, TOL.refine_click_sigma_px)
    return _Problem(
        cameras=(given["side"], given["iso"]),
        observed=observed,
        sigma_px=sigma_px,
        rest=np.arange(rest),
        rest_tip=rest_tip_mm(actuator),
        clamp=clamp,
    )


@dataclass(frozen=True)
class _Directions:
    """What the run determines of the cameras' parameters."""

    free: np.ndarray  # (2·PER_CAMERA,) bool: the parameters solved for
    freed_focal: np.ndarray  # (2,) bool
    focal_sigma: np.ndarray  # (2,) relative
    determined: int  # directions with information over TOL.refine_min_information
    root: np.ndarray  # the prior's square root that holds the others


def _directions(problem: _Problem) -> _Directions:
    """The information the data and the rest geometry give on the cameras' parameters, in
    units of the prior's (whose own is the identity): which focal lengths are freed, and the
    prior that holds the directions the run does not determine."""
    n = 2 * PER_CAMERA
    zero = np.zeros((2, PER_CAMERA))
    J = problem.evaluate(zero, prior=False, robust=False)[1] * np.tile(_prior_sigma(), 2)
    information = J.T @ J
    # each focal length's, the poses marginalised with their prior
    with_pose_prior = information + np.diag(np.tile([1.0] * POSE + [0.0], 2))
    focal_sigma = np.full(2, math.inf)
    for k in range(2):
        f = k * PER_CAMERA + POSE
        others = [i for i in range(n) if i != f]
        h_ff = with_pose_prior[f, f] - with_pose_prior[f, others] @ np.linalg.solve(
            with_pose_prior[np.ix_(others, others)], with_pose_prior[others, f]
        )
        if h_ff > 0:
            focal_sigma[k] = TOL.refine_prior_focal / math.sqrt(h_ff)
    freed_focal = focal_sigma <= TOL.refine_focal_max_sigma
    free = np.ones(n, dtype=bool)
    free[POSE::PER_CAMERA] = freed_focal
    eigen, vectors = np.linalg.eigh(information[np.ix_(free, free)])
    held = eigen < TOL.refine_min_information
    # the directions the run does not determine (the whole rig turned or scaled, and what
    # a narrow view confuses with it) are held at the given cameras: there the data hold
    # only the trackers' small biases, which a weak prior would let move the tips
    root = np.zeros((n, n))
    sub = vectors * np.sqrt(np.where(held, TOL.refine_hold_weight, 1.0))
    root[np.ix_(free, free)] = sub.T
    root[~free, ~free] = 1.0
    return _Directions(free, freed_focal, focal_sigma, int(np.sum(~held)), root)


def _solve(
    problem: _Problem, free: np.ndarray, given: Mapping[str, Camera]
) -> tuple[Any, dict[str, Camera]]:
    """Bounded, robust least squares over the ``free`` parameters: the solution and the
    cameras it moves the given ones to."""
    n = 2 * PER_CAMERA

    def deltas_of(z: np.ndarray) -> np.ndarray:
        d = np.zeros(n)
        d[free] = z
        return d.reshape(2, PER_CAMERA)

    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def evaluate(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = z.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = problem.evaluate(deltas_of(z))
        return cache[key]

    bound = np.tile(_bounds(), 2)[free]
    solution = optimize.least_squares(
        lambda z: evaluate(z)[0],
        np.zeros(int(free.sum())),
        jac=lambda z: evaluate(z)[1][:, free],
        bounds=(-bound, bound),
        x_scale=np.tile(_prior_sigma(), 2)[free],
        method="trf",
        max_nfev=TOL.refine_max_evaluations,
    )
    deltas = deltas_of(solution.x)
    refined = {view: _moved(given[view], deltas[k]) for k, view in enumerate(VIEWS)}
    return solution, refined


def _verdict(
    solution: Any, directions: _Directions, tri_after: Any, before: float, clamped: bool
) -> tuple[bool, str]:
    """Whether the refined cameras are applied, and why (or why not), in one sentence."""
    after = tri_after.reprojection_rms_px
    # a calibration error moves every frame's rays; frames the refined cameras still do not
    # explain are frames the tracker got wrong (a same-coloured lead, a far blob), and a
    # refinement fitted around them must not make the track look good
    errors = tri_after.combined_error_px[tri_after.valid]
    outliers = float(np.mean(errors > TOL.refine_outlier_px)) if errors.size else 1.0
    bound = np.tile(_bounds(), 2)[directions.free]
    if directions.determined == 0:
        return False, "the motion determines none of the cameras' parameters"
    if not solution.success:
        return False, f"the solver did not converge: {solution.message}"
    if (np.abs(solution.x) >= (1 - 1e-3) * bound).any():
        return False, (
            "a camera parameter reached the refinement's bound: the calibration is off by "
            "more than a refinement may change"
        )
    if outliers > TOL.refine_max_outlier_fraction:
        return False, (
            f"{100 * outliers:.3g} % of the frames stay over {TOL.refine_outlier_px:g} px "
            "with the refined cameras: the track disagrees with itself, not with the "
            "calibration"
        )
    if not (
        before - after >= TOL.refine_min_gain_px and after <= (1 - TOL.refine_min_gain) * before
    ):
        return False, (
            f"it would take the reprojection RMS from {before:.3g} to {after:.3g} px, "
            "not a meaningful improvement"
        )
    reason = f"it takes the reprojection RMS from {before:.3g} to {after:.3g} px"
    if not clamped:
        # measured: 0.24-0.97 % of the diameter left without the clamp, 0.08-0.36 % with it
        reason += (
            "; without the clamp clicked in both views (base_points_px), the rig's height "
            "and its turn about the rest tip stay as the given cameras have them"
        )
    return True, reason
