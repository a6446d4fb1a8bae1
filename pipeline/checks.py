"""Argument checks shared by the pipeline: arrays of a shape, finite numbers.

Every check converts once (``np.asarray(x, dtype=np.float64)``) and raises ``error``
(ValueError, or a subclass such as :class:`pipeline.camera.CalibrationError`) with a message
that names the argument and states the shape it must have, e.g. ``tip_mm must have shape
(N, 3), got (300, 2)``, or the first entry that is not finite, ``t_s must be finite:
t_s[3]=nan``.
"""

from __future__ import annotations

import numpy as np


def check_finite(a: np.ndarray, name: str, *, error: type[ValueError] = ValueError) -> np.ndarray:
    """``a`` itself when every entry is finite; else ``error`` naming the first one that is not.

    >>> check_finite(np.array([[0.0, 1.0], [np.nan, 2.0]]), "px")
    Traceback (most recent call last):
    ...
    ValueError: px must be finite: px[1, 0]=nan
    """
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        if a.ndim == 0:
            raise error(f"{name} must be finite, got {a}")
        index = tuple(int(i) for i in bad[0])
        # the argument alone, without a prefix such as "fit document: "
        entry = f"{name.rsplit(' ', 1)[-1]}[{', '.join(map(str, index))}]"
        raise error(f"{name} must be finite: {entry}={a[index]}")
    return a


def as_array(
    value: object, shape: tuple[int, ...], name: str, *, error: type[ValueError] = ValueError
) -> np.ndarray:
    """``value`` as finite float64 numbers of exactly ``shape``.

    >>> as_array([[1, 0], [0, 1]], (3, 3), "R")
    Traceback (most recent call last):
    ...
    ValueError: R must have shape (3, 3), got (2, 2)
    """
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise error(f"{name} must be numbers of shape {shape}") from None
    if a.shape != shape:
        raise error(f"{name} must have shape {shape}, got {a.shape}")
    return check_finite(a, name, error=error)


def as_points(
    value: object,
    dim: int | None,
    name: str,
    *,
    rows: str = "N",
    min_rows: int = 0,
    finite: bool = True,
) -> np.ndarray:
    """``value`` as float64 ``(rows, dim)`` (any number of columns, at least one, when
    ``dim`` is None), with at least ``min_rows`` rows, finite unless ``finite`` is False.

    ``rows`` names the first axis in the message, as the caller's docstring does.

    >>> as_points([[0.0, 1.0, 2.0]], 3, "tip_mm").shape
    (1, 3)
    >>> as_points([0.0, 1.0], 3, "tip_mm", rows="F")
    Traceback (most recent call last):
    ...
    ValueError: tip_mm must have shape (F, 3), got (2,)
    """
    a = np.asarray(value, dtype=np.float64)
    columns = "D" if dim is None else dim
    if a.ndim != 2 or (dim is not None and a.shape[1] != dim) or a.shape[1] < 1:
        at_least = f" with {rows} >= {min_rows}" if min_rows else ""
        raise ValueError(f"{name} must have shape ({rows}, {columns}){at_least}, got {a.shape}")
    if len(a) < min_rows:
        raise ValueError(
            f"{name} must have shape ({rows}, {columns}) with {rows} >= {min_rows}, got {a.shape}"
        )
    return check_finite(a, name) if finite else a


def as_vector(value: object, name: str, *, rows: str = "M", finite: bool = False) -> np.ndarray:
    """``value`` as float64 ``(rows,)``; a scalar is one entry.

    >>> as_vector(0.5, "u")
    array([0.5])
    >>> as_vector([[0.5]], "u")
    Traceback (most recent call last):
    ...
    ValueError: u must be a scalar or have shape (M,), got (1, 1)
    """
    a = np.atleast_1d(np.asarray(value, dtype=np.float64))
    if a.ndim != 1:
        raise ValueError(f"{name} must be a scalar or have shape ({rows},), got {a.shape}")
    return check_finite(a, name) if finite else a
