"""NetworkPolicy drives episodes in the simulator with an actor or a BC network."""

from __future__ import annotations

import pytest
import torch

from bcsac.sim.build import build_scenes
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.env import Simulator
from bcsac.sim.rollout import run_episodes
from bcsac.sim.scene import Scene
from bcsac.training.config import EncoderConfig, NetworkConfig
from bcsac.training.networks import Actor, BCNet
from bcsac.training.policy import NetworkPolicy
from tests.sim.conftest import tiny_arrays

OBS_CFG = ObservationConfig(num_agents=8, num_road_points=8, num_lights=2, num_route_points=4)
NET_CFG = NetworkConfig(hidden_sizes=(16,), encoder=EncoderConfig(d_model=8, num_latents=2))


@pytest.fixture(scope="module")
def tiny_scene() -> Scene:
    """The two 11-step hand-made segments of tests/sim/conftest.py."""
    return build_scenes(tiny_arrays(), None, SimConfig(), obs_cfg=OBS_CFG)


def _episode(scene: Scene, policy: NetworkPolicy) -> torch.Tensor:
    return run_episodes(scene, policy, obs_cfg=OBS_CFG).ego


def test_actor_policy_runs_episodes(tiny_scene: Scene) -> None:
    torch.manual_seed(0)
    actor = Actor(OBS_CFG, NET_CFG)
    mean_policy = NetworkPolicy(actor)
    assert mean_policy.needs_observation and mean_policy.name == "bc-sac"
    ego = _episode(tiny_scene, mean_policy)
    assert ego.shape == (2, tiny_scene.num_steps + 1, 4) and torch.isfinite(ego).all()
    assert torch.equal(ego, _episode(tiny_scene, NetworkPolicy(actor)))  # deterministic
    sampled = [
        _episode(tiny_scene, NetworkPolicy(actor, deterministic=False, seed=s)) for s in (1, 1, 2)
    ]
    assert torch.equal(sampled[0], sampled[1]) and not torch.equal(sampled[0], sampled[2])


def test_policy_actions_are_env_actions_within_bounds(tiny_scene: Scene) -> None:
    torch.manual_seed(1)
    actor = Actor(OBS_CFG, NET_CFG)
    last = actor.head[-1]
    assert isinstance(last, torch.nn.Linear)
    with torch.no_grad():
        last.bias.copy_(torch.tensor([20.0, -20.0, 0.0, 0.0]))  # tanh(mean) near (1, -1)
    sim = Simulator(tiny_scene, obs_cfg=OBS_CFG)
    obs = sim.reset()
    assert obs is not None
    action = NetworkPolicy(actor).act(tiny_scene, 0, sim.ego, obs)
    assert action.shape == (2, 2) and action.dtype == obs.ego.dtype
    assert not action.is_inference()
    torch.testing.assert_close(action, torch.tensor([[0.6, -8.0]]).expand(2, 2), atol=1e-3, rtol=0)
    with pytest.raises(ValueError, match="observations"):
        NetworkPolicy(actor).act(tiny_scene, 0, sim.ego, None)


def test_bc_policy_takes_the_argmax_grid_action(tiny_scene: Scene) -> None:
    torch.manual_seed(2)
    net = BCNet(OBS_CFG, NET_CFG)
    last = net.head[-1]
    assert isinstance(last, torch.nn.Linear)
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
        last.bias[15 * 7 + 5] = 10.0  # steer 0 rad, accel 2 m/s^2
    rollout = run_episodes(
        tiny_scene, NetworkPolicy(net, name="bc", bc_action="argmax"), obs_cfg=OBS_CFG
    )
    speed = rollout.ego[:, :, 3]
    n, dt = tiny_scene.num_steps, tiny_scene.dt_s
    torch.testing.assert_close(speed[0, -1] - speed[0, 0], torch.tensor(2.0 * n * dt))
    # segment 1 starts reversing: the first step stops it (no reversing), then it speeds up
    assert speed[1, 0] < 0 and speed[1, 1] == 0
    torch.testing.assert_close(speed[1, -1], torch.tensor(2.0 * (n - 1) * dt))


def _two_bin_net() -> BCNet:
    """A BCNet whose softmax is 3/4 on (0 rad, 0 m/s^2) and 1/4 on (0.04 rad, 2 m/s^2)."""
    torch.manual_seed(3)
    net = BCNet(OBS_CFG, NET_CFG)
    last = net.head[-1]
    assert isinstance(last, torch.nn.Linear)
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-1e4)
        last.bias[15 * 7 + 4] = float(torch.log(torch.tensor(3.0)))
        last.bias[16 * 7 + 5] = 0.0
    return net


def test_bc_actions_mean_argmax_and_sample(tiny_scene: Scene) -> None:
    net = _two_bin_net()
    sim = Simulator(tiny_scene, obs_cfg=OBS_CFG)
    obs = sim.reset()
    assert obs is not None
    x = obs.to("cpu")
    torch.testing.assert_close(net.act(x, "mean"), torch.tensor([[0.01, 0.5]]).expand(2, 2))
    torch.testing.assert_close(net.act(x, "argmax"), torch.zeros(2, 2))
    draws = torch.cat([net.act(x, "sample", torch.Generator().manual_seed(s)) for s in range(200)])
    fast = (draws[:, 1] == 2.0).float().mean()
    assert set(draws[:, 1].tolist()) == {0.0, 2.0} and 0.15 < fast < 0.35
    with pytest.raises(ValueError, match="argmax, mean or sample"):
        net.act(x, "median")
    a = NetworkPolicy(net, name="bc", bc_action="sample", seed=1).act(tiny_scene, 0, sim.ego, obs)
    b = NetworkPolicy(net, name="bc", bc_action="sample", seed=1).act(tiny_scene, 0, sim.ego, obs)
    assert torch.equal(a, b)  # seeded
