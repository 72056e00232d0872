"""The inverse-dynamics solvers on tracks from the bicycle model itself (true actions known)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import least_squares

from bcsac.dynamics import BicycleParams, corner_rmse, corners, rollout, step
from bcsac.inverse_dynamics.config import InverseDynamicsConfig
from bcsac.inverse_dynamics.fit import fit_in_batches, fit_tracks
from bcsac.inverse_dynamics.per_step import solve_per_step
from bcsac.inverse_dynamics.smooth import (
    BAND,
    BLOCK,
    _banded,
    _normal_equations,
    make_problem,
    warm_start,
)
from bcsac.inverse_dynamics.synthetic import TrueTracks, noisy_tracks, true_tracks
from bcsac.inverse_dynamics.tracks import Tracks, make_tracks

DT = 1.0 / 15.0
T = 150
CLEAN = InverseDynamicsConfig(corner_sigma_m=0.002)  # the sigma matches a noise-free log


def exact_tracks(truth: TrueTracks, valid: np.ndarray | None = None) -> Tracks:
    """The truth as a perfect log: poses and speeds exactly (headings wrapped like a log)."""
    s = truth.states
    v = s[..., 3]
    valid = np.ones(s.shape[:2], bool) if valid is None else valid
    heading = (s[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return make_tracks(
        s[..., 0],
        s[..., 1],
        heading,
        v * np.cos(heading),
        v * np.sin(heading),
        valid,
        truth.length_m,
        truth.width_m,
    )


def truth_from_actions(
    s0: np.ndarray, actions: np.ndarray, length: float = 4.8, reverse: bool = False
) -> TrueTracks:
    n = s0.shape[0]
    params = BicycleParams()
    lengths = np.full(n, length)
    states = rollout(s0, actions, params.wheelbase_m(lengths), DT, params.rear_fraction, reverse)
    return TrueTracks(states=states, actions=actions, length_m=lengths, width_m=np.full(n, 2.0))


def replay_error(
    fit_state0: np.ndarray, actions: np.ndarray, truth: TrueTracks, reverse: bool = False
) -> np.ndarray:
    p = BicycleParams()
    rep = rollout(fit_state0, actions, p.wheelbase_m(truth.length_m), DT, p.rear_fraction, reverse)
    return corner_rmse(rep, truth.states, truth.length_m[:, None], truth.width_m[:, None])


@pytest.mark.parametrize("mode", ["smooth", "per-step"])
def test_forward_of_inverse_reproduces_noise_free_logs(mode: str) -> None:
    truth = true_tracks(24, T, DT, seed=0)
    fit = fit_tracks(exact_tracks(truth), dataclasses.replace(CLEAN, mode=mode), DT)
    assert replay_error(fit.state0, fit.actions, truth).max() < 0.01  # < 1 cm over 10 s
    assert fit.replay_error_m.max() < 0.01
    assert not fit.infeasible.any()


def test_noise_free_actions_are_recovered() -> None:
    truth = true_tracks(24, T, DT, seed=1)
    fit = fit_tracks(exact_tracks(truth), CLEAN, DT)
    err = fit.actions - truth.actions
    assert np.sqrt((err[..., 0] ** 2).mean()) < 0.005
    assert np.sqrt((err[..., 1] ** 2).mean()) < 0.1


def test_noisy_logs_meet_the_accuracy_targets() -> None:
    truth = true_tracks(32, T, DT, seed=2)
    fit = fit_tracks(noisy_tracks(truth, 0.05, 0.01, DT, seed=3), InverseDynamicsConfig(), DT)
    err = fit.actions - truth.actions
    assert np.sqrt((err[..., 0] ** 2).mean()) < 0.03
    assert np.sqrt((err[..., 1] ** 2).mean()) < 0.5
    assert np.percentile(replay_error(fit.state0, fit.actions, truth), 95) < 0.10


def test_bounds_are_respected_and_flagged() -> None:
    n = 6
    actions = np.zeros((n, T, 2))
    actions[:, 40:60, 1] = -11.0  # harder braking than the -8 m/s^2 bound
    actions[:, 80:100, 0] = 0.9  # more steer than the 0.6 rad bound
    s0 = np.tile([0.0, 0.0, 0.3, 25.0], (n, 1))
    truth = truth_from_actions(s0, actions)
    for mode in ("smooth", "per-step"):
        fit = fit_tracks(exact_tracks(truth), dataclasses.replace(CLEAN, mode=mode), DT)
        p = BicycleParams()
        assert (fit.actions >= p.lower()).all() and (fit.actions <= p.upper()).all()
        assert fit.at_bound[:, 45:55, 1].all() and fit.at_bound[:, 85:95, 0].all()
        assert not fit.at_bound[:, :30].any()


def test_stopped_vehicle_gets_zero_actions() -> None:
    truth = truth_from_actions(np.tile([5.0, -3.0, 1.0, 0.0], (4, 1)), np.zeros((4, T, 2)))
    tracks = noisy_tracks(truth, 0.02, 0.005, DT, seed=4)
    for mode in ("smooth", "per-step"):
        fit = fit_tracks(tracks, InverseDynamicsConfig(mode=mode), DT)
        assert np.isfinite(fit.actions).all()
        if mode == "smooth":
            assert np.abs(fit.actions[..., 0]).max() < 0.05
            assert np.abs(fit.actions[..., 1]).max() < 0.5
            assert replay_error(fit.state0, fit.actions, truth).max() < 0.1


def test_vehicle_that_stops_and_starts_again() -> None:
    actions = np.zeros((3, T, 2))
    actions[:, :45, 1] = -3.0  # 8 m/s -> 0 in 2.67 s ... then hold, then go
    actions[:, 40:45, 1] = 0.0
    actions[:, 100:, 1] = 1.5
    actions[:, 110:, 0] = 0.1
    truth = truth_from_actions(np.tile([0.0, 0.0, 0.0, 8.0], (3, 1)), actions)
    assert truth.states[:, 50:100, 3].max() < 0.5
    fit = fit_tracks(exact_tracks(truth), CLEAN, DT)
    assert replay_error(fit.state0, fit.actions, truth).max() < 0.01


def test_reversing_vehicle() -> None:
    """With ``reverse=True`` the fit follows a vehicle driving backwards."""
    actions = np.zeros((4, T, 2))
    actions[..., 0] = np.linspace(-0.2, 0.2, 4)[:, None]
    actions[:, 50:, 1] = -0.5  # reversing faster
    truth = truth_from_actions(np.tile([0.0, 0.0, 2.0, -2.0], (4, 1)), actions, reverse=True)
    rev = dataclasses.replace(CLEAN, reverse=True)
    for tracks, cfg, tol in (
        (exact_tracks(truth), rev, 0.01),
        (noisy_tracks(truth, 0.02, 0.005, DT, seed=5), InverseDynamicsConfig(reverse=True), 0.1),
    ):
        fit = fit_tracks(tracks, cfg, DT)
        assert np.sqrt(((fit.actions - truth.actions)[..., 0] ** 2).mean()) < 0.03
        assert replay_error(fit.state0, fit.actions, truth, reverse=True).max() < tol


def test_forward_only_fit_never_reverses() -> None:
    """By default the fit uses the simulator's model: a vehicle that brakes to a stop and stays
    there is fitted with actions whose replay stops and never rolls backwards."""
    actions = np.zeros((3, T, 2))
    actions[:, :40, 1] = -3.0  # 3 m/s -> 0 in 1 s, then stopped (the clamp holds it at 0)
    truth = truth_from_actions(np.tile([0.0, 0.0, 0.5, 3.0], (3, 1)), actions)
    assert (truth.states[..., 3] >= 0).all() and (truth.states[:, 20:, 3] == 0).all()
    fit = fit_tracks(exact_tracks(truth), CLEAN, DT)
    assert replay_error(fit.state0, fit.actions, truth).max() < 0.01
    p = BicycleParams()
    rep = rollout(fit.state0, fit.actions, p.wheelbase_m(truth.length_m), DT, p.rear_fraction)
    assert (rep[..., 3] >= 0).all()


def test_heading_wrap_around_pi() -> None:
    actions = np.zeros((2, T, 2))
    actions[:, :, 0] = [[0.05], [-0.05]]
    truth = truth_from_actions(
        np.array([[0, 0, np.pi - 0.2, 10.0], [0, 0, -np.pi + 0.2, 10.0]]), actions
    )
    crossing = np.abs(np.diff((truth.states[..., 2] + np.pi) % (2 * np.pi) - np.pi)) > np.pi
    assert crossing.any(axis=1).all()  # the logged heading jumps by 2 pi
    fit = fit_tracks(exact_tracks(truth), CLEAN, DT)
    np.testing.assert_allclose(fit.actions, truth.actions, atol=2e-3)
    assert replay_error(fit.state0, fit.actions, truth).max() < 0.01


def test_gaps_are_bridged_and_masked() -> None:
    truth = true_tracks(3, T, DT, seed=6)
    valid = np.ones((3, T + 1), bool)
    valid[:, :20] = False  # appears late
    valid[:, 70:90] = False  # occluded
    fit = fit_tracks(exact_tracks(truth, valid), CLEAN, DT)
    assert not fit.valid[:, 70:90].any() and fit.valid[:, 30:60].all()
    assert (fit.replay_error_m[~valid] == 0).all()
    assert fit.replay_error_m.max() < 0.02


def test_batches_give_the_same_fit() -> None:
    truth = true_tracks(10, T, DT, seed=7)
    tracks = noisy_tracks(truth, 0.05, 0.01, DT, seed=8)
    cfg = InverseDynamicsConfig()
    whole = fit_in_batches(tracks, cfg, DT)
    again = fit_in_batches(tracks, cfg, DT)
    np.testing.assert_array_equal(whole.actions, again.actions)  # deterministic
    parts = fit_in_batches(tracks, dataclasses.replace(cfg, batch_agents=3), DT)
    np.testing.assert_allclose(parts.actions, whole.actions, atol=1e-6)


def test_band_storage_is_the_full_gauss_newton_matrix() -> None:
    """The packed band equals the dense block-tridiagonal matrix, which has no entry beyond the
    6th sub-diagonal."""
    truth = true_tracks(2, 6, DT, seed=9)
    p = make_problem(noisy_tracks(truth, 0.05, 0.01, DT, seed=1), InverseDynamicsConfig(), DT)
    z = warm_start(p)
    e, _, _ = _normal_equations(z, p)
    n_k = z.shape[1]
    dense = np.zeros((2 * n_k * BLOCK,) * 2)
    for b in range(2):
        for k in range(n_k):
            i = (b * n_k + k) * BLOCK
            dense[i : i + BLOCK, i : i + BLOCK] = e[b, k, :, :BLOCK]
            if k + 1 < n_k:
                dense[i : i + BLOCK, i + BLOCK : i + 2 * BLOCK] = e[b, k, :, BLOCK:]
                dense[i + BLOCK : i + 2 * BLOCK, i : i + BLOCK] = e[b, k, :, BLOCK:].T
    assert np.allclose(dense, dense.T)
    rows, cols = np.nonzero(dense)
    assert (rows - cols).max() <= BAND
    band = _banded(e.copy(), np.zeros(2))
    for d in range(BAND + 1):
        np.testing.assert_array_equal(band[d, : dense.shape[0] - d], np.diagonal(dense, -d))


def _corner_residuals(u: np.ndarray, s: np.ndarray, target: np.ndarray, size: tuple) -> np.ndarray:
    """(8,) the literal corner errors of one forward step, divided so |r|^2 = mean squared error."""
    p = BicycleParams()
    nxt = step(s, u, p.wheelbase_m(size[0]), DT, p.rear_fraction)
    goal = corners(target[0], target[1], target[2], *size)
    return (corners(nxt[0], nxt[1], nxt[2], *size) - goal).ravel() / 2.0


def test_vectorised_per_step_fit_equals_scipy_per_step() -> None:
    """Same problem as scipy's bounded least_squares on the 8 literal corner residuals."""
    truth = true_tracks(2, 20, DT, seed=10)
    tracks = noisy_tracks(truth, 0.05, 0.01, DT, seed=11)
    p = BicycleParams()
    ours = solve_per_step(tracks, p, DT)
    states, poses = tracks.states(), tracks.poses()
    for b in range(2):
        size = (tracks.length_m[b], tracks.width_m[b])
        for t in range(0, 20, 3):
            s, target = states[b, t], poses[b, t + 1]
            ref = least_squares(
                _corner_residuals,
                np.zeros(2),
                args=(s, target, size),
                bounds=(p.lower(), p.upper()),
                xtol=1e-15,
                ftol=1e-15,
            ).x
            # accel barely moves a corner (dt^2 / 2 = 2 mm per m/s^2), so compare costs too
            cost_ours = (_corner_residuals(ours[b, t], s, target, size) ** 2).sum()
            cost_ref = (_corner_residuals(ref, s, target, size) ** 2).sum()
            assert cost_ours <= cost_ref + 1e-12
            assert abs(ours[b, t, 0] - ref[0]) < 1e-4 and abs(ours[b, t, 1] - ref[1]) < 2e-3
