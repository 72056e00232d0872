"""Learner and rollout throughput of ``bcsac train`` (issue #6).

In one process, on the same replay contents and the same networks (``TrainConfig()`` defaults:
the small Perceiver encoder, (256, 256) heads, batch 64), one torch thread:

* BC-SAC learner: the schedule of ``Learner.next_kind`` (8 RL updates, then 1 imitation update),
  batches sampled from the rollout and demo replays -> gradient steps/s;
* bare SAC update: the same networks and RL update with no imitation step and no scheduling,
  on the same batches -> gradient steps/s (the target: BC-SAC >= 0.8 x bare SAC);
* rollouts: ``RolloutActor.run_round`` (the worker body of every engine) driving the current
  actor on ``--envs`` segments -> ego steps/s.

The replays are filled from a small synthetic dataset built once (cached with ``--cache``).

Usage:  python benchmarks/learner.py [--updates 90] [--reps 3] [--envs 16] [--cache DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import torch

from bcsac.ingest.pipeline import ingest
from bcsac.inverse_dynamics.pipeline import infer_actions
from bcsac.sim.config import ObservationConfig
from bcsac.sim.selection import split_segment_ids
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus
from bcsac.training.config import TrainConfig
from bcsac.training.demos import DemoWorker
from bcsac.training.engines import RolloutActor, WorkerSpec
from bcsac.training.learner import Learner
from bcsac.training.replay import ReplayBuffer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import median_s  # noqa: E402


def make_dataset(root: Path) -> Path:
    ds = root / "learner-bench-ds"
    if (ds / ".complete").is_file():
        return ds
    shutil.rmtree(ds, ignore_errors=True)
    write_corpus(root / "learner-bench-logs", SynthConfig(num_logs=8, minutes=1.0, seed=5), "mcap")
    ingest(root / "learner-bench-logs", ds, workers=2)
    infer_actions(ds, workers=2)
    (ds / ".complete").write_text("ok")
    return ds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=90, help="updates per timed repetition")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--cache", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bcsac-learnerbench-") as tmp:
        root = args.cache or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        ds = make_dataset(root)
        cfg, obs_cfg = TrainConfig(), ObservationConfig()
        ids = split_segment_ids(ds, "train")
        spec = WorkerSpec(
            ds=str(ds),
            segment_ids=tuple(ids),
            num_envs=args.envs,
            seed=0,
            obs_cfg=obs_cfg,
            net_cfg=cfg.network,
        )
        actor = RolloutActor(spec)
        learner = Learner(cfg, obs_cfg)
        replay, demos = ReplayBuffer(20_000, obs_cfg), ReplayBuffer(20_000, obs_cfg, seed=1)
        for _ in range(4):
            replay.insert(actor.run_round(learner.policy_state(), 32)[0])
        demos.insert(DemoWorker(ds, "train", ids, batch_segments=8, obs_cfg=obs_cfg).next_chunk())
        steps = 8
        t_roll = median_s(lambda: actor.run_round(learner.policy_state(), steps), args.reps)
        batches = [replay.sample(cfg.batch_size) for _ in range(args.updates)]
        demo_batches = [demos.sample(cfg.batch_size) for _ in range(args.updates)]

        def bc_sac() -> None:
            for i in range(args.updates):
                kind = learner.next_kind()
                learner.update(kind, batches[i] if kind == "rl" else demo_batches[i])

        def bare_sac() -> None:
            for batch in batches:
                learner.rl_update(batch)

        t_bcsac = median_s(bc_sac, args.reps)
        t_sac = median_s(bare_sac, args.reps)
    n = args.updates
    print(
        f"networks: TrainConfig() defaults, batch {cfg.batch_size}, 1 torch thread, "
        f"median of {args.reps} x {n} updates"
    )
    print(f"BC-SAC learner (8 RL : 1 IL) : {n / t_bcsac:8.1f} gradient steps/s")
    print(f"bare SAC update              : {n / t_sac:8.1f} gradient steps/s")
    ratio = t_sac / t_bcsac
    print(
        f"BC-SAC / bare SAC            : {ratio:8.2f}x  (target >= 0.8: "
        f"{'PASS' if ratio >= 0.8 else 'FAIL'})"
    )
    print(
        f"rollouts ({args.envs} envs x {steps} steps): {args.envs * steps / t_roll:8.0f} ego "
        "steps/s"
    )


if __name__ == "__main__":
    main()
