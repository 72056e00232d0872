"""Rollout workers: seeded episodes of the training segments under an actor."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

from bcsac.device import cpu_threads
from bcsac.sim.config import RewardConfig, SimConfig
from bcsac.sim.observations import Observation
from bcsac.sim.policies import ExpertPolicy
from bcsac.sim.rollout import run_episodes
from bcsac.training.collect import RolloutWorker
from bcsac.training.transitions import UNIT_EPS, Transitions, unit_actions

T = 150
"""Steps per segment of the shared synthetic dataset."""
SHAPED = RewardConfig(collision_offset_m=10.0, offroad_offset_m=5.0, progress_weight=0.1)
"""Offsets and a progress term that make most steps' rewards non-zero (the expert never fails)."""


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    with cpu_threads("cpu", 1):
        yield


def random_actor(seed: int) -> Callable[[Observation], torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return lambda obs: torch.rand(obs.ego.shape[0], 2, generator=gen) * 2.4 - 1.2


def obs_actor(obs: Observation) -> torch.Tensor:
    """A deterministic actor that reads the observation (gentle steering, speed keeping)."""
    steer = 0.3 * torch.tanh(obs.route[:, 4, 1] * 5.0)
    accel = torch.tanh(1.0 - 2.0 * obs.ego[:, 0]) * 0.5 + 0.2
    return torch.stack([steer, accel], dim=-1)


def brake_actor(obs: Observation) -> torch.Tensor:
    """Straight ahead, full braking."""
    return torch.tensor([[0.0, -1.0]]).expand(obs.ego.shape[0], 2)


def _same(a: Transitions, b: Transitions) -> bool:
    return all(
        torch.equal(x, y)
        for x, y in [
            (a.action, b.action),
            (a.reward, b.reward),
            (a.obs.agents, b.obs.agents),
            (a.obs.road, b.obs.road),
            (a.next_obs.route, b.next_obs.route),
            (a.terminal, b.terminal),
        ]
    )


def test_runs_are_seeded(sim_ds: Path) -> None:
    a = RolloutWorker(sim_ds, "train", num_envs=3, seed=1)
    b = RolloutWorker(sim_ds, "train", num_envs=3, seed=1)
    ta, tb = a.run(random_actor(0), 20), b.run(random_actor(0), 20)
    assert ta.num == 3 * 20 and a.env_steps == 60
    assert _same(ta, tb) and a.current_segment_ids == b.current_segment_ids
    assert len(set(a.current_segment_ids)) == 3  # without replacement from the 4 segments
    assert float(ta.action.abs().max()) <= 1.0 - UNIT_EPS  # actions beyond +-1 are clipped
    torch.testing.assert_close(ta.next_obs.ego[:-3], ta.obs.ego[3:])  # step-major rows
    draws = set()
    for seed in (2, 3, 4, 5):
        w = RolloutWorker(sim_ds, "train", num_envs=3, seed=seed)
        w.run(random_actor(0), 1)
        draws.add(w.current_segment_ids)
    assert len(draws) > 1  # the seed picks the segments


def test_episode_boundary_and_stats(sim_ds: Path) -> None:
    worker = RolloutWorker(sim_ds, "train", num_envs=3, seed=0, terminate_on_failure=True)
    tr = worker.run(random_actor(1), T + 10)
    assert tr.num == 3 * (T + 10)
    stats = worker.take_stats()
    assert stats.episodes == 3 and 0 < stats.failures <= 3
    failed_envs = tr.terminal.view(T + 10, 3)[:T].any(0)  # terminal = a failure step
    assert int(failed_envs.sum()) == stats.failures
    assert stats.failures >= max(stats.collisions, stats.offroads)
    assert worker.take_stats().episodes == 0 and worker.total_stats.episodes == 3
    assert worker.simulator is not None and worker.simulator.t == 10
    scene = worker.simulator.scene
    start = tr.obs.ego.view(T + 10, 3, -1)[T]  # the first step of the new episode
    torch.testing.assert_close(start[:, 0], scene.ego_start[:, 3] / 20.0)
    assert not torch.equal(tr.next_obs.ego.view(T + 10, 3, -1)[T - 1], start)
    summary = stats.summary()
    assert summary["episodes"] == 3 and 0 <= summary["failure_pct"] <= 100


def test_expert_actions_give_the_expert_rewards(sim_ds: Path) -> None:
    worker = RolloutWorker(
        sim_ds, "train", num_envs=4, seed=0, reward_cfg=SHAPED, terminate_on_failure=True
    )
    worker.run(random_actor(0), T)  # one whole episode; the next run starts a fresh one
    cfg = SimConfig()
    captured = []

    def expert(obs: Observation) -> torch.Tensor:
        sim = worker.simulator
        assert sim is not None
        captured.append(sim.scene)
        return unit_actions(sim.scene.expert_actions[:, sim.t], cfg)

    tr = worker.run(expert, T)
    replay = run_episodes(captured[0], ExpertPolicy(), reward_cfg=SHAPED)
    assert (replay.reward != 0).float().mean() > 0.5
    torch.testing.assert_close(tr.reward, replay.reward.T.reshape(-1), atol=1e-4, rtol=0)
    failed = (replay.steps.collision | replay.steps.offroad).T.reshape(-1)
    assert torch.equal(tr.terminal, failed)
    assert worker.take_stats().episodes == 8


@pytest.mark.parametrize("agents", ["log", "idm"])
def test_resume_continues_exactly(sim_ds: Path, agents: str) -> None:
    cfg = SimConfig(agents=agents)
    actor = obs_actor if agents == "log" else brake_actor  # braking: followers react
    whole = RolloutWorker(sim_ds, "train", num_envs=2, seed=5, sim_cfg=cfg)
    first = whole.run(actor, 40)
    state = whole.state_dict()
    sim = whole.simulator
    assert sim is not None and (sim.agents is not None) == (agents == "idm")
    assert agents == "log" or (sim.agents is not None and sim.agents.reactive.any())
    rest = whole.run(actor, T)  # crosses into a second episode
    resumed = RolloutWorker(sim_ds, "train", num_envs=2, seed=123, sim_cfg=cfg)
    resumed.load_state_dict(state)
    again = resumed.run(actor, T)
    assert first.num == 80 and _same(rest, again)
    assert resumed.total_stats == whole.total_stats and resumed.env_steps == whole.env_steps
    assert resumed.current_segment_ids == whole.current_segment_ids


def test_small_pools_are_rebuilt(sim_ds: Path) -> None:
    worker = RolloutWorker(sim_ds, "train", num_envs=3, seed=0, pool_segments=2, pool_reuse=1)
    seen = set()
    for _ in range(3):
        worker.run(random_actor(2), T)
        seen.add(frozenset(worker._pool_ids))
    assert all(len(p) == 2 for p in seen) and len(seen) > 1
    assert worker.total_stats.episodes == 9
