"""File names of a run's results, the same for ``helixlab get`` and the service's downloads
(``Content-Disposition``); nothing but the standard library, so either may import it."""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

#: the meshes of a run (``GET .../meshes/{name}``), in the order the export makes them
MESH_NAMES = ("final.stl", "final.glb", "animated.glb", "rest.stl")


def safe_name(text: str) -> str:
    """``text`` as a file name part every file system takes: letters, digits, ``.``, ``_``
    and ``-`` only, no leading dot, at most 80 characters.

    >>> safe_name("17mm run 3/ok?")
    '17mm-run-3-ok'
    >>> safe_name("..")
    'run'
    """
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-._")[:80].strip("-._")
    return cleaned or "run"


def run_prefix(experiment: Mapping[str, Any]) -> str:
    """The start of every file name of one run: diameter, voltage and label.

    >>> run_prefix({"outer_diameter_mm": 17.0, "voltage_v": 1.5, "label": "run 3",
    ...             "experiment_id": "e1"})
    '17mm-1.5V-run-3'
    """
    label = experiment.get("label") or experiment["experiment_id"]
    return safe_name(f"{experiment['outer_diameter_mm']:g}mm-{experiment['voltage_v']:g}V-{label}")
