"""Per-step and per-episode metrics on hand-built scenes, and the top-k candidate shortcut."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bcsac.sim.config import SimConfig
from bcsac.sim.geometry import RoadEdges, box_corners, box_distance, boxes_overlap
from bcsac.sim.metrics import (
    EpisodeMetrics,
    StepMetrics,
    episode_metrics,
    progress_ratio,
    stack_steps,
    step_metrics,
    summarize,
)

F64 = torch.float64
ROAD = np.array([[-10.0, -5.0], [10.0, -5.0], [10.0, 5.0], [-10.0, 5.0]])  # CCW, 20 x 10 m


def t64(x: object) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def road(batch: int, vertices: np.ndarray = ROAD) -> RoadEdges:
    a = t64(vertices)[None].expand(batch, -1, -1)
    b = t64(np.roll(vertices, -1, 0))[None].expand(batch, -1, -1)
    return RoadEdges(a, b, torch.ones(batch, len(vertices), dtype=torch.bool))


def ego(xy: list[list[float]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """B egos at ``xy``, heading 0, 4 x 2 m."""
    n = len(xy)
    return t64(xy), torch.zeros(n, dtype=F64), t64([[4.0, 2.0]] * n)


def agents(xy: list[list[list[float]]], valid: list[list[bool]]) -> tuple[torch.Tensor, ...]:
    """Agents (B, A) at ``xy``, heading 0, 4 x 2 m."""
    pos = t64(xy)
    return (
        pos,
        torch.zeros(pos.shape[:2], dtype=F64),
        torch.full_like(pos, 2.0) * t64([2, 1]),
        torch.tensor(valid),
    )


def test_collision_near_miss_and_distance() -> None:
    ax, ah, asz, av = agents(
        [
            [[4.5, 0.0], [50.0, 50.0]],  # 0.5 m gap ahead: near miss
            [[3.0, 0.5], [50.0, 50.0]],  # overlapping: collision (and near miss)
            [[0.0, 0.0], [1.0, 0.0]],  # overlapping but invalid: nothing
            [[4.0, 0.0], [0.0, 2.0]],
        ],  # touching ahead and beside: no collision, distance 0
        [[True, True], [True, False], [False, False], [True, True]],
    )
    m = step_metrics(*ego([[0.0, 0.0]] * 4), ax, ah, asz, av, road(4), SimConfig())
    assert m.collision.tolist() == [False, True, False, False]
    np.testing.assert_allclose(m.min_distance_m.numpy(), [0.5, 0.0, math.inf, 0.0], atol=1e-12)
    assert m.near_miss.tolist() == [True, True, False, True]
    assert m.min_distance_m.dtype == F64 and m.collision.dtype == torch.bool


def test_no_agent_slots() -> None:
    empty = torch.zeros(2, 0, 2, dtype=F64)
    m = step_metrics(
        *ego([[0.0, 0.0]] * 2),
        empty,
        empty[..., 0],
        empty,
        torch.zeros(2, 0, dtype=torch.bool),
        road(2),
        SimConfig(),
    )
    assert not m.collision.any() and torch.isinf(m.min_distance_m).all()


def test_offroad_inside_straddling_outside() -> None:
    ax, ah, asz, av = agents([[[50.0, 50.0]]] * 4, [[False]] * 4)
    xy = [[0.0, 0.0], [0.0, 4.5], [0.0, 8.0], [8.0, 4.0]]
    m = step_metrics(*ego(xy), ax, ah, asz, av, road(4), SimConfig())
    # inside: 4 m from the long edges; straddling by 0.5 m; outside, farthest corner 4 m out;
    # a corner exactly on the corner of the road: on the boundary is not off-road
    np.testing.assert_allclose(m.edge_distance_m.numpy(), [-4.0, 0.5, 4.0, 0.0], atol=1e-12)
    assert m.offroad.tolist() == [False, True, True, False]
    none = RoadEdges(road(4).edge_a, road(4).edge_b, torch.zeros(4, 4, dtype=torch.bool))
    m = step_metrics(*ego(xy), ax, ah, asz, av, none, SimConfig())
    assert m.offroad.all() and torch.isinf(m.edge_distance_m).all()


def test_indexed_edges_and_scene_like_argument() -> None:
    """The grid index (here one cell listing every edge) and a Scene-like object give the same
    metrics as the full scan."""
    full = road(3)
    cells = torch.arange(4).reshape(1, 1, 4).expand(3, 1, 4)
    indexed = RoadEdges(
        full.edge_a, full.edge_b, full.edge_valid, torch.zeros(3, 2, dtype=F64), 50.0, (1, 1), cells
    )
    scene = SimpleNamespace(
        edge_a=full.edge_a,
        edge_b=full.edge_b,
        edge_valid=full.edge_valid,
        grid_origin=indexed.grid_origin,
        grid_cell_m=50.0,
        grid_shape=(1, 1),
        edge_cells=cells,
    )
    ax, ah, asz, av = agents([[[5.0, 0.0]]] * 3, [[True]] * 3)
    args = (*ego([[0.0, 0.0], [0.0, 4.5], [3.0, -3.9]]), ax, ah, asz, av)
    ref = step_metrics(*args, full, SimConfig())
    for edges in (indexed, scene):
        got = step_metrics(*args, edges, SimConfig())  # type: ignore[arg-type]
        for f in dataclasses.fields(StepMetrics):
            torch.testing.assert_close(getattr(got, f.name), getattr(ref, f.name))


def random_scene(rng: np.random.Generator, batch: int, n_agents: int, near: int):
    """Agents spread over 200 x 200 m, plus up to ``near`` of them moved next to the ego."""
    xy = rng.uniform(-100, 100, size=(batch, n_agents, 2))
    close = rng.integers(0, near + 1, size=batch)
    for b in range(batch):
        xy[b, : close[b]] = rng.uniform(-6, 6, size=(close[b], 2))
    heading = rng.uniform(-np.pi, np.pi, size=(batch, n_agents))
    size = rng.uniform([3.0, 1.5], [12.0, 3.0], size=(batch, n_agents, 2))
    valid = rng.uniform(size=(batch, n_agents)) > 0.1
    ego_pose = (
        t64(rng.normal(size=(batch, 2))),
        t64(rng.uniform(-np.pi, np.pi, batch)),
        t64(rng.uniform([4.0, 1.8], [5.5, 2.2], size=(batch, 2))),
    )
    return ego_pose, (t64(xy), t64(heading), t64(size), torch.as_tensor(valid))


def test_top_k_shortcut_equals_all_pairs_when_few_are_near() -> None:
    rng = np.random.default_rng(4)
    (exy, eh, esz), (axy, ah, asz, av) = random_scene(rng, 300, 60, near=6)
    args = (exy, eh, esz, axy, ah, asz, av, road(300))
    cfg = SimConfig(exact_candidates=8)
    fast = step_metrics(*args, cfg)
    exact = step_metrics(*args, dataclasses.replace(cfg, exact_candidates=60))
    # brute force for the all-pairs reference itself
    ego_c = box_corners(exy, eh, esz)[:, None]
    ag_c = box_corners(axy, ah, asz)
    pair = torch.where(av, box_distance(ego_c, ag_c), torch.inf)
    torch.testing.assert_close(exact.min_distance_m, pair.amin(-1), rtol=0, atol=1e-9)
    assert torch.equal(exact.collision, (boxes_overlap(ego_c, ag_c) & av).any(-1))
    assert exact.collision.any() and exact.near_miss.any() and not exact.collision.all()
    assert torch.equal(fast.collision, exact.collision)
    assert torch.equal(fast.near_miss, exact.near_miss)
    torch.testing.assert_close(fast.min_distance_m, exact.min_distance_m, rtol=0, atol=0)


def test_top_k_shortcut_guarantee_with_many_near() -> None:
    """With more than k agents near, the reported distance is never below the true one and is
    exact whenever it is at most the k-th smallest lower bound; a collision is still found when
    at most k agents have a bound <= 0."""
    rng = np.random.default_rng(5)
    (exy, eh, esz), (axy, ah, asz, av) = random_scene(rng, 300, 40, near=40)
    args = (exy, eh, esz, axy, ah, asz, av, road(300))
    k = 4
    fast = step_metrics(*args, SimConfig(exact_candidates=k))
    exact = step_metrics(*args, SimConfig(exact_candidates=40))
    bound = (
        (axy - exy[:, None]).norm(dim=-1) - 0.5 * esz.norm(dim=-1)[:, None] - 0.5 * asz.norm(dim=-1)
    )
    bound = torch.where(av, bound, torch.inf)
    kth = bound.sort(-1).values[:, k - 1]
    assert (fast.min_distance_m >= exact.min_distance_m).all()
    sure = fast.min_distance_m <= kth
    torch.testing.assert_close(fast.min_distance_m[sure], exact.min_distance_m[sure])
    few_touching = (bound <= 0).sum(-1) <= k
    assert torch.equal(fast.collision[few_touching], exact.collision[few_touching])


def steps(collision: list[list[int]], offroad: list[list[int]], near: list[list[int]]):
    c = torch.tensor(collision, dtype=torch.bool)
    per_t = [
        StepMetrics(
            collision=c[:, t],
            min_distance_m=torch.where(c[:, t], 0.0, 5.0).double(),
            near_miss=torch.tensor(near, dtype=torch.bool)[:, t],
            offroad=torch.tensor(offroad, dtype=torch.bool)[:, t],
            edge_distance_m=torch.full((c.shape[0],), -1.0, dtype=F64),
        )
        for t in range(c.shape[1])
    ]
    return stack_steps(per_t)


def test_episode_metrics() -> None:
    per_step = steps(
        collision=[[0, 0, 0, 0], [0, 0, 1, 1], [0, 0, 0, 0], [0, 0, 0, 1]],
        offroad=[[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]],
        near=[[0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 0], [0, 0, 0, 1]],
    )
    assert per_step.collision.shape == (4, 4)
    progress = t64([50.0, 10.0, 0.0, 25.0])
    ep = episode_metrics(per_step, progress, t64([50.0, 40.0, 30.0, 50.0]))
    assert ep.collision.tolist() == [False, True, False, True]
    assert ep.offroad.tolist() == [False, True, False, False]
    assert ep.near_miss.tolist() == [True, True, False, True]
    assert ep.failure.tolist() == [False, True, False, True]
    assert ep.first_failure_step.tolist() == [-1, 1, -1, 3]
    assert ep.first_failure_step.dtype == torch.int64
    np.testing.assert_allclose(ep.progress_ratio.numpy(), [1.0, 0.25, 0.0, 0.5])
    # an episode that ended after step 2 does not count its later steps
    valid = torch.tensor([[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 0]]).bool()
    ep = episode_metrics(per_step, progress, progress, step_valid=valid)
    assert ep.failure.tolist() == [False, True, False, False]
    assert ep.first_failure_step.tolist() == [-1, 1, -1, -1]
    assert ep.near_miss.tolist() == [True, True, False, False]
    np.testing.assert_allclose(ep.progress_ratio.numpy(), [1.0, 1.0, 1.0, 1.0])  # 0 of 0: 1


def test_progress_ratio_when_the_expert_barely_moves() -> None:
    got = progress_ratio(
        t64([60.0, 0.0, 0.3, -0.8, 3.0, -4.0, 2.0]), t64([60.0, 60.0, 0.5, 0.0, 0.5, 0.2, 1.0])
    )
    np.testing.assert_allclose(got.numpy(), [1.0, 0.0, 1.0, 1.0, 3.0, -4.0, 2.0])


def test_summarize() -> None:
    b = torch.tensor
    ep = EpisodeMetrics(
        collision=b([True, False, False, False]),
        offroad=b([True, True, False, False]),
        near_miss=b([True, False, True, False]),
        failure=b([True, True, False, False]),
        first_failure_step=b([3, 7, -1, -1]),
        progress_ratio=b([0.5, 1.0, 1.0, 1.5]),
    )
    assert summarize(ep) == {
        "episodes": 4.0,
        "failure_pct": 50.0,
        "collision_pct": 25.0,
        "offroad_pct": 50.0,
        "near_miss_pct": 50.0,
        "progress_ratio_mean": 1.0,
    }


@pytest.mark.parametrize("device, dtype", [("cpu", torch.float32), ("meta", F64)])
def test_device_and_dtype_follow_the_inputs(device: str, dtype: torch.dtype) -> None:
    """Nothing is pinned to the CPU: the 'meta' device fails on a tensor made elsewhere."""
    z = torch.zeros(3, 5, 2, dtype=dtype, device=device)
    edges = RoadEdges(z, z + 1, torch.ones(3, 5, dtype=torch.bool, device=device))
    m = step_metrics(
        z[:, 0],
        z[:, 0, 0],
        z[:, 0] + 2,
        z,
        z[..., 0],
        z + 2,
        torch.ones(3, 5, dtype=torch.bool, device=device),
        edges,
        SimConfig(),
    )
    for f in dataclasses.fields(StepMetrics):
        value = getattr(m, f.name)
        assert value.device.type == device and value.shape == (3,)
    assert m.min_distance_m.dtype == dtype and m.edge_distance_m.dtype == dtype
    ep = episode_metrics(stack_steps([m, m]), z[:, 0, 0], z[:, 0, 0] + 5)
    assert ep.first_failure_step.device.type == device and ep.progress_ratio.dtype == dtype
