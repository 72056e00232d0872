"""The shared bicycle model: analytic Jacobians, corners, replay, the closed-form inverse."""

from __future__ import annotations

import numpy as np
import pytest

from bcsac.dynamics import (
    BicycleParams,
    closed_form_inverse,
    corner_rmse,
    corners,
    corners_jacobian,
    rollout,
    signed_speed,
    step,
    step_with_jacobians,
)

DT = 1.0 / 15.0
RF = 0.5


def _random_inputs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    state = np.stack(
        [
            rng.uniform(-50, 50, n),
            rng.uniform(-50, 50, n),
            rng.uniform(-4, 4, n),
            rng.uniform(-5, 25, n),  # reversing included
        ],
        axis=-1,
    )
    action = np.stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-8, 4, n)], axis=-1)
    return state, action, rng.uniform(2.0, 4.0, n)


def test_step_jacobians_match_finite_differences() -> None:
    state, action, wb = _random_inputs(200, 0)
    _, fs, fa = step_with_jacobians(state, action, wb, DT, RF)
    eps = 1e-6
    for k in range(4):
        d = np.zeros(4)
        d[k] = eps
        num = (step(state + d, action, wb, DT, RF) - step(state - d, action, wb, DT, RF)) / (
            2 * eps
        )
        np.testing.assert_allclose(fs[..., k], num, atol=1e-7)
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        num = (step(state, action + d, wb, DT, RF) - step(state, action - d, wb, DT, RF)) / (
            2 * eps
        )
        np.testing.assert_allclose(fa[..., k], num, atol=1e-7)


def test_acceleration_moves_the_next_position() -> None:
    """The midpoint step lets accel reach x' (an explicit Euler step would not)."""
    state, action, wb = _random_inputs(50, 1)
    state[:, 3] = np.abs(state[:, 3]) + 1.0  # moving forward: the no-reversing clamp is idle
    _, _, fa = step_with_jacobians(state, action, wb, DT, RF)
    dpos = np.hypot(fa[:, 0, 1], fa[:, 1, 1])
    np.testing.assert_allclose(dpos, 0.5 * DT**2, rtol=3e-2)


def test_corners_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(2)
    x, y, h = rng.normal(size=(3, 30))
    length, width = rng.uniform(3, 6, 30), rng.uniform(1.5, 2.5, 30)
    jac = corners_jacobian(h, length, width)
    eps = 1e-6
    for k, (dx, dy, dh) in enumerate(np.eye(3) * eps):
        plus = corners(x + dx, y + dy, h + dh, length, width)
        minus = corners(x - dx, y - dy, h - dh, length, width)
        np.testing.assert_allclose(jac[..., k], (plus - minus) / (2 * eps), atol=1e-7)


def test_corners_are_the_box() -> None:
    c = corners(np.array(1.0), np.array(2.0), np.array(np.pi / 2), np.array(4.0), np.array(2.0))
    np.testing.assert_allclose(c, [[0.0, 4.0], [2.0, 4.0], [2.0, 0.0], [0.0, 0.0]], atol=1e-12)


def test_corner_rmse_equals_the_four_corner_definition() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(100, 3)) * [3, 3, 4]
    b = a + rng.normal(size=(100, 3)) * [0.3, 0.3, 1.0]
    length, width = rng.uniform(3, 6, 100), rng.uniform(1.5, 2.5, 100)
    ca = corners(a[:, 0], a[:, 1], a[:, 2], length, width)
    cb = corners(b[:, 0], b[:, 1], b[:, 2], length, width)
    literal = np.sqrt(((ca - cb) ** 2).sum(-1).mean(-1))
    np.testing.assert_allclose(corner_rmse(a, b, length, width), literal, rtol=1e-10)
    # periodic in heading: a full turn is no error
    np.testing.assert_allclose(corner_rmse(a, a + [0, 0, 2 * np.pi], length, width), 0, atol=1e-12)


def test_rollout_is_repeated_step() -> None:
    state, action, wb = _random_inputs(8, 4)
    actions = np.repeat(action[:, None], 5, axis=1)
    states = rollout(state, actions, wb, DT, RF)
    s = state
    for t in range(5):
        s = step(s, actions[:, t], wb, DT, RF)
        np.testing.assert_allclose(states[:, t + 1], s)


def test_closed_form_inverse_recovers_heading_and_speed_changes() -> None:
    params = BicycleParams()
    state, action, wb = _random_inputs(40, 5)
    state[:, 3] = np.abs(state[:, 3]) + 7.0  # keeps moving: 20 steps at -4 m/s^2 lose 5.3 m/s
    actions = np.repeat(params.clip(action * 0.5)[:, None], 20, axis=1)
    states = rollout(state, actions, wb, DT, RF)
    np.testing.assert_allclose(closed_form_inverse(states, wb, DT, params), actions, atol=1e-9)


def test_signed_speed_is_negative_when_reversing() -> None:
    h = np.array([0.3, 0.3])
    v = signed_speed(np.array([2.0, -2.0]) * np.cos(h), np.array([2.0, -2.0]) * np.sin(h), h)
    np.testing.assert_allclose(v, [2.0, -2.0])


@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_bicycle_clip_respects_bounds(bad: float) -> None:
    p = BicycleParams(max_steer_rad=0.5, min_accel_mps2=-6, max_accel_mps2=3)
    out = p.clip(np.array([[10.0, 10.0], [-10.0, -10.0], [bad, bad]]))
    assert (out >= p.lower()).all() and (out <= p.upper()).all()


def test_torch_step_equals_numpy_step() -> None:
    import torch

    from bcsac.dynamics import step_torch

    state, action, wb = _random_inputs(300, 6)
    ours = step_torch(
        torch.from_numpy(state), torch.from_numpy(action), torch.from_numpy(wb), DT, RF
    )
    np.testing.assert_allclose(ours.numpy(), step(state, action, wb, DT, RF), rtol=0, atol=1e-12)
    as_f32 = step_torch(
        torch.from_numpy(state).float(),
        torch.from_numpy(action).float(),
        torch.from_numpy(wb).float(),
        DT,
        RF,
    )
    np.testing.assert_allclose(as_f32.numpy(), step(state, action, wb, DT, RF), atol=1e-4)


def test_braking_stops_the_car_and_never_reverses() -> None:
    """No reversing: v' >= 0 after every step, and a step that would overshoot stops exactly."""
    import torch

    from bcsac.dynamics import step_torch

    state, action, wb = _random_inputs(500, 7)
    nxt = step(state, action, wb, DT, RF)
    assert (nxt[:, 3] >= 0).all()
    ours = step_torch(
        torch.from_numpy(state), torch.from_numpy(action), torch.from_numpy(wb), DT, RF
    )
    assert (ours[:, 3] >= 0).all()
    # 0.3 m/s braking at -8 m/s^2 would reach -0.23 m/s: it stops, having rolled v dt / 2
    one = step(np.array([0.0, 0.0, 0.0, 0.3]), np.array([0.0, -8.0]), np.array(2.88), DT, RF)
    np.testing.assert_allclose(one, [0.5 * 0.3 * DT, 0.0, 0.0, 0.0], atol=1e-12)
    # stopped and braking: stays put
    still = step(np.array([1.0, 2.0, 0.5, 0.0]), np.array([0.2, -3.0]), np.array(2.88), DT, RF)
    np.testing.assert_allclose(still, [1.0, 2.0, 0.5, 0.0], atol=1e-12)


def test_the_clamp_does_not_bind_on_forward_trajectories() -> None:
    """Where v + a dt >= 0 the step is the plain bicycle (inverse dynamics fits stay exact)."""
    state, action, wb = _random_inputs(300, 8)
    state[:, 3] = np.abs(state[:, 3]) + 1.0
    action[:, 1] = np.maximum(action[:, 1], -state[:, 3] / DT)
    _, _, fa = step_with_jacobians(state, action, wb, DT, RF)
    assert fa is not None and (fa[:, 3, 1] == DT).all()
