"""Per-step and per-episode metrics on hand-built scenes, and the top-k candidate shortcut."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bcsac.schema import LightState
from bcsac.sim.config import SimConfig
from bcsac.sim.geometry import RoadEdges, RouteTable, box_corners, box_distance, boxes_overlap
from bcsac.sim.metrics import (
    EVENTS,
    EpisodeMetrics,
    StepMetrics,
    episode_metrics,
    lights_on_route,
    progress_ratio,
    rate_summary,
    red_light_steps,
    route_projection,
    stack_steps,
    step_metrics,
    summarize,
    wilson_interval,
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


def steps(
    collision: list[list[int]],
    offroad: list[list[int]],
    near: list[list[int]],
    rear: list[list[int]] | None = None,
):
    c = torch.tensor(collision, dtype=torch.bool)
    r = torch.zeros_like(c) if rear is None else torch.tensor(rear, dtype=torch.bool) & c
    per_t = [
        StepMetrics(
            collision=c[:, t],
            min_distance_m=torch.where(c[:, t], 0.0, 5.0).double(),
            near_miss=torch.tensor(near, dtype=torch.bool)[:, t],
            offroad=torch.tensor(offroad, dtype=torch.bool)[:, t],
            edge_distance_m=torch.full((c.shape[0],), -1.0, dtype=F64),
            rear_collision=r[:, t],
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


def test_progress_ratio_when_the_expert_barely_moves_and_clipping() -> None:
    got = progress_ratio(
        t64([60.0, 0.0, 0.3, -0.8, 3.0, -4.0, 2.0, 150.0, -10.0]),
        t64([60.0, 60.0, 0.5, 0.0, 0.5, 0.2, 1.0, 50.0, 50.0]),
    )
    # 3 m where the expert crept 0.5 m would be 3, 150 m of 50 m 3: both clipped to 2; reversing
    # (-4 m, -10 m) clips to 0
    np.testing.assert_allclose(got.numpy(), [1.0, 0.0, 1.0, 1.0, 2.0, 0.0, 2.0, 2.0, 0.0])


def episodes(**values: list) -> EpisodeMetrics:
    """Hand-made episode metrics: the given fields, the rest False / 0 (progress 10 m of 10 m)."""
    n = len(next(iter(values.values())))
    base: dict[str, torch.Tensor] = {
        f.name: torch.zeros(n, dtype=torch.bool) for f in dataclasses.fields(EpisodeMetrics)
    }
    base.update(
        first_failure_step=torch.full((n,), -1),
        progress_m=torch.full((n,), 10.0, dtype=F64),
        expert_progress_m=torch.full((n,), 10.0, dtype=F64),
    )
    base.update({k: torch.tensor(v) for k, v in values.items()})
    base["progress_ratio"] = progress_ratio(base["progress_m"], base["expert_progress_m"])
    base["expert_static"] = base["expert_progress_m"] < 1.0
    return EpisodeMetrics(**base)


def test_summarize() -> None:
    ep = episodes(
        collision=[True, False, False, False],
        at_fault_collision=[True, False, False, False],
        offroad=[True, True, False, False],
        near_miss=[True, False, True, False],
        failure=[True, True, False, False],
        first_failure_step=[3, 7, -1, -1],
        progress_m=[5.0, 10.0, 10.0, 15.0],
    )
    got = summarize(ep)
    lo, hi = wilson_interval(2, 4)
    assert got["episodes"] == 4.0
    assert list(got)[1:5] == ["failure_pct", "failure_pct_lo", "failure_pct_hi", "failure_count"]
    assert got["failure_pct"] == 50.0 and got["failure_count"] == 2.0
    assert (got["failure_pct_lo"], got["failure_pct_hi"]) == (100.0 * lo, 100.0 * hi)
    assert got["collision_pct"] == 25.0 and got["at_fault_pct"] == 25.0
    assert got["rear_ended_pct"] == 0.0 and got["rear_ended_pct_lo"] == 0.0
    assert got["offroad_pct"] == 50.0 and got["near_miss_pct"] == 50.0
    assert got["red_light_pct"] == 0.0 and got["red_light_pct_hi"] == pytest.approx(48.99, abs=0.01)
    assert got["progress_ratio_mean"] == 1.0 and got["progress_total_ratio"] == 1.0
    assert got["progress_m_sum"] == 40.0 and got["expert_progress_m_sum"] == 40.0
    assert got["expert_static"] == 0.0 and math.isnan(got["expert_static_moved_pct"])
    keys = {f"{k}{s}" for k, _ in EVENTS for s in ("_pct", "_pct_lo", "_pct_hi", "_count")}
    assert keys <= set(got)
    empty = summarize(EpisodeMetrics.empty())
    assert empty["episodes"] == 0.0 and math.isnan(empty["failure_pct"])
    assert math.isnan(empty["progress_ratio_mean"]) and math.isnan(empty["progress_total_ratio"])


def test_progress_total_and_static_segments() -> None:
    """Segments where the expert moved < 1 m are counted apart and left out of the mean ratio;
    the total ratio is the sum of the policy's metres over the expert's."""
    ep = episodes(
        progress_m=[30.0, 10.0, 25.0, 0.5, 8.0],
        expert_progress_m=[40.0, 20.0, 10.0, 0.2, 0.0],
    )
    assert ep.expert_static.tolist() == [False, False, False, True, True]
    np.testing.assert_allclose(ep.progress_ratio.numpy(), [0.75, 0.5, 2.0, 1.0, 2.0])  # 2.5 -> 2
    got = summarize(ep)
    assert got["progress_ratio_mean"] == pytest.approx((0.75 + 0.5 + 2.0) / 3)
    assert got["progress_ratio_segments"] == 3.0 and got["expert_static"] == 2.0
    assert got["progress_total_ratio"] == pytest.approx(73.5 / 70.2)
    assert got["progress_m_sum"] == pytest.approx(73.5)
    assert got["expert_progress_m_sum"] == pytest.approx(70.2)
    assert got["expert_static_moved_count"] == 1.0 and got["expert_static_moved_pct"] == 50.0


def test_wilson_interval_hand_computed() -> None:
    """Wilson: centre (p + z^2/2n) / (1 + z^2/n), half width z sqrt(p(1-p)/n + z^2/4n^2) /
    (1 + z^2/n), z = 1.96."""
    assert wilson_interval(5, 10) == pytest.approx((0.236590, 0.763410), abs=1e-6)
    # 0 of 10: (0, z^2 / (n + z^2)) = (0, 3.8416 / 13.8416)
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.277540, abs=1e-6))
    assert wilson_interval(10, 10) == (pytest.approx(0.722460, abs=1e-6), 1.0)
    # 1 of 4: centre 0.7302 / 1.9604 = 0.372475, half 1.96 sqrt(0.046875 + 0.060025) / 1.9604
    assert wilson_interval(1, 4) == pytest.approx((0.045586, 0.699364), abs=1e-6)
    assert wilson_interval(81, 263) == pytest.approx((0.255288, 0.366211), abs=1e-6)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)
    r = rate_summary("x", 1, 4)
    assert r == {
        "x_pct": 25.0,
        "x_pct_lo": pytest.approx(4.5586, abs=1e-4),
        "x_pct_hi": pytest.approx(69.9364, abs=1e-4),
        "x_count": 1.0,
    }


# ----------------------------------------------------------------------------- at fault


def contact(xy: list[float], heading: float = 0.0) -> StepMetrics:
    """One step: the 4 x 2 m ego at the origin (heading 0) and one 4 x 2 m agent at ``xy``."""
    ax, ah, asz, av = agents([[xy]], [[True]])
    return step_metrics(*ego([[0.0, 0.0]]), ax, ah + heading, asz, av, road(1), SimConfig())


@pytest.mark.parametrize(
    "xy, heading, rear",
    [
        ([3.5, 0.0], 0.0, False),  # the ego's nose 0.5 m into the agent's tail: front
        ([-3.5, 0.0], 0.0, True),  # the agent's nose 0.5 m into the ego's tail: rear
        ([-3.5, 1.5], 0.0, True),  # from behind, offset half a car to the left: rear
        ([0.0, -1.8], 0.0, False),  # side by side, 0.2 m overlap: beside
        ([-1.0, 2.5], math.pi / 2, False),  # a crossing car's nose into the ego's left rear door
        ([-3.0, 0.0], math.pi, True),  # head-on into the tail (a reversing agent): rear
    ],
)
def test_rear_collision_by_contact_direction(xy: list[float], heading: float, rear: bool) -> None:
    m = contact(xy, heading)
    assert m.collision.item() and m.rear_collision.item() == rear


def test_rear_collision_needs_every_contact_behind() -> None:
    ax, ah, asz, av = agents([[[-3.5, 0.0], [3.5, 0.0]]], [[True, True]])
    both = step_metrics(*ego([[0.0, 0.0]]), ax, ah, asz, av, road(1), SimConfig())
    assert both.collision.item() and not both.rear_collision.item()
    av[0, 1] = False  # the one ahead is not there: only the rear contact is left
    rear = step_metrics(*ego([[0.0, 0.0]]), ax, ah, asz, av, road(1), SimConfig())
    assert rear.rear_collision.item()
    none = contact([10.0, 0.0])
    assert not none.collision.item() and not none.rear_collision.item()


def test_at_fault_split_at_the_first_collision_step() -> None:
    per_step = steps(
        collision=[[0, 1, 1, 0], [0, 1, 1, 0], [0, 0, 1, 1], [0, 1, 0, 0], [0, 0, 0, 0]],
        offroad=[[0] * 4] * 5,
        near=[[0] * 4] * 5,
        rear=[[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1], [0, 1, 0, 0], [0, 0, 0, 0]],
    )
    speed = t64([[5.0] * 4, [5.0] * 4, [5.0] * 4, [-1.0] * 4, [5.0] * 4])
    ep = episode_metrics(per_step, t64([10.0] * 5), t64([10.0] * 5), ego_speed_mps=speed)
    # 0: rear contact first (then a front one): rear-ended; 1: front first: at fault; 2: rear;
    # 3: rear contact while reversing: at fault; 4: no collision
    assert ep.collision.tolist() == [True, True, True, True, False]
    assert ep.rear_ended.tolist() == [True, False, True, False, False]
    assert ep.at_fault_collision.tolist() == [False, True, False, True, False]
    assert torch.equal(ep.collision, ep.at_fault_collision | ep.rear_ended)
    no_speed = episode_metrics(per_step, t64([10.0] * 5), t64([10.0] * 5))
    assert no_speed.rear_ended.tolist() == [True, False, True, True, False]


# ----------------------------------------------------------------------------- red lights


def light_scene(light_xy: list[list[float]], valid: list[bool]) -> SimpleNamespace:
    """One segment: a straight route along y = 0 from x = 0 to 100 m and lights at ``light_xy``."""
    xs = torch.arange(0.0, 101.0, 2.0, dtype=F64)
    route_xy = torch.stack([xs, torch.zeros_like(xs)], -1)[None]
    return SimpleNamespace(
        light_xy=t64([light_xy]),
        light_valid=torch.tensor([valid]),
        table=RouteTable.build(route_xy, xs[None], torch.ones(1, len(xs), dtype=torch.bool)),
    )


def test_lights_on_the_route() -> None:
    scene = light_scene([[30.0, 1.5], [30.0, -3.5], [50.0, 0.0], [120.0, 0.0]], [1, 1, 0, 1])
    s, dist = route_projection(scene.table, scene.light_xy)
    np.testing.assert_allclose(s.numpy(), [[30.0, 30.0, 50.0, 100.0]])
    np.testing.assert_allclose(dist.numpy(), [[1.5, 3.5, 0.0, 20.0]])
    s_on, on = lights_on_route(scene, scene.table)  # type: ignore[arg-type]
    assert torch.equal(s_on, s)
    # 1.5 m beside the route: on it; 3.5 m (the next lane): off; invalid; 20 m past its end
    assert on.tolist() == [[True, False, False, False]]


def drive(x_m: list[float], y_m: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(1, K, 2) ego centres along y = y_m and their route arc length (the route is y = 0)."""
    xy = torch.stack([t64(x_m), torch.full((len(x_m),), y_m, dtype=F64)], -1)[None]
    return xy, t64(x_m).clamp(0.0, 100.0)[None]


def test_red_light_running_on_a_hand_built_scene() -> None:
    """The ego drives from x = 26 m to 34 m, 2 m a step, past lights at x = 30 m."""
    red, green = int(LightState.RED), int(LightState.GREEN)
    x = [26.0, 28.0, 30.0, 32.0, 34.0]  # crosses s = 30 between t = 1 and t = 2 (s[2] = 30)
    xy, s = drive(x)
    light_xy = t64([[[30.0, 1.0], [30.0, 1.0], [30.0, -3.5], [40.0, 0.0]]])
    on_route = torch.tensor([[True, True, False, True]])
    states = torch.tensor([[[red] * 5, [green] * 5, [red] * 5, [red] * 5]])
    light_s = t64([[30.0, 30.0, 30.0, 40.0]])
    per_light = []
    for i in range(
        4
    ):  # one light at a time: red on the route / green / off the route / not reached
        keep = torch.arange(4) == i
        per_light.append(
            red_light_steps(xy, s, light_xy, light_s, on_route & keep, states).tolist()
        )
    assert per_light[0] == [[False, True, False, False]]  # step t = 2 (index 1)
    assert per_light[1] == per_light[2] == per_light[3] == [[False] * 4]
    # red only at the crossing step counts; red before it and green at it does not
    turns = torch.tensor([[[red, red, red, green, green]]])
    one = (xy, s, light_xy[:, :1], light_s[:, :1], on_route[:, :1])
    assert red_light_steps(*one, turns).tolist() == [[False, True, False, False]]
    late = torch.tensor([[[red, red, green, red, red]]])
    assert not red_light_steps(*one, late).any()
    # an ego 4 m beside the route (projected onto it, but 5 m from the light) does not run it
    far_xy, far_s = drive(x, y_m=-4.0)
    assert not red_light_steps(far_xy, far_s, *one[2:], turns).any()
    # stopping at the light (s stays below 30) does not run it; reversing back over it does not
    stop_xy, stop_s = drive([26.0, 28.0, 29.5, 29.9, 29.9])
    assert not red_light_steps(stop_xy, stop_s, *one[2:], turns).any()
    back_xy, back_s = drive([32.0, 31.0, 30.0, 29.0, 28.0])
    assert not red_light_steps(back_xy, back_s, *one[2:], turns).any()


def test_red_light_in_episode_metrics() -> None:
    per_step = steps(collision=[[0, 0], [0, 0]], offroad=[[0, 0], [0, 0]], near=[[0, 0], [0, 0]])
    red = torch.tensor([[False, True], [False, False]])
    ep = episode_metrics(per_step, t64([5.0, 5.0]), t64([5.0, 5.0]), red_light=red)
    assert ep.ran_red_light.tolist() == [True, False] and not ep.failure.any()
    valid = torch.tensor([[True, False], [True, True]])  # ended before it ran the light
    ended = episode_metrics(per_step, t64([5.0, 5.0]), t64([5.0, 5.0]), valid, red_light=red)
    assert not ended.ran_red_light.any()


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
