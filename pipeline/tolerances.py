"""Every numerical tolerance of the pipeline, in one frozen place (after trimesh's constants)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    # -- kinematics ------------------------------------------------------------------------
    # relative width of the bracket at which the coil-count root of the fixed-length IK stops
    coil_root_rtol: float = 1e-15
    # bisection steps of that root; 2**-80 of the initial bracket is below float resolution
    coil_root_iterations: int = 80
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


TOL = Tolerances()
