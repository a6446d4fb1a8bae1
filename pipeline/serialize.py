"""Canonical JSON: the same value always gives the same bytes (the digest later stages cache on)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: significant digits kept for every float; far below any physical resolution of the product,
#: far above the last-bit noise that differs between BLAS builds
FLOAT_DIGITS = 12


def _float(x: float) -> float | None:
    if not math.isfinite(x):
        return None
    x = float(f"{x:.{FLOAT_DIGITS}g}")
    return 0.0 if x == 0 else x  # no "-0.0"


def _canonical(value: Any) -> Any:
    # the exact built-in types first: documents are mostly floats in lists and dicts
    kind = type(value)
    if kind is float:
        return _float(value)
    if kind is list:
        return [_canonical(v) for v in value]
    if kind is dict:
        return {str(k): _canonical(v) for k, v in value.items()}
    if kind is str or kind is int or value is None:
        return value
    if isinstance(value, bool | None | str):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return _float(float(value))
    if isinstance(value, np.ndarray):
        return [_canonical(v) for v in value.tolist()]
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, Sequence):
        return [_canonical(v) for v in value]
    raise TypeError(f"cannot serialise {type(value).__name__} to canonical JSON")


def canonical_json(value: Any) -> bytes:
    """Serialise ``value`` to canonical JSON bytes.

    Keys sorted, no insignificant white space, floats rounded to ``FLOAT_DIGITS`` significant
    digits, NaN and infinities written as ``null``, numpy scalars and arrays accepted.

    >>> canonical_json({"b": np.float64(0.1) + 0.2, "a": [1, float("nan")]})
    b'{"a":[1,null],"b":0.3}'
    """
    return json.dumps(
        _canonical(value), sort_keys=True, separators=(",", ":"), allow_nan=False
    ).encode()
