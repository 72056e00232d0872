"""Tracks driven by the project's own bicycle model, so the true actions are known.

Used by the tests and by ``benchmarks/inverse_dynamics.py``. Actions are smooth random signals (a
few sinusoids with periods of 2-10 s); steer is scaled so lateral acceleration stays below
3 m/s^2, and the start speed is chosen so the vehicle keeps moving forward at >= 1 m/s. Noise is
added to the logged positions and headings; the logged velocity is then the central difference of
the noisy positions, as a pipeline derives it when a source has none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.dynamics import BicycleParams, rollout
from bcsac.inverse_dynamics.tracks import Tracks, make_tracks


@dataclass(frozen=True)
class TrueTracks:
    """Ground truth of :func:`bicycle_tracks`."""

    states: np.ndarray
    """(B, K, 4) true states."""
    actions: np.ndarray
    """(B, T, 2) true (steer, accel)."""
    length_m: np.ndarray
    """(B,)"""
    width_m: np.ndarray
    """(B,)"""


def _smooth_signal(
    rng: np.random.Generator, n_b: int, t_s: np.ndarray, amp: np.ndarray
) -> np.ndarray:
    """(B, K) sum of three sinusoids with random periods 2-10 s, phases, and amplitudes <= amp."""
    period = rng.uniform(2.0, 10.0, size=(n_b, 3, 1))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(n_b, 3, 1))
    weight = rng.dirichlet(np.ones(3), size=n_b)[..., None] * amp[:, None, None]
    return (weight * np.sin(2.0 * np.pi * t_s / period + phase)).sum(axis=1)


def true_tracks(
    n_tracks: int, num_steps: int, dt_s: float, seed: int, params: BicycleParams | None = None
) -> TrueTracks:
    """``n_tracks`` noise-free bicycle trajectories of ``num_steps`` actions."""
    params = params or BicycleParams()
    rng = np.random.default_rng(seed)
    t_s = np.arange(num_steps) * dt_s
    length = rng.uniform(4.0, 5.5, n_tracks)
    width = rng.uniform(1.8, 2.2, n_tracks)
    wheelbase = params.wheelbase_m(length)
    accel = _smooth_signal(rng, n_tracks, t_s, rng.uniform(0.3, 2.5, n_tracks))
    speed_gain = np.cumsum(accel, axis=1) * dt_s
    v0 = np.maximum(rng.uniform(3.0, 20.0, n_tracks), 1.0 - speed_gain.min(axis=1))
    speed = v0[:, None] + speed_gain
    curvature_max = 3.0 / np.maximum(speed, 1.0) ** 2
    steer_max = np.minimum(np.arctan(wheelbase[:, None] * curvature_max), 0.5)
    steer = _smooth_signal(rng, n_tracks, t_s, np.ones(n_tracks)) * steer_max
    actions = params.clip(np.stack([steer, accel], axis=-1))
    s0 = np.stack(
        [
            rng.uniform(-500.0, 500.0, n_tracks),
            rng.uniform(-500.0, 500.0, n_tracks),
            rng.uniform(-np.pi, np.pi, n_tracks),
            v0,
        ],
        axis=-1,
    )
    states = rollout(s0, actions, wheelbase, dt_s, params.rear_fraction, params.reverse)
    return TrueTracks(states=states, actions=actions, length_m=length, width_m=width)


def noisy_tracks(
    truth: TrueTracks, pos_sigma_m: float, heading_sigma_rad: float, dt_s: float, seed: int
) -> Tracks:
    """The truth as a log would hold it: noisy x, y, heading wrapped to [-pi, pi), and the velocity
    from central differences of the noisy positions (one-sided at the ends)."""
    rng = np.random.default_rng(seed)
    shape = truth.states.shape[:2]
    x = truth.states[..., 0] + rng.normal(0.0, pos_sigma_m, shape)
    y = truth.states[..., 1] + rng.normal(0.0, pos_sigma_m, shape)
    heading = truth.states[..., 2] + rng.normal(0.0, heading_sigma_rad, shape)
    heading = (heading + np.pi) % (2.0 * np.pi) - np.pi
    vx = np.gradient(x, dt_s, axis=1)
    vy = np.gradient(y, dt_s, axis=1)
    return make_tracks(
        x, y, heading, vx, vy, np.ones(shape, dtype=bool), truth.length_m, truth.width_m
    )
