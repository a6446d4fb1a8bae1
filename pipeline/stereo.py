"""From the two cameras' pixel tracks to the 3D tip track of docs/rest.md (``GET .../track``).

The iso track is put on the side camera's clock (by the iso camera's ``offset_s``, or by the
offset the motion onsets in both views give), both views are triangulated frame by frame,
frames the iso view lost fall back to the paper's side-only reading (x and z at the bending
plane, y empty and flagged), and the quality gates say whether the track can be trusted.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.actuator import Actuator
from pipeline.camera import Camera, CameraPair
from pipeline.refine import refine_cameras
from pipeline.rig import rest_gates, rest_scale_px_per_mm
from pipeline.tolerances import TOL
from pipeline.tracking import Track
from pipeline.triangulate import (
    Quality,
    Triangulation,
    align_to_reference,
    assess,
    estimate_offset,
    rms_threshold_px,
    side_only,
)

TRACK_CSV_COLUMNS = (
    "t_s",
    "x_mm",
    "y_mm",
    "z_mm",
    "side_u_px",
    "side_v_px",
    "iso_u_px",
    "iso_v_px",
    "reprojection_error_px",
    "confidence",
)


def camera_track_document(
    camera: str, t_s: np.ndarray, track: Track, timestamps_source: str
) -> dict[str, Any]:
    """One camera's pixel track as a JSON document (the ``track`` stage's output)."""
    px = [
        None if lost else [float(u), float(v)]
        for (u, v), lost in zip(track.px, track.lost, strict=True)
    ]
    return {
        "camera": camera,
        "t_s": np.asarray(t_s, dtype=np.float64).tolist(),
        "px": px,
        "confidence": track.confidence.tolist(),
        "lost": track.lost.tolist(),
        "interpolated": track.interpolated.tolist(),
        "timestamps_source": timestamps_source,
    }


# -- the track document (track.json): its type, reader and writer ----------------------------

XYZ = tuple[float, float | None, float]


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _pair(value: object, where: str) -> tuple[float, float] | None:
    if value is None:
        return None
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 2:
        raise ValueError(f"track document: {where} must be [u, v] px or null, got {value!r}")
    if not all(_number(v) for v in value):
        raise ValueError(f"track document: {where} must hold finite numbers, got {value!r}")
    return float(value[0]), float(value[1])


@dataclass(frozen=True)
class TrackFrame:
    """One side frame of the track document (docs/rest.md ``GET .../track``).

    ``tip_mm`` is ``(x, y, z)`` mm in the base frame, or None when the frame has no tip; a
    side-only frame (``side_only``) has x and z at the bending plane and y None.
    """

    t_s: float
    tip_mm: XYZ | None
    side_px: tuple[float, float] | None = None
    iso_px: tuple[float, float] | None = None
    reprojection_error_px: float | None = None
    confidence: float = 0.0
    lost: bool = False
    interpolated: bool = False
    side_only: bool = False

    @property
    def has_tip(self) -> bool:
        """The one rule every reader keeps: a frame has a tip when it is not lost and has
        ``tip_mm``; a side-only frame has one, in the bending plane, with y unknown."""
        return not self.lost and self.tip_mm is not None

    def to_dict(self) -> dict[str, Any]:
        return {
            "t_s": self.t_s,
            "tip_mm": None if self.tip_mm is None else list(self.tip_mm),
            "side_px": None if self.side_px is None else list(self.side_px),
            "iso_px": None if self.iso_px is None else list(self.iso_px),
            "reprojection_error_px": self.reprojection_error_px,
            "confidence": self.confidence,
            "lost": self.lost,
            "interpolated": self.interpolated,
            "side_only": self.side_only,
        }

    @classmethod
    def from_dict(cls, frame: object, i: int) -> TrackFrame:
        """A frame of the document as made, or after a JSON round trip; ValueError names
        ``frames[i]`` and the field. Fields other than ``t_s`` and ``tip_mm`` may be missing
        (a hand-made track): they take the defaults a frame of that tip has."""
        if not isinstance(frame, Mapping):
            raise ValueError(f"track document: frames[{i}] must be an object")
        tip = frame.get("tip_mm")
        t = frame.get("t_s")
        if not _number(t):
            raise ValueError(f"track document: frames[{i}].t_s must be a finite number, got {t!r}")
        if tip is not None:
            if not isinstance(tip, Sequence) or isinstance(tip, str) or len(tip) != 3:
                raise ValueError(
                    f"track document: frames[{i}].tip_mm must be [x, y, z], got {tip!r}"
                )
            if not all(c is None or _number(c) for c in tip):
                raise ValueError(
                    f"track document: frames[{i}].tip_mm must hold finite numbers or nulls, "
                    f"got {tip!r}"
                )
            tip = tuple(None if c is None else float(c) for c in tip)
        error = frame.get("reprojection_error_px")
        if error is not None and not _number(error):
            raise ValueError(
                f"track document: frames[{i}].reprojection_error_px must be a number or null"
            )
        flags = {}
        for key, default in (
            ("lost", tip is None),
            ("interpolated", False),
            ("side_only", tip is not None and None in tip),
        ):
            flags[key] = frame.get(key, default)
            if not isinstance(flags[key], bool):
                raise ValueError(f"track document: frames[{i}].{key} must be true or false")
        confidence = frame.get("confidence", 0.0)
        if not _number(confidence):
            raise ValueError(f"track document: frames[{i}].confidence must be a number")
        return cls(
            t_s=float(t),
            tip_mm=tip,
            side_px=_pair(frame.get("side_px"), f"frames[{i}].side_px"),
            iso_px=_pair(frame.get("iso_px"), f"frames[{i}].iso_px"),
            reprojection_error_px=None if error is None else float(error),
            confidence=float(confidence),
            **flags,
        )


#: the track document's optional fields: written only when set (an imported track has no
#: offset estimate, no timestamps and no refinement; a video track no ``imported``)
_OPTIONAL = (
    "iso_offset_estimated",
    "quality",
    "timestamps_source",
    "calibration_refinement",
    "imported",
)


@dataclass(frozen=True)
class TrackDocument:
    """``track.json``: the 3D tip track (docs/rest.md ``GET .../track``).

    Written by :func:`track_document` (from the two cameras) and by the track import
    (``services.media.tracks``); read by the fit, reconstruct and export stages, the figures and
    the record through :meth:`from_dict` and :meth:`tips`, so that all of them see the same
    frames.
    """

    frames: tuple[TrackFrame, ...]
    iso_offset_s: float = 0.0
    iso_offset_estimated: bool | None = None
    quality: dict[str, Any] | None = None
    timestamps_source: dict[str, str | None] | None = None
    calibration_refinement: dict[str, Any] | None = None
    imported: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        document: dict[str, Any] = {
            "frames": [frame.to_dict() for frame in self.frames],
            "iso_offset_s": self.iso_offset_s,
        }
        for key in _OPTIONAL:
            if getattr(self, key) is not None:
                document[key] = getattr(self, key)
        return document

    @classmethod
    def from_dict(cls, document: object) -> TrackDocument:
        """The document as made or after a JSON round trip; ValueError names the field."""
        frames = document.get("frames") if isinstance(document, Mapping) else None
        if not isinstance(frames, Sequence) or isinstance(frames, str):
            raise ValueError("track document: frames must be a list")
        offset = document.get("iso_offset_s", 0.0)
        if not _number(offset):
            raise ValueError(f"track document: iso_offset_s must be a number, got {offset!r}")
        return cls(
            frames=tuple(TrackFrame.from_dict(frame, i) for i, frame in enumerate(frames)),
            iso_offset_s=float(offset),
            **{key: document[key] for key in _OPTIONAL if document.get(key) is not None},
        )

    def tips(self, *, whole: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Times ``(K,)`` s and tips ``(K, 3)`` mm of the frames that have a tip.

        A side-only frame's tip has NaN for y; ``whole`` leaves those frames out, for the
        readers that need a 3D tip (the fit, the reconstruction, the record's ``/tip``).

        >>> track = TrackDocument.from_dict({"frames": [
        ...     {"t_s": 0.0, "tip_mm": [8.0, 0.0, 0.0]},
        ...     {"t_s": 0.1, "tip_mm": None},
        ...     {"t_s": 0.2, "tip_mm": [7.9, None, -0.1]}]})
        >>> track.tips()
        (array([0. , 0.2]), array([[ 8. ,  0. ,  0. ],
               [ 7.9,  nan, -0.1]]))
        >>> track.tips(whole=True)
        (array([0.]), array([[8., 0., 0.]]))
        """
        kept = [f for f in self.frames if f.has_tip and not (whole and None in f.tip_mm)]
        t_s = np.array([f.t_s for f in kept], dtype=np.float64)
        tips = [[math.nan if c is None else c for c in f.tip_mm] for f in kept]
        return t_s, np.array(tips, dtype=np.float64).reshape(-1, 3)


def _columns(document: Mapping[str, Any]) -> tuple[np.ndarray, ...]:
    t = np.asarray(document["t_s"], dtype=np.float64)
    px = np.array(
        [p if p is not None else [math.nan, math.nan] for p in document["px"]], dtype=np.float64
    ).reshape(-1, 2)
    confidence = np.asarray(document["confidence"], dtype=np.float64)
    interpolated = np.asarray(document["interpolated"], dtype=bool)
    return t, px, confidence, interpolated


def _nearest(t_ref: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` of the frame of ``t`` nearest each time of ``t_ref``."""
    index = np.clip(np.searchsorted(t, t_ref), 1, max(len(t) - 1, 1))
    before = np.clip(index - 1, 0, len(t) - 1)
    index = np.clip(index, 0, len(t) - 1)
    nearer = np.where(np.abs(t[before] - t_ref) <= np.abs(t[index] - t_ref), before, index)
    return values[nearer]


def track_document(
    side_track: Mapping[str, Any],
    iso_track: Mapping[str, Any],
    cameras: Mapping[str, Camera],
    *,
    iso_offset_s: float | None = None,
    actuator: Actuator | None = None,
    method: str = "marker",
    refine: bool = False,
    base_points_px: Mapping[str, Any] | None = None,
    max_rms_px: float | None = None,
    max_lost_fraction: float = TOL.quality_max_lost_fraction,
    max_rest_fraction: float = TOL.quality_rest_max_fraction_of_diameter,
) -> dict[str, Any]:
    """The track document (docs/rest.md) from the two cameras' pixel tracks.

    ``iso_offset_s`` None estimates the offset from the motion onsets (``iso_offset_estimated``
    says so). Frames are the side camera's; ``lost`` is a frame with no 3D tip at all;
    ``side_only`` a frame whose tip is the side-only reading (``tip_mm`` y is null).

    With the ``actuator``, its rest geometry sets the quality gates' image scale (the
    reprojection gate is :func:`pipeline.triangulate.rms_threshold_px` of ``method`` unless
    ``max_rms_px`` fixes it), checks the rig (:func:`pipeline.rig.rest_gates`), and, with
    ``refine``, anchors :func:`pipeline.refine.refine_cameras`, whose report is the
    document's ``calibration_refinement`` and whose cameras, when it applied, triangulate.
    Markerless tracks are not refined from: each view's tip is the end of the strip as that
    view sees it, up to a strip's width from the other's (1–2 px of disagreement on a right
    calibration), which a refinement would take for a calibration error.
    """
    cameras = used = CameraPair.of(cameras)
    t_side, side_px, side_conf, side_interp = _columns(side_track)
    t_iso, iso_px, iso_conf, iso_interp = _columns(iso_track)
    estimated = iso_offset_s is None
    if estimated:
        offset = estimate_offset(t_side, side_px, t_iso, iso_px).offset_s
    else:
        offset = float(iso_offset_s)
    iso_on_side = align_to_reference(t_side, t_iso, iso_px, offset)
    conf_on_side = _nearest(t_side, t_iso + offset, iso_conf)
    interp_on_side = _nearest(t_side, t_iso + offset, iso_interp)

    refinement: dict[str, Any] = {
        "applied": False,
        "reason": "switched off (params.triangulate.refine: false)",
    }
    if actuator is not None and refine and method == "markerless":
        refinement["reason"] = (
            "markerless tips are where each view sees the strip's end, not one point seen "
            "twice, so they cannot tell a calibration error from the views' disagreement"
        )
    elif actuator is not None and refine:
        refined = refine_cameras(
            cameras,
            t_side,
            side_px,
            iso_on_side,
            actuator,
            base_points_px=base_points_px,
        )
        used = CameraPair.of(refined.cameras)
        refinement = refined.to_dict()
    tri = used.triangulate(side_px, iso_on_side)
    valid = tri.valid
    fallback = ~valid & np.isfinite(side_px).all(axis=1) & ~np.isfinite(iso_on_side).all(axis=1)
    plane = side_only(used.side, side_px[fallback]) if fallback.any() else np.zeros((0, 3))
    lost = ~valid & ~fallback
    lost_fraction = float(np.mean(~valid)) if len(valid) else 1.0
    quality = _quality(
        tri,
        lost_fraction,
        cameras,
        used,
        actuator,
        method,
        max_rms_px,
        max_lost_fraction,
        {"side": _first_found(side_track), "iso": _first_found(iso_track)},
        max_rest_fraction,
    )

    frames = []
    fallback_rows = iter(plane)
    for k, t in enumerate(t_side):
        if valid[k]:
            tip = tuple(float(x) for x in tri.tip_mm[k])
        elif fallback[k]:
            x, _, z = next(fallback_rows)
            tip = (float(x), None, float(z)) if np.isfinite([x, z]).all() else None
        else:
            tip = None
        s_px = side_px[k] if np.isfinite(side_px[k]).all() else None
        i_px = iso_on_side[k] if np.isfinite(iso_on_side[k]).all() else None
        error = tri.combined_error_px[k]
        frames.append(
            TrackFrame(
                t_s=float(t),
                tip_mm=tip,
                side_px=None if s_px is None else (float(s_px[0]), float(s_px[1])),
                iso_px=None if i_px is None else (float(i_px[0]), float(i_px[1])),
                reprojection_error_px=float(error) if np.isfinite(error) else None,
                confidence=float(min(side_conf[k], conf_on_side[k])) if valid[k] else 0.0,
                lost=bool(lost[k] or tip is None),
                interpolated=bool(side_interp[k] or interp_on_side[k]),
                side_only=bool(fallback[k] and tip is not None),
            )
        )
    return TrackDocument(
        frames=tuple(frames),
        iso_offset_s=offset,
        iso_offset_estimated=estimated,
        quality=quality.to_dict(),
        timestamps_source={
            "side": side_track.get("timestamps_source"),
            "iso": iso_track.get("timestamps_source"),
        },
        calibration_refinement=refinement if actuator is not None else None,
    ).to_dict()


def _first_found(track: Mapping[str, Any]) -> np.ndarray | None:
    """The tip in the first frame of a camera's track in which it was found."""
    return next((np.asarray(p, dtype=np.float64) for p in track["px"] if p is not None), None)


def _quality(
    tri: Triangulation,
    lost_fraction: float,
    given: CameraPair,
    used: CameraPair,
    actuator: Actuator | None,
    method: str,
    max_rms_px: float | None,
    max_lost_fraction: float,
    first_px: Mapping[str, np.ndarray | None],
    max_rest_fraction: float,
) -> Quality:
    """The quality gates: scaled to the image by the actuator's rest geometry when it is
    known, with the rig's sanity check on the cameras as given."""
    if actuator is None:
        threshold = TOL.quality_max_rms_px if max_rms_px is None else max_rms_px
        return assess(tri, lost_fraction, threshold, max_lost_fraction)
    if max_rms_px is None:
        scale = rest_scale_px_per_mm(actuator, used)
        strip_px = actuator.width_mm * float(np.mean(list(scale.values())))
        threshold = rms_threshold_px(method, strip_px)
        fraction = threshold / strip_px if math.isfinite(strip_px) and strip_px > 0 else math.nan
        basis = f"{fraction:.2g} of the strip's {strip_px:.3g} px width, {method} tracking"
    else:
        threshold, basis = max_rms_px, "set by params.triangulate.max_rms_px"
    more = rest_gates(actuator, given, first_px, max_rest_fraction)
    return assess(tri, lost_fraction, threshold, max_lost_fraction, rms_basis=basis, more=more)


def track_csv(document: Mapping[str, Any]) -> bytes:
    """The ``track.csv`` of ``helixlab track``: a row per frame, empty cells where one was lost."""

    def cell(value: Any, digits: int = 6) -> str:
        return "" if value is None else f"{value:.{digits}f}"

    out = io.StringIO()
    out.write(",".join(TRACK_CSV_COLUMNS) + "\n")
    for f in document["frames"]:
        tip = f["tip_mm"] or [None, None, None]
        side = f["side_px"] or [None, None]
        iso = f["iso_px"] or [None, None]
        cells = [
            cell(f["t_s"]),
            *(cell(v) for v in tip),
            *(cell(v, 3) for v in (*side, *iso)),
            cell(f["reprojection_error_px"], 3),
            cell(f["confidence"], 3),
        ]
        out.write(",".join(cells) + "\n")
    return out.getvalue().encode()
