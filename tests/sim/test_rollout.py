"""Episodes: the simulator's step contract, the built-in policies, and what they do on synthetic
logs with and without designed hazards."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.pipeline import ingest
from bcsac.inverse_dynamics.pipeline import infer_actions
from bcsac.schema import LightState
from bcsac.sim.config import SimConfig
from bcsac.sim.env import Simulator, route_position
from bcsac.sim.load import load_scenes
from bcsac.sim.policies import POLICIES, ConstVelPolicy, ExpertPolicy, IdmPolicy, make_policy
from bcsac.sim.rollout import log_episode, run_episodes, simulate_split
from bcsac.sim.scene import Scene
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus


def _dataset(root: Path, hazards_per_min: float, seed: int) -> Path:
    write_corpus(
        root / "logs",
        SynthConfig(seed=seed, num_logs=3, minutes=1.0, hazard_rate_per_min=hazards_per_min),
        "mcap",
    )
    ingest(root / "logs", root / "DS", IngestConfig(max_agents=32, test_fraction=0.0))
    infer_actions(root / "DS")
    return root / "DS"


@pytest.fixture(scope="module")
def calm_ds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """15 train segments without designed hazards."""
    return _dataset(tmp_path_factory.mktemp("calm"), 0.0, seed=5)


@pytest.fixture(scope="module")
def hazard_ds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """15 train segments with 8 designed hazards per minute."""
    return _dataset(tmp_path_factory.mktemp("hazards"), 8.0, seed=5)


def test_step_contract(train_scene: Scene) -> None:
    sim = Simulator(train_scene)
    obs = sim.reset()
    assert obs is not None and obs.agents.shape[0] == train_scene.batch_size
    b = train_scene.batch_size
    wild = torch.tensor([[5.0, 50.0]]).expand(b, 2)  # far beyond the bounds
    res = sim.step(wild)
    assert res.ego.shape == (b, 4) and res.reward.shape == (b,)
    speed_gain = res.ego[:, 3] - train_scene.ego_start[:, 3]
    torch.testing.assert_close(speed_gain, torch.full((b,), 4.0 * train_scene.dt_s))  # clipped
    for _ in range(train_scene.num_steps - 1):
        res = sim.step(torch.zeros(b, 2), with_obs=False)
    assert sim.done and res.obs is None
    with pytest.raises(RuntimeError, match="reset"):
        sim.step(torch.zeros(b, 2))
    sim.reset(with_obs=False)
    assert sim.t == 0 and torch.equal(sim.ego, train_scene.ego_start)


def test_policies_by_name() -> None:
    assert [make_policy(n).name for n in POLICIES] == list(POLICIES)
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("teleport")


def test_episodes_are_deterministic(train_scene: Scene) -> None:
    a = run_episodes(train_scene, IdmPolicy())
    b = run_episodes(train_scene, IdmPolicy())
    assert torch.equal(a.ego, b.ego) and torch.equal(a.reward, b.reward)


def test_const_vel_keeps_speed_and_heading(train_scene: Scene) -> None:
    roll = run_episodes(train_scene, ConstVelPolicy())
    torch.testing.assert_close(roll.ego[:, -1, 3], train_scene.ego_start[:, 3])
    torch.testing.assert_close(roll.ego[:, -1, 2], train_scene.ego_start[:, 2])


def _park_on_route(scene: Scene, ahead_m: float) -> tuple[Scene, torch.Tensor]:
    """Agent slot 0 becomes a car parked on the route ``ahead_m`` past the ego's start, for the
    whole episode; returns the scene and the car's route arc length (B,)."""
    s0 = route_position(scene, scene.ego_start)
    last = scene.route_valid.sum(1) - 1
    idx = torch.searchsorted(scene.route_s.contiguous(), (s0 + ahead_m)[:, None].contiguous())
    idx = torch.minimum(idx[:, 0], last - 1)
    rows = torch.arange(scene.batch_size)
    here, nxt = scene.route_xy[rows, idx], scene.route_xy[rows, idx + 1]
    heading = torch.atan2(nxt[:, 1] - here[:, 1], nxt[:, 0] - here[:, 0])
    fields = {k: v.clone() for k, v in scene.__dict__.items() if isinstance(v, torch.Tensor)}
    fields["agent_xy"][:, 0] = here[:, None, :]
    fields["agent_heading"][:, 0] = heading[:, None]
    fields["agent_vel"][:, 0] = 0.0
    fields["agent_valid"][:, 0] = True
    fields["agent_size"][:, 0] = torch.tensor([4.5, 2.0])
    parked = Scene(**{**scene.__dict__, **fields})
    return parked, scene.route_s[rows, idx]


def test_idm_stops_behind_a_car_parked_on_its_route(train_scene: Scene) -> None:
    scene, s_car = _park_on_route(train_scene, 30.0)
    roll = run_episodes(scene, IdmPolicy())
    free = run_episodes(train_scene, IdmPolicy())
    moving = scene.ego_start[:, 3] > 2.0
    assert moving.any()
    clear = 0.5 * (4.5 + scene.ego_size[:, 0])
    s_end = route_position(scene, roll.ego[:, -1])
    assert (s_end[moving] < s_car[moving] - clear[moving]).all()  # never reached it
    assert (roll.ego[moving, -1, 3].abs() < 0.5).all()  # and stands still
    s_free = route_position(train_scene, free.ego[:, -1])
    assert (s_free[moving] > s_car[moving]).all()  # without the car it drives past that point


def test_calm_logs_expert_and_log_never_fail(calm_ds: Path) -> None:
    scene = load_scenes(calm_ds, "train")
    expert = run_episodes(scene, ExpertPolicy())
    log = log_episode(scene)
    assert scene.batch_size >= 10
    assert not expert.episode.failure.any() and not log.failure.any()
    # the expert's replay stays on the log, as the inverse-dynamics quality says
    drift = (expert.ego[..., :2] - scene.ego_log[..., :2]).norm(dim=-1)
    assert drift.quantile(0.95) < 0.1 and drift.max() < 0.3
    torch.testing.assert_close(
        expert.episode.progress_ratio, torch.ones(scene.batch_size), atol=0.02, rtol=0
    )


def test_hazards_make_simple_policies_fail_more_than_the_expert(hazard_ds: Path) -> None:
    summary = simulate_split(hazard_ds, [make_policy(n) for n in POLICIES], "train")
    expert, log = summary["expert"], summary["log"]
    assert abs(expert["failure_pct"] - log["failure_pct"]) <= 1.0
    assert summary["const-vel"]["failure_pct"] > expert["failure_pct"]
    assert summary["idm"]["failure_pct"] > expert["failure_pct"]


def test_simulate_split_batches_give_the_same_summary(hazard_ds: Path) -> None:
    policies = [ConstVelPolicy()]
    whole = simulate_split(hazard_ds, policies, "train", batch_size=256)
    parts = simulate_split(hazard_ds, policies, "train", batch_size=4, sim_cfg=SimConfig())
    assert list(whole) == list(parts)
    for name, summary in whole.items():  # NaN (a share of no segments) != NaN: compare as NaN
        assert summary.keys() == parts[name].keys()
        for key, value in summary.items():
            assert value == parts[name][key] or (math.isnan(value) and math.isnan(parts[name][key]))


# ----------------------------------------------------------------------------- what happened


def _replace(scene: Scene, **values: torch.Tensor) -> Scene:
    return dataclasses.replace(scene, **values)


def _with_light(scene: Scene, xy: torch.Tensor, state: LightState) -> Scene:
    """``scene`` with one more light at ``xy`` (B, 2), in ``state`` at every step."""
    b, _, k = scene.light_state.shape
    return _replace(
        scene,
        light_xy=torch.cat([scene.light_xy, xy[:, None].to(scene.light_xy.dtype)], 1),
        light_state=torch.cat([scene.light_state, torch.full((b, 1, k), int(state))], 1),
        light_valid=torch.cat([scene.light_valid, torch.ones(b, 1, dtype=torch.bool)], 1),
    )


def test_red_light_running_of_the_logged_ego(train_scene: Scene) -> None:
    """A light put on the logged path between steps 50 and 51 (every logged ego drives past that
    point, some after waiting there): the log runs it when it is red; not when green, nor when
    the light is 3.5 m to the side (the next lane, off the route)."""
    scene, t = train_scene, 50
    a, b = scene.ego_log[:, t, :2], scene.ego_log[:, t + 1, :2]
    assert not log_episode(scene).ran_red_light.any()
    mid = 0.5 * (a + b)
    red = log_episode(_with_light(scene, mid, LightState.RED))
    assert red.ran_red_light.all()
    assert not red.failure.any()  # a red light is not a failure (the paper's; docs/metrics.md)
    assert not log_episode(_with_light(scene, mid, LightState.GREEN)).ran_red_light.any()
    h = scene.ego_log[:, t, 2]
    beside = mid + 3.5 * torch.stack([-h.sin(), h.cos()], -1)
    assert not log_episode(_with_light(scene, beside, LightState.RED)).ran_red_light.any()
    expert = run_episodes(_with_light(scene, mid, LightState.RED), ExpertPolicy())
    assert expert.episode.ran_red_light.all()  # the replay drives the same path


def _follower(scene: Scene, offset_m: float, from_t: int = 30) -> Scene:
    """Agent slot 0 becomes a 4.5 x 2 m car that drives the ego's logged path ``offset_m`` ahead
    of it (negative: behind), 0.5 m into the ego box, from step ``from_t`` on."""
    ego = scene.ego_log
    reach = 0.5 * (4.5 + scene.ego_size[:, 0]) - 0.5
    along = (offset_m * reach)[:, None]
    h = ego[..., 2]
    xy = ego[..., :2] + along[..., None] * torch.stack([h.cos(), h.sin()], -1)
    valid = torch.arange(ego.shape[1]) >= from_t
    fields = {
        "agent_xy": scene.agent_xy.clone(),
        "agent_heading": scene.agent_heading.clone(),
        "agent_valid": scene.agent_valid.clone(),
        "agent_size": scene.agent_size.clone(),
    }
    fields["agent_xy"][:, 0] = xy
    fields["agent_heading"][:, 0] = h
    fields["agent_valid"][:, 0] = valid
    fields["agent_size"][:, 0] = torch.tensor([4.5, 2.0])
    return _replace(scene, **fields)


def test_rear_ended_is_not_at_fault(train_scene: Scene) -> None:
    forward = (train_scene.ego_log[:, 30, 3] >= 0).all()
    assert forward
    behind = log_episode(_follower(train_scene, -1.0))
    assert behind.collision.all() and behind.rear_ended.all()
    assert not behind.at_fault_collision.any() and behind.failure.all()
    ahead = log_episode(_follower(train_scene, 1.0))
    assert ahead.collision.all() and ahead.at_fault_collision.all() and not ahead.rear_ended.any()
    assert torch.equal(ahead.first_failure_step, torch.full_like(ahead.first_failure_step, 29))
    replay = run_episodes(_follower(train_scene, -1.0), ExpertPolicy()).episode
    assert replay.rear_ended.all() and not replay.at_fault_collision.any()
