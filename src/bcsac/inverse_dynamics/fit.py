"""Fit expert actions to tracks and measure how well they explain the log.

:func:`fit_tracks` is the stage's pure core: arrays in, a :class:`TrackFit` out. The quality
figures are measured, not assumed: the one-step corner residual of every action, and the replay
error of the fitted actions run open loop from the fitted start state over the whole track.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.dynamics import corner_rmse, rollout, step
from bcsac.inverse_dynamics.config import InverseDynamicsConfig
from bcsac.inverse_dynamics.per_step import solve_per_step
from bcsac.inverse_dynamics.smooth import solve_smooth
from bcsac.inverse_dynamics.tracks import Tracks


@dataclass(frozen=True)
class TrackFit:
    """Fitted actions of B tracks with T actions each, and their quality."""

    actions: np.ndarray
    """(B, T, 2) float64 (steer_rad, accel_mps2), within the bounds."""
    valid: np.ndarray
    """(B, T) bool: the log holds both ends of the step."""
    at_bound: np.ndarray
    """(B, T, 2) bool: steer / accel sits on a bound."""
    state0: np.ndarray
    """(B, 4) start state of the replay (x_m, y_m, heading_rad, speed_mps)."""
    corner_residual_m: np.ndarray
    """(B, T) RMS corner distance between the log at t+1 and one forward step of the action from the
    logged pose at t (x, y, heading; with the fitted speed in smooth mode, the logged one in
    per-step mode). Unlike the replay error it does not accumulate, and it includes log noise."""
    replay_error_m: np.ndarray
    """(B, T+1) RMS corner distance between the open-loop replay and the log (0 where invalid)."""
    infeasible: np.ndarray
    """(B,) bool: the fit does not explain the log (see the ``infeasible_*`` config fields)."""
    iterations: np.ndarray
    """(B,) solver iterations used."""


def _bound_flags(actions: np.ndarray, cfg: InverseDynamicsConfig) -> np.ndarray:
    p = cfg.bicycle()
    tol = np.array([1e-4, 1e-3])
    return (actions <= p.lower() + tol) | (actions >= p.upper() - tol)


def fit_tracks(tracks: Tracks, cfg: InverseDynamicsConfig, dt_s: float) -> TrackFit:
    """Fit ``cfg.mode`` actions to ``tracks`` (all at once; see :func:`fit_in_batches`)."""
    params = cfg.bicycle()
    wheelbase = params.wheelbase_m(tracks.length_m)
    logged = tracks.states()
    if cfg.mode == "smooth":
        states, actions, iters = solve_smooth(tracks, cfg, dt_s)
    else:
        states, actions = logged, solve_per_step(tracks, params, dt_s)
        iters = np.zeros(tracks.num_tracks, dtype=np.int64)
    length, width = tracks.length_m[:, None], tracks.width_m[:, None]
    # One step from the logged pose at t (with the fit's speed, which a log may lack) to t + 1.
    start = np.concatenate([logged[:, :-1, :3], states[:, :-1, 3:]], axis=-1)
    pred = step(start, actions, wheelbase[:, None], dt_s, params.rear_fraction, params.reverse)
    residual = corner_rmse(pred, logged[:, 1:], length, width)
    replay = rollout(states[:, 0], actions, wheelbase, dt_s, params.rear_fraction, params.reverse)
    replay_err = np.where(tracks.valid, corner_rmse(replay, logged, length, width), 0.0)
    valid = tracks.valid[:, :-1] & tracks.valid[:, 1:]
    residual = np.where(valid, residual, 0.0)
    mean_res = residual.sum(axis=1) / np.maximum(valid.sum(axis=1), 1)
    infeasible = (replay_err.max(axis=1) > cfg.infeasible_drift_m) | (
        mean_res > cfg.infeasible_residual_m
    )
    return TrackFit(
        actions=actions,
        valid=valid,
        at_bound=_bound_flags(actions, cfg) & valid[..., None],
        state0=states[:, 0].copy(),
        corner_residual_m=residual,
        replay_error_m=replay_err,
        infeasible=infeasible,
        iterations=iters,
    )


def fit_in_batches(tracks: Tracks, cfg: InverseDynamicsConfig, dt_s: float) -> TrackFit:
    """:func:`fit_tracks` over slices of ``cfg.batch_agents`` tracks (bounded memory)."""
    n = tracks.num_tracks
    size = max(cfg.batch_agents, 1)
    parts = [
        fit_tracks(tracks.take(np.arange(lo, min(lo + size, n))), cfg, dt_s)
        for lo in range(0, n, size)
    ]
    if n == 0:
        return empty_fit(tracks.num_steps)
    if len(parts) == 1:
        return parts[0]
    fields = TrackFit.__dataclass_fields__
    return TrackFit(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in fields})


def empty_fit(num_steps: int) -> TrackFit:
    """A :class:`TrackFit` of no tracks."""
    t = num_steps
    return TrackFit(
        actions=np.zeros((0, t, 2)),
        valid=np.zeros((0, t), bool),
        at_bound=np.zeros((0, t, 2), bool),
        state0=np.zeros((0, 4)),
        corner_residual_m=np.zeros((0, t)),
        replay_error_m=np.zeros((0, t + 1)),
        infeasible=np.zeros(0, bool),
        iterations=np.zeros(0, np.int64),
    )
