"""Rollout workers: the current actor drives ``num_envs`` training segments in the closed-loop
simulator and the steps come back as :class:`Transitions` (the actors of the paper's
IMPALA-style architecture, docs/training.md).

A :class:`RolloutWorker` reads its split's arrays once and builds a *pool* scene of up to
``pool_segments`` segments (all of ``segment_ids`` when they fit); every episode takes
``num_envs`` segments of the pool (seeded; without replacement when the pool is large enough), so
a new episode costs a ``Scene.take`` (about 1 ms per segment) instead of a scene build (about
12 ms per segment). A larger segment list is served by pools drawn from it in turn, each rebuilt
after ``pool_reuse * pool_segments`` env-episodes.

Episodes run for the segment's T steps; a segment ending by time is a truncation (terminal False).
Rows of :meth:`RolloutWorker.run` are step-major: row ``i * num_envs + b`` is step i of env b.

On the CPU, step with one torch thread (:func:`bcsac.device.cpu_threads`): the simulator's
tensors are small and extra threads cost more than they give, far more on a busy machine.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from bcsac.errors import RequestError
from bcsac.sim.build import build_scenes, select_segments
from bcsac.sim.config import ObservationConfig, RewardConfig, SimConfig
from bcsac.sim.env import Simulator
from bcsac.sim.load import read_split
from bcsac.sim.metrics import progress_ratio
from bcsac.sim.observations import Observation
from bcsac.sim.rollout import expert_progress_m
from bcsac.sim.scene import Scene
from bcsac.training.actions import to_env
from bcsac.training.transitions import Transitions, cat_observations, clip_unit

__all__ = ["ActFn", "EpisodeStats", "RolloutWorker"]

log = logging.getLogger(__name__)

ActFn = Callable[[Observation], torch.Tensor]
"""Observation of B envs -> (B, 2) unit actions (clipped to [-1, 1] by the worker)."""


@dataclass
class EpisodeStats:
    """Counts over finished episodes (one episode = one segment driven for its T steps)."""

    episodes: int = 0
    failures: int = 0
    """Episodes with a collision or off-road step (docs/metrics.md)."""
    collisions: int = 0
    offroads: int = 0
    progress_ratio_sum: float = 0.0
    return_sum: float = 0.0
    """Sum over episodes of the undiscounted episode return."""

    @property
    def failure_rate(self) -> float:
        """Share of episodes that failed (NaN without episodes)."""
        return self.failures / self.episodes if self.episodes else float("nan")

    def summary(self) -> dict[str, float]:
        """Rates in %, means per episode (NaN without episodes), for logging."""
        n = self.episodes or float("nan")
        return {
            "episodes": float(self.episodes),
            "failure_pct": 100.0 * self.failures / n,
            "collision_pct": 100.0 * self.collisions / n,
            "offroad_pct": 100.0 * self.offroads / n,
            "progress_ratio_mean": self.progress_ratio_sum / n,
            "return_mean": self.return_sum / n,
        }

    def add(self, other: EpisodeStats) -> None:
        for name, value in asdict(other).items():
            setattr(self, name, getattr(self, name) + value)


class RolloutWorker:
    """``num_envs`` segments of ``segment_ids`` stepped together under an actor; see the module
    docstring. ``run(act_fn, num_steps)`` continues the current episodes across calls."""

    def __init__(
        self,
        ds: Path | str,
        split: str = "train",
        segment_ids: list[str] | None = None,
        num_envs: int = 16,
        sim_cfg: SimConfig | None = None,
        reward_cfg: RewardConfig | None = None,
        obs_cfg: ObservationConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
        *,
        terminate_on_failure: bool = False,
        pool_segments: int = 1024,
        pool_reuse: int = 4,
    ) -> None:
        if num_envs < 1 or pool_segments < 1 or pool_reuse < 1:
            raise RequestError("num_envs, pool_segments and pool_reuse must be at least 1")
        self.sim_cfg, self.reward_cfg = sim_cfg or SimConfig(), reward_cfg or RewardConfig()
        self.obs_cfg = obs_cfg or ObservationConfig()
        self.num_envs, self.device = num_envs, torch.device(device)
        self.terminate_on_failure = terminate_on_failure
        self.pool_segments, self.pool_reuse = pool_segments, pool_reuse
        self._arrays, self._actions, ids = read_split(ds, split, segment_ids)
        if not ids:
            raise RequestError("a rollout worker needs at least one segment")
        self.segment_ids = ids
        self._gen = torch.Generator()
        self._gen.manual_seed(seed)
        self._pool: Scene | None = None
        self._pool_ids: list[str] = []
        self._pool_left = 0
        self._index: torch.Tensor | None = None
        self._sim: Simulator | None = None
        self._obs: Observation | None = None
        self._episode: dict[str, torch.Tensor] = {}
        self.stats = EpisodeStats()
        """Episodes finished since the last :meth:`take_stats`."""
        self.total_stats = EpisodeStats()
        """Episodes finished since creation."""
        self.env_steps = 0

    # ------------------------------------------------------------------------- stepping

    @torch.no_grad()
    def run(self, act_fn: ActFn, num_steps: int) -> Transitions:
        """Step every env ``num_steps`` times -> num_steps * num_envs transitions (step-major);
        an env whose episode ends starts a new one (new segments) at its next step."""
        obs_rows: list[Observation] = []
        next_rows: list[Observation] = []
        actions, rewards, terminals = [], [], []
        for _ in range(num_steps):
            if self._sim is None:
                self._begin_episode()
            assert self._sim is not None and self._obs is not None
            unit = clip_unit(act_fn(self._obs).to(self.device))
            result = self._sim.step(to_env(unit, self.sim_cfg))
            assert result.obs is not None
            failed = result.metrics.collision | result.metrics.offroad
            self._track(result.metrics.collision, result.metrics.offroad, result.reward)
            obs_rows.append(self._obs)
            next_rows.append(result.obs)
            actions.append(unit)
            rewards.append(result.reward.float())
            terminals.append(failed if self.terminate_on_failure else torch.zeros_like(failed))
            self._obs = result.obs
            self.env_steps += self.num_envs
            if self._sim.done:
                self._end_episode(result.progress_m)
        if not num_steps:
            return Transitions.empty(self.obs_cfg, self.device)
        return Transitions(
            obs=cat_observations(obs_rows),
            action=torch.cat(actions),
            reward=torch.cat(rewards),
            next_obs=cat_observations(next_rows),
            terminal=torch.cat(terminals),
        )

    @property
    def simulator(self) -> Simulator | None:
        """The simulator of the episode in progress (None between episodes); read-only use."""
        return self._sim

    @property
    def current_segment_ids(self) -> tuple[str, ...]:
        """The segments of the episode in progress (empty between episodes)."""
        return () if self._sim is None else self._sim.scene.segment_id

    def take_stats(self) -> EpisodeStats:
        """The episodes finished since the last call (and start counting anew)."""
        out, self.stats = self.stats, EpisodeStats()
        return out

    # ------------------------------------------------------------------------- episodes

    def _begin_episode(self) -> None:
        """Draw num_envs segments of the pool (rebuilding it when used up) and reset."""
        if self._pool is None or self._pool_left <= 0:
            self._new_pool()
        n_pool = len(self._pool_ids)
        if self.num_envs <= n_pool:
            index = torch.randperm(n_pool, generator=self._gen)[: self.num_envs]
        else:
            index = torch.randint(n_pool, (self.num_envs,), generator=self._gen)
        self._pool_left -= self.num_envs
        self._start(index)
        assert self._sim is not None
        self._obs = self._sim.reset()

    def _start(self, index: torch.Tensor) -> None:
        """A simulator over the pool rows ``index`` (num_envs,), with fresh episode trackers."""
        assert self._pool is not None
        scene = self._pool.take(index)
        self._index = index
        self._sim = Simulator(scene, self.sim_cfg, self.reward_cfg, self.obs_cfg)
        zeros = torch.zeros(self.num_envs, device=self.device)
        self._episode = {
            "collision": zeros.bool(),
            "offroad": zeros.bool(),
            "return": zeros.clone(),
            "expert_progress_m": expert_progress_m(scene).float(),
        }

    def _track(self, collision: torch.Tensor, offroad: torch.Tensor, reward: torch.Tensor) -> None:
        self._episode["collision"] |= collision
        self._episode["offroad"] |= offroad
        self._episode["return"] += reward.float()

    def _end_episode(self, progress_m: torch.Tensor) -> None:
        """Count the finished episodes; the next step starts new ones."""
        ep = self._episode
        ratio = progress_ratio(progress_m.float(), ep["expert_progress_m"])
        done = EpisodeStats(
            episodes=self.num_envs,
            failures=int((ep["collision"] | ep["offroad"]).sum()),
            collisions=int(ep["collision"].sum()),
            offroads=int(ep["offroad"].sum()),
            progress_ratio_sum=float(ratio.double().sum()),
            return_sum=float(ep["return"].double().sum()),
        )
        self.stats.add(done)
        self.total_stats.add(done)
        self._sim, self._obs, self._index = None, None, None

    def _new_pool(self) -> None:
        """Build the next pool: every segment when they fit, else a seeded draw of them."""
        n = len(self.segment_ids)
        if n <= self.pool_segments:
            ids = list(self.segment_ids)
            self._pool_left = 1 << 62  # never rebuilt
        else:
            rows = torch.randperm(n, generator=self._gen)[: self.pool_segments].tolist()
            ids = [self.segment_ids[i] for i in rows]
            self._pool_left = self.pool_reuse * self.pool_segments
        self._build_pool(ids)

    def _build_pool(self, ids: list[str]) -> None:
        log.debug("building a rollout pool of %d segments", len(ids))
        arrays = select_segments(self._arrays, ids)
        self._pool = build_scenes(
            arrays, self._actions, self.sim_cfg, self.device, obs_cfg=self.obs_cfg
        )
        self._pool_ids = ids

    # ------------------------------------------------------------------------- resume

    def state_dict(self) -> dict[str, Any]:
        """RNG, pool, the episode in progress (simulator state and trackers) and the counts."""
        sim = self._sim
        return {
            "generator": self._gen.get_state(),
            "pool_ids": list(self._pool_ids),
            "pool_left": self._pool_left,
            "index": None if self._index is None else self._index.clone(),
            "sim": None if sim is None else sim.state_dict(),
            "episode": {k: v.clone() for k, v in self._episode.items()},
            "stats": asdict(self.stats),
            "total_stats": asdict(self.total_stats),
            "env_steps": self.env_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`: the next :meth:`run` continues as the saved worker would."""
        self._gen.set_state(state["generator"])
        if state["pool_ids"] and state["pool_ids"] != self._pool_ids:
            self._build_pool(list(state["pool_ids"]))
        self._pool_left = int(state["pool_left"])
        self._sim, self._obs, self._index = None, None, None
        if state["index"] is not None:
            self._start(state["index"])
            assert self._sim is not None
            self._sim.load_state_dict(state["sim"])
            self._episode = {k: v.to(self.device) for k, v in state["episode"].items()}
            self._obs = self._sim.observe()
        self.stats = EpisodeStats(**state["stats"])
        self.total_stats = EpisodeStats(**state["total_stats"])
        self.env_steps = int(state["env_steps"])
