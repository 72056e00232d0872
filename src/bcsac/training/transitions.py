"""Transitions: the one format the demo workers, the rollout workers and the replay buffers share.

A :class:`Transitions` holds N rows ``(obs_t, a_t, r_{t+1}, obs_{t+1}, terminal)``. Actions are in
*unit* form: the env action (steer_rad, accel_mps2) mapped from the
:class:`~bcsac.sim.config.SimConfig` bounds to [-1, 1]^2 (:func:`bcsac.training.actions.to_unit`)
and clipped to +-(1 - :data:`UNIT_EPS`),
so that ``atanh`` of a stored action (the tanh-squashed actor's log-likelihood) is finite.

A segment that ends by time is a truncation, not a terminal: ``terminal`` is False there (the
critic bootstraps through it). Collectors may set it on a collision or off-road step
(``terminate_on_failure``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import torch

from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.observations import Observation, ego_layout, observation_shapes
from bcsac.training.actions import to_unit

__all__ = [
    "OBS_FIELDS",
    "UNIT_EPS",
    "Transitions",
    "cat_observations",
    "clip_unit",
    "concat",
    "drop_history",
    "empty_observation",
    "index_observation",
    "unit_actions",
]

OBS_FIELDS = tuple(f.name for f in fields(Observation))
"""Names of the :class:`Observation` fields, in order."""
UNIT_EPS = 1e-6
"""Stored unit actions lie in [-1 + UNIT_EPS, 1 - UNIT_EPS]."""


def clip_unit(unit: torch.Tensor) -> torch.Tensor:
    """(..., 2) unit actions clipped to +-(1 - UNIT_EPS), float32."""
    return unit.float().clamp(-1.0 + UNIT_EPS, 1.0 - UNIT_EPS)


def unit_actions(env_actions: torch.Tensor, sim_cfg: SimConfig) -> torch.Tensor:
    """(..., 2) env actions -> (..., 2) float32 unit actions as stored (clipped)."""
    return clip_unit(to_unit(env_actions.float(), sim_cfg))


def cat_observations(parts: Sequence[Observation]) -> Observation:
    """Observations of (N_i, ...) rows -> one of (sum N_i, ...) rows, in order."""
    return Observation(**{n: torch.cat([getattr(p, n) for p in parts]) for n in OBS_FIELDS})


def drop_history(
    obs: Observation, obs_cfg: ObservationConfig, share: float, generator: torch.Generator
) -> Observation:
    """``obs`` with the ego-history features of a random ``share`` of its rows zeroed (the
    copycat guard of imitation: the policy also learns to act without its own past motion)."""
    history = ego_layout(obs_cfg)["history"]
    if share <= 0.0 or history.start == history.stop:
        return obs
    n = obs.ego.shape[0]
    keep = torch.rand(n, generator=generator, device=generator.device) >= share
    mask = torch.ones_like(obs.ego)
    mask[:, history] = keep.to(obs.ego.dtype)[:, None].to(mask.device)
    return replace(obs, ego=obs.ego * mask)


def index_observation(obs: Observation, idx: torch.Tensor) -> Observation:
    """The rows ``idx`` (M,) int64 of every field -> (M, ...)."""
    return Observation(**{n: getattr(obs, n)[idx] for n in OBS_FIELDS})


def empty_observation(
    obs_cfg: ObservationConfig, device: torch.device | str = "cpu"
) -> Observation:
    """An observation with 0 rows (float32 features, bool masks)."""
    out = {}
    for name, shape in observation_shapes(obs_cfg).items():
        dtype = torch.bool if name.endswith("_mask") else torch.float32
        out[name] = torch.zeros((0, *shape), dtype=dtype, device=device)
    return Observation(**out)


@dataclass(frozen=True)
class Transitions:
    """N transitions; every tensor has N rows."""

    obs: Observation
    """Observation at t, each field (N, ...)."""
    action: torch.Tensor
    """(N, 2) float32 unit action at t, in [-1 + UNIT_EPS, 1 - UNIT_EPS]."""
    reward: torch.Tensor
    """(N,) float32 reward of the state after the action (r_{t+1})."""
    next_obs: Observation
    """Observation at t + 1, each field (N, ...)."""
    terminal: torch.Tensor
    """(N,) bool: no bootstrapping past this transition (never set by a time limit)."""

    @property
    def num(self) -> int:
        return int(self.action.shape[0])

    @property
    def device(self) -> torch.device:
        return self.action.device

    def index(self, idx: torch.Tensor) -> Transitions:
        """The rows ``idx`` (M,) int64 (or an (N,) bool mask)."""
        idx = idx.to(self.device)
        return Transitions(
            obs=index_observation(self.obs, idx),
            action=self.action[idx],
            reward=self.reward[idx],
            next_obs=index_observation(self.next_obs, idx),
            terminal=self.terminal[idx],
        )

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Transitions:
        """The same transitions on ``device``."""

        def move(x: torch.Tensor) -> torch.Tensor:
            return x.to(device, non_blocking=non_blocking)

        def move_obs(o: Observation) -> Observation:
            return Observation(**{n: move(getattr(o, n)) for n in OBS_FIELDS})

        return Transitions(
            obs=move_obs(self.obs),
            action=move(self.action),
            reward=move(self.reward),
            next_obs=move_obs(self.next_obs),
            terminal=move(self.terminal),
        )

    @staticmethod
    def concat(parts: Sequence[Transitions]) -> Transitions:
        """The rows of every part, in order (at least one part)."""
        if not parts:
            raise ValueError("concat needs at least one Transitions")
        return Transitions(
            obs=cat_observations([p.obs for p in parts]),
            action=torch.cat([p.action for p in parts]),
            reward=torch.cat([p.reward for p in parts]),
            next_obs=cat_observations([p.next_obs for p in parts]),
            terminal=torch.cat([p.terminal for p in parts]),
        )

    @staticmethod
    def empty(obs_cfg: ObservationConfig, device: torch.device | str = "cpu") -> Transitions:
        """No transitions, with the field shapes of ``obs_cfg``."""
        return Transitions(
            obs=empty_observation(obs_cfg, device),
            action=torch.zeros(0, 2, device=device),
            reward=torch.zeros(0, device=device),
            next_obs=empty_observation(obs_cfg, device),
            terminal=torch.zeros(0, dtype=torch.bool, device=device),
        )


def concat(parts: Sequence[Transitions]) -> Transitions:
    """:meth:`Transitions.concat`."""
    return Transitions.concat(parts)
