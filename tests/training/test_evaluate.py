"""``evaluate``: a run's (untrained, seeded) policy over the difficulty slices of a split, checked
against ``simulate_split`` and ``log_episode`` on the same segments."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from bcsac.config import to_dict
from bcsac.device import cpu_threads
from bcsac.difficulty.pipeline import STAGE_SCORE, bucket, publish_table
from bcsac.schema import DIFFICULTY_SCHEMA
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.load import load_scenes
from bcsac.sim.metrics import summarize, wilson_interval
from bcsac.sim.rollout import log_episode, simulate_split
from bcsac.sim.selection import bucket_members, split_segment_ids
from bcsac.training.checkpoint import (
    load_policy,
    policy_network,
    read_run,
    run_config,
    save_checkpoint,
    write_run,
)
from bcsac.training.config import EncoderConfig, NetworkConfig, TrainConfig
from bcsac.training.evaluate import (
    ACTION_BINS,
    ACTION_NAMES,
    EVAL_FILE,
    ActionRecorder,
    ActionTally,
    evaluate,
    read_eval,
)

TINY_NET = NetworkConfig(
    hidden_sizes=(16,), encoder=EncoderConfig(d_model=8, num_latents=2, num_heads=1)
)
TRAIN_SCORES = (1.0, 2.0, 3.0, 4.0)
"""Difficulty scores of the 4 train segments (sorted ids): the bucket reference."""
TEST_SCORES = (3.5, 0.5)
"""Test segment 0 is in top50 only (thresholds 4, 4, 3 for top1, top10, top50); top1 and top10
hold no test segment."""
EVENTS = ("failure", "collision", "at_fault", "rear_ended", "offroad", "red_light", "near_miss")


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    with cpu_threads("cpu", 1):
        yield


def make_run(
    run: Path, ds: Path, algo: str = "bc-sac", seed: int = 0, train_on: str = "all"
) -> Path:
    """A run folder with an untrained network seeded with ``seed`` as its step-0 checkpoint."""
    cfg = TrainConfig(algo=algo, seed=seed, train_on=train_on, network=TINY_NET)
    write_run(run, {"dataset": str(ds), "config": to_dict(cfg), "status": "done", "step": 0})
    torch.manual_seed(seed)
    save_checkpoint(run, 0, {"policy": policy_network(cfg).state_dict()})
    return run


def add_buckets(ds: Path) -> Path:
    """Give ``ds`` a ``difficulty`` table of fixed scores, then bucket it (``bcsac bucket``)."""
    per_split = {}
    for split, scores in (("train", TRAIN_SCORES), ("test", TEST_SCORES)):
        ids = split_segment_ids(ds, split)
        per_split[split] = pa.table(
            {
                "segment_id": ids,
                "score": pa.array(scores, pa.float32()),
                "model": ["fixed"] * len(ids),
            }
        )
    publish_table(ds, "difficulty", DIFFICULTY_SCHEMA, per_split, STAGE_SCORE, {})
    bucket(ds)
    return ds


@pytest.fixture(scope="module")
def bucketed_ds(sim_ds: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shared synthetic dataset (4 train, 2 test segments) with difficulty buckets."""
    ds = tmp_path_factory.mktemp("eval") / "DS"
    shutil.copytree(sim_ds, ds)
    return add_buckets(ds)


@pytest.fixture(scope="module")
def evaluated(bucketed_ds: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    run = make_run(tmp_path_factory.mktemp("eval-run") / "run", bucketed_ds, seed=3)
    with cpu_threads("cpu", 1):
        return run, evaluate(run, batch_size=1)


def _rates(summary: dict[str, float]) -> dict[str, float | None]:
    """A summary as ``eval.json`` keeps it: without ``episodes``, NaN as None."""
    return {k: None if math.isnan(v) else v for k, v in summary.items() if k != "episodes"}


def test_slices_match_bucket_members_and_simulation(
    bucketed_ds: Path, evaluated: tuple[Path, dict]
) -> None:
    run, result = evaluated
    slices = result["slices"]
    assert list(slices) == ["top1", "top10", "top50", "all"]
    assert slices["top50"]["segments"] == len(bucket_members(bucketed_ds, "test", "top50")) == 1
    assert slices["all"]["segments"] == result["segments"] == 2
    for empty in ("top1", "top10"):
        assert slices[empty]["segments"] == 0
        assert all(v is None for v in slices[empty]["policy"].values())
    policy = load_policy(run)
    reference = simulate_split(bucketed_ds, [policy], "test", batch_size=1)
    assert slices["all"]["policy"] == _rates(reference["bc-sac"])
    assert slices["all"]["log"] == _rates(reference["log"])
    assert slices["all"]["log"] == _rates(summarize(log_episode(load_scenes(bucketed_ds, "test"))))
    top50 = bucket_members(bucketed_ds, "test", "top50")
    ref50 = simulate_split(bucketed_ds, [policy], "test", batch_size=1, segment_ids=top50)
    assert slices["top50"]["policy"] == _rates(ref50["bc-sac"])
    assert slices["top50"]["log"] == _rates(ref50["log"])
    assert result["checkpoint_step"] == 0 and result["algo"] == "bc-sac" and result["seed"] == 3


def test_rates_carry_counts_and_wilson_intervals(evaluated: tuple[Path, dict]) -> None:
    _, result = evaluated
    for name, entry in result["slices"].items():
        n = entry["segments"]
        for who in ("policy", "log"):
            rates = entry[who]
            assert list(rates)[0] == "failure_pct"  # the paper's rate first
            if n == 0:
                assert all(v is None for v in rates.values())
                continue
            for event in EVENTS:
                count = rates[f"{event}_count"]
                assert count == int(count) and 0 <= count <= n, (name, who, event)
                lo, hi = wilson_interval(count, n)
                assert rates[f"{event}_pct"] == pytest.approx(100.0 * count / n)
                assert (rates[f"{event}_pct_lo"], rates[f"{event}_pct_hi"]) == pytest.approx(
                    (100.0 * lo, 100.0 * hi)
                )
            assert rates["collision_count"] == rates["at_fault_count"] + rates["rear_ended_count"]
    log = result["slices"]["all"]["log"]
    assert log["progress_total_ratio"] == 1.0 and log["progress_m_sum"] > 0


def test_action_histograms_count_every_step(
    bucketed_ds: Path, evaluated: tuple[Path, dict]
) -> None:
    _, result = evaluated
    scene = load_scenes(bucketed_ds, "test")
    actions = result["actions"]
    steps = scene.batch_size * scene.num_steps
    logged = int(scene.has_actions.sum()) * scene.num_steps
    assert actions["policy"]["steps"] == steps and actions["log"]["steps"] == logged > 0
    for axis, bins in zip(("steer_rad", "accel_mps2"), ACTION_BINS, strict=True):
        assert len(actions["bins"][axis]) == bins + 1
        assert len(actions["policy"][axis]) == bins and sum(actions["policy"][axis]) == steps
        assert sum(actions["log"][axis]) == logged
    assert actions["bins"]["steer_rad"][0] == -SimConfig().max_steer_rad
    assert all(0.0 <= v <= 1.0 for v in actions["policy"]["at_bound"].values())


def test_eval_json_is_written_and_reproducible(evaluated: tuple[Path, dict]) -> None:
    run, result = evaluated
    first = (run / EVAL_FILE).read_text()
    assert json.loads(first) == result == read_eval(run)
    seen: list[tuple[int, int]] = []
    again = evaluate(run, batch_size=1, on_progress=lambda d, t: seen.append((d, t)))
    assert (run / EVAL_FILE).read_text() == first and again == result
    assert seen == [(1, 2), (2, 2)]


def test_tally_matches_numpy_histograms() -> None:
    cfg = SimConfig()
    gen = torch.Generator().manual_seed(0)
    actions = torch.rand(500, 2, generator=gen) * torch.tensor([1.6, 16.0]) - torch.tensor(
        [0.8, 10.0]
    )  # some beyond the bounds: counted at the bounds, as the simulator clips them
    tally = ActionTally(cfg)
    tally.add(actions[:200])
    tally.add(actions[200:])
    lo = np.array([-cfg.max_steer_rad, cfg.min_accel_mps2])
    hi = np.array([cfg.max_steer_rad, cfg.max_accel_mps2])
    clipped = np.clip(actions.double().numpy(), lo, hi)
    record = tally.record()
    edges = tally.edges()
    for i, axis in enumerate(("steer_rad", "accel_mps2")):
        counts, _ = np.histogram(clipped[:, i], bins=np.asarray(edges[axis]))
        assert record[axis] == counts.tolist()
    tol = 0.01 * (hi - lo)
    at = (clipped - lo <= tol) | (hi - clipped <= tol)
    assert record["at_bound"]["steer_rad"] == pytest.approx(at[:, 0].mean())
    assert record["at_bound"]["any"] == pytest.approx(at.any(1).mean())
    assert record["steps"] == 500


def test_recorder_keeps_what_act_returns() -> None:
    class Constant:
        name, needs_observation = "constant", False

        def act(self, scene: object, t: int, ego: torch.Tensor, obs: object) -> torch.Tensor:
            return torch.tensor([[0.6, -8.0], [0.0, float(t)]])

    rec = ActionRecorder(Constant())
    assert rec.name == "constant" and not rec.needs_observation
    for t in range(3):
        rec.act(None, t, torch.zeros(2, 4), None)  # type: ignore[arg-type]
    taken = rec.take()
    assert taken.shape == (6, 2) and taken[5].tolist() == [0.0, 2.0] and rec.take().shape == (0, 2)


def test_requests_that_cannot_be_evaluated(sim_ds: Path, tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", sim_ds)
    with pytest.raises(ValueError, match="run `bcsac bucket"):
        evaluate(run)
    with pytest.raises(FileNotFoundError, match="run bcsac evaluate"):
        read_eval(run)
    with pytest.raises(ValueError, match="split"):
        evaluate(run, on=("all",), split="val")
    empty = make_run(tmp_path / "empty", sim_ds)
    shutil.rmtree(empty / "checkpoints")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        evaluate(empty, on=("all",))


def test_unknown_bucket_and_all_only(bucketed_ds: Path, tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", bucketed_ds, algo="bc", seed=1)
    with pytest.raises(ValueError, match=r"no bucket 'top5' \(buckets: all, top1, top10, top50\)"):
        evaluate(run, on=("top5",))
    result = evaluate(run, on=("all",), split="train", batch_size=4)
    assert list(result["slices"]) == ["all"] and result["segments"] == 4
    assert result["algo"] == "bc" and result["split"] == "train"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu(evaluated: tuple[Path, dict], tmp_path: Path) -> None:
    run, cpu = evaluated
    gpu_run = tmp_path / "run"
    shutil.copytree(run, gpu_run)
    gpu = evaluate(gpu_run, batch_size=1, device="cuda")
    assert gpu["device"] == "cuda"
    for name, entry in cpu["slices"].items():
        assert gpu["slices"][name]["segments"] == entry["segments"]
        for event in EVENTS:
            key = f"{event}_count"
            assert gpu["slices"][name]["log"][key] == entry["log"][key], (name, key)
        for key in ("policy", "log"):
            if entry[key]["progress_ratio_mean"] is not None:
                assert gpu["slices"][name][key]["progress_ratio_mean"] == pytest.approx(
                    entry[key]["progress_ratio_mean"], abs=1e-3
                )
    assert gpu["actions"]["policy"]["steps"] == cpu["actions"]["policy"]["steps"]
    assert gpu["actions"]["log"] == cpu["actions"]["log"]


def test_evaluate_observes_as_the_run_was_trained(bucketed_ds: Path, tmp_path: Path) -> None:
    """The run's ObservationConfig (not the default) drives the policy: a network built for 8
    route points and one past state would fail on the default observation's shapes."""
    obs = ObservationConfig(num_route_points=8, history_steps=1, num_agents=4)
    cfg = TrainConfig(algo="bc", network=TINY_NET, observation=obs)
    run = tmp_path / "run"
    write_run(
        run, {"dataset": str(bucketed_ds), "config": to_dict(cfg), "status": "done", "step": 0}
    )
    save_checkpoint(run, 0, {"policy": policy_network(cfg).state_dict()})
    result = evaluate(run, on=("all",), batch_size=2)
    assert result["slices"]["all"]["segments"] == 2
    assert run_config(read_run(run)).observation == obs


def test_a_run_of_observation_layout_1_is_refused(sim_ds: Path, tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", sim_ds)
    info = json.loads((run / "run.json").read_text())
    del info["config"]["observation"]
    info["version"] = 1
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="observation layout 1"):
        evaluate(run, on=("all",))


def test_evaluate_simulates_as_the_run_was_trained(bucketed_ds: Path, tmp_path: Path) -> None:
    """The run's SimConfig (not the default) drives evaluation and the policy's action bounds:
    a run trained among reactive agents with a softer braking bound is evaluated so, unless
    --agents says otherwise."""
    sim = SimConfig(agents="idm", min_accel_mps2=-3.0)
    cfg = TrainConfig(algo="bc", network=TINY_NET, sim=sim)
    run = tmp_path / "run"
    write_run(
        run, {"dataset": str(bucketed_ds), "config": to_dict(cfg), "status": "done", "step": 0}
    )
    save_checkpoint(run, 0, {"policy": policy_network(cfg).state_dict()})
    assert run_config(read_run(run)).sim == sim
    assert load_policy(run, "cpu").sim_cfg == sim
    result = evaluate(run, on=("all",), batch_size=2)
    assert result["agents"] == "idm" and (run / "eval-idm.json").is_file()
    assert not (run / "eval.json").exists()
    accel_edges = result["actions"]["bins"][ACTION_NAMES[1]]
    assert accel_edges[0] == -3.0 and accel_edges[-1] == sim.max_accel_mps2
    assert evaluate(run, on=("all",), batch_size=2, agents="log")["agents"] == "log"
    assert (run / "eval.json").is_file()
