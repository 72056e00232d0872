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
            assert torch.equal(fast.rear_collision, ref.rear_collision)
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
    assert torch.equal(fast.rear_collision, ref.rear_collision)
    assert (fast.min_distance_m == 0).all()


@pytest.mark.parametrize(
    "ahead, side, turn_rad, rear",
    [
        ((1.0, -1.0), (0.0, 0.0), 0.0, True),  # the agent's nose 1 m into the ego's tail
        ((-1.0, 1.0), (0.0, 0.0), 0.0, False),  # the ego's nose 1 m into the agent's tail
        ((0.0, 0.0), (1.0, -1.0), 0.0, False),  # side by side, 1 m overlap: beside
        ((1.0, -1.5), (0.0, 0.8), 0.3, True),  # from behind, offset and turned: still rear
    ],
)
def test_fast_rear_collision_equals_the_reference(
    train_scene: Scene,
    ahead: tuple[float, float],
    side: tuple[float, float],
    turn_rad: float,
    rear: bool,
) -> None:
    """Egos put in contact with an agent from behind, in front and beside: the rear sector of the
    fast path and of the reference agree, and with the geometry. The ego centre is ``ahead[0] *
    (half lengths) + ahead[1]`` ahead of the agent's and ``side[0] * (half widths) + side[1]``
    to its left, in the agent's frame."""
    t, scene = 50, train_scene
    first = scene.agent_valid[:, :, t].float().argmax(dim=1)
    rows = torch.arange(scene.batch_size)
    heading = scene.agent_heading[rows, first, t]
    half = 0.5 * (scene.agent_size[rows, first] + scene.ego_size)  # (B, 2)
    u = ahead[0] * half[:, 0] + ahead[1]
    v = side[0] * half[:, 1] + side[1]
    cos_h, sin_h = heading.cos(), heading.sin()
    xy = scene.agent_xy[rows, first, t] + torch.stack(
        [cos_h * u - sin_h * v, sin_h * u + cos_h * v], -1
    )
    pose = torch.cat([xy, (heading + turn_rad)[:, None]], -1)
    cfg = SimConfig(exact_candidates=10_000)
    fast = evaluate_pose(scene, t, pose, cfg)
    ref = evaluate_pose_reference(scene, t, pose, cfg)
    assert fast.collision.all() and ref.collision.all()
    assert torch.equal(fast.rear_collision, ref.rear_collision)
    if rear:  # another agent touching the ego as well would make it not a rear collision
        assert ref.rear_collision.float().mean() > 0.5
    else:
        assert not ref.rear_collision.any()
