"""The one vehicle model of bcsac: Rajamani's kinematic bicycle, its corners and its Jacobians.

Inverse dynamics fits actions with it and the simulator steps with it, so both stages share this
file. Everything is vectorised over leading axes (``...``); a state is ``(..., 4)`` =
(x_m, y_m, heading_rad, speed_mps) of the box centre, an action is ``(..., 2)`` =
(steer_rad, accel_mps2), where steer is the front tire angle.

Discretisation (step ``dt``, so that acceleration reaches the next position, as it must for an
inverse fit from positions):

    v_mid   = v + a dt / 2
    beta    = atan(rear_fraction * tan(steer))        slip angle at the box centre
    omega   = v_mid sin(beta) / l_r                   l_r = rear_fraction * wheelbase
    psi_mid = psi + omega dt / 2
    x'      = x + v_mid cos(psi_mid + beta) dt
    y'      = y + v_mid sin(psi_mid + beta) dt
    psi'    = psi + omega dt
    v'      = v + a dt

No reversing (the default, ``reverse=False``): the acceleration that is applied is
``max(a, -v / dt)``, so a step brakes to a stop (``v' = 0``, having rolled ``v dt / 2``) rather
than driving backwards, and ``v' >= 0`` after every step whatever the start speed. The simulator
(:func:`step_torch`) and inverse dynamics (:func:`step_with_jacobians`, whose Jacobians follow the
clamp) share this rule; along a fitted trajectory with speeds >= 0 it never binds, since there
``v + a dt = v' >= 0``. ``reverse=True`` is the plain model, for fitting logs of vehicles that do
reverse (``bcsac infer-actions --set reverse=true``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

STATE_DIM = 4
ACTION_DIM = 2


@dataclass(frozen=True)
class BicycleParams:
    """Geometry and bounds of the kinematic bicycle; wheelbase and l_r follow from box length."""

    wheelbase_fraction: float = 0.6
    """Wheelbase as a fraction of the box length (a 4.8 m car gets 2.88 m)."""
    rear_fraction: float = 0.5
    """Distance from rear axle to the box centre, as a fraction of the wheelbase."""
    max_steer_rad: float = 0.6
    """Largest front tire angle magnitude, rad (bound of the action)."""
    min_accel_mps2: float = -8.0
    """Strongest braking, m/s^2 (lower bound of the action)."""
    max_accel_mps2: float = 4.0
    """Strongest acceleration, m/s^2 (upper bound of the action)."""
    reverse: bool = False
    """Allow speeds below 0 (driving backwards); False, as the simulator: a step brakes to a
    stop at most."""

    def wheelbase_m(self, length_m: np.ndarray) -> np.ndarray:
        """(...) box length -> (...) wheelbase, m."""
        return self.wheelbase_fraction * np.asarray(length_m, dtype=np.float64)

    def lower(self) -> np.ndarray:
        """(2,) lower action bound (steer, accel)."""
        return np.array([-self.max_steer_rad, self.min_accel_mps2])

    def upper(self) -> np.ndarray:
        """(2,) upper action bound (steer, accel)."""
        return np.array([self.max_steer_rad, self.max_accel_mps2])

    def clip(self, action: np.ndarray) -> np.ndarray:
        """(..., 2) actions clipped to the bounds."""
        return np.clip(action, self.lower(), self.upper())


def _slip(steer_rad: np.ndarray, rear_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """beta(steer) and d beta / d steer, same shape as ``steer_rad``."""
    tan_s = np.tan(steer_rad)
    beta = np.arctan(rear_fraction * tan_s)
    dbeta = rear_fraction * (1.0 + tan_s**2) / (1.0 + (rear_fraction * tan_s) ** 2)
    return beta, dbeta


def step(
    state: np.ndarray,
    action: np.ndarray,
    wheelbase_m: np.ndarray,
    dt_s: float,
    rear_fraction: float,
    reverse: bool = False,
) -> np.ndarray:
    """One step of the bicycle: (..., 4) state, (..., 2) action, (...) wheelbase -> (..., 4)."""
    return step_with_jacobians(
        state, action, wheelbase_m, dt_s, rear_fraction, jacobians=False, reverse=reverse
    )[0]


def step_with_jacobians(
    state: np.ndarray,
    action: np.ndarray,
    wheelbase_m: np.ndarray,
    dt_s: float,
    rear_fraction: float,
    jacobians: bool = True,
    reverse: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Next state (..., 4) and the analytic Jacobians d next / d state (..., 4, 4) and
    d next / d action (..., 4, 2) (both None when ``jacobians`` is False)."""
    x, y, psi, v = np.moveaxis(np.asarray(state, dtype=np.float64), -1, 0)
    steer, accel = np.moveaxis(np.asarray(action, dtype=np.float64), -1, 0)
    stop = (accel < -v / dt_s) & (not reverse)  # the no-reversing clamp binds
    accel = np.where(stop, -v / dt_s, accel)
    l_r = rear_fraction * np.asarray(wheelbase_m, dtype=np.float64)
    beta, dbeta = _slip(steer, rear_fraction)
    sin_b = np.sin(beta)
    v_mid = v + 0.5 * dt_s * accel
    omega = v_mid * sin_b / l_r
    theta = psi + 0.5 * dt_s * omega + beta
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    nxt = np.stack(
        [
            x + v_mid * cos_t * dt_s,
            y + v_mid * sin_t * dt_s,
            psi + omega * dt_s,
            v + accel * dt_s,
        ],
        axis=-1,
    )
    if not jacobians:
        return nxt, None, None
    fs, fa = _step_jacobians(v_mid, sin_b, beta, dbeta, l_r, cos_t, sin_t, dt_s)
    # where the clamp binds, the applied acceleration is -v / dt: it follows v, not the action
    fs[..., :, 3] -= np.where(stop[..., None], fa[..., :, 1] / dt_s, 0.0)
    fa[..., :, 1] = np.where(stop[..., None], 0.0, fa[..., :, 1])
    return nxt, fs, fa


def _step_jacobians(
    v_mid: np.ndarray,
    sin_b: np.ndarray,
    beta: np.ndarray,
    dbeta: np.ndarray,
    l_r: np.ndarray,
    cos_t: np.ndarray,
    sin_t: np.ndarray,
    dt_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The chain rule of :func:`step_with_jacobians`, from its intermediate values."""
    shape = v_mid.shape
    domega_dv = sin_b / l_r
    domega_ds = v_mid * np.cos(beta) * dbeta / l_r
    # theta = psi + dt/2 * omega + beta, with omega depending on v, accel (via v_mid) and steer.
    dtheta_dv = 0.5 * dt_s * domega_dv
    dtheta_da = 0.5 * dt_s * dtheta_dv
    dtheta_ds = 0.5 * dt_s * domega_ds + dbeta
    vdt = v_mid * dt_s
    fs = np.zeros(shape + (4, 4))
    fs[..., 0, 0] = 1.0
    fs[..., 1, 1] = 1.0
    fs[..., 2, 2] = 1.0
    fs[..., 3, 3] = 1.0
    fs[..., 0, 2] = -vdt * sin_t
    fs[..., 1, 2] = vdt * cos_t
    fs[..., 0, 3] = cos_t * dt_s - vdt * sin_t * dtheta_dv
    fs[..., 1, 3] = sin_t * dt_s + vdt * cos_t * dtheta_dv
    fs[..., 2, 3] = domega_dv * dt_s
    fa = np.zeros(shape + (4, 2))
    fa[..., 0, 0] = -vdt * sin_t * dtheta_ds
    fa[..., 1, 0] = vdt * cos_t * dtheta_ds
    fa[..., 2, 0] = domega_ds * dt_s
    fa[..., 0, 1] = 0.5 * dt_s * cos_t * dt_s - vdt * sin_t * dtheta_da
    fa[..., 1, 1] = 0.5 * dt_s * sin_t * dt_s + vdt * cos_t * dtheta_da
    fa[..., 2, 1] = 0.5 * dt_s * domega_dv * dt_s
    fa[..., 3, 1] = dt_s
    return fs, fa


def rollout(
    state0: np.ndarray,
    actions: np.ndarray,
    wheelbase_m: np.ndarray,
    dt_s: float,
    rear_fraction: float,
    reverse: bool = False,
) -> np.ndarray:
    """Open-loop replay: (B, 4) start, (B, T, 2) actions, (B,) wheelbase -> (B, T+1, 4) states.

    Replay is sequential by nature, so this loops over the T steps; each step is vectorised over
    all B agents at once.
    """
    n_b, n_t = actions.shape[:2]
    states = np.empty((n_b, n_t + 1, STATE_DIM))
    states[:, 0] = state0
    for t in range(n_t):
        states[:, t + 1] = step(
            states[:, t], actions[:, t], wheelbase_m, dt_s, rear_fraction, reverse
        )
    return states


_CORNER_SIGNS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
"""Front-left, front-right, rear-right, rear-left, as multiples of (length/2, width/2)."""


def corners(
    x_m: np.ndarray,
    y_m: np.ndarray,
    heading_rad: np.ndarray,
    length_m: np.ndarray,
    width_m: np.ndarray,
) -> np.ndarray:
    """The four box corners: arrays broadcasting to (...) -> (..., 4, 2), in the order
    front-left, front-right, rear-right, rear-left."""
    half = np.stack(np.broadcast_arrays(0.5 * np.asarray(length_m), 0.5 * np.asarray(width_m)), -1)
    offsets = half[..., None, :] * _CORNER_SIGNS  # (..., 4, 2) in the body frame
    c, s = np.cos(heading_rad)[..., None], np.sin(heading_rad)[..., None]
    cx = np.asarray(x_m)[..., None] + c * offsets[..., 0] - s * offsets[..., 1]
    cy = np.asarray(y_m)[..., None] + s * offsets[..., 0] + c * offsets[..., 1]
    return np.stack([cx, cy], axis=-1)


def corners_jacobian(
    heading_rad: np.ndarray, length_m: np.ndarray, width_m: np.ndarray
) -> np.ndarray:
    """d corners / d (x, y, heading): (...) -> (..., 4, 2, 3). Corners do not depend on speed."""
    half = np.stack(np.broadcast_arrays(0.5 * np.asarray(length_m), 0.5 * np.asarray(width_m)), -1)
    offsets = half[..., None, :] * _CORNER_SIGNS
    c, s = np.cos(heading_rad)[..., None], np.sin(heading_rad)[..., None]
    jac = np.zeros(offsets.shape[:-1] + (2, 3))
    jac[..., 0, 0] = 1.0
    jac[..., 1, 1] = 1.0
    jac[..., 0, 2] = -s * offsets[..., 0] - c * offsets[..., 1]
    jac[..., 1, 2] = c * offsets[..., 0] - s * offsets[..., 1]
    return jac


def corner_rmse(
    pred: np.ndarray, ref: np.ndarray, length_m: np.ndarray, width_m: np.ndarray
) -> np.ndarray:
    """Root-mean-square distance of the four corners of two poses, from (x, y, heading) alone.

    ``pred`` and ``ref`` are (..., >=3) with x, y, heading first; returns (...) metres. Because the
    corner offsets sum to zero and all have length d/2 (d = the box diagonal), the mean squared
    corner error is exactly ``|dp|^2 + d^2 sin^2(dheading / 2)`` (see docs/inverse_dynamics.md).
    """
    diag2 = np.asarray(length_m, dtype=np.float64) ** 2 + np.asarray(width_m, dtype=np.float64) ** 2
    dx = pred[..., 0] - ref[..., 0]
    dy = pred[..., 1] - ref[..., 1]
    half = np.sin(0.5 * (pred[..., 2] - ref[..., 2]))
    return np.sqrt(dx**2 + dy**2 + diag2 * half**2)


def signed_speed(vx_mps: np.ndarray, vy_mps: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """Velocity projected on the heading: (...) -> (...) m/s, negative when reversing."""
    return np.asarray(vx_mps) * np.cos(heading_rad) + np.asarray(vy_mps) * np.sin(heading_rad)


def closed_form_inverse(
    states: np.ndarray, wheelbase_m: np.ndarray, dt_s: float, params: BicycleParams
) -> np.ndarray:
    """Waymax-style inverse from headings and speeds alone: (B, T+1, 4) -> (B, T, 2) actions.

    accel = dv / dt; the heading change then fixes sin(beta) = l_r * dpsi / (v_mid dt), which is the
    exact inverse of this model's heading and speed updates. Positions are ignored; results are
    clipped to the bounds. Where the vehicle barely moves the steer is set to 0.
    """
    psi, v = states[..., 2], states[..., 3]
    accel = np.diff(v, axis=-1) / dt_s
    dist = (v[..., :-1] + 0.5 * accel * dt_s) * dt_s
    l_r = params.rear_fraction * np.asarray(wheelbase_m, dtype=np.float64)[..., None]
    moving = np.abs(dist) > 1e-3
    sin_b = np.where(moving, l_r * np.diff(psi, axis=-1) / np.where(moving, dist, 1.0), 0.0)
    beta = np.arcsin(np.clip(sin_b, -0.99, 0.99))
    steer = np.arctan(np.tan(beta) / params.rear_fraction)
    return params.clip(np.stack([steer, accel], axis=-1))


def step_torch(
    state: torch.Tensor,
    action: torch.Tensor,
    wheelbase_m: torch.Tensor,
    dt_s: float,
    rear_fraction: float,
    reverse: bool = False,
) -> torch.Tensor:
    """:func:`step` for torch tensors (the simulator's step; ``tests/test_dynamics.py`` proves the
    two equal): (..., 4) state, (..., 2) action, (...) wheelbase -> (..., 4)."""
    x, y, psi, v = state.unbind(-1)
    steer, accel = action.unbind(-1)
    if not reverse:
        accel = torch.maximum(accel, -v / dt_s)  # no reversing: brake to a stop at most
    beta = torch.atan(rear_fraction * torch.tan(steer))
    v_mid = v + 0.5 * dt_s * accel
    omega = v_mid * torch.sin(beta) / (rear_fraction * wheelbase_m)
    theta = psi + 0.5 * dt_s * omega + beta
    return torch.stack(
        [
            x + v_mid * torch.cos(theta) * dt_s,
            y + v_mid * torch.sin(theta) * dt_s,
            psi + omega * dt_s,
            v + accel * dt_s,
        ],
        dim=-1,
    )


@dataclass(frozen=True)
class IdmParams:
    """The Intelligent Driver Model's parameters (Treiber et al. 2000), shared by the ``idm``
    ego policy and the reactive agents (:mod:`bcsac.sim.reactive`)."""

    max_accel_mps2: float = 1.5
    """a: comfortable acceleration."""
    comfort_brake_mps2: float = 2.0
    """b: comfortable deceleration."""
    time_headway_s: float = 1.5
    """T: desired time gap."""
    min_gap_m: float = 2.0
    """s0: standstill gap."""


def idm_accel(
    speed_mps: torch.Tensor,
    lead_speed_mps: torch.Tensor,
    gap_m: torch.Tensor,
    desired_speed_mps: torch.Tensor,
    params: IdmParams,
) -> torch.Tensor:
    """The IDM acceleration (m/s^2) of followers behind leads ``gap_m`` ahead (bumper to bumper;
    +inf: no lead, the free-road term only). All tensors broadcast against each other (...).

        s*   = s0 + v T + v (v - v_lead) / (2 sqrt(a b))
        accel = a (1 - max(v / v0, 0)^4 - (max(s*, 0) / gap)^2)

    Unbounded below (a gap near 0 asks for any braking); callers clip it."""
    v, a, b = speed_mps, params.max_accel_mps2, params.comfort_brake_mps2
    closing = v * (v - lead_speed_mps) / (2 * (a * b) ** 0.5)
    s_star = params.min_gap_m + v * params.time_headway_s + closing
    interaction = torch.where(
        torch.isfinite(gap_m), (s_star.clamp(min=0) / gap_m) ** 2, torch.zeros_like(v)
    )
    return a * (1.0 - (v / desired_speed_mps).clamp(min=0) ** 4 - interaction)
