"""Reactive agents (``SimConfig.agents = "idm"``): the log mode is untouched, a logged follower
stops behind an ego that stops where the log did not, agents that never meet the ego replay
their log, the invariants of the rule, what the metrics and observations see, reset and resume."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from bcsac.datasets.api import SegmentArrays
from bcsac.schema import MapFeatureType
from bcsac.sim.build import build_scenes
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.env import Simulator, evaluate_pose, evaluate_pose_reference
from bcsac.sim.metrics import episode_metrics, stack_steps
from bcsac.sim.observations import Observation, observe, past_states
from bcsac.sim.policies import ConstVelPolicy
from bcsac.sim.reactive import LoggedPaths, ReactiveAgents
from bcsac.sim.rollout import Rollout, run_episodes
from bcsac.sim.scene import Scene

IDM = SimConfig(agents="idm")
STEPS = 61
"""6 s at 10 Hz."""
FOLLOWER, BYSTANDER = 0, 1
"""Agent slots of :func:`straight_road`."""


def straight_road() -> Scene:
    """One segment on a straight road along +x: the logged ego drives at 10 m/s from x = 0; a
    4.5 x 2 m car (slot 0) follows it on the same line 15 m behind at 10 m/s; another (slot 1)
    comes the other way on y = 8 m at 8 m/s (it never meets the ego's lane)."""
    t = np.arange(STEPS) * 0.1
    shape = (1, 3, STEPS)
    x, y, vx = np.zeros(shape), np.zeros(shape), np.zeros(shape, np.float32)
    heading = np.zeros(shape, np.float32)
    x[0, 0], vx[0, 0] = 10.0 * t, 10.0
    x[0, 1], vx[0, 1] = -15.0 + 10.0 * t, 10.0
    x[0, 2], y[0, 2], vx[0, 2], heading[0, 2] = 60.0 - 8.0 * t, 8.0, -8.0, np.pi
    edge = np.array([[-60.0, -12.0], [200.0, -12.0], [200.0, 12.0], [-60.0, 12.0], [-60.0, -12]])
    return build_scenes(
        SegmentArrays(
            segment_id=np.array(["road_000000"]),
            t0_ns=np.zeros(1, np.int64),
            dt_s=0.1,
            x_m=x,
            y_m=y,
            heading_rad=heading,
            vx_mps=vx,
            vy_mps=np.zeros(shape, np.float32),
            valid=np.ones(shape, bool),
            agent_type=np.array([[1, 1, 1]], np.int8),
            length_m=np.array([[4.5, 4.5, 4.5]], np.float32),
            width_m=np.array([[2.0, 2.0, 2.0]], np.float32),
            track_id=np.array([["ego", "f", "b"]], dtype=object),
            map_xy=edge[None],
            map_type=np.full((1, 5), MapFeatureType.ROAD_EDGE, np.int8),
            map_polyline=np.zeros((1, 5), np.int32),
            map_valid=np.ones((1, 5), bool),
            route_xy=np.array([[[0.0, 0.0], [150.0, 0.0]]]),
            route_valid=np.ones((1, 2), bool),
            light_xy=np.zeros((1, 1, 2)),
            light_state=np.zeros((1, 1, STEPS), np.int8),
            light_valid=np.zeros((1, 1), bool),
        ),
        obs_cfg=ObservationConfig(num_road_points=8),
    )


@dataclass(frozen=True)
class Brake:
    """Full braking, straight ahead: the ego stops within 1.25 s where the log drove on."""

    name: str = "brake"
    needs_observation: bool = True

    def act(self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None) -> torch.Tensor:
        return torch.tensor([[0.0, -8.0]]).expand(ego.shape[0], 2)


OBS = ObservationConfig(num_road_points=8)


@pytest.fixture(scope="module")
def road() -> Scene:
    return straight_road()


def _episode(scene: Scene, cfg: SimConfig, policy: object = Brake()) -> Rollout:
    return run_episodes(scene, policy, cfg, obs_cfg=OBS)  # type: ignore[arg-type]


def test_log_mode_is_the_simulator_without_the_option(train_scene: Scene) -> None:
    """agents="log" steps on the given scene (no copy) and gives what the scene's own metrics
    and observations of the same ego states give, bit for bit, where "idm" does not."""
    plain, log = Simulator(train_scene), Simulator(train_scene, SimConfig(agents="log"))
    idm = Simulator(train_scene, IDM)
    assert log.scene is train_scene and log.agents is None and idm.scene is not train_scene
    policy, differs = ConstVelPolicy(), False
    obs = [s.reset() for s in (plain, log, idm)]
    for t in range(train_scene.num_steps):
        action = policy.act(train_scene, t, plain.ego, None)
        a, b, c = (s.step(action) for s in (plain, log, idm))
        assert torch.equal(a.ego, b.ego) and torch.equal(a.reward, b.reward)
        for name in ("collision", "min_distance_m", "near_miss", "edge_distance_m"):
            assert torch.equal(getattr(a.metrics, name), getattr(b.metrics, name))
        assert a.obs is not None and b.obs is not None and c.obs is not None
        assert torch.equal(a.obs.agents, b.obs.agents) and torch.equal(a.obs.ego, b.obs.ego)
        by_hand = observe(train_scene, t + 1, log.ego, None, past_states(log.trail, log.obs_cfg))
        assert torch.equal(by_hand.agents, b.obs.agents)
        fast = evaluate_pose(train_scene, t + 1, log.ego, log.sim_cfg)
        assert torch.equal(fast.min_distance_m, b.metrics.min_distance_m)
        differs |= not torch.equal(c.obs.agents, b.obs.agents)
    assert differs and obs[0] is not None  # const-vel makes some agents react under "idm"


def test_follower_rear_ends_under_log_and_stops_behind_under_idm(road: Scene) -> None:
    logged, reactive = _episode(road, SimConfig()), _episode(road, IDM)
    assert logged.episode.collision.all() and logged.episode.rear_ended.all()
    assert not reactive.episode.collision.any() and not reactive.episode.near_miss.any()
    follower = reactive.scene.agent_xy[0, FOLLOWER]  # (K, 2)
    ego_x = reactive.ego[0, :, 0]
    bumper_gap = ego_x - follower[:, 0] - 4.5  # both 4.5 m long, on y = 0
    assert bumper_gap.min() > 1.0
    assert abs(float(bumper_gap[-1]) - 2.0) < 0.2  # at rest the IDM's standstill gap, s0 = 2 m
    assert torch.equal(follower[:, 1], torch.zeros(STEPS))  # on its logged path: y = 0
    assert torch.equal(reactive.scene.agent_heading[0, FOLLOWER], torch.zeros(STEPS))
    speed = reactive.scene.agent_vel[0, FOLLOWER].norm(dim=-1)
    assert float(speed[-1]) < 0.05 and float(follower[-1, 0]) < float(road.agent_xy[0, 0, -1, 0])


def test_the_policy_is_given_the_scene_as_simulated(road: Scene) -> None:
    """run_episodes hands the policy the scene with the reactive agents (an ``idm`` ego brakes
    for them, not for where their log would be)."""
    seen: list[Scene] = []

    class Spy(Brake):
        def act(
            self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None
        ) -> torch.Tensor:
            seen.append(scene)
            return super().act(scene, t, ego, obs)

    rollout = _episode(road, IDM, Spy())
    assert rollout.scene is not road and all(scene is rollout.scene for scene in seen)
    assert len(seen) == road.num_steps and _episode(road, SimConfig(), Spy()).scene is road


def test_an_agent_that_never_meets_the_ego_replays_its_log(road: Scene) -> None:
    sim = Simulator(road, IDM, obs_cfg=OBS)
    sim.reset()
    for t in range(road.num_steps):
        sim.step(Brake().act(road, t, sim.ego, None), with_obs=False)
    assert sim.agents is not None and sim.agents.reactive[0].tolist() == [True, False]
    for name in ("agent_xy", "agent_heading", "agent_vel"):
        assert torch.equal(getattr(sim.scene, name)[0, BYSTANDER], getattr(road, name)[0, 1])


def _track(scene: Scene, policy: object, steps: int) -> tuple[Simulator, list[dict]]:
    """An "idm" simulator after ``steps`` steps of ``policy`` and its agents' state after each."""
    sim = Simulator(scene, IDM, obs_cfg=OBS)
    obs, states = sim.reset(), []
    for t in range(steps):
        result = sim.step(policy.act(sim.scene, t, sim.ego, obs))  # type: ignore[attr-defined]
        obs = result.obs
        assert sim.agents is not None
        states.append(sim.agents.state_dict())
    return sim, states


@pytest.mark.parametrize("which", ["road", "synthetic"])
def test_never_ahead_of_the_log_and_never_backwards(
    which: str, road: Scene, train_scene: Scene
) -> None:
    scene, policy = (road, Brake()) if which == "road" else (train_scene, ConstVelPolicy())
    sim, states = _track(scene, policy, scene.num_steps)
    assert sim.agents is not None and sim.agents.reactive.any()
    s_log = LoggedPaths.build(scene).s_m.view(scene.agent_valid.shape)
    for t, state in enumerate(states, start=1):
        assert (state["s_m"] <= s_log[:, :, t]).all()
        assert (state["speed_mps"] >= 0).all()
        if t > 1:
            assert (state["s_m"] >= states[t - 2]["s_m"])[state["reactive"]].all()
    lag = s_log[:, :, -1] - states[-1]["s_m"]
    assert (lag[~states[-1]["reactive"]] == 0).all() and (lag[states[-1]["reactive"]] > 0).any()


@pytest.mark.parametrize(("speed_mps", "after_mps"), [(0.5, 0.0), (5.0, 4.2)])
def test_a_reactive_agent_brakes_at_most_8_mps2_and_stops_without_reversing(
    road: Scene, speed_mps: float, after_mps: float
) -> None:
    """The follower, reactive at ``speed_mps``, with the ego at rest 0.5 m ahead of its bumper:
    the strongest braking (8 m/s^2, or to a stop within the step), never backwards."""
    agents = ReactiveAgents(road)
    agents.reactive[0, FOLLOWER], agents.speed_mps[0, FOLLOWER] = True, speed_mps
    ego = torch.tensor([[-15.0 + 4.5 + 0.5, 0.0, 0.0, 0.0]])
    s_before = agents.s_m.clone()
    agents.step(0, ego)
    assert float(agents.speed_mps[0, FOLLOWER]) == pytest.approx(after_mps, abs=1e-5)
    travelled = float(agents.s_m[0, FOLLOWER] - s_before[0, FOLLOWER])
    assert travelled == pytest.approx(0.5 * (speed_mps + after_mps) * road.dt_s, abs=1e-5)
    if after_mps == 0.0:
        assert float(agents.speed_mps[0, FOLLOWER]) == 0.0
        s_stopped = agents.s_m.clone()
        agents.step(1, ego)
        assert agents.speed_mps[0, FOLLOWER] == 0.0
        assert agents.s_m[0, FOLLOWER] == s_stopped[0, FOLLOWER]


def test_metrics_and_observations_see_the_reactive_pose(road: Scene) -> None:
    sim = Simulator(road, IDM, obs_cfg=OBS)
    sim.reset()
    seen = near = 0
    for t in range(road.num_steps):
        res = sim.step(Brake().act(road, t, sim.ego, None))
        assert res.obs is not None
        xy = sim.scene.agent_xy[0, FOLLOWER, sim.t]
        if torch.equal(xy, road.agent_xy[0, FOLLOWER, sim.t]):
            continue
        seen += 1
        c, s = sim.ego[0, 2].cos(), sim.ego[0, 2].sin()
        rel = xy - sim.ego[0, :2]
        local = torch.stack([c * rel[0] + s * rel[1], c * rel[1] - s * rel[0]])  # ego frame
        token = res.obs.agents[0, :, :2] * OBS.position_scale_m
        assert torch.isclose(token, local, atol=1e-4).all(-1).any()  # the follower's token
        reference = evaluate_pose_reference(sim.scene, sim.t, sim.ego, sim.sim_cfg)
        exact = sim.sim_cfg.exact_within_m  # the fast path's distance is exact below this
        fast, slow = res.metrics.min_distance_m.clamp(max=exact), reference.min_distance_m
        torch.testing.assert_close(fast, slow.clamp(max=exact))
        near += int(slow < exact)
    assert seen > 20 and near > 20


def test_reset_restores_the_log(road: Scene) -> None:
    sim = Simulator(road, IDM, obs_cfg=OBS)
    first = sim.reset()
    for t in range(road.num_steps):
        sim.step(Brake().act(road, t, sim.ego, None), with_obs=False)
    assert not torch.equal(sim.scene.agent_xy, road.agent_xy)
    again = sim.reset()
    assert sim.agents is not None and not sim.agents.reactive.any()
    for name in ("agent_xy", "agent_heading", "agent_vel"):
        assert torch.equal(getattr(sim.scene, name), getattr(road, name))
    assert first is not None and again is not None and torch.equal(first.agents, again.agents)
    replay = [sim.step(Brake().act(road, t, sim.ego, None)) for t in range(road.num_steps)]
    rerun = _episode(road, IDM)
    assert torch.equal(torch.stack([r.ego for r in replay], 1), rerun.ego[:, 1:])
    steps = stack_steps([r.metrics for r in replay])
    assert torch.equal(steps.min_distance_m, rerun.steps.min_distance_m)
    assert not episode_metrics(steps, torch.zeros(1), torch.ones(1)).collision.any()


def test_resume_mid_episode_continues_the_same_episode(train_scene: Scene) -> None:
    policy, half = ConstVelPolicy(), 60
    whole, _ = _track(train_scene, policy, train_scene.num_steps)
    part, _ = _track(train_scene, policy, half)
    resumed = Simulator(train_scene, IDM, obs_cfg=OBS)
    resumed.reset()
    resumed.load_state_dict(part.state_dict())
    for t in range(half, train_scene.num_steps):
        res = resumed.step(policy.act(resumed.scene, t, resumed.ego, None))
    assert whole.agents is not None and resumed.agents is not None
    assert torch.equal(resumed.ego, whole.ego) and res.obs is not None
    assert torch.equal(resumed.agents.s_m, whole.agents.s_m)
    k = train_scene.num_steps
    assert torch.equal(resumed.scene.agent_xy[:, :, k], whole.scene.agent_xy[:, :, k])


def test_agents_mode_is_checked() -> None:
    with pytest.raises(ValueError, match="unknown agents mode 'teleport': use log or idm"):
        SimConfig(agents="teleport")
