"""The reward of docs/metrics.md ("The reward") at chosen distances, its binary variant, weights
and progress."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bcsac.sim.config import RewardConfig
from bcsac.sim.metrics import StepMetrics
from bcsac.sim.rewards import reward, reward_terms

F64 = torch.float64


def step(min_distance: list[float], edge_distance: list[float]) -> StepMetrics:
    d = torch.tensor(min_distance, dtype=F64)
    e = torch.tensor(edge_distance, dtype=F64)
    return StepMetrics(
        collision=d == 0.0,
        min_distance_m=d,
        near_miss=d < 1.0,
        offroad=e > 0.0,
        edge_distance_m=e,
        rear_collision=d < 0.0,
    )


def test_collision_term() -> None:
    """R_collision = min(d - 1, 0): 0.3 m -> -0.7; touching or colliding -> -1; >= 1 m -> 0."""
    s = step([0.3, 0.0, 1.0, 2.5, math.inf], [-5.0] * 5)
    np.testing.assert_allclose(
        reward_terms(s, RewardConfig()).collision.numpy(), [-0.7, -1.0, 0.0, 0.0, 0.0]
    )


def test_offroad_term() -> None:
    """R_off-road = clip(-1 - d_to_edge, -2, 0): -3 -> 0, -0.5 -> -0.5 (still on the road),
    -1 -> 0, 0 -> -1, +2 -> -3 clipped to -2, no edge near (+inf) -> -2."""
    s = step([5.0] * 6, [-3.0, -0.5, -1.0, 0.0, 2.0, math.inf])
    np.testing.assert_allclose(
        reward_terms(s, RewardConfig()).offroad.numpy(), [0.0, -0.5, 0.0, -1.0, -2.0, -2.0]
    )


def test_reward_sums_the_weighted_terms() -> None:
    s = step([0.3, 0.3, 5.0, 0.0], [-3.0, -0.5, 2.0, 0.5])
    np.testing.assert_allclose(
        reward(s, torch.zeros(4, dtype=F64), RewardConfig()).numpy(), [-0.7, -1.2, -2.0, -2.5]
    )
    cfg = RewardConfig(collision_weight=1.5, offroad_weight=0.5)
    np.testing.assert_allclose(
        reward(s, torch.zeros(4, dtype=F64), cfg).numpy(), [-1.05, -1.3, -1.0, -2.25]
    )
    cfg = RewardConfig(collision_offset_m=2.0, offroad_offset_m=0.0, offroad_min=-1.0)
    np.testing.assert_allclose(
        reward(s, torch.zeros(4, dtype=F64), cfg).numpy(), [-1.7, -1.7, -1.0, -2.5]
    )


def test_progress_term() -> None:
    s = step([5.0, 0.3], [-3.0, -3.0])
    progress = torch.tensor([1.5, -0.5], dtype=F64)
    np.testing.assert_allclose(reward(s, progress, RewardConfig()).numpy(), [0.0, -0.7])
    cfg = RewardConfig(progress_weight=0.1)
    np.testing.assert_allclose(reward(s, progress, cfg).numpy(), [0.15, -0.75])


def test_binary_reward() -> None:
    s = step([0.0, 0.3, 5.0, 5.0], [-3.0, -0.5, 0.2, -2.0])  # collision, near, off-road, clear
    got = reward(s, torch.ones(4, dtype=F64), RewardConfig(binary=True))
    np.testing.assert_allclose(got.numpy(), [-1.0, 0.0, -1.0, 0.0])
    both = step([0.0], [3.0])
    assert float(reward(both, torch.zeros(1, dtype=F64), RewardConfig(binary=True))[0]) == -1.0
    cfg = RewardConfig(binary=True, progress_weight=0.5)
    np.testing.assert_allclose(
        reward(s, torch.ones(4, dtype=F64), cfg).numpy(), [-0.5, 0.5, -0.5, 0.5]
    )


@pytest.mark.parametrize("device, dtype", [("cpu", torch.float32), ("meta", F64)])
def test_device_and_dtype_follow_the_inputs(device: str, dtype: torch.dtype) -> None:
    z = torch.zeros(3, dtype=dtype, device=device)
    s = StepMetrics(z == 0, z, z == 0, z > 0, z, z < 0)
    for cfg in (RewardConfig(), RewardConfig(binary=True, progress_weight=0.1)):
        r = reward(s, z, cfg)
        assert r.device.type == device and r.dtype == dtype and r.shape == (3,)
