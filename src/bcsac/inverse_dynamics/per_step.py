"""The paper's literal one-step fit: from each logged state, the bounded action whose single forward
step puts the four corners closest to the logged corners at the next step.

All B x T small problems are solved at once by projected Gauss-Newton on the 2 x 2 normal
equations (closed-form inverse, bound-held variables fixed), with no loop over steps or tracks.
"""

from __future__ import annotations

import numpy as np

from bcsac.dynamics import BicycleParams, closed_form_inverse, step_with_jacobians
from bcsac.inverse_dynamics.tracks import Tracks


def one_step_residual(
    states: np.ndarray,
    actions: np.ndarray,
    target: np.ndarray,
    wheelbase_m: np.ndarray,
    diag_m: np.ndarray,
    dt_s: float,
    rear_fraction: float,
    reverse: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Corner residual of one forward step and its Jacobian in the action.

    (..., 4) states, (..., 2) actions, (..., 3) target poses, (...) wheelbase and box diagonal ->
    residual (..., 3) whose squared norm is the mean squared corner error, Jacobian (..., 3, 2).
    """
    nxt, _, fa = step_with_jacobians(
        states, actions, wheelbase_m, dt_s, rear_fraction, reverse=reverse
    )
    assert fa is not None
    half = 0.5 * (nxt[..., 2] - target[..., 2])
    res = np.stack(
        [nxt[..., 0] - target[..., 0], nxt[..., 1] - target[..., 1], diag_m * np.sin(half)], -1
    )
    jac = fa[..., :3, :].copy()
    jac[..., 2, :] *= (0.5 * diag_m * np.cos(half))[..., None]
    return res, jac


def solve_per_step(
    tracks: Tracks, params: BicycleParams, dt_s: float, iterations: int = 12
) -> np.ndarray:
    """(B, T, 2) bounded actions, each fitted from the logged state at t to the log at t + 1."""
    states = tracks.states()
    wheelbase = params.wheelbase_m(tracks.length_m)[:, None]
    diag = np.hypot(tracks.length_m, tracks.width_m)[:, None]
    target = tracks.poses()[:, 1:]
    u = closed_form_inverse(states, wheelbase[:, 0], dt_s, params)
    lo, hi = params.lower(), params.upper()
    for _ in range(iterations):
        res, jac = one_step_residual(
            states[:, :-1], u, target, wheelbase, diag, dt_s, params.rear_fraction, params.reverse
        )
        grad = np.einsum("...ri,...r->...i", jac, res)
        # Projected Newton: a variable on a bound that the gradient pushes outward stays fixed.
        held = ((u <= lo) & (grad > 0)) | ((u >= hi) & (grad < 0))
        jac = jac * ~held[..., None, :]
        grad = np.where(held, 0.0, grad)
        h = np.einsum("...ri,...rj->...ij", jac, jac)
        ridge = 1e-9 * (h[..., 0, 0] + h[..., 1, 1]) + 1e-12
        a, b, c = h[..., 0, 0] + ridge, h[..., 0, 1], h[..., 1, 1] + ridge
        det = a * c - b * b
        du0 = -(c * grad[..., 0] - b * grad[..., 1]) / det
        du1 = -(a * grad[..., 1] - b * grad[..., 0]) / det
        u = params.clip(u + np.stack([du0, du1], axis=-1))
    return u
