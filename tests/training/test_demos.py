"""Demo transitions: the expert's inferred actions replayed through the simulator, and perturbed
demonstrations labelled by the log tracker."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from bcsac.device import cpu_threads
from bcsac.errors import RequestError
from bcsac.sim.config import RewardConfig, SimConfig
from bcsac.sim.env import Simulator
from bcsac.sim.load import load_scenes
from bcsac.sim.policies import ExpertPolicy, TrackerPolicy
from bcsac.sim.rollout import run_episodes
from bcsac.sim.scene import Scene
from bcsac.training.actions import to_env
from bcsac.training.demos import DemoNoise, DemoWorker, demo_rollout, demo_transitions, ou_noise
from bcsac.training.transitions import OBS_FIELDS, UNIT_EPS, Transitions, unit_actions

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
    with pytest.raises(RequestError, match="not in split"):
        DemoWorker(sim_ds, "train", segment_ids=["nope"])


# ----------------------------------------------------------------------------- perturbed demos

NOISY = DemoNoise(perturb_fraction=1.0, steer_rad=0.05, accel_mps2=1.0, correlation_steps=10.0)


def _same(a: Transitions, b: Transitions) -> bool:
    """Every field of the two transitions is identical."""
    obs = all(torch.equal(getattr(a.obs, n), getattr(b.obs, n)) for n in OBS_FIELDS)
    nxt = all(torch.equal(getattr(a.next_obs, n), getattr(b.next_obs, n)) for n in OBS_FIELDS)
    rest = all(torch.equal(x, y) for x, y in [(a.action, b.action), (a.reward, b.reward),
                                             (a.terminal, b.terminal)])  # fmt: skip
    return obs and nxt and rest


def _expert_path(scene: Scene) -> torch.Tensor:
    """(B, K, 4) the expert replay's ego states."""
    return run_episodes(scene, ExpertPolicy()).ego


def test_ou_noise_is_zero_mean_correlated_and_seeded() -> None:
    noise = ou_noise(400, 150, (0.05, 1.0), 10.0, torch.Generator().manual_seed(0))
    assert noise.shape == (400, 150, 2)
    torch.testing.assert_close(noise.std(dim=(0, 1)), torch.tensor([0.05, 1.0]), rtol=0.05, atol=0)
    assert (noise.mean(dim=(0, 1)).abs() < 0.06 * torch.tensor([0.05, 1.0])).all()  # zero-mean
    lag1 = (noise[:, 1:] * noise[:, :-1]).mean(dim=(0, 1)) / noise.var(dim=(0, 1))
    torch.testing.assert_close(lag1, torch.full((2,), 0.905), atol=0.02, rtol=0)  # exp(-1/10)
    again = ou_noise(400, 150, (0.05, 1.0), 10.0, torch.Generator().manual_seed(0))
    assert torch.equal(noise, again)
    white = ou_noise(400, 150, (0.05, 1.0), 0.0, torch.Generator().manual_seed(0))
    assert (white[:, 1:] * white[:, :-1]).mean(dim=(0, 1)).abs().max() < 0.01


def test_perturbed_demos_store_the_trackers_clean_action(scene: Scene) -> None:
    """Perturbed episodes execute tracker + noise; the label at every visited state is the
    tracker's action there (recomputed), the reward and next state follow the executed action."""
    out = demo_rollout(scene, reward_cfg=SHAPED, noise=NOISY, generator=torch.Generator())
    n_b, n_t = scene.batch_size, scene.num_steps
    tr, cfg, tracker = out.transitions, SimConfig(), TrackerPolicy()
    assert out.perturbed.all() and out.segment_id == scene.segment_id
    assert tr.num == n_b * n_t and tr.action.shape == (n_b * n_t, 2)
    assert out.ego.shape == (n_b, n_t + 1, 4) and out.label.shape == out.executed.shape
    clean = demo_transitions(scene, reward_cfg=SHAPED)
    assert all(getattr(tr.obs, n).shape == getattr(clean.obs, n).shape for n in OBS_FIELDS)
    for t in range(n_t):
        assert torch.equal(out.label[:, t], tracker.act(scene, t, out.ego[:, t], None))
    assert torch.equal(tr.action, unit_actions(out.label, cfg).transpose(0, 1).reshape(-1, 2))
    noise = out.executed - out.label
    assert noise.abs().amax(dim=(0, 1)).min() > 0  # both channels perturbed
    assert (out.executed[..., 0].abs() <= cfg.max_steer_rad).all()
    assert (out.executed[..., 1] >= -out.ego[:, :-1, 3].clamp(min=0) / scene.dt_s - 1e-6).all()
    assert (out.ego[..., 3] >= -1e-6).all()  # never reversing
    sim = Simulator(scene, reward_cfg=SHAPED)
    sim.reset(with_obs=False)
    for t in range(n_t):  # the stored rewards and states are those of the executed actions
        step = sim.step(out.executed[:, t], with_obs=False)
        assert torch.equal(step.ego, out.ego[:, t + 1])
        assert torch.equal(step.reward.float(), tr.reward[t * n_b : (t + 1) * n_b])
    deviation = (out.ego[..., :2] - _expert_path(scene)[..., :2]).norm(dim=-1)
    assert deviation.amax() > 0.1  # it left the expert's path ...
    assert not torch.equal(tr.action, clean.action)  # ... and its labels bring it back


def test_some_episodes_perturbed_the_others_the_expert_replay(scene: Scene) -> None:
    half = dataclasses.replace(NOISY, perturb_fraction=0.5)
    outs = [demo_rollout(scene, noise=half, generator=torch.Generator().manual_seed(s))
            for s in range(6)]  # fmt: skip
    mixed = next(o for o in outs if 0 < int(o.perturbed.sum()) < scene.batch_size)
    expert = _expert_path(scene)
    keep = ~mixed.perturbed
    assert torch.equal(mixed.ego[keep], expert[keep])
    assert torch.equal(mixed.label[keep], scene.expert_actions[keep])
    assert torch.equal(mixed.executed[keep], scene.expert_actions[keep])
    assert not torch.equal(mixed.ego[~keep], expert[~keep])


def test_perturb_fraction_zero_is_the_expert_replay(scene: Scene, sim_ds: Path) -> None:
    off = dataclasses.replace(NOISY, perturb_fraction=0.0)
    expert = demo_transitions(scene, reward_cfg=SHAPED)
    assert _same(demo_transitions(scene, reward_cfg=SHAPED, noise=off), expert)
    a = DemoWorker(sim_ds, "train", batch_segments=3, seed=7, noise=off)
    b = DemoWorker(sim_ds, "train", batch_segments=3, seed=7)
    assert _same(a.next_chunk(), b.next_chunk()) and _same(a.next_chunk(), b.next_chunk())
    assert a.perturbed_episodes == 0 and a.episodes == 4


def test_demo_worker_noise_is_seeded(sim_ds: Path) -> None:
    def worker(seed: int) -> DemoWorker:
        return DemoWorker(sim_ds, "train", batch_segments=4, seed=seed, noise=NOISY)

    a, b, c = worker(7), worker(7), worker(8)
    first = a.next_chunk()
    assert _same(first, b.next_chunk())  # same seed: the same transitions
    assert not torch.equal(first.action, c.next_chunk().action)  # another seed: other noise
    state = a.state_dict()
    second = a.next_chunk()  # the next pass over the same 4 segments: fresh noise
    assert a.epoch == 1 and a.perturbed_episodes == 8
    assert not torch.equal(second.action, first.action)
    d = worker(0)
    d.load_state_dict(state)  # restores the order and the noise
    assert _same(d.next_chunk(), second)
