"""Driving policies behind one interface: ``act(scene, t, ego, obs) -> (B, 2)`` actions.

- ``expert``: replays the inferred actions of the dataset's ``actions`` table;
- ``const-vel``: zero steer and zero acceleration (keeps speed and heading);
- ``idm``: pure-pursuit steering along the route and the Intelligent Driver Model's acceleration
  behind the nearest agent ahead in its corridor (it does not stop for traffic lights).

Learned checkpoints implement the same protocol (they read ``obs``). Every policy is vectorised over
the B segments of a scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from bcsac.sim.env import route_position
from bcsac.sim.observations import Observation
from bcsac.sim.scene import Scene

POLICIES = ("expert", "const-vel", "idm")


class Policy(Protocol):
    """Maps the state at step t to actions (B, 2) = (steer_rad, accel_mps2)."""

    @property
    def name(self) -> str: ...

    @property
    def needs_observation(self) -> bool: ...

    def act(
        self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None
    ) -> torch.Tensor: ...


@dataclass(frozen=True)
class ExpertPolicy:
    """Replays ``scene.expert_actions`` (the inferred actions); needs ``bcsac infer-actions``."""

    name: str = "expert"
    needs_observation: bool = False

    def act(self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None) -> torch.Tensor:
        return scene.expert_actions[:, t]


@dataclass(frozen=True)
class ConstVelPolicy:
    """Keeps the current speed and heading: steer 0, accel 0."""

    name: str = "const-vel"
    needs_observation: bool = False

    def act(self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None) -> torch.Tensor:
        return torch.zeros(ego.shape[0], 2, dtype=ego.dtype, device=ego.device)


@dataclass(frozen=True)
class IdmPolicy:
    """Route following (pure pursuit) with IDM car following. Distances in m, speeds in m/s."""

    name: str = "idm"
    needs_observation: bool = False
    wheelbase_fraction: float = 0.6
    """As the simulator's bicycle."""
    rear_fraction: float = 0.5
    """As the simulator's bicycle."""
    lookahead_s: float = 1.0
    """Pure-pursuit look-ahead time; the distance is clamped to [min, max]_lookahead_m."""
    min_lookahead_m: float = 4.0
    """Shortest look-ahead distance."""
    max_lookahead_m: float = 20.0
    """Longest look-ahead distance."""
    min_desired_speed_mps: float = 5.0
    """Desired speed = max(this, the fastest logged ego speed: a speed-limit proxy)."""
    max_accel_mps2: float = 1.5
    """IDM a: comfortable acceleration."""
    comfort_brake_mps2: float = 2.0
    """IDM b: comfortable deceleration."""
    time_headway_s: float = 1.5
    """IDM T: desired time gap."""
    min_gap_m: float = 2.0
    """IDM s0: standstill gap."""
    corridor_half_width_m: float = 1.5
    """An agent is 'ahead' when its centre is within this of the ego's heading line, plus half its
    width."""

    def act(self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None) -> torch.Tensor:
        steer = self._steer(scene, ego)
        accel = self._accel(scene, t, ego)
        return torch.stack([steer, accel], dim=-1)

    def _steer(self, scene: Scene, ego: torch.Tensor) -> torch.Tensor:
        """Pure pursuit towards the route point one look-ahead distance past the projection."""
        s_now = route_position(scene, ego)
        speed = ego[:, 3].abs()
        look = (speed * self.lookahead_s).clamp(self.min_lookahead_m, self.max_lookahead_m)
        last = scene.route_valid.sum(dim=1).clamp(min=1) - 1
        s_end = scene.route_s.gather(1, last[:, None])[:, 0]
        s_goal = torch.minimum(s_now + look, s_end)
        idx = torch.searchsorted(scene.route_s.contiguous(), s_goal[:, None].contiguous())
        idx = torch.minimum(idx[:, 0], last)
        target = scene.route_xy[torch.arange(ego.shape[0], device=ego.device), idx]
        d = target - ego[:, :2]
        cos_h, sin_h = torch.cos(ego[:, 2]), torch.sin(ego[:, 2])
        lateral = -sin_h * d[:, 0] + cos_h * d[:, 1]
        dist2 = (d**2).sum(dim=-1).clamp(min=1.0)
        curvature = 2.0 * lateral / dist2
        l_r = self.rear_fraction * self.wheelbase_fraction * scene.ego_size[:, 0]
        beta = torch.asin((curvature * l_r).clamp(-0.95, 0.95))
        return torch.atan(torch.tan(beta) / self.rear_fraction)

    def _accel(self, scene: Scene, t: int, ego: torch.Tensor) -> torch.Tensor:
        """IDM acceleration behind the nearest valid agent ahead in the corridor."""
        cos_h, sin_h = torch.cos(ego[:, 2])[:, None], torch.sin(ego[:, 2])[:, None]
        d = scene.agent_xy[:, :, t] - ego[:, None, :2]
        ahead = cos_h * d[..., 0] + sin_h * d[..., 1]
        side = -sin_h * d[..., 0] + cos_h * d[..., 1]
        half_w = 0.5 * scene.agent_size[..., 1]
        in_lane = (side.abs() < self.corridor_half_width_m + half_w) & (ahead > 0)
        in_lane &= scene.agent_valid[:, :, t]
        gap = ahead - 0.5 * (scene.ego_size[:, None, 0] + scene.agent_size[..., 0])
        gap = torch.where(in_lane, gap.clamp(min=0.1), torch.full_like(gap, float("inf")))
        gap_min, lead = gap.min(dim=1)
        vel = scene.agent_vel[:, :, t].gather(1, lead[:, None, None].expand(-1, 1, 2))[:, 0]
        lead_speed = cos_h[:, 0] * vel[:, 0] + sin_h[:, 0] * vel[:, 1]
        v = ego[:, 3]
        v0 = scene.ego_log[:, :, 3].amax(dim=1).clamp(min=self.min_desired_speed_mps)
        a, b = self.max_accel_mps2, self.comfort_brake_mps2
        closing = v * (v - lead_speed) / (2 * (a * b) ** 0.5)
        s_star = self.min_gap_m + v * self.time_headway_s + closing
        interaction = torch.where(
            torch.isfinite(gap_min), (s_star.clamp(min=0) / gap_min) ** 2, torch.zeros_like(v)
        )
        accel = a * (1.0 - (v / v0).clamp(min=0) ** 4 - interaction)
        return torch.maximum(accel, -v.clamp(min=0) / scene.dt_s)  # brake to a stop, not reverse


def make_policy(name: str) -> Policy:
    """The named built-in policy (see :data:`POLICIES`)."""
    if name == "expert":
        return ExpertPolicy()
    if name == "const-vel":
        return ConstVelPolicy()
    if name == "idm":
        return IdmPolicy()
    raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
