"""Fixed-time traffic signals: two phases per intersection (major road, minor road).

Each intersection cycles ``major green, major yellow, all red, minor green, minor yellow, all red``
with its own offset, so the two crossing directions are never both non-red.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.schema import LightState

__all__ = ["SignalPlan", "plan_signals"]

YELLOW_S = 3.5
"""Duration of the yellow light."""
ALL_RED_S = 2.0
"""Clearance interval with both phases red."""


@dataclass(frozen=True)
class SignalPlan:
    """Timing of every intersection's signals. ``I`` intersections."""

    green_s: np.ndarray
    """(I, 2) float64: green duration of phase 0 (major road) and phase 1 (minor road)."""
    offset_s: np.ndarray
    """(I,) float64: time into the cycle at ``t = 0``."""

    @property
    def cycle_s(self) -> np.ndarray:
        """(I,) float64: cycle length."""
        return self.green_s.sum(axis=1) + 2 * (YELLOW_S + ALL_RED_S)

    def _phase_start(self) -> np.ndarray:
        """(I, 2) start of each phase's green within the cycle."""
        start1 = self.green_s[:, 0] + YELLOW_S + ALL_RED_S
        return np.stack([np.zeros_like(start1), start1], axis=1)

    def state(self, t_s: np.ndarray | float) -> np.ndarray:
        """(..., I, 2) int8 :class:`LightState` of each phase at times ``t_s`` (shape ``(...)``)."""
        since = self.time_in_phase(t_s)
        green = self.green_s
        return np.where(
            since < green,
            np.int8(LightState.GREEN),
            np.where(since < green + YELLOW_S, np.int8(LightState.YELLOW), np.int8(LightState.RED)),
        ).astype(np.int8)

    def time_in_phase(self, t_s: np.ndarray | float) -> np.ndarray:
        """(..., I, 2) seconds since each phase's green started (in ``[0, cycle)``)."""
        t = np.asarray(t_s, dtype=np.float64)[..., None, None]
        tau = np.mod(t + self.offset_s[:, None], self.cycle_s[:, None])
        return np.mod(tau - self._phase_start(), self.cycle_s[:, None])

    def green_left(self, t_s: float) -> np.ndarray:
        """(I, 2) seconds of green left for each phase at ``t_s`` (<= 0 when not green)."""
        return self.green_s - self.time_in_phase(t_s)


def plan_signals(n_intersections: int, rng: np.random.Generator) -> SignalPlan:
    """Random but plausible timings: 25-40 s green on the major road, 10-18 s on the minor one."""
    green = np.stack(
        [rng.uniform(25.0, 40.0, n_intersections), rng.uniform(10.0, 18.0, n_intersections)], axis=1
    )
    plan = SignalPlan(green_s=green, offset_s=np.zeros(n_intersections))
    offset = rng.uniform(0.0, 1.0, n_intersections) * plan.cycle_s
    return SignalPlan(green_s=green, offset_s=offset)
