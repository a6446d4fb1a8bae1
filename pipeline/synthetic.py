"""Synthetic actuations from the forward model: ground truth for tests, examples and demos."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.actuator import Actuator
from pipeline.kinematics import Helix, backbone, coils_for_length

#: the paper's three spirals (Fig. 4); widths chosen so each has 3 coils that do not overlap
PAPER_ACTUATORS = {
    8.5: Actuator(outer_diameter_mm=8.5, width_mm=0.6),
    10.5: Actuator(outer_diameter_mm=10.5, width_mm=0.8),
    17.0: Actuator(outer_diameter_mm=17.0, width_mm=1.0),
}


@dataclass(frozen=True)
class StepResponse:
    """A first-order response to a voltage step, as the final shape the actuator settles to.

    The helix's height, outer radius and rotation each move as 1 − exp(−τ/τc) after the
    onset, scaled by ``voltage_v / 1.5`` (the paper's 1.5 V runs); the coil count follows from
    the strip's fixed length. ``height_per_diameter`` gives the settled height in outer
    diameters (downward for a negative value); ``radius_change`` the relative change of r2.
    """

    voltage_v: float = 1.5
    onset_s: float = 1.0
    time_constant_s: float = 1.2
    height_per_diameter: float = -0.26
    radius_change: float = -0.07
    rotation_rad: float = 0.35

    def progress(self, t_s: np.ndarray) -> np.ndarray:
        """σ(t) in [0, 1): 0 before the onset, then the first-order rise."""
        tau = np.maximum(np.asarray(t_s, dtype=np.float64) - self.onset_s, 0.0)
        return -np.expm1(-tau / self.time_constant_s)

    def helix(self, actuator: Actuator, t_s: np.ndarray) -> Helix:
        """The true shape at every time ``t_s (F,)``."""
        gain = self.voltage_v / 1.5 * self.progress(t_s)
        r1, r2 = actuator.inner_radius_mm, actuator.outer_radius_mm
        height = gain * self.height_per_diameter * actuator.outer_diameter_mm
        radius = r2 * (1.0 + gain * self.radius_change)
        coils = coils_for_length(r1, radius, height, actuator.rest_length_mm)
        return Helix(r1, radius, coils, height, gain * self.rotation_rad, q=actuator.q)


def tip_track(
    actuator: Actuator,
    response: StepResponse = StepResponse(),
    *,
    duration_s: float = 11.0,
    fps: float = 30.0,
    noise_mm: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, Helix]:
    """Times, measured tips and the true helix of a synthetic actuation.

    Returns
    -------
    t_s : (F,) float, s
    tip_mm : (F, 3) float, mm
        The true tip plus Gaussian noise of ``noise_mm`` per axis.
    truth : Helix
        ``F`` frames.
    """
    t_s = np.arange(round(duration_s * fps) + 1) / fps
    truth = response.helix(actuator, t_s)
    tip = backbone(truth, np.array([1.0]))[:, 0]
    rng = np.random.default_rng(seed)
    return t_s, tip + rng.normal(0.0, noise_mm, tip.shape), truth
