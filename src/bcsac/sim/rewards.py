"""The reward of the paper (docs/metrics.md) from a step's metrics, in torch.

    R_collision = min(d_collision - d_c_offset, 0)               d_collision = min_distance_m
    R_off-road  = clip(-d_o_offset - d_to_edge, offroad_min, 0)   d_to_edge = edge_distance_m
    R = collision_weight * R_collision + offroad_weight * R_off-road + progress_weight * progress

or, with ``binary``, R = -1 on a step with a collision or off-road event, else 0 (plus the same
progress term). docs/metrics.md works through examples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bcsac.sim.config import RewardConfig
from bcsac.sim.metrics import StepMetrics


@dataclass(frozen=True)
class RewardTerms:
    """The unweighted shaped terms of one step, (B,) each (for logging)."""

    collision: torch.Tensor
    """R_collision in [-d_c_offset, 0]; 0 without agents (d_collision = +inf)."""
    offroad: torch.Tensor
    """R_off-road in [offroad_min, 0]; offroad_min without a road edge near (d_to_edge = +inf)."""


def reward_terms(step: StepMetrics, cfg: RewardConfig) -> RewardTerms:
    """R_collision and R_off-road of a step (B,) -> (B,) each."""
    collision = (step.min_distance_m - cfg.collision_offset_m).clamp_max(0.0)
    offroad = (-cfg.offroad_offset_m - step.edge_distance_m).clamp(cfg.offroad_min, 0.0)
    return RewardTerms(collision=collision, offroad=offroad)


def reward(step: StepMetrics, progress_delta_m: torch.Tensor, cfg: RewardConfig) -> torch.Tensor:
    """Reward of one step (B,): metrics of the step and the metres advanced along the route during
    it (B,) -> (B,), in the dtype of ``step.edge_distance_m``."""
    dtype = step.edge_distance_m.dtype
    progress = cfg.progress_weight * progress_delta_m.to(dtype)
    if cfg.binary:
        return -(step.collision | step.offroad).to(dtype) + progress
    terms = reward_terms(step, cfg)
    shaped = cfg.collision_weight * terms.collision + cfg.offroad_weight * terms.offroad
    return shaped.to(dtype) + progress
