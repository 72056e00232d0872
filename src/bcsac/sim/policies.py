"""Driving policies behind one interface: ``act(scene, t, ego, obs) -> (B, 2)`` actions.

- ``expert``: replays the inferred actions of the dataset's ``actions`` table;
- ``const-vel``: zero steer and zero acceleration (keeps speed and heading);
- ``idm``: pure-pursuit steering along the route and the Intelligent Driver Model's acceleration
  (:func:`bcsac.dynamics.idm_accel`) behind the nearest agent ahead in its corridor (it does not
  stop for traffic lights);
- ``tracker``: follows the logged ego trajectory in closed loop: the expert's inferred action as
  feedforward plus pure-pursuit steering and speed / along-route position feedback, so it equals
  the expert on the log and steers back to it from anywhere near it (the labeller of the
  perturbed demonstrations, :mod:`bcsac.training.demos`).

Learned checkpoints implement the same protocol (they read ``obs``). Every policy is vectorised over
the B segments of a scene.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Protocol

import torch

from bcsac.dynamics import BicycleParams, IdmParams, idm_accel, step_torch
from bcsac.errors import RequestError
from bcsac.sim.config import SimConfig
from bcsac.sim.env import action_bounds, route_position
from bcsac.sim.observations import Observation
from bcsac.sim.scene import Scene

POLICIES = ("expert", "const-vel", "idm", "tracker")


class Policy(Protocol):
    """Maps the state at step t to actions (B, 2) = (steer_rad, accel_mps2)."""

    @property
    def name(self) -> str: ...

    @property
    def needs_observation(self) -> bool: ...

    def act(
        self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None
    ) -> torch.Tensor: ...


def pure_pursuit_steer(
    scene: Scene,
    pose: torch.Tensor,
    lookahead_m: torch.Tensor,
    wheelbase_fraction: float,
    rear_fraction: float,
) -> torch.Tensor:
    """(B,) steer_rad of pure pursuit for poses (B, >=3: x_m, y_m, heading_rad): the arc through
    the route point ``lookahead_m`` (B,) past each pose's projection on the route (the first
    resampled point at or past it, the last valid one at most; padded route points are never
    chosen), turned into a tire angle of the simulator's bicycle (slip at the box centre)."""
    s_now = route_position(scene, pose)
    last = scene.route_valid.sum(dim=1).clamp(min=1) - 1
    s_end = scene.route_s.gather(1, last[:, None])[:, 0]
    s_goal = torch.minimum(s_now + lookahead_m, s_end)
    s_sorted = torch.where(scene.route_valid, scene.route_s, torch.inf)  # padding sorts last
    idx = torch.searchsorted(s_sorted.contiguous(), s_goal[:, None].contiguous())
    idx = torch.minimum(idx[:, 0], last)
    target = scene.route_xy[torch.arange(pose.shape[0], device=pose.device), idx]
    d = target - pose[:, :2]
    cos_h, sin_h = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    lateral = -sin_h * d[:, 0] + cos_h * d[:, 1]
    dist2 = (d**2).sum(dim=-1).clamp(min=1.0)
    curvature = 2.0 * lateral / dist2
    l_r = rear_fraction * wheelbase_fraction * scene.ego_size[:, 0]
    beta = torch.asin((curvature * l_r).clamp(-0.95, 0.95))
    return torch.atan(torch.tan(beta) / rear_fraction)


_REPLAYS: dict[tuple[int, float, float, float, float, float], torch.Tensor] = {}


def expert_replay(scene: Scene, cfg: SimConfig | None = None) -> torch.Tensor:
    """(B, T + 1, 4) ego states of the open-loop replay of ``scene.expert_actions`` (clipped to
    ``cfg``'s bounds) from ``scene.ego_start`` through the bicycle of ``cfg``: what the
    ``expert`` policy drives. Computed on first use per scene and configuration, dropped with
    the scene (so the scene's tensors must not change in place afterwards)."""
    cfg = cfg or SimConfig()
    key = (id(scene), cfg.wheelbase_fraction, cfg.rear_fraction, cfg.max_steer_rad,
           cfg.min_accel_mps2, cfg.max_accel_mps2)  # fmt: skip
    states = _REPLAYS.get(key)
    if states is None:
        states = _REPLAYS[key] = _replay(scene, cfg)
        weakref.finalize(scene, _REPLAYS.pop, key, None)
    return states


def _replay(scene: Scene, cfg: SimConfig) -> torch.Tensor:
    """The states of :func:`expert_replay`, by the same ops as the simulator's step."""
    ego = scene.ego_start.clone()
    lower, upper = action_bounds(cfg, ego)
    wheelbase_m = cfg.wheelbase_fraction * scene.ego_size[:, 0]
    states = [ego]
    for t in range(scene.num_steps):
        action = scene.expert_actions[:, t].to(ego.dtype)
        action = torch.maximum(torch.minimum(action, upper), lower)
        ego = step_torch(ego, action, wheelbase_m, scene.dt_s, cfg.rear_fraction)
        states.append(ego)
    return torch.stack(states, dim=1)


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
    wheelbase_fraction: float = BicycleParams.wheelbase_fraction
    """As the simulator's bicycle."""
    rear_fraction: float = BicycleParams.rear_fraction
    """As the simulator's bicycle."""
    lookahead_s: float = 1.0
    """Pure-pursuit look-ahead time; the distance is clamped to [min, max]_lookahead_m."""
    min_lookahead_m: float = 4.0
    """Shortest look-ahead distance."""
    max_lookahead_m: float = 20.0
    """Longest look-ahead distance."""
    min_desired_speed_mps: float = 5.0
    """Desired speed = max(this, the fastest logged ego speed: a speed-limit proxy)."""
    max_accel_mps2: float = IdmParams.max_accel_mps2
    """IDM a: comfortable acceleration."""
    comfort_brake_mps2: float = IdmParams.comfort_brake_mps2
    """IDM b: comfortable deceleration."""
    time_headway_s: float = IdmParams.time_headway_s
    """IDM T: desired time gap."""
    min_gap_m: float = IdmParams.min_gap_m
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
        look = (ego[:, 3].abs() * self.lookahead_s).clamp(
            self.min_lookahead_m, self.max_lookahead_m
        )
        return pure_pursuit_steer(scene, ego, look, self.wheelbase_fraction, self.rear_fraction)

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
        accel = idm_accel(v, lead_speed, gap_min, v0, self.idm())
        return torch.maximum(accel, -v.clamp(min=0) / scene.dt_s)  # brake to a stop, not reverse

    def idm(self) -> IdmParams:
        """This policy's IDM parameters."""
        return IdmParams(
            self.max_accel_mps2, self.comfort_brake_mps2, self.time_headway_s, self.min_gap_m
        )


@dataclass(frozen=True)
class TrackerPolicy:
    """Closed-loop tracking of the logged ego trajectory. At step t, with the reference state
    ``ref`` (:meth:`reference`: the expert replay of the log, else the log) and pure pursuit
    ``pp`` along the route (:func:`pure_pursuit_steer`, the look-ahead from the reference speed,
    the same for the ego and ``ref``):

    - steer_rad = ff_steer + steer_gain * (pp(ego) - pp(ref));
    - accel_mps2 = ff_accel + speed_gain_per_s * (v_ref - v) + position_gain_per_s2 * (s_ref - s),
      s the arc length along the route (the error clamped to +-max_position_error_m);
    - clipped to the action bounds and to at least -max(v, 0) / dt (it stops, never reverses).

    The feedforward ff is ``scene.expert_actions[:, t]`` where ``scene.has_actions``, so at zero
    deviation (ego == ref) every feedback term is exactly 0 and the tracker returns the expert's
    action. Without fitted actions it is (steer_gain * pp(ref), the log's acceleration
    (v[t+1] - v[t]) / dt), which makes the steering plain pure pursuit.

    The speed term is the error with which the ego reaches the reference speed at t+1 under the
    feedforward (v + ff_accel dt against v_ref + ff_accel dt). Linearised, the along-route error
    obeys e'' + speed_gain e' + position_gain e = 0: critically damped at the defaults, time
    constant 1 / sqrt(position_gain_per_s2) = 1 s. The lateral error follows pure pursuit's
    dynamics (natural frequency sqrt(2 steer_gain) v / look-ahead, damping 1 / sqrt(2))."""

    name: str = "tracker"
    needs_observation: bool = False
    wheelbase_fraction: float = BicycleParams.wheelbase_fraction
    """As the simulator's bicycle (``SimConfig.wheelbase_fraction``)."""
    rear_fraction: float = BicycleParams.rear_fraction
    """As the simulator's bicycle (``SimConfig.rear_fraction``)."""
    max_steer_rad: float = BicycleParams.max_steer_rad
    """Steer bound, as ``SimConfig.max_steer_rad``."""
    min_accel_mps2: float = BicycleParams.min_accel_mps2
    """Braking bound, as ``SimConfig.min_accel_mps2``."""
    max_accel_mps2: float = BicycleParams.max_accel_mps2
    """Acceleration bound, as ``SimConfig.max_accel_mps2``."""
    steer_gain: float = 1.0
    """Weight of the pure-pursuit steering difference (1: full pure pursuit on the deviation)."""
    lookahead_s: float = 0.8
    """Pure-pursuit look-ahead time at the reference speed, clamped to [min, max]_lookahead_m."""
    min_lookahead_m: float = 3.0
    """Shortest look-ahead distance."""
    max_lookahead_m: float = 20.0
    """Longest look-ahead distance."""
    speed_gain_per_s: float = 2.0
    """Acceleration per m/s of speed error (m/s^2 per m/s)."""
    position_gain_per_s2: float = 1.0
    """Acceleration per m of along-route position error (m/s^2 per m; behind: speed up)."""
    max_position_error_m: float = 10.0
    """The along-route position error is clamped to this magnitude."""

    @classmethod
    def for_sim(cls, cfg: SimConfig) -> TrackerPolicy:
        """A tracker with the bicycle geometry and action bounds of ``cfg``."""
        return cls(
            wheelbase_fraction=cfg.wheelbase_fraction,
            rear_fraction=cfg.rear_fraction,
            max_steer_rad=cfg.max_steer_rad,
            min_accel_mps2=cfg.min_accel_mps2,
            max_accel_mps2=cfg.max_accel_mps2,
        )

    def act(self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None) -> torch.Tensor:
        ref = self.reference(scene, t).to(ego.dtype)
        look = (ref[:, 3].abs() * self.lookahead_s).clamp(
            self.min_lookahead_m, self.max_lookahead_m
        )
        pp_ego = pure_pursuit_steer(scene, ego, look, self.wheelbase_fraction, self.rear_fraction)
        pp_ref = pure_pursuit_steer(scene, ref, look, self.wheelbase_fraction, self.rear_fraction)
        ff = self._feedforward(scene, t, pp_ref)
        steer = ff[:, 0] + self.steer_gain * (pp_ego - pp_ref)
        s_err = route_position(scene, ref) - route_position(scene, ego)
        s_err = s_err.clamp(-self.max_position_error_m, self.max_position_error_m)
        v_err = ref[:, 3] - ego[:, 3]
        accel = ff[:, 1] + self.speed_gain_per_s * v_err + self.position_gain_per_s2 * s_err
        return self.clip(torch.stack([steer, accel], dim=-1), ego[:, 3], scene.dt_s)

    def reference(self, scene: Scene, t: int) -> torch.Tensor:
        """(B, 4) the state tracked at step t (0 ... T): the expert replay's
        (:func:`expert_replay`) where ``has_actions``, else the logged state ``ego_log[:, t]``.

        The replay is the log as the simulator's bicycle drives it under the fitted actions
        (within a few cm, the fit's replay drift). Tracking the log itself would tie the
        feedback to the log's heading, which need not be the bicycle's box heading (the
        synthetic logs record the direction of travel, off by the slip angle, up to 0.05 rad:
        pure pursuit then cut every curve by about 0.3 m); on the replay the feedback is exactly
        0, so the clean tracker drives the expert replay."""
        replay = expert_replay(scene, self.bicycle())[:, t]
        return torch.where(scene.has_actions[:, None], replay, scene.ego_log[:, t])

    def bicycle(self) -> SimConfig:
        """The simulator configuration with this tracker's bicycle and bounds."""
        return SimConfig(
            wheelbase_fraction=self.wheelbase_fraction,
            rear_fraction=self.rear_fraction,
            max_steer_rad=self.max_steer_rad,
            min_accel_mps2=self.min_accel_mps2,
            max_accel_mps2=self.max_accel_mps2,
        )

    def clip(self, action: torch.Tensor, speed_mps: torch.Tensor, dt_s: float) -> torch.Tensor:
        """(B, 2) actions clipped to the bounds and to accel >= -max(speed_mps, 0) / dt_s (a stop
        within the step, never a reversal)."""
        steer = action[:, 0].clamp(-self.max_steer_rad, self.max_steer_rad)
        accel = action[:, 1].clamp(self.min_accel_mps2, self.max_accel_mps2)
        accel = torch.maximum(accel, -speed_mps.clamp(min=0) / dt_s)
        return torch.stack([steer, accel], dim=-1)

    def _feedforward(self, scene: Scene, t: int, pp_ref: torch.Tensor) -> torch.Tensor:
        """(B, 2): the expert action where fitted, else (steer_gain * pp(ref), the log's
        acceleration (v[t+1] - v[t]) / dt)."""
        log_accel = (scene.ego_log[:, t + 1, 3] - scene.ego_log[:, t, 3]) / scene.dt_s
        fallback = torch.stack([self.steer_gain * pp_ref, log_accel.to(pp_ref.dtype)], dim=-1)
        expert = scene.expert_actions[:, t].to(pp_ref.dtype)
        return torch.where(scene.has_actions[:, None], expert, fallback)


def make_policy(name: str) -> Policy:
    """The named built-in policy (see :data:`POLICIES`)."""
    if name == "expert":
        return ExpertPolicy()
    if name == "const-vel":
        return ConstVelPolicy()
    if name == "idm":
        return IdmPolicy()
    if name == "tracker":
        return TrackerPolicy()
    raise RequestError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
