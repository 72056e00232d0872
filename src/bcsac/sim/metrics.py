"""Safety and progress metrics of SPEC section 6, per step and per episode, in torch.

A step is judged from the ego box, the other agents' boxes at that step and the road edges; an
episode from its stacked steps and its route progress. docs/metrics.md defines every field.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch

from bcsac.sim.config import SimConfig
from bcsac.sim.geometry import RoadEdges, box_corners, box_pair
from bcsac.sim.scene import Scene

OFFROAD_TOL_M = 1e-6
"""A corner counts as off the road only when it is more than this beyond the edge, so a corner on
the boundary (up to rounding) is on the road."""
MIN_EXPERT_PROGRESS_M = 1.0
"""Below this expert route progress the ratio is not a quotient (see :func:`progress_ratio`)."""


@dataclass(frozen=True)
class StepMetrics:
    """What happened at one step of B episodes; every field is (B,), or (B, T) once stacked."""

    collision: torch.Tensor
    """bool: the ego box overlaps a valid agent box (touching boxes do not)."""
    min_distance_m: torch.Tensor
    """Distance between the ego box and the nearest valid agent box, 0 when colliding, +inf
    without agents."""
    near_miss: torch.Tensor
    """bool: ``min_distance_m < near_miss_m``; collision steps are near misses too."""
    offroad: torch.Tensor
    """bool: some ego corner is off the drivable surface (``edge_distance_m >``
    :data:`OFFROAD_TOL_M`)."""
    edge_distance_m: torch.Tensor
    """Largest signed road-edge distance over the 4 ego corners: negative on the road, positive
    off-road, +inf where no road edge is near."""


def stack_steps(steps: Sequence[StepMetrics]) -> StepMetrics:
    """T per-step metrics of (B,) -> one with (B, T) fields (time last)."""
    names = [f.name for f in fields(StepMetrics)]
    return StepMetrics(**{n: torch.stack([getattr(s, n) for s in steps], -1) for n in names})


def _agent_lower_bound_m(
    ego_xy: torch.Tensor,
    ego_size: torch.Tensor,
    agent_xy: torch.Tensor,
    agent_size: torch.Tensor,
    agent_valid: torch.Tensor,
) -> torch.Tensor:
    """Cheap lower bound of the ego-agent box distance (B, A): centre distance minus both half
    diagonals; +inf for invalid agents."""
    half_diag_ego = 0.5 * ego_size.norm(dim=-1)[:, None]
    half_diag = 0.5 * agent_size.norm(dim=-1)
    bound = (agent_xy - ego_xy[:, None, :]).norm(dim=-1) - half_diag_ego - half_diag
    return torch.where(agent_valid, bound, torch.full_like(bound, torch.inf))


def agent_proximity(
    ego_pose: torch.Tensor,
    ego_size: torch.Tensor,
    agent_xy: torch.Tensor,
    agent_heading: torch.Tensor,
    agent_size: torch.Tensor,
    bound_m: torch.Tensor,
    candidates: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact overlap and box distance for the ``candidates`` agents with the smallest lower bound
    ``bound_m`` (B, A) (+inf = invalid): ego pose (B, 3: x, y, heading) and size (B, 2) ->
    collision (B,) bool, min distance (B,) (0 when colliding, +inf without a valid agent)."""
    k = min(candidates, bound_m.shape[-1])
    bound_k, idx = torch.topk(bound_m, k, dim=-1, largest=False)
    pick2 = idx[..., None].expand(-1, -1, 2)
    overlap, dist = box_pair(
        ego_pose[:, None, :2],
        ego_pose[:, None, 2],
        ego_size[:, None, :],
        agent_xy.gather(1, pick2),
        agent_heading.gather(1, idx),
        agent_size.gather(1, pick2),
    )  # (B, k)
    valid = torch.isfinite(bound_k)
    dist = torch.where(valid, dist, torch.full_like(bound_k, torch.inf))
    none = bound_m.new_full((bound_m.shape[0], 1), torch.inf)  # keeps the min defined when k == 0
    return (overlap & valid).any(-1), torch.cat([dist, none], -1).amin(-1)


def step_metrics(
    ego_xy: torch.Tensor,
    ego_heading: torch.Tensor,
    ego_size: torch.Tensor,
    agent_xy: torch.Tensor,
    agent_heading: torch.Tensor,
    agent_size: torch.Tensor,
    agent_valid: torch.Tensor,
    edges: RoadEdges | Scene,
    cfg: SimConfig,
) -> StepMetrics:
    """Metrics of one step of B episodes: ego centre (B, 2), heading (B,), (length, width) (B, 2);
    agents at this step (B, A, 2), (B, A), (B, A, 2), valid (B, A); the road edges of the B
    segments: a :class:`RoadEdges` (full scan or indexed), or a :class:`Scene` (its grid index).

    Exact box tests run only for the ``cfg.exact_candidates`` agents nearest by a lower bound
    (centre distance minus the two half diagonals), which is exact whenever at most that many
    agents are within ``near_miss_m`` by the bound (docs/metrics.md)."""
    ego_corners = box_corners(ego_xy, ego_heading, ego_size)  # (B, 4, 2)
    bound = _agent_lower_bound_m(ego_xy, ego_size, agent_xy, agent_size, agent_valid)
    ego_pose = torch.cat([ego_xy, ego_heading[:, None]], -1)
    collision, min_distance = agent_proximity(
        ego_pose, ego_size, agent_xy, agent_heading, agent_size, bound, cfg.exact_candidates
    )
    road = edges if isinstance(edges, RoadEdges) else RoadEdges.from_scene(edges)
    edge_distance = road.signed_distance(ego_corners).amax(-1)
    return StepMetrics(
        collision=collision,
        min_distance_m=min_distance,
        near_miss=min_distance < cfg.near_miss_m,
        offroad=edge_distance > OFFROAD_TOL_M,
        edge_distance_m=edge_distance,
    )


@dataclass(frozen=True)
class EpisodeMetrics:
    """Outcome of B episodes; every field is (B,)."""

    collision: torch.Tensor
    """bool: a collision at some step."""
    offroad: torch.Tensor
    """bool: off-road at some step."""
    near_miss: torch.Tensor
    """bool: a near miss (or collision) at some step."""
    failure: torch.Tensor
    """bool: ``collision | offroad`` (SPEC: the failure rate is the share of these)."""
    first_failure_step: torch.Tensor
    """int64: first step with a collision or off-road, -1 if none."""
    progress_ratio: torch.Tensor
    """Route progress of the policy over the expert's (:func:`progress_ratio`)."""


def progress_ratio(progress_m: torch.Tensor, expert_progress_m: torch.Tensor) -> torch.Tensor:
    """Policy route progress over expert route progress, (B,) each -> (B,).

    When the expert advanced less than :data:`MIN_EXPERT_PROGRESS_M` (stopped at a light, say)
    the ratio is 1 if the policy also stayed within that distance (``|progress| <= 1 m``) and
    ``progress_m / 1 m`` otherwise."""
    floor = MIN_EXPERT_PROGRESS_M
    small = torch.where(progress_m.abs() <= floor, torch.ones_like(progress_m), progress_m / floor)
    return torch.where(
        expert_progress_m >= floor, progress_m / expert_progress_m.clamp_min(floor), small
    )


def episode_metrics(
    per_step: StepMetrics,
    progress_m: torch.Tensor,
    expert_progress_m: torch.Tensor,
    step_valid: torch.Tensor | None = None,
) -> EpisodeMetrics:
    """Reduce stacked step metrics ((B, T) fields, see :func:`stack_steps`) and the route
    progress of policy and expert (B,) to episode metrics. ``step_valid`` (B, T) bool, if given,
    ignores steps after an episode ended."""
    valid = torch.ones_like(per_step.collision) if step_valid is None else step_valid
    collision = per_step.collision & valid
    offroad = per_step.offroad & valid
    failed = collision | offroad
    steps = torch.arange(failed.shape[-1], device=failed.device).expand_as(failed)
    horizon = failed.shape[-1]
    first = torch.where(failed, steps, torch.full_like(steps, horizon)).amin(-1)
    return EpisodeMetrics(
        collision=collision.any(-1),
        offroad=offroad.any(-1),
        near_miss=(per_step.near_miss & valid).any(-1),
        failure=failed.any(-1),
        first_failure_step=torch.where(first < horizon, first, torch.full_like(first, -1)),
        progress_ratio=progress_ratio(progress_m, expert_progress_m),
    )


def summarize(metrics: EpisodeMetrics) -> dict[str, float]:
    """Rates in % of episodes and the mean progress ratio, for printing (NaN for 0 episodes)."""

    def pct(flag: torch.Tensor) -> float:
        return float(flag.double().mean() * 100.0)

    return {
        "episodes": float(metrics.failure.shape[0]),
        "failure_pct": pct(metrics.failure),
        "collision_pct": pct(metrics.collision),
        "offroad_pct": pct(metrics.offroad),
        "near_miss_pct": pct(metrics.near_miss),
        "progress_ratio_mean": float(metrics.progress_ratio.double().mean()),
    }
