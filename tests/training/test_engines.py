"""Rollout engines: in-process, worker processes and Ray actors give the same rounds."""

from __future__ import annotations

import os
import pickle
import signal
from pathlib import Path

import pytest
import torch

from bcsac.datasets.api import load_segments
from bcsac.training.config import EncoderConfig, NetworkConfig
from bcsac.training.engines import (
    InlinePool,
    ProcessPool,
    RolloutWorkerError,
    RoundResult,
    WorkerPool,
    WorkerSpec,
    cpu_state,
    make_pool,
)
from bcsac.training.networks import Actor
from bcsac.training.transitions import OBS_FIELDS, UNIT_EPS, Transitions

NET = NetworkConfig(
    hidden_sizes=(16,), encoder=EncoderConfig(d_model=8, num_latents=2, num_heads=1)
)
ENVS, STEPS = 3, 40
"""Per worker and round; the shared dataset's segments last 150 steps, so round 4 ends episodes."""


def _specs(ds: Path, n: int) -> list[WorkerSpec]:
    ids = tuple(load_segments(ds, "train").segment_id.tolist())
    return [
        WorkerSpec(ds=str(ds), segment_ids=ids, num_envs=ENVS, seed=7 + w, net_cfg=NET)
        for w in range(n)
    ]


def _policy(k: int) -> dict[str, torch.Tensor]:
    """The k-th round's weights (as if the learner had trained in between)."""
    torch.manual_seed(100 + k)
    return Actor(cfg=NET).state_dict()


def _rounds(pool: WorkerPool, first: int, last: int) -> list[list[RoundResult]]:
    out = []
    for k in range(first, last):
        pool.dispatch(_policy(k), STEPS)
        out.append(pool.collect())
    return out


def _assert_same(a: list[list[RoundResult]], b: list[list[RoundResult]]) -> None:
    assert len(a) == len(b)
    for round_a, round_b in zip(a, b, strict=True):
        assert len(round_a) == len(round_b)
        for (ta, sa), (tb, sb) in zip(round_a, round_b, strict=True):
            _assert_same_transitions(ta, tb)
            assert sa == sb


def _assert_same_transitions(a: Transitions, b: Transitions) -> None:
    for name in ("action", "reward", "terminal"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    for name in OBS_FIELDS:
        assert torch.equal(getattr(a.obs, name), getattr(b.obs, name)), name
        assert torch.equal(getattr(a.next_obs, name), getattr(b.next_obs, name)), name


def test_spec_and_make_pool_checks(sim_ds: Path) -> None:
    spec = _specs(sim_ds, 1)[0]
    assert pickle.loads(pickle.dumps(spec)) == spec
    with pytest.raises(ValueError, match="at least one segment"):
        WorkerSpec(ds="x", segment_ids=())
    with pytest.raises(ValueError, match="unknown engine"):
        make_pool("dask", [spec], in_process=True)
    with pytest.raises(ValueError, match="at least one worker spec"):
        make_pool("local", [], in_process=False)
    threads = torch.get_num_threads()
    with make_pool("ray", [spec], in_process=True) as pool:  # in_process wins over the engine
        assert isinstance(pool, InlinePool) and isinstance(pool, WorkerPool)
        assert pool.num_workers == 1 and not pool.in_flight
        with pytest.raises(RuntimeError, match="no round was dispatched"):
            pool.collect()
        policy = _policy(0)
        before = torch.random.get_rng_state()
        pool.dispatch(policy, 2)
        for v in policy.values():
            v.add_(1.0)  # the learner trains on: the dispatched round keeps the old weights
        with pytest.raises(RuntimeError, match="not collected"):
            pool.state_dicts()
        ((tr, stats),) = pool.collect()
        assert torch.equal(torch.random.get_rng_state(), before)  # the global RNG is untouched
    assert torch.get_num_threads() == threads  # and so is the learner's thread count
    assert tr.num == 2 * ENVS and stats.episodes == 0
    assert float(tr.action.abs().max()) <= 1.0 - UNIT_EPS and not tr.action.is_inference()
    with InlinePool([spec]) as again:
        again.dispatch(_policy(0), 2)
        _assert_same([[(tr, stats)]], [again.collect()])
    with pytest.raises(RuntimeError, match="closed"):
        pool.dispatch(_policy(0), 2)


def test_processes_match_inline_and_resume(sim_ds: Path) -> None:
    specs = _specs(sim_ds, 2)
    inline = InlinePool(specs)
    expected = _rounds(inline, 0, 4)
    assert sum(stats.episodes for _, stats in expected[-1]) == 2 * ENVS  # episodes ended
    assert not torch.equal(expected[0][0][0].action, expected[0][1][0].action)  # own seeds
    pool = make_pool("local", specs, in_process=False)
    assert isinstance(pool, ProcessPool) and pool.num_workers == 2
    pids = pool.pids
    try:
        got = _rounds(pool, 0, 2)
        states = pickle.loads(pickle.dumps(pool.state_dicts()))  # as a checkpoint keeps them
        got += _rounds(pool, 2, 4)
        _assert_same(got, expected)
        pool.load_state_dicts(states)  # the process pool rewinds ...
        _assert_same(_rounds(pool, 2, 3), expected[2:3])
    finally:
        pool.close()
    assert not any(p.is_alive() for p in pool.processes)
    assert all(not _pid_alive(pid) for pid in pids)
    pool.close()  # idempotent
    resumed = InlinePool(specs)  # ... and an in-process pool continues from a process pool
    resumed.load_state_dicts(states)
    _assert_same(_rounds(resumed, 2, 4), expected[2:4])


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_worker_errors_reach_the_learner(sim_ds: Path) -> None:
    spec = _specs(sim_ds, 1)[0]
    inline = InlinePool([spec])
    inline.dispatch({"bad": torch.zeros(1)}, 1)
    with pytest.raises(RolloutWorkerError, match="worker 0 failed"):
        inline.collect()
    with pytest.raises(RolloutWorkerError, match="worker 0 failed"):  # fails in the worker
        ProcessPool([WorkerSpec(ds=str(sim_ds), segment_ids=("no-such-segment",))]).close()
    with ProcessPool([spec]) as pool:
        pool.dispatch({"bad": torch.zeros(1)}, 1)
        with pytest.raises(RolloutWorkerError, match=r"(?s)Traceback.*load_state_dict"):
            pool.collect()
        pool.dispatch(cpu_state(_policy(0)), 1)  # the worker survives its error
        assert pool.collect()[0][0].num == ENVS
        pool.dispatch(_policy(0), STEPS)
        os.kill(pool.pids[0], signal.SIGKILL)
        with pytest.raises(RolloutWorkerError, match=r"died \(exit code -9\)"):
            pool.collect()
        with pytest.raises(RolloutWorkerError, match="died"):
            pool.dispatch(_policy(0), 1)
    assert not pool.processes[0].is_alive()


@pytest.mark.ray
def test_ray_matches_inline(sim_ds: Path) -> None:
    ray = pytest.importorskip("ray")
    specs = _specs(sim_ds, 2)
    expected = _rounds(InlinePool(specs), 0, 3)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with make_pool("ray", specs, in_process=False) as pool:
            got = _rounds(pool, 0, 1)
            states = pool.state_dicts()
            got += _rounds(pool, 1, 3)
            _assert_same(got, expected)
            pool.load_state_dicts(states)
            _assert_same(_rounds(pool, 1, 2), expected[1:2])
            pool.dispatch({"bad": torch.zeros(1)}, 1)
            with pytest.raises(RolloutWorkerError, match="worker 0 failed"):
                pool.collect()
        assert ray.is_initialized()  # the pool leaves a Ray it did not start running
    finally:
        ray.shutdown()
