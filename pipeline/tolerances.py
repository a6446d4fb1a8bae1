"""Every numerical tolerance of the pipeline, in one frozen place (after trimesh's constants)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    # -- kinematics ------------------------------------------------------------------------
    # relative Newton step at which the coil-count root of the fixed-length IK stops (the
    # convergence is quadratic: the step after it is below float resolution, and is taken)
    coil_root_rtol: float = 1e-12
    # Newton steps at most; quadratic convergence needs about 6 from the mean-radius start
    coil_root_iterations: int = 60
    # |t_r x t| below this (mm^2 per rad) means the cone generator is parallel to the tangent
    degenerate_cross: float = 1e-12
    # fewest coils a fixed-length shape may have (an out-of-reach tip is clamped to this)
    min_coils: float = 1e-6

    # -- meshes ----------------------------------------------------------------------------
    # largest turn of the tangent (and of the cross-section about it) between mesh stations
    mesh_max_turn_rad: float = math.radians(2.0)
    # largest vertex error that thinning the animated keyframes may cause, mm
    keyframe_max_error_mm: float = 0.01
    # doubled triangle area |(b - a) x (c - a)| below which a face has no normal (STL: 0), mm^2
    degenerate_face_mm2: float = 1e-12

    # -- parametric fit --------------------------------------------------------------------
    ci_level: float = 0.95
    # singular values of the scaled basis below this fraction of the largest make the fit
    # rank-deficient: past a condition number of 1e12 fewer than 4 of 16 digits survive
    fit_rcond: float = 1e-12
    # an axis whose data deviates from its mean by less than this (RMS, mm) is flat; its R² is
    # 1 when the fit matches it that closely too, else 0 (never the 0/0 of the formula);
    # also the smallest loss scale of the robust fit, for data it matches exactly
    flat_axis_mm: float = 1e-9
    # onset detection: rest and noise come from the first max(samples, seconds) of the run,
    # at most a quarter of it
    onset_rest_min_samples: int = 10
    onset_rest_window_s: float = 0.5
    # the tip has left its rest when it stays this many noise σ away for that many samples
    onset_threshold_sigma: float = 5.0
    onset_persist_samples: int = 3
    # the onset is refined by a hinge fit to the motion up to this fraction of its largest
    # displacement, where a concave quadratic still matches a first-order step to well
    # under the noise
    onset_fit_reach: float = 0.5
    # the hinge's onset is searched on this many points per frame interval
    onset_grid_per_frame: int = 20
    # noise σ never taken below this (mm), so noise-free data still has a finite threshold
    onset_noise_floor_mm: float = 1e-6


TOL = Tolerances()
