"""The actuator's geometry (docs/model.md): a flat spiral strip cut from a PPy/PVDF/PPy laminate."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from pipeline.kinematics import arc_length

HANDEDNESS = {"left": -1, "right": +1}


class GeometryError(ValueError):
    """An actuator that cannot exist; the message names the field and the figures."""


@dataclass(frozen=True)
class Actuator:
    """A helix-forming actuator as cut, at rest.

    Parameters
    ----------
    outer_diameter_mm : float
        Outer diameter of the cut spiral (8.5, 10.5 and 17 mm in the paper).
    width_mm : float
        Strip width, in the spiral's plane.
    inner_radius_mm : float
        Backbone radius at the clamp, ``r1``.
    coils : float
        Spiral turns at rest, ``l``.
    thickness_mm : float
        Strip thickness (PVDF 110 µm + 2 × 30 µm PPy).
    handedness : {"left", "right"}
        ``left`` is the paper's (q = −1).

    Examples
    --------
    >>> a = Actuator(outer_diameter_mm=17.0, width_mm=1.0)
    >>> a.outer_radius_mm, a.q
    (8.0, -1)
    >>> Actuator(outer_diameter_mm=8.5, width_mm=1.0)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    pipeline.actuator.GeometryError: the spiral overlaps itself at rest: ... = 0.75 mm is not ...
    """

    outer_diameter_mm: float
    width_mm: float
    inner_radius_mm: float = 1.5
    coils: float = 3.0
    thickness_mm: float = 0.17
    handedness: str = "left"

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "handedness":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise GeometryError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise GeometryError(f"{f.name} must be finite, got {value}")
            object.__setattr__(self, f.name, float(value))
        if self.handedness not in HANDEDNESS:
            raise GeometryError(f"handedness must be 'left' or 'right', got {self.handedness!r}")
        for name in ("outer_diameter_mm", "width_mm", "inner_radius_mm", "coils", "thickness_mm"):
            if getattr(self, name) <= 0:
                raise GeometryError(f"{name} must be positive, got {getattr(self, name):g}")
        r1, r2 = self.inner_radius_mm, self.outer_radius_mm
        if r1 >= r2:
            raise GeometryError(
                f"inner_radius_mm = {r1:g} mm must be smaller than the backbone's outer radius "
                f"r2 = outer_diameter_mm/2 - width_mm/2 = {r2:g} mm"
            )
        pitch = (r2 - r1) / self.coils
        if pitch <= self.width_mm:
            raise GeometryError(
                f"the spiral overlaps itself at rest: radial pitch (r2 - r1)/coils = {pitch:.4g} mm"
                f" is not larger than width_mm = {self.width_mm:g} mm"
            )

    @property
    def outer_radius_mm(self) -> float:
        """Backbone radius at the tip, ``r2``: the strip's centreline at the outer end."""
        return self.outer_diameter_mm / 2 - self.width_mm / 2

    @property
    def q(self) -> int:
        """Handedness sign of Eq. 9: −1 left, +1 right."""
        return HANDEDNESS[self.handedness]

    @property
    def rest_length_mm(self) -> float:
        """Arc length of the backbone, the flat spiral's (fixed for the inextensible strip)."""
        return float(arc_length(self.inner_radius_mm, self.outer_radius_mm, self.coils, 0.0))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Actuator:
        """Build from the metadata's ``actuator`` object, refusing unknown or missing fields."""
        if not isinstance(data, Mapping):
            raise GeometryError(f"actuator must be a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise GeometryError(f"unknown actuator field(s): {', '.join(unknown)}")
        for required in ("outer_diameter_mm", "width_mm"):
            if required not in data:
                raise GeometryError(f"actuator.{required} is required")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}
