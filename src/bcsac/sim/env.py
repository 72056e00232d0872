"""The batched closed-loop simulator: B segments step together.

The ego moves by the shared bicycle model (:func:`bcsac.dynamics.step_torch`) under the policy's
actions; every other agent replays its log at the same step and exists where its valid mask says
(``SimConfig.agents = "log"``), or, with ``"idm"``, replays it until the log would drive it into
the ego and then brakes behind the ego along its logged path (:mod:`bcsac.sim.reactive`). Each
step yields the safety metrics of the new state, the reward, and (on request) the ego-centric
observation. No Python loop over segments or agents: one step is a fixed number of tensor ops.

:class:`Simulator` is a thin stateful wrapper over the pure functions of this module.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Any

import torch

from bcsac.dynamics import step_torch
from bcsac.sim.config import ObservationConfig, RewardConfig, SimConfig
from bcsac.sim.geometry import RouteTable
from bcsac.sim.kernel import StepKernel
from bcsac.sim.metrics import StepMetrics, step_metrics
from bcsac.sim.observations import (
    Observation,
    backfill_trail,
    observe,
    observers_of,
    past_states,
)
from bcsac.sim.reactive import AgentStep, ReactiveAgents
from bcsac.sim.rewards import reward
from bcsac.sim.scene import Scene


@dataclass(frozen=True)
class StepResult:
    """What one simulator step returns (all (B,) unless noted)."""

    ego: torch.Tensor
    """(B, 4) ego state after the step: x_m, y_m, heading_rad, speed_mps (local frame)."""
    reward: torch.Tensor
    """(B,) reward of the new state."""
    metrics: StepMetrics
    """Safety metrics of the new state."""
    progress_m: torch.Tensor
    """(B,) route arc length advanced since the start of the episode."""
    obs: Observation | None
    """The observation of the new state (None when not asked for)."""


def action_bounds(cfg: SimConfig, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(2,) lower and upper action bounds with the dtype and device of ``like``."""
    lo = torch.tensor([-cfg.max_steer_rad, cfg.min_accel_mps2], dtype=like.dtype)
    hi = torch.tensor([cfg.max_steer_rad, cfg.max_accel_mps2], dtype=like.dtype)
    return lo.to(like.device), hi.to(like.device)


_KERNELS: dict[int, StepKernel] = {}


def step_kernel(scene: Scene) -> StepKernel:
    """The scene's packed :class:`StepKernel`, built on first use and dropped with the scene."""
    kernel = _KERNELS.get(id(scene))
    if kernel is None:
        kernel = _KERNELS[id(scene)] = StepKernel.build(scene)
        weakref.finalize(scene, _KERNELS.pop, id(scene), None)
    return kernel


def evaluate_pose(scene: Scene, t: int, pose: torch.Tensor, cfg: SimConfig) -> StepMetrics:
    """Metrics of ego poses (B, >=3: x, y, heading) against the agents' logged boxes at step t
    (the fast path of :func:`bcsac.sim.metrics.step_metrics`)."""
    return step_kernel(scene).metrics(t, pose, cfg)


def evaluate_pose_reference(
    scene: Scene, t: int, pose: torch.Tensor, cfg: SimConfig
) -> StepMetrics:
    """:func:`evaluate_pose` by the readable reference implementation."""
    return step_metrics(
        pose[:, :2],
        pose[:, 2],
        scene.ego_size,
        scene.agent_xy[:, :, t],
        scene.agent_heading[:, :, t],
        scene.agent_size,
        scene.agent_valid[:, :, t],
        scene,
        cfg,
    )


def write_agent_step(scene: Scene, step: AgentStep) -> None:
    """Carry the agent poses a :class:`~bcsac.sim.reactive.ReactiveAgents` wrote into ``scene``
    at ``step.t`` into the scene's packed copies made so far (its :class:`StepKernel` and
    Observers); packs made later read the scene's tensors themselves."""
    kernel = _KERNELS.get(id(scene))
    if kernel is not None:
        kernel.agents.write(step.t, step.reactive, step.xy, step.heading)
    for observer in observers_of(scene):
        observer.write_agents(step.t, step.reactive, step.xy, step.heading, step.vel)


_ROUTES: dict[int, RouteTable] = {}


def route_table(scene: Scene) -> RouteTable:
    """The scene's :class:`RouteTable`, built on first use and dropped with the scene."""
    table = _ROUTES.get(id(scene))
    if table is None:
        table = _ROUTES[id(scene)] = RouteTable.build(
            scene.route_xy, scene.route_s, scene.route_valid
        )
        weakref.finalize(scene, _ROUTES.pop, id(scene), None)
    return table


def route_position(scene: Scene, pose: torch.Tensor) -> torch.Tensor:
    """(B,) arc length along the route of the projection of ego positions (B, >=2)."""
    return route_table(scene).arclength(pose[:, :2])


class Simulator:
    """B segments of a :class:`Scene`, stepped together. ``reset()`` then ``step(action)`` x T.

    :attr:`scene` is what the simulator steps on: the given scene with ``sim_cfg.agents ==
    "log"``; with ``"idm"`` a copy of it whose agent poses at steps 1 .. t are the reactive
    agents' (:attr:`agents`; the metrics, the observations and a policy given :attr:`scene` see
    them), back to the log at every :meth:`reset`. :attr:`log_scene` is the given scene."""

    def __init__(
        self,
        scene: Scene,
        sim_cfg: SimConfig | None = None,
        reward_cfg: RewardConfig | None = None,
        obs_cfg: ObservationConfig | None = None,
    ) -> None:
        self.log_scene = self.scene = scene
        self.sim_cfg = sim_cfg or SimConfig()
        self.agents: ReactiveAgents | None = None
        """The reactive agents (None: the agents replay their log)."""
        if self.sim_cfg.agents == "idm":
            self.agents = ReactiveAgents(scene)
            self.scene = self.agents.scene
        self.reward_cfg = reward_cfg or RewardConfig()
        self.obs_cfg = obs_cfg or ObservationConfig()
        self.wheelbase_m = self.sim_cfg.wheelbase_fraction * scene.ego_size[:, 0]
        self.lower, self.upper = action_bounds(self.sim_cfg, scene.ego_start)
        self.t = 0
        self.ego = scene.ego_start.clone()
        self.trail = backfill_trail(self.ego, scene.dt_s, self.obs_cfg)
        """(B, history_steps * history_stride, 4) the ego's previous states, oldest first (before
        step 0: the constant-speed backfill)."""
        self.start_s = route_position(scene, self.ego)
        self.last_s = self.start_s

    @property
    def done(self) -> bool:
        return self.t >= self.scene.num_steps

    def reset(self, with_obs: bool = True) -> Observation | None:
        """Back to step 0 at ``scene.ego_start`` (and the agents on their log); returns the
        first observation if asked."""
        if self.agents is not None:
            self.scene = self.agents.reset()
        self.t = 0
        self.ego = self.scene.ego_start.clone()
        self.trail = backfill_trail(self.ego, self.scene.dt_s, self.obs_cfg)
        self.start_s = route_position(self.scene, self.ego)
        self.last_s = self.start_s
        return self.observe() if with_obs else None

    def observe(self) -> Observation:
        past = past_states(self.trail, self.obs_cfg)
        return observe(self.scene, self.t, self.ego, self.obs_cfg, past)

    def step(self, action: torch.Tensor, with_obs: bool = True) -> StepResult:
        """Apply (B, 2) actions (clipped to the bounds) for one step."""
        if self.done:
            raise RuntimeError("the episode is over; call reset()")
        action = torch.maximum(torch.minimum(action.to(self.ego.dtype), self.upper), self.lower)
        if self.trail.shape[1]:
            self.trail = torch.cat([self.trail[:, 1:], self.ego[:, None]], dim=1)
        if self.agents is not None:  # they move against the ego of step t, as the policy did
            write_agent_step(self.scene, self.agents.step(self.t, self.ego))
        self.ego = step_torch(
            self.ego, action, self.wheelbase_m, self.scene.dt_s, self.sim_cfg.rear_fraction
        )
        self.t += 1
        metrics = evaluate_pose(self.scene, self.t, self.ego, self.sim_cfg)
        s_now = route_position(self.scene, self.ego)
        r = reward(metrics, s_now - self.last_s, self.reward_cfg)
        self.last_s = s_now
        obs = self.observe() if with_obs else None
        return StepResult(self.ego, r, metrics, s_now - self.start_s, obs)

    def state_dict(self) -> dict[str, Any]:
        """The episode in progress: step, ego state and trail, route positions (and the reactive
        agents' state with ``agents == "idm"``), for :meth:`load_state_dict`."""
        state: dict[str, Any] = {"t": self.t}
        for name in _STATE:
            state[name] = getattr(self, name).clone()
        if self.agents is not None:
            state["agents"] = self.agents.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue the episode of :meth:`state_dict` (on this simulator's scene and device); a
        state without reactive agents starts them on their log at its step."""
        self.t = int(state["t"])
        for name in _STATE:
            setattr(self, name, state[name].to(self.ego.device))
        if self.agents is not None:
            if state.get("agents") is None:
                self.agents.restart(self.t)
            else:
                write_agent_step(self.scene, self.agents.load_state_dict(state["agents"], self.t))


_STATE = ("ego", "trail", "start_s", "last_s")
"""The tensors of :meth:`Simulator.state_dict`."""
