"""Demo transitions: the expert's inferred actions replayed through the simulator."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from bcsac.sim.build import load_scenes
from bcsac.sim.config import RewardConfig, SimConfig
from bcsac.sim.pipeline import cpu_threads
from bcsac.sim.policies import ExpertPolicy
from bcsac.sim.rollout import run_episodes
from bcsac.sim.scene import Scene
from bcsac.training.actions import to_env
from bcsac.training.demos import DemoWorker, demo_transitions
from bcsac.training.transitions import UNIT_EPS

SHAPED = RewardConfig(collision_offset_m=10.0, offroad_offset_m=5.0, progress_weight=0.1)
"""Offsets and a progress term that make most steps' rewards non-zero (the expert never fails)."""


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """The simulator steps small tensors: one CPU thread is faster (much, on a busy machine)."""
    with cpu_threads("cpu", 1):
        yield


@pytest.fixture(scope="module")
def scene(sim_ds: Path) -> Scene:
    """The 4 train segments of the shared synthetic dataset (all with inferred actions)."""
    return load_scenes(sim_ds, "train")


def test_demo_transitions_replay_the_expert(scene: Scene) -> None:
    tr = demo_transitions(scene, reward_cfg=SHAPED)
    n_b, n_t = scene.batch_size, scene.num_steps
    assert bool(scene.has_actions.all()) and tr.num == n_b * n_t
    assert float(tr.action.abs().max()) <= 1.0 - UNIT_EPS
    expert = run_episodes(scene, ExpertPolicy(), reward_cfg=SHAPED)
    assert (tr.reward != 0).float().mean() > 0.5
    assert torch.equal(tr.reward, expert.reward.T.reshape(-1))  # step-major rows, same numbers
    bounds = SimConfig()
    clipped = scene.expert_actions.clamp(
        torch.tensor([-bounds.max_steer_rad, bounds.min_accel_mps2]),
        torch.tensor([bounds.max_steer_rad, bounds.max_accel_mps2]),
    )
    torch.testing.assert_close(
        to_env(tr.action, bounds), clipped.transpose(0, 1).reshape(-1, 2), atol=1e-5, rtol=0
    )
    assert torch.equal(tr.next_obs.agents[:-n_b], tr.obs.agents[n_b:])  # obs_{t+1} chains on
    torch.testing.assert_close(tr.obs.ego[:n_b, 0], scene.ego_start[:, 3] / 20.0)
    assert not tr.terminal.any()


def test_only_segments_with_actions(scene: Scene) -> None:
    some = dataclasses.replace(scene, has_actions=torch.tensor([True, False, True, False]))
    tr = demo_transitions(some, reward_cfg=SHAPED)
    assert tr.num == 2 * scene.num_steps
    full = demo_transitions(scene, reward_cfg=SHAPED).reward.view(scene.num_steps, -1)
    torch.testing.assert_close(tr.reward.view(scene.num_steps, 2), full[:, [0, 2]])
    none = dataclasses.replace(scene, has_actions=torch.zeros(4, dtype=torch.bool))
    assert demo_transitions(none).num == 0


def test_terminal_on_failure(scene: Scene) -> None:
    tr = demo_transitions(scene, terminate_on_failure=True)
    steps = run_episodes(scene, ExpertPolicy()).steps
    assert torch.equal(tr.terminal, (steps.collision | steps.offroad).T.reshape(-1))


def test_demo_worker_cycles_in_a_seeded_order(sim_ds: Path) -> None:
    a = DemoWorker(sim_ds, "train", batch_segments=3, seed=7)
    b = DemoWorker(sim_ds, "train", batch_segments=3, seed=7)
    assert len(a.segment_ids) == 4 and a.transitions_per_epoch == 4 * a.num_steps
    first = a.next_chunk()
    assert first.num == 3 * a.num_steps
    assert torch.equal(first.reward, b.next_chunk().reward)  # deterministic
    state = a.state_dict()
    rest = a.next_batch_ids()
    assert len(rest) == 1 and a.epoch == 0
    epoch = [a.next_batch_ids(), a.next_batch_ids()]
    assert a.epoch == 1 and sorted(epoch[0] + epoch[1]) == sorted(a.segment_ids)
    other = DemoWorker(sim_ds, "train", batch_segments=4, seed=8)
    assert sorted(other.next_batch_ids()) == sorted(a.segment_ids)
    c = DemoWorker(sim_ds, "train", batch_segments=3, seed=0)
    c.load_state_dict(state)  # resumes the saved order
    assert c.next_batch_ids() == rest and c.next_batch_ids() == epoch[0]
    with pytest.raises(KeyError, match="not in split"):
        DemoWorker(sim_ds, "train", segment_ids=["nope"])
