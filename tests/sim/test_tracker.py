"""The log tracker: the expert on its own path, back onto it from an offset, and as safe as the log
on hazard-rich logs; the pure-pursuit helper it shares with IDM."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.pipeline import ingest
from bcsac.inverse_dynamics.pipeline import infer_actions
from bcsac.sim.config import SimConfig
from bcsac.sim.env import Simulator, evaluate_pose
from bcsac.sim.load import load_scenes
from bcsac.sim.policies import (
    ConstVelPolicy,
    ExpertPolicy,
    IdmPolicy,
    TrackerPolicy,
    expert_replay,
    make_policy,
)
from bcsac.sim.rollout import run_episodes, simulate_split
from bcsac.sim.scene import Scene
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus


@pytest.fixture(scope="module")
def hazard_test_ds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """15 test segments (three 1-minute logs) with 8 designed hazards per minute."""
    root = tmp_path_factory.mktemp("hazard_test")
    cfg = SynthConfig(seed=5, num_logs=3, minutes=1.0, hazard_rate_per_min=8.0)
    write_corpus(root / "logs", cfg, "mcap")
    ingest(root / "logs", root / "DS", IngestConfig(max_agents=32, test_fraction=1.0))
    infer_actions(root / "DS")
    return root / "DS"


def test_by_name_and_bounds() -> None:
    assert isinstance(make_policy("tracker"), TrackerPolicy)
    cfg = SimConfig(max_steer_rad=0.5, min_accel_mps2=-6.0, wheelbase_fraction=0.55)
    tracker = TrackerPolicy.for_sim(cfg)
    assert (tracker.max_steer_rad, tracker.min_accel_mps2) == (0.5, -6.0)
    assert tracker.bicycle().wheelbase_fraction == 0.55
    wild = torch.tensor([[2.0, -20.0], [-2.0, 20.0], [0.0, -20.0]])
    clipped = tracker.clip(wild, torch.tensor([10.0, 10.0, 0.4]), 0.1)
    assert torch.equal(clipped, torch.tensor([[0.5, -6.0], [-0.5, 4.0], [0.0, -4.0]]))


def test_at_zero_deviation_it_is_the_expert(train_scene: Scene) -> None:
    """On its reference (the expert replay) every feedback term is exactly 0."""
    scene, tracker = train_scene, TrackerPolicy()
    replay = expert_replay(scene)
    assert bool(scene.has_actions.all())
    for t in range(scene.num_steps):
        ref = tracker.reference(scene, t)
        assert torch.equal(ref, replay[:, t])
        expert = scene.expert_actions[:, t]
        clipped = tracker.clip(expert, ref[:, 3], scene.dt_s)  # no reversing at a stop
        assert torch.equal(tracker.act(scene, t, ref, None), clipped)
    inside = tracker.clip(scene.expert_actions[:, 0], replay[:, 0, 3], scene.dt_s)
    assert torch.equal(inside, scene.expert_actions[:, 0])  # the clip changes nothing here


def test_without_noise_it_drives_the_expert_replay(train_scene: Scene) -> None:
    tracked = run_episodes(train_scene, TrackerPolicy())
    expert = run_episodes(train_scene, ExpertPolicy())
    assert torch.equal(tracked.ego, expert.ego)
    assert torch.equal(expert.ego, expert_replay(train_scene))


def _offset_run(scene: Scene, lateral_m: float, speed_mps: float) -> torch.Tensor:
    """(B, K, 4) the tracker's episode from ``scene.ego_start`` moved ``lateral_m`` to the left
    and ``speed_mps`` faster (at least 0); it tracks the unmoved scene's reference."""
    start = scene.ego_start.clone()
    h = start[:, 2]
    start[:, 0] -= lateral_m * torch.sin(h)
    start[:, 1] += lateral_m * torch.cos(h)
    start[:, 3] = (start[:, 3] + speed_mps).clamp(min=0.0)
    sim = Simulator(dataclasses.replace(scene, ego_start=start))
    sim.reset(with_obs=False)
    tracker, states = TrackerPolicy(), [sim.ego]
    for t in range(scene.num_steps):
        states.append(sim.step(tracker.act(scene, t, sim.ego, None), with_obs=False).ego)
    return torch.stack(states, dim=1)


def _errors(ego: torch.Tensor, ref: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Lateral (left +) and along-track offsets (m) and speed error (m/s) of ``ego`` against
    ``ref``, both (B, K, 4)."""
    d = ego[..., :2] - ref[..., :2]
    cos_h, sin_h = torch.cos(ref[..., 2]), torch.sin(ref[..., 2])
    lateral = -sin_h * d[..., 0] + cos_h * d[..., 1]
    along = cos_h * d[..., 0] + sin_h * d[..., 1]
    return lateral, along, ego[..., 3] - ref[..., 3]


@pytest.mark.parametrize(("lateral_m", "speed_mps"), [(1.0, -2.0), (-1.0, 2.0)])
def test_it_comes_back_from_an_offset(
    train_scene: Scene, lateral_m: float, speed_mps: float
) -> None:
    """1 m to the side and 2 m/s off: after 3 s within 0.1 m of the path, 0.5 m along it and
    0.3 m/s of the speed; after 5 s within 2 cm and 0.15 m (segments whose reference drives above
    2 m/s for those 3 s: a car that stands still cannot move sideways)."""
    ref = expert_replay(train_scene)
    lateral, along, speed = _errors(_offset_run(train_scene, lateral_m, speed_mps), ref)
    at_3s, at_5s = round(3.0 / train_scene.dt_s), round(5.0 / train_scene.dt_s)
    moving = ref[:, : at_3s + 1, 3].amin(dim=1) > 2.0
    assert int(moving.sum()) >= 2
    assert (lateral[:, 0].abs() > 0.99).all()  # it did start off the path
    assert (lateral[moving, at_3s].abs() < 0.1).all() and (along[moving, at_3s].abs() < 0.5).all()
    assert (speed[moving, at_3s].abs() < 0.3).all()
    assert (lateral[moving, at_5s].abs() < 0.02).all() and (along[moving, at_5s].abs() < 0.15).all()


def test_without_actions_it_follows_the_log(train_scene: Scene) -> None:
    """No fitted actions: the reference is the log, the feedforward the log's acceleration and
    pure pursuit; it stays within 0.5 m of the logged positions."""
    scene = dataclasses.replace(
        train_scene,
        has_actions=torch.zeros_like(train_scene.has_actions),
        expert_actions=torch.zeros_like(train_scene.expert_actions),
        ego_start=train_scene.ego_log[:, 0].clone(),
    )
    tracker = TrackerPolicy()
    assert torch.equal(tracker.reference(scene, 7), scene.ego_log[:, 7])
    ego = run_episodes(scene, tracker).ego
    drift = (ego[..., :2] - scene.ego_log[..., :2]).norm(dim=-1)
    assert drift.max() < 0.5
    const = run_episodes(scene, ConstVelPolicy()).ego
    assert (const[..., :2] - scene.ego_log[..., :2]).norm(dim=-1).max() > 2.0


def test_pure_pursuit_ignores_route_padding(sim_ds: Path, train_scene: Scene) -> None:
    """Segments with shorter routes are padded in a batch; each driven alone (built without
    padding) steers the same (a search over the padded arc lengths used to pick targets at the
    route start)."""
    assert not bool(train_scene.route_valid.all())  # some route is padded
    batch = run_episodes(train_scene, IdmPolicy()).ego
    for b, segment in enumerate(train_scene.segment_id):
        alone = run_episodes(load_scenes(sim_ds, "train", segment_ids=[segment]), IdmPolicy())
        torch.testing.assert_close(alone.ego[0], batch[b], atol=1e-3, rtol=0)


def test_on_hazard_rich_logs_it_fails_no_more_than_the_log(hazard_test_ds: Path) -> None:
    summary = simulate_split(hazard_test_ds, [TrackerPolicy(), ConstVelPolicy()], "test")
    tracker, log = summary["tracker"], summary["log"]
    assert tracker["episodes"] == 15
    assert tracker["failure_pct"] <= log["failure_pct"] + 1.0
    assert summary["const-vel"]["failure_pct"] > tracker["failure_pct"] + 20.0
    scene = load_scenes(hazard_test_ds, "test")
    cfg = SimConfig()
    for lateral_m, speed_mps in [(1.0, -2.0), (-1.0, 2.0)]:  # and when it starts off the log
        ego = _offset_run(scene, lateral_m, speed_mps)
        failed = torch.zeros(scene.batch_size, dtype=torch.bool)
        for t in range(1, scene.num_steps + 1):
            m = evaluate_pose(scene, t, ego[:, t], cfg)
            failed |= m.collision | m.offroad
        assert 100.0 * float(failed.float().mean()) <= log["failure_pct"] + 1.0
