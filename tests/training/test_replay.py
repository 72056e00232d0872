"""Replay buffer (ring inserts, seeded sampling, resume) and the sample-to-insert rate limiter."""

from __future__ import annotations

import pytest
import torch

from bcsac.sim.config import ObservationConfig
from bcsac.sim.observations import Observation, observation_shapes
from bcsac.training.replay import RateLimiter, ReplayBuffer
from bcsac.training.transitions import Transitions

SMALL = ObservationConfig(num_agents=2, num_road_points=3, num_lights=1, num_route_points=2)


def _obs(n: int, gen: torch.Generator) -> Observation:
    parts = {}
    for name, shape in observation_shapes(SMALL).items():
        x = torch.rand((n, *shape), generator=gen)
        parts[name] = x > 0.5 if name.endswith("_mask") else x
    return Observation(**parts)


def _rows(start: int, n: int, seed: int = 0) -> Transitions:
    """n transitions whose reward is their running number start, start + 1, ..."""
    gen = torch.Generator().manual_seed(seed + start)
    return Transitions(
        obs=_obs(n, gen),
        action=torch.rand(n, 2, generator=gen) * 2 - 1,
        reward=torch.arange(start, start + n, dtype=torch.float32),
        next_obs=_obs(n, gen),
        terminal=torch.rand(n, generator=gen) < 0.1,
    )


SMALL_FIELDS = tuple(observation_shapes(SMALL))


def _equal(a: Transitions, b: Transitions) -> bool:
    same = [torch.equal(getattr(a.obs, f), getattr(b.obs, f)) for f in SMALL_FIELDS]
    same += [torch.equal(getattr(a.next_obs, f), getattr(b.next_obs, f)) for f in SMALL_FIELDS]
    same += [torch.equal(getattr(a, f), getattr(b, f)) for f in ("action", "reward", "terminal")]
    return all(same)


def test_transitions_helpers() -> None:
    a, b = _rows(0, 3), _rows(3, 4)
    both = Transitions.concat([a, b])
    assert both.num == 7 and both.reward.tolist() == list(range(7))
    picked = both.index(torch.tensor([6, 0]))
    assert picked.reward.tolist() == [6.0, 0.0]
    assert torch.equal(picked.obs.road, both.obs.road[[6, 0]])
    assert _equal(both.to("cpu"), both)
    assert Transitions.empty(SMALL).num == 0


def test_ring_buffer_keeps_the_newest_rows() -> None:
    buf = ReplayBuffer(10, SMALL, seed=0)
    buf.insert(_rows(0, 7))
    assert len(buf) == 7
    buf.insert(_rows(7, 6))  # wraps: rows 10..12 overwrite slots 0..2
    assert len(buf) == 10 and buf.inserted == 13
    stored = buf.state_dict()["data"]["reward"]
    assert stored.tolist() == [10, 11, 12, 3, 4, 5, 6, 7, 8, 9]
    buf.insert(_rows(13, 25))  # more than the capacity: the last 10, as if one by one
    stored = buf.state_dict()["data"]["reward"]
    assert sorted(stored.tolist()) == list(range(28, 38))
    assert stored[(13 + 25 - 1) % 10] == 37  # the newest row sits before the write position
    batch = buf.sample(256)
    assert batch.num == 256 and set(batch.reward.tolist()) == set(range(28, 38))
    row = int(batch.reward[0]) - 28  # fields of one sampled row stay together
    assert torch.equal(batch.obs.agents[0], _rows(13, 25).obs.agents[15 + row])


def test_sampling_is_seeded_and_resumable() -> None:
    def filled(seed: int) -> ReplayBuffer:
        buf = ReplayBuffer(50, SMALL, seed=seed)
        buf.insert(_rows(0, 30))
        return buf

    a, b, c = filled(1), filled(1), filled(2)
    assert torch.equal(a.sample(64).reward, b.sample(64).reward)
    assert not torch.equal(a.sample(64).reward, c.sample(64).reward)
    state = a.state_dict()
    resumed = ReplayBuffer(50, SMALL, seed=99)
    resumed.load_state_dict(state)
    for start in (30, 45):  # keeps sampling and wrapping exactly like the original
        assert _equal(a.sample(64), resumed.sample(64))
        a.insert(_rows(start, 15))
        resumed.insert(_rows(start, 15))
    assert _equal(a.sample(64), resumed.sample(64)) and len(resumed) == 50
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(40, SMALL).load_state_dict(state)
    with pytest.raises(RuntimeError, match="empty"):
        ReplayBuffer(5, SMALL).sample(1)


def test_bytes_per_transition_default() -> None:
    assert 7_400 < ReplayBuffer.bytes_per_transition() < 7_700  # observation v2: 7,541 B
    half = ReplayBuffer.bytes_per_transition(store_next_obs=False)
    assert half < 0.51 * ReplayBuffer.bytes_per_transition()


def test_a_demo_buffer_keeps_obs_and_actions_only() -> None:
    """Without next observations the same rows come back, with obs standing in for next_obs."""
    full, lean = (
        ReplayBuffer(20, SMALL, seed=4),
        ReplayBuffer(20, SMALL, seed=4, store_next_obs=False),
    )
    for buf in (full, lean):
        buf.insert(_rows(0, 12))
    assert not any(k.startswith("next_obs") for k in lean.state_dict()["data"])
    a, b = full.sample(32), lean.sample(32)
    assert torch.equal(a.reward, b.reward) and torch.equal(a.action, b.action)
    for name in SMALL_FIELDS:
        assert torch.equal(getattr(a.obs, name), getattr(b.obs, name))
    assert b.next_obs is b.obs


def _drive(limiter: RateLimiter, chunk: int, batch: int, rounds: int) -> list[float]:
    """Actors insert ``chunk`` rows and the learner samples ``batch`` rows whenever allowed, in
    alternation; returns the excess after every action."""
    excess = []
    for _ in range(rounds):
        moved = False
        if limiter.can_insert(chunk):
            limiter.record_insert(chunk)
            moved = True
        while limiter.can_sample(batch):
            limiter.record_sample(batch)
            moved = True
            excess.append(limiter.excess)
        assert moved, "the limiter refused both"
    return excess


@pytest.mark.parametrize("chunk", [16, 50, 160])
def test_sample_to_insert_ratio_holds(chunk: int) -> None:
    limiter = RateLimiter(samples_per_insert=8.0, min_size_to_sample=1000)
    limiter.check_chunks(chunk, 64)
    excess = _drive(limiter, chunk, 64, rounds=200_000 // chunk)
    assert limiter.inserts - limiter.min_size_to_sample > 100_000
    assert abs(limiter.ratio - 8.0) / 8.0 < 0.05  # the acceptance item: within 5 %
    assert abs(limiter.ratio - 8.0) / 8.0 < 0.01  # in fact much closer
    bound = limiter.error_buffer + 8.0 * chunk + 64
    assert max(abs(e) for e in excess) <= bound


def test_ratio_holds_with_a_real_buffer() -> None:
    limiter = RateLimiter(samples_per_insert=8.0, min_size_to_sample=200, error_buffer=600)
    limiter.check_chunks(48, 64)
    buf = ReplayBuffer(1000, SMALL, seed=0)
    inserted = 0
    for _ in range(400):
        if limiter.can_insert(48):
            buf.insert(_rows(inserted, 48))
            inserted += 48
            limiter.record_insert(48)
        while limiter.can_sample(64):
            buf.sample(64)
            limiter.record_sample(64)
    assert buf.inserted == limiter.inserts and buf.sampled == limiter.samples
    assert abs(limiter.ratio - 8.0) / 8.0 < 0.05


def test_rate_limiter_rules_and_state() -> None:
    limiter = RateLimiter(samples_per_insert=4.0, min_size_to_sample=10, error_buffer=20)
    assert not limiter.can_sample(1) and limiter.can_insert(100)  # warm-up
    limiter.record_insert(10)
    assert limiter.excess == 0 and limiter.can_sample(20) and not limiter.can_sample(21)
    assert limiter.can_insert(5) and not limiter.can_insert(6)  # 4 * 6 > 20
    limiter.record_sample(20)
    assert limiter.ratio == 0.0 and not limiter.can_sample(1)
    limiter.record_insert(5)
    assert limiter.ratio == 4.0
    restored = RateLimiter(samples_per_insert=4.0, min_size_to_sample=10, error_buffer=20)
    restored.load_state_dict(limiter.state_dict())
    assert (restored.inserts, restored.samples) == (15, 20)
    with pytest.raises(ValueError, match="error_buffer"):
        limiter.check_chunks(10, 64)
    assert RateLimiter(8.0, 1000).error_buffer == 800.0
