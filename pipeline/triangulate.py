"""From two pixel tracks to the 3D tip (docs/rig-and-metadata.md; the track in docs/rest.md).

The iso track is put on the side camera's clock (:func:`align_to_reference`), by the metadata's
``offset_s`` or, when it is not given, by the motion onset seen in each view
(:func:`estimate_offset`). Then each frame's two pixels are triangulated (:func:`triangulate`):
a linear DLT on undistorted coordinates, refined by Gauss–Newton on the reprojection error in
pixels, distortion included. Where only the side view is usable, :func:`side_only` gives the
paper's reading: x and z where the side camera's ray meets the bending plane. :func:`assess`
applies the quality gates of the ``quality`` object.

Pixel tracks are ``(N, 2)`` arrays with NaN rows for frames where the tip was lost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.camera import Camera
from pipeline.fit import OnsetNotFoundError, detect_onset
from pipeline.lazy import lazy
from pipeline.tolerances import TOL

cv2 = lazy("cv2")


def _times(t: Any, name: str) -> np.ndarray:
    a = np.asarray(t, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must have shape (N,), got {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"{name} must be finite: {name}[{bad[0]}]={a[bad[0]]}")
    back = np.flatnonzero(np.diff(a) <= 0)
    if back.size:
        i = back[0] + 1
        raise ValueError(
            f"{name} must be strictly increasing: {name}[{i}]={a[i]} <= {name}[{i - 1}]={a[i - 1]}"
        )
    return a


def _pixels(px: Any, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(px, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or (n is not None and len(a) != n):
        expected = "(N, 2)" if n is None else f"({n}, 2)"
        raise ValueError(f"{name} must have shape {expected}, got {a.shape}")
    if np.any(np.isinf(a)):
        raise ValueError(f"{name} must be finite or NaN (a lost frame), not infinite")
    return a


# -- sync ---------------------------------------------------------------------------------


def align_to_reference(t_ref_s: Any, t_other_s: Any, other_px: Any, offset_s: float) -> np.ndarray:
    """Resample the iso track onto the side camera's frame times.

    Iso frame k happened at ``t_other_s[k] + offset_s`` on the side clock (the metadata's
    ``offset_s``: when the iso video's first frame happened on the side video's clock, for
    iso times that start at 0). Each side time gets the iso pixels linearly interpolated
    between the two iso frames around it.

    Parameters
    ----------
    t_ref_s : (K,) float, s
        Side frame times, strictly increasing.
    t_other_s : (M,) float, s
        Iso frame times on the iso clock, strictly increasing.
    other_px : (M, 2) float, px
        The iso track, NaN rows where the tip was lost.
    offset_s : float, s

    Returns
    -------
    (K, 2) float, px
        NaN where the side time is outside the iso track or either iso frame around it was
        lost (a side time that falls exactly on an iso frame needs only that frame).

    Examples
    --------
    >>> iso = np.array([[0.0, 0.0], [10.0, 20.0], [np.nan, np.nan], [30.0, 60.0]])
    >>> align_to_reference([0.05, 0.1, 0.15, 0.25], [0.0, 0.1, 0.2, 0.3], iso, 0.05)
    array([[ 0.,  0.],
           [ 5., 10.],
           [10., 20.],
           [nan, nan]])
    """
    t_ref = _times(t_ref_s, "t_ref_s")
    t_other = _times(t_other_s, "t_other_s")
    px = _pixels(other_px, "other_px", len(t_other))
    offset = float(offset_s)
    if not math.isfinite(offset):
        raise ValueError(f"offset_s must be finite, got {offset_s}")
    out = np.full((len(t_ref), 2), np.nan)
    if len(t_other) == 0:
        return out
    shifted = t_other + offset
    if len(t_other) == 1:
        out[t_ref == shifted[0]] = px[0]
        return out
    j = np.clip(np.searchsorted(shifted, t_ref, side="right") - 1, 0, len(shifted) - 2)
    w = ((t_ref - shifted[j]) / (shifted[j + 1] - shifted[j]))[:, None]
    before, after = px[j], px[j + 1]
    blended = np.where(w == 0, before, np.where(w == 1, after, (1 - w) * before + w * after))
    inside = (t_ref >= shifted[0]) & (t_ref <= shifted[-1])
    out[inside] = blended[inside]
    return out


@dataclass(frozen=True)
class OffsetEstimate:
    """The iso camera's offset as the motion onsets give it.

    Attributes
    ----------
    offset_s : float, s
        When the iso video's first frame happened on the side clock: side_onset − iso_onset.
    side_onset_s : float, s
        The motion onset in the side view, on the side clock.
    iso_onset_s : float, s
        The motion onset in the iso view, on the iso clock.
    """

    offset_s: float
    side_onset_s: float
    iso_onset_s: float


def _onset(t_s: Any, px: Any, view: str) -> float:
    t = _times(t_s, f"t_{view}_s")
    p = _pixels(px, f"{view}_px", len(t))
    seen = np.all(np.isfinite(p), axis=1)
    try:
        return detect_onset(t[seen], p[seen], unit="px")
    except OnsetNotFoundError as error:
        raise OnsetNotFoundError(
            f"no motion onset in the {view} view ({int(seen.sum())} of {len(t)} frames "
            f"tracked): {error}"
        ) from None


def estimate_offset(t_side_s: Any, side_px: Any, t_iso_s: Any, iso_px: Any) -> OffsetEstimate:
    """Estimate the iso camera's ``offset_s`` from the motion onset seen in each view.

    Both views see the same voltage step, so the time the tip leaves its rest in each view
    puts the two clocks side by side. Each onset is :func:`pipeline.fit.detect_onset` on the
    pixel track (its lost frames left out): rest and noise from the first samples, a
    noise-scaled threshold that must hold for a few samples, then a hinge fit that places the
    onset between frames.

    Parameters
    ----------
    t_side_s : (N,) float, s
        Side frame times, strictly increasing.
    side_px : (N, 2) float, px
        The side track, NaN rows where lost.
    t_iso_s : (M,) float, s
        Iso frame times on the iso clock.
    iso_px : (M, 2) float, px
        The iso track, NaN rows where lost.

    Returns
    -------
    OffsetEstimate

    Raises
    ------
    pipeline.fit.OnsetNotFoundError
        (a ``ValueError``) naming the view whose tip never leaves its rest, or with too few
        tracked frames.
    ValueError
        On malformed input.
    """
    side = _onset(t_side_s, side_px, "side")
    iso = _onset(t_iso_s, iso_px, "iso")
    return OffsetEstimate(offset_s=side - iso, side_onset_s=side, iso_onset_s=iso)


# -- triangulation --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Triangulation:
    """Per-frame 3D tips of two views.

    Attributes
    ----------
    tip_mm : (N, 3) float, mm
        Base frame; NaN where a view was missing or the point came out behind a camera.
    reprojection_error_px : (N, 2) float, px
        Distance between each view's pixel and the tip's reprojection: (side, iso).
    combined_error_px : (N,) float, px
        The RMS of the two: √((e_side² + e_iso²)/2), docs/rest.md's per-frame
        ``reprojection_error_px``.
    missing : (N,) bool
        A view had no pixel (the tip was lost in it).
    behind_camera : (N,) bool
        Both pixels were there, but the rays meet behind a camera, or not at all (parallel):
        a mismatched pair or a wrong calibration.
    """

    tip_mm: np.ndarray
    reprojection_error_px: np.ndarray
    combined_error_px: np.ndarray
    missing: np.ndarray
    behind_camera: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: frames with a tip."""
        return ~(self.missing | self.behind_camera)

    @property
    def reprojection_rms_px(self) -> float:
        """RMS reprojection error over the valid frames and both views, px; NaN if none."""
        errors = self.combined_error_px[self.valid]
        return float(np.sqrt(np.mean(errors**2))) if errors.size else math.nan


def _project(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of points (N, 3) and their Jacobian (N, 2, 3) in the points.

    OpenCV's Jacobian is in the pose; in the translation t it is d(px)/d(R·X + t), so the
    Jacobian in X is that times R.
    """
    pixels, jacobian = cv2.projectPoints(points, camera.rvec, camera.t, camera.K, camera.dist)
    d_dt = jacobian[:, 3:6].reshape(-1, 2, 3)
    return pixels.reshape(-1, 2), d_dt @ camera.R


def _dlt(side: Camera, iso: Camera, side_xy: np.ndarray, iso_xy: np.ndarray) -> np.ndarray:
    """Homogeneous DLT solutions (N, 4) from normalised coordinates (N, 2) of each view."""
    rows = []
    for camera, xy in ((side, side_xy), (iso, iso_xy)):
        P = camera.projection_matrix()
        rows.append(xy[:, 0, None] * P[2] - P[0])
        rows.append(xy[:, 1, None] * P[2] - P[1])
    A = np.stack(rows, axis=1)
    # A's last column holds translations (tens of mm), the others rotations (order 1): scaled
    # alike, the SVD weighs the four unknowns alike
    scale = float(np.mean([np.linalg.norm(side.t), np.linalg.norm(iso.t)])) or 1.0
    A[:, :, 3] /= scale
    h = np.linalg.svd(A)[2][:, -1]
    h[:, 3] /= scale
    return h


def triangulate(side: Camera, iso: Camera, side_px: Any, iso_px: Any) -> Triangulation:
    """Triangulate the tip in every frame seen by both cameras.

    A linear DLT on the undistorted (normalised) coordinates of both views, then
    ``TOL.triangulation_iterations`` Gauss–Newton steps (fewer once every step is below
    ``TOL.triangulation_step_mm``) on the reprojection error in pixels through the full
    camera models, distortion included: the maximum-likelihood point for Gaussian pixel
    noise. All frames at once; no loop over frames.

    Parameters
    ----------
    side, iso : Camera
        In the base frame.
    side_px, iso_px : (N, 2) float, px
        Tip pixels of the same N instants (iso already on the side clock:
        :func:`align_to_reference`), NaN rows where lost.

    Returns
    -------
    Triangulation
        NaN tips (and errors) where a view is missing (``missing``) or where the rays meet
        behind either camera or are parallel (``behind_camera``).
    """
    s_px = _pixels(side_px, "side_px")
    i_px = _pixels(iso_px, "iso_px", len(s_px))
    n = len(s_px)
    missing = ~(np.all(np.isfinite(s_px), axis=1) & np.all(np.isfinite(i_px), axis=1))
    tip = np.full((n, 3), np.nan)
    errors = np.full((n, 2), np.nan)
    behind = np.zeros(n, dtype=bool)
    seen = np.flatnonzero(~missing)
    if seen.size:
        observed = np.concatenate([s_px[seen], i_px[seen]], axis=1)
        h = _dlt(side, iso, side.undistort(s_px[seen]), iso.undistort(i_px[seen]))
        at_infinity = np.abs(h[:, 3]) <= TOL.triangulation_min_weight * np.linalg.norm(h, axis=1)
        X = h[:, :3] / np.where(at_infinity, 1.0, h[:, 3])[:, None]
        for _ in range(TOL.triangulation_iterations):
            (ps, js), (pi, ji) = _project(side, X), _project(iso, X)
            r = np.concatenate([ps, pi], axis=1) - observed
            J = np.concatenate([js, ji], axis=1)
            # a point in a camera's focal plane has no finite projection: it stays put
            # (and is refused below)
            finite = np.all(np.isfinite(J), axis=(1, 2)) & np.all(np.isfinite(r), axis=1)
            step = np.zeros_like(X)
            step[finite] = -(np.linalg.pinv(J[finite]) @ r[finite, :, None])[:, :, 0]
            X = X + step
            if np.abs(step).max() < TOL.triangulation_step_mm:
                break
        depth_ok = (side.to_camera(X)[:, 2] > 0) & (iso.to_camera(X)[:, 2] > 0)
        good = depth_ok & ~at_infinity & np.all(np.isfinite(X), axis=1)
        behind[seen] = ~good
        ps, pi = _project(side, X)[0], _project(iso, X)[0]
        e = np.stack(
            [np.linalg.norm(ps - s_px[seen], axis=1), np.linalg.norm(pi - i_px[seen], axis=1)],
            axis=1,
        )
        tip[seen[good]] = X[good]
        errors[seen[good]] = e[good]
    combined = np.sqrt(np.mean(errors**2, axis=1))
    for a in (tip, errors, combined, missing, behind):
        a.setflags(write=False)
    return Triangulation(
        tip_mm=tip,
        reprojection_error_px=errors,
        combined_error_px=combined,
        missing=missing,
        behind_camera=behind,
    )


def side_only(side: Camera, side_px: Any, plane_y_mm: float = 0.0) -> np.ndarray:
    """The paper's one-camera reading: x and z of the tip from the side view alone.

    The side camera is perpendicular to the bending plane y = ``plane_y_mm``; each pixel's ray
    is met with that plane, which gives x and z. The tip's y is not measured (it is only
    assumed to lie on the plane), so it is returned as NaN: a frame read this way is flagged
    by its y.

    Parameters
    ----------
    side : Camera
    side_px : (N, 2) float, px
        NaN rows where lost.
    plane_y_mm : float, mm

    Returns
    -------
    (N, 3) float, mm
        ``[x, NaN, z]``; all NaN where lost, where the ray runs parallel to the plane or meets
        it behind the camera.
    """
    px = _pixels(side_px, "side_px")
    plane = float(plane_y_mm)
    if not math.isfinite(plane):
        raise ValueError(f"plane_y_mm must be finite, got {plane_y_mm}")
    xy = side.undistort(px)
    rays = np.column_stack([xy, np.ones(len(xy))]) @ side.R
    centre = side.centre_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (plane - centre[1]) / rays[:, 1]
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    out = centre + depth[:, None] * rays
    out[:, 1] = np.nan
    return out


# -- quality gates --------------------------------------------------------------------------


@dataclass(frozen=True)
class Gate:
    """One quality gate's verdict: its measured value against its threshold.

    Attributes
    ----------
    name : str
        ``reprojection_rms_px``, ``lost_fraction``, ``rest_tip_side_px``, ``rest_tip_iso_px``.
    value, threshold : float
        In the gate's unit (px, or a fraction); the gate passes when value ≤ threshold.
        A value of NaN (nothing to measure) fails.
    reason : str
        One sentence saying why it failed; empty when it passed.
    """

    name: str
    value: float
    threshold: float
    reason: str = ""

    @property
    def passed(self) -> bool:
        return not self.reason

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "value": self.value if math.isfinite(self.value) else None,
            "threshold": self.threshold,
            "passed": self.passed,
        }


@dataclass(frozen=True)
class Quality:
    """The ``quality`` object (docs/rest.md) of a track.

    Attributes
    ----------
    reprojection_rms_px : float, px
        NaN when no frame was triangulated.
    lost_fraction : float
        Fraction of frames lost, 0–1.
    passed : bool
    reasons : list of str
        Why it did not pass, one sentence per gate failed; empty when it passed.
    gates : tuple of Gate
        Every gate applied, passed or not.
    """

    reprojection_rms_px: float
    lost_fraction: float
    passed: bool
    reasons: list[str]
    gates: tuple[Gate, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form; NaN is written as ``None``."""
        rms = self.reprojection_rms_px
        return {
            "reprojection_rms_px": rms if math.isfinite(rms) else None,
            "lost_fraction": self.lost_fraction,
            "passed": self.passed,
            "reasons": list(self.reasons),
            "gates": [gate.to_dict() for gate in self.gates],
        }


def assess(
    triangulation: Triangulation,
    lost_fraction: float,
    rms_threshold_px: float = TOL.quality_max_rms_px,
    max_lost_fraction: float = TOL.quality_max_lost_fraction,
    *,
    rms_basis: str = "",
    more: Sequence[Gate] = (),
) -> Quality:
    """Apply the quality gates to a triangulated track.

    Parameters
    ----------
    triangulation : Triangulation
    lost_fraction : float
        Fraction of frames lost in tracking, 0–1.
    rms_threshold_px : float, px
        The largest reprojection RMS that passes (:func:`rms_threshold_px` gives it from the
        image scale).
    max_lost_fraction : float
        The largest fraction of lost frames that passes.
    rms_basis : str
        What ``rms_threshold_px`` stands for, for the reason (e.g. ``"0.08 of the strip's
        25.6 px width, marker tracking"``).
    more : sequence of Gate
        Gates measured elsewhere (the rig's sanity check: :func:`pipeline.rig.rest_gates`).

    Returns
    -------
    Quality

    Examples
    --------
    >>> nothing = triangulate(*[Camera(np.diag([900.0, 900, 1]), np.zeros(5), np.eye(3),
    ...     [x, 0, 150], (640, 480)) for x in (0, 50)], np.full((7, 2), np.nan),
    ...     np.full((7, 2), np.nan))
    >>> assess(nothing, 1.0).reasons
    ['no frame was triangulated', '100 % of frames lost, more than 5 %']
    """
    lost = float(lost_fraction)
    if not 0.0 <= lost <= 1.0:
        raise ValueError(f"lost_fraction must be in [0, 1], got {lost_fraction}")
    rms = triangulation.reprojection_rms_px
    basis = f" ({rms_basis})" if rms_basis else ""
    if math.isnan(rms):
        rms_reason = "no frame was triangulated"
    elif rms > rms_threshold_px:
        rms_reason = f"reprojection RMS {rms:.3g} px is over {rms_threshold_px:.3g} px{basis}"
    else:
        rms_reason = ""
    lost_reason = (
        f"{100 * lost:.3g} % of frames lost, more than {100 * max_lost_fraction:.3g} %"
        if lost > max_lost_fraction
        else ""
    )
    gates = (
        Gate("reprojection_rms_px", rms, float(rms_threshold_px), rms_reason),
        Gate("lost_fraction", lost, float(max_lost_fraction), lost_reason),
        *more,
    )
    reasons = [gate.reason for gate in gates if gate.reason]
    return Quality(
        reprojection_rms_px=rms,
        lost_fraction=lost,
        passed=not reasons,
        reasons=reasons,
        gates=gates,
    )


def rms_threshold_px(method: str, strip_px: float) -> float:
    """The reprojection gate of a track, px: a fraction of the strip's width in the image.

    Parameters
    ----------
    method : {"marker", "markerless"}
    strip_px : float, px
        The strip's width at the tip's rest, in the image (``width_mm`` times
        :func:`pipeline.rig.rest_scale_px_per_mm`, the mean of both views).

    Returns
    -------
    float, px
        ``TOL.quality_rms_strip_fraction_<method>`` of ``strip_px``, at least
        ``TOL.quality_rms_floor_px``; ``TOL.quality_max_rms_px`` when the scale is unknown.

    >>> rms_threshold_px("marker", 25.0), rms_threshold_px("markerless", 25.0)
    (2.0, 4.0)
    """
    fraction = {
        "marker": TOL.quality_rms_strip_fraction_marker,
        "markerless": TOL.quality_rms_strip_fraction_markerless,
    }[method]
    if not (math.isfinite(strip_px) and strip_px > 0):
        return TOL.quality_max_rms_px
    return max(TOL.quality_rms_floor_px, fraction * strip_px)
