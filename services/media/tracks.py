"""Tip tracks a lab already has, imported as a run's track (SPEC §6 ``POST /experiments`` with
``track``): a CSV ``t_s,x_mm,y_mm,z_mm`` in the base frame (what ``helixlab model`` reads), or
an anipose ``pose-3d`` CSV (``<bodypart>_x/_y/_z/_error/_ncams/_score`` columns; the body part
named by ``metadata.track_import.bodypart``, frame times from ``metadata.track_import.fps``
and its ``fnum`` column, or the row number without one).

The import makes the document the ``triangulate`` stage would have made (``track.json``,
docs/rest.md), with no pixels: the fit, reconstruct and export stages run on it unchanged.
A row without a tip (empty cells, or NaN as anipose writes an unseen point) is a lost frame.
Every error names the row (1 is the header) and the column.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from services.media.files import TIP_COLUMNS

#: the anipose pose-3d columns of a body part, after ``<bodypart>_``
ANIPOSE_SUFFIXES = ("x", "y", "z", "error", "ncams", "score")
#: rows a track may have (a day at 1 kHz is far beyond any actuation)
MAX_ROWS = 1_000_000


class TrackError(ValueError):
    """A track the service cannot import; the message names the row and the column."""


def _number(cell: str, row: int, column: str, *, missing_ok: bool) -> float | None:
    text = cell.strip()
    if text == "" or text.lower() == "nan":
        if missing_ok:
            return None
        raise TrackError(f"track: row {row}, column {column}: empty, a number is needed")
    try:
        value = float(text)
    except ValueError:
        raise TrackError(
            f"track: row {row}, column {column}: not a number: {text[:40]!r}"
        ) from None
    if not math.isfinite(value):
        raise TrackError(f"track: row {row}, column {column}: not finite: {text[:40]}")
    return value


def _rows(data: bytes) -> tuple[list[str], list[list[str]]]:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise TrackError("track: not UTF-8 text (a CSV is needed)") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader, [])]
        rows = []
        for row in reader:
            rows.append(row)
            if len(rows) > MAX_ROWS:
                raise TrackError(f"track: more than {MAX_ROWS} rows")
    except csv.Error as e:
        raise TrackError(f"track: row {reader.line_num}: not CSV: {e}") from None
    if not header or header == [""]:
        raise TrackError("track: empty (a header row is needed)")
    return header, rows


def _frame(t_s: float, tip: list[float | None], error: float | None, score: float | None):
    lost = any(v is None for v in tip)
    return {
        "t_s": t_s,
        "tip_mm": None if lost else tip,
        "side_px": None,
        "iso_px": None,
        "reprojection_error_px": None if lost else error,
        "confidence": 0.0 if lost else (1.0 if score is None else min(max(score, 0.0), 1.0)),
        "lost": lost,
        "interpolated": False,
        "side_only": False,
    }


def _plain(header: list[str], rows: list[list[str]]) -> list[dict[str, Any]]:
    index = {c: header.index(c) for c in TIP_COLUMNS}
    frames = []
    for number, row in enumerate(rows, start=2):
        if not any(cell.strip() for cell in row):
            continue
        cells = {c: row[i] if i < len(row) else "" for c, i in index.items()}
        t = _number(cells["t_s"], number, "t_s", missing_ok=False)
        tip = [_number(cells[c], number, c, missing_ok=True) for c in TIP_COLUMNS[1:]]
        frames.append((number, _frame(t, tip, None, None)))
    return _in_order(frames)


def _anipose(
    header: list[str], rows: list[list[str]], bodypart: str, fps: float
) -> list[dict[str, Any]]:
    columns = {s: f"{bodypart}_{s}" for s in ANIPOSE_SUFFIXES}
    missing = [c for s, c in columns.items() if s in ("x", "y", "z") and c not in header]
    if missing:
        parts = sorted({h.rsplit("_", 1)[0] for h in header if h.endswith("_x")})
        raise TrackError(
            f"track: no column(s) {', '.join(missing)} for metadata.track_import.bodypart "
            f"{bodypart!r}; the body parts there are {', '.join(parts) or 'none'}"
        )
    index = {s: header.index(c) for s, c in columns.items() if c in header}
    fnum = header.index("fnum") if "fnum" in header else None
    frames = []
    for number, row in enumerate(rows, start=2):
        if not any(cell.strip() for cell in row):
            continue
        row = row + [""] * (len(header) - len(row))

        def cell(i: int, row: list[str] = row) -> str:
            return row[i]

        if fnum is not None:
            frame = _number(cell(fnum), number, "fnum", missing_ok=False)
            if frame != int(frame) or frame < 0:
                raise TrackError(f"track: row {number}, column fnum: not a frame number: {frame}")
        else:
            frame = number - 2
        tip = [_number(cell(index[s]), number, columns[s], missing_ok=True) for s in "xyz"]
        extra = {
            s: _number(cell(index[s]), number, columns[s], missing_ok=True)
            for s in ("error", "score")
            if s in index
        }
        frames.append((number, _frame(frame / fps, tip, extra.get("error"), extra.get("score"))))
    return _in_order(frames)


def _in_order(frames: list[tuple[int, dict[str, Any]]]) -> list[dict[str, Any]]:
    for (_, before), (number, frame) in itertools.pairwise(frames):
        if not frame["t_s"] > before["t_s"]:
            raise TrackError(
                f"track: row {number}, column t_s: {frame['t_s']:g} s does not come after the "
                f"row before ({before['t_s']:g} s); times must increase"
            )
    seen = sum(not f["lost"] for _, f in frames)
    if seen < 2:
        raise TrackError(f"track: {seen} row(s) with a tip; at least 2 are needed")
    return [f for _, f in frames]


def _to_base_frame(frames: list[dict[str, Any]], base_frame: Mapping[str, Any] | None) -> None:
    """X_base = Rᵀ(X_world − t_mm) for tips given in the world of ``base_frame``."""
    if base_frame is None:
        return
    rotation = np.asarray(base_frame["R"], dtype=np.float64)
    offset = np.asarray(base_frame["t_mm"], dtype=np.float64)
    for f in frames:
        if f["tip_mm"] is not None:
            f["tip_mm"] = (rotation.T @ (np.asarray(f["tip_mm"]) - offset)).tolist()


def import_track(
    data: bytes,
    bodypart: str | None = None,
    fps: float | None = None,
    base_frame: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``track.json`` document of an imported track.

    Parameters
    ----------
    data : bytes
        The CSV: ``t_s,x_mm,y_mm,z_mm`` (more columns may follow), or anipose pose-3d when
        ``bodypart`` is given.
    bodypart, fps : str and float, optional
        anipose's body part that is the tip, and its videos' frame rate (frames per second).
    base_frame : mapping, optional
        ``{"R", "t_mm"}`` (docs/rig-and-metadata.md): where the actuator stands in the
        track's world; the tips are moved into the base frame by it.

    Raises
    ------
    TrackError
        Naming the row and the column of what is wrong.
    """
    header, rows = _rows(data)
    if bodypart is not None:
        if fps is None:
            raise TrackError("metadata.track_import.fps: required with a bodypart (anipose)")
        frames = _anipose(header, rows, bodypart, fps)
        source = {"format": "anipose", "bodypart": bodypart, "fps": fps}
    else:
        missing = [c for c in TIP_COLUMNS if c not in header]
        if missing:
            raise TrackError(
                f"track: row 1: missing column(s) {', '.join(missing)} (the header must name "
                f"{','.join(TIP_COLUMNS)}, or give metadata.track_import.bodypart for anipose)"
            )
        frames = _plain(header, rows)
        source = {"format": "csv"}
    _to_base_frame(frames, base_frame)
    lost = sum(f["lost"] for f in frames) / len(frames)
    errors = [f["reprojection_error_px"] for f in frames if f["reprojection_error_px"] is not None]
    return {
        "frames": frames,
        "iso_offset_s": 0.0,
        "quality": {
            "reprojection_rms_px": float(np.sqrt(np.mean(np.square(errors)))) if errors else None,
            "lost_fraction": float(lost),
            # the lab's own tracker judged its track; the import stage gates the lost rows
            "passed": True,
            "reasons": [],
            "gates": [],
        },
        "imported": {**source, "rows": len(frames)},
    }
