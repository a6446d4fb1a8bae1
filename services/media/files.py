"""Reading the command line's input files and writing its output folders."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.nesting import check_nesting

TIP_COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm")


class InputError(ValueError):
    """Bad input from a user; the message names the file and the problem in one line."""


def read_json(path: Path, what: str) -> Any:
    """Parse a JSON file, naming it in any error."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(f"cannot read {what} {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(f"{what} {path} is not UTF-8 text") from None
    try:
        check_nesting(text, f"{what} {path}")  # json.loads recurses as deep as the text nests
        return json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise InputError(f"{what} {path} is not valid JSON: {e.msg} at line {e.lineno}") from None
    except ValueError as e:
        raise InputError(f"{what} {path}: {e}") from None


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows")


def read_tip_csv(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """A measured tip trajectory: CSV with header ``t_s,x_mm,y_mm,z_mm`` (base frame, mm).

    More columns may follow (``helixlab track`` writes pixels and errors too). A row whose
    x, y and z cells are all empty is a lost frame and is left out.

    Returns
    -------
    t_s : (F,) float, s
    tip_mm : (F, 3) float, mm
    lost : int
        Rows left out as lost frames.
    """
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"cannot read tip track {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(f"tip track {path} is not UTF-8 text") from None
    rows = csv.reader(io.StringIO(text))
    header = [h.strip() for h in next(rows, [])]
    missing = [c for c in TIP_COLUMNS if c not in header]
    if missing:
        raise InputError(
            f"tip track {path}: missing column(s) {', '.join(missing)} "
            f"(the header must name {','.join(TIP_COLUMNS)})"
        )
    index = [header.index(c) for c in TIP_COLUMNS]
    times, tips, lost = [], [], 0
    for line, row in enumerate(rows, start=2):
        if not any(cell.strip() for cell in row):
            continue
        cells = [row[i].strip() if i < len(row) else "" for i in index]
        if cells[0] and not any(cells[1:]):
            lost += 1
            continue
        values = []
        for name, cell in zip(TIP_COLUMNS, cells, strict=True):
            try:
                value = float(cell)
            except ValueError:
                raise InputError(
                    f"tip track {path}, line {line}: {name} is not a number: {cell!r}"
                ) from None
            if not math.isfinite(value):
                raise InputError(f"tip track {path}, line {line}: {name} is not finite: {cell}")
            values.append(value)
        times.append(values[0])
        tips.append(values[1:])
    if len(times) < 2:
        raise InputError(f"tip track {path}: {len(times)} frame(s) with a tip, at least 2 needed")
    return np.array(times), np.array(tips), lost


def format_tip_csv(t_s: np.ndarray, tip_mm: np.ndarray) -> bytes:
    """The CSV that ``read_tip_csv`` reads, µm and µs resolution."""
    out = io.StringIO()
    out.write(",".join(TIP_COLUMNS) + "\n")
    for t, (x, y, z) in zip(np.asarray(t_s).tolist(), np.asarray(tip_mm).tolist(), strict=True):
        out.write(f"{t:.6f},{x:.6f},{y:.6f},{z:.6f}\n")
    return out.getvalue().encode()


def current_umask() -> int:
    """The process's umask (read by setting it and putting it back: there is no getter)."""
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def make_staging(folder: Path) -> Path:
    """An empty folder beside ``folder`` to write into, then rename to it.

    ``tempfile.mkdtemp`` makes it mode 0700; an output folder is chmodded to what ``mkdir``
    would have made (0777 less the umask), so colleagues on a shared server read it as they
    read any other folder.
    """
    folder = Path(folder)
    parent = folder.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=parent))
        staging.chmod(0o777 & ~current_umask())
    except OSError as e:
        raise InputError(f"cannot write to {parent}: {e.strerror}") from None
    return staging


def write_folder(folder: Path, files: Mapping[str, bytes]) -> None:
    """Write ``files`` into ``folder`` all or nothing.

    They are written to a temporary folder beside it first and moved in only when every one
    is complete, so a failure leaves no half-written output (and no new folder).
    """
    folder = Path(folder)
    staging = make_staging(folder)
    try:
        for name, data in files.items():
            with open(staging / name, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        if not folder.exists():
            staging.rename(folder)
            return
        if not folder.is_dir():
            raise InputError(f"output {folder} exists and is not a folder")
        for name in files:
            os.replace(staging / name, folder / name)
    except OSError as e:
        raise InputError(f"cannot write to {folder}: {e.strerror}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
