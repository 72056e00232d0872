"""The per-step fast path equals the reference metrics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bcsac.sim.config import SimConfig
from bcsac.sim.env import evaluate_pose, evaluate_pose_reference
from bcsac.sim.scene import Scene


def _poses(scene: Scene, t: int, jitter_m: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pose = scene.ego_log[:, t, :3].clone()
    pose[:, :2] += torch.randn(pose[:, :2].shape, generator=g, dtype=pose.dtype) * jitter_m
    pose[:, 2] += torch.randn(pose.shape[0], generator=g, dtype=pose.dtype) * 0.3
    return pose


@pytest.mark.parametrize("jitter_m", [0.0, 1.5, 4.0])
def test_fast_metrics_equal_the_reference_on_synthetic_scenes(
    train_scene: Scene, jitter_m: float
) -> None:
    cfg = SimConfig(exact_candidates=10_000)  # the reference checks every agent exactly
    seen = {"collision": 0, "offroad": 0, "near": 0}
    for t in (1, 40, 90, 150):
        for seed in range(3):
            pose = _poses(train_scene, t, jitter_m, seed)
            # put some egos on top of an agent to get collisions
            fast = evaluate_pose(train_scene, t, pose, cfg)
            ref = evaluate_pose_reference(train_scene, t, pose, cfg)
            assert torch.equal(fast.collision, ref.collision)
            assert torch.equal(fast.offroad, ref.offroad)
            assert torch.equal(fast.near_miss, ref.near_miss)
            finite = torch.isfinite(ref.min_distance_m)
            assert torch.equal(torch.isfinite(fast.min_distance_m), finite)
            exact = ref.min_distance_m < cfg.exact_within_m  # beyond it: a lower bound
            np.testing.assert_allclose(
                fast.min_distance_m[exact].numpy(), ref.min_distance_m[exact].numpy(), atol=1e-4
            )
            far = finite & ~exact
            assert (fast.min_distance_m[far] <= ref.min_distance_m[far] + 1e-4).all()
            assert (fast.min_distance_m[far] >= cfg.exact_within_m - 1e-4).all()
            near = ref.edge_distance_m.abs() < 10
            np.testing.assert_allclose(
                fast.edge_distance_m[near].numpy(), ref.edge_distance_m[near].numpy(), atol=1e-4
            )
            seen["collision"] += int(ref.collision.sum())
            seen["offroad"] += int(ref.offroad.sum())
            seen["near"] += int(ref.near_miss.sum())
    if jitter_m >= 4.0:
        assert seen["offroad"] > 0


def test_fast_metrics_see_collisions(train_scene: Scene) -> None:
    """Egos placed on an agent's box collide in both implementations."""
    t = 50
    valid = train_scene.agent_valid[:, :, t]
    assert valid.any(dim=1).all()
    first = valid.float().argmax(dim=1)
    rows = torch.arange(train_scene.batch_size)
    pose = torch.stack(
        [
            train_scene.agent_xy[rows, first, t, 0] + 0.5,
            train_scene.agent_xy[rows, first, t, 1],
            train_scene.agent_heading[rows, first, t] + 0.2,
        ],
        dim=-1,
    )
    cfg = SimConfig()
    fast = evaluate_pose(train_scene, t, pose, cfg)
    ref = evaluate_pose_reference(train_scene, t, pose, cfg)
    assert fast.collision.all() and ref.collision.all()
    assert (fast.min_distance_m == 0).all()
