"""Demo workers: logged segments with inferred actions -> expert :class:`Transitions`.

The expert's inferred actions (``scene.expert_actions``) are replayed through the closed-loop
:class:`~bcsac.sim.env.Simulator` from the fitted start state, so observations, rewards and
actions are exactly what a rollout of the expert policy sees (the same format as the rollout
workers' transitions; SPEC section 7: "log states, inferred actions, rewards").

Rows are step-major: row ``t * B + b`` is step t of segment b (only segments with actions).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import torch

from bcsac.sim.build import build_scenes, read_split, select_segments
from bcsac.sim.config import ObservationConfig, RewardConfig, SimConfig
from bcsac.sim.env import Simulator
from bcsac.sim.observations import Observation
from bcsac.sim.scene import Scene
from bcsac.training.transitions import Transitions, cat_observations, unit_actions

__all__ = ["DemoWorker", "demo_transitions"]

log = logging.getLogger(__name__)


@torch.no_grad()
def demo_transitions(
    scene: Scene,
    sim_cfg: SimConfig | None = None,
    reward_cfg: RewardConfig | None = None,
    obs_cfg: ObservationConfig | None = None,
    *,
    terminate_on_failure: bool = False,
) -> Transitions:
    """The expert replay of every segment of ``scene`` with ``has_actions``: B' * T transitions
    (obs_t, unit(expert action_t), r_{t+1}, obs_{t+1}), step-major, on the scene's device.

    ``terminate_on_failure`` marks collision or off-road steps terminal (default: none is)."""
    sim_cfg, obs_cfg = sim_cfg or SimConfig(), obs_cfg or ObservationConfig()
    keep = torch.nonzero(scene.has_actions.cpu()).flatten()
    if keep.numel() == 0:
        return Transitions.empty(obs_cfg, scene.device)
    if keep.numel() < scene.batch_size:
        scene = scene.take(keep)
    sim = Simulator(scene, sim_cfg, reward_cfg, obs_cfg)
    first = sim.reset()
    assert first is not None
    observations: list[Observation] = [first]
    rewards, terminals = [], []
    for t in range(scene.num_steps):
        result = sim.step(scene.expert_actions[:, t])
        assert result.obs is not None
        observations.append(result.obs)
        rewards.append(result.reward.float())
        failed = result.metrics.collision | result.metrics.offroad
        terminals.append(failed if terminate_on_failure else torch.zeros_like(failed))
    action = unit_actions(scene.expert_actions, sim_cfg).transpose(0, 1).reshape(-1, 2)
    return Transitions(
        obs=cat_observations(observations[:-1]),
        action=action,
        reward=torch.cat(rewards),
        next_obs=cat_observations(observations[1:]),
        terminal=torch.cat(terminals),
    )


class DemoWorker:
    """Cycles through ``segment_ids`` of ``split`` (those with inferred ego actions) in a seeded
    shuffled order, ``batch_segments`` at a time; :meth:`next_chunk` returns the expert
    transitions of the next batch. The split's arrays are read once, at construction; each chunk
    builds its batch's scene (about 12 ms per segment on one CPU core) and replays it.
    """

    def __init__(
        self,
        ds: Path | str,
        split: str = "train",
        segment_ids: list[str] | None = None,
        batch_segments: int = 64,
        sim_cfg: SimConfig | None = None,
        reward_cfg: RewardConfig | None = None,
        obs_cfg: ObservationConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
        *,
        terminate_on_failure: bool = False,
    ) -> None:
        if batch_segments < 1:
            raise ValueError(f"batch_segments must be at least 1, not {batch_segments}")
        self.sim_cfg, self.reward_cfg = sim_cfg or SimConfig(), reward_cfg or RewardConfig()
        self.obs_cfg = obs_cfg or ObservationConfig()
        self.batch_segments, self.device = batch_segments, torch.device(device)
        self.terminate_on_failure = terminate_on_failure
        self._arrays, self._actions, ids = read_split(ds, split, segment_ids)
        self.segment_ids = _with_actions(ids, self._actions, f"split {split!r} of {ds}")
        self.num_steps = int(self._arrays.x_m.shape[2]) - 1
        self._gen = torch.Generator()
        self._gen.manual_seed(seed)
        self._order: list[int] = []
        self._pos = 0
        self.epoch = 0
        """Completed passes over the segments."""

    @property
    def transitions_per_epoch(self) -> int:
        """Transitions of one pass: segments with actions x T."""
        return len(self.segment_ids) * self.num_steps

    def next_batch_ids(self) -> list[str]:
        """The segment ids of the next chunk (advances the order)."""
        if self._pos >= len(self._order):
            if self._order:
                self.epoch += 1
            self._order = torch.randperm(len(self.segment_ids), generator=self._gen).tolist()
            self._pos = 0
        rows = self._order[self._pos : self._pos + self.batch_segments]
        self._pos += len(rows)
        return [self.segment_ids[i] for i in rows]

    def next_chunk(self) -> Transitions:
        """Expert transitions of the next batch of segments (batch x T rows)."""
        ids = self.next_batch_ids()
        scene = build_scenes(
            select_segments(self._arrays, ids),
            self._actions,
            self.sim_cfg,
            self.device,
            obs_cfg=self.obs_cfg,
        )
        return demo_transitions(
            scene,
            self.sim_cfg,
            self.reward_cfg,
            self.obs_cfg,
            terminate_on_failure=self.terminate_on_failure,
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "generator": self._gen.get_state(),
            "order": list(self._order),
            "pos": self._pos,
            "epoch": self.epoch,
            "segment_ids": list(self.segment_ids),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (ValueError for another segment list)."""
        if list(state["segment_ids"]) != self.segment_ids:
            raise ValueError("the state was saved for another list of demo segments")
        self._gen.set_state(state["generator"])
        self._order, self._pos = list(state["order"]), int(state["pos"])
        self.epoch = int(state["epoch"])


def _with_actions(ids: list[str], actions: pa.Table | None, where: str) -> list[str]:
    """``ids`` that have an ego row in the ``actions`` table (ValueError when none has)."""
    have = set() if actions is None else set(pc.unique(actions["segment_id"]).to_pylist())
    kept = [s for s in ids if s in have]
    if not kept:
        raise ValueError(f"no segment of {where} has inferred actions; run bcsac infer-actions")
    if len(kept) < len(ids):
        log.warning(
            "%d of %d demo segments have no inferred actions", len(ids) - len(kept), len(ids)
        )
    return kept
