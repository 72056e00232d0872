"""Simulator throughput: the batched simulator against a per-segment Python loop.

Builds (once, cached with ``--cache``) a synthetic dataset of >= 256 segments ingested with
``max_agents=127`` (128 agents with the ego) and fitted expert actions, then, in this one process
and on the same segments:

* batched : one ``Simulator`` over B = 256 segments, 150 steps, expert actions, observations and
            rewards included -> ego steps/s (median of ``--reps`` episodes);
* loop    : the same computation one segment at a time (a Python loop over ``--loop-segments``
            single-segment scenes) -> ego steps/s; and the ratio.

Targets: batched >= 50x the loop, and >= 50k ego steps/s on 2 cores.

One intra-op thread is the default: on this 2-core machine torch's 2 threads make the small
per-step ops slower (measured: 44k against 57k ego steps/s).

Usage:  python benchmarks/simulator.py [--reps 3] [--loop-segments 16] [--threads 1] [--cache DIR]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.pipeline import ingest
from bcsac.inverse_dynamics.pipeline import infer_actions
from bcsac.sim.config import SimConfig
from bcsac.sim.env import Simulator
from bcsac.sim.load import load_scenes
from bcsac.sim.policies import ExpertPolicy
from bcsac.sim.scene import Scene
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus

BATCH = 256
AGENTS = 128


def make_dataset(root: Path) -> Path:
    """6 synthetic logs of 7.2 min (>= 256 segments), 128 agents, expert actions."""
    ds = root / "sim-bench-ds"
    if (ds / ".complete").is_file():
        return ds
    shutil.rmtree(root / "sim-bench-logs", ignore_errors=True)
    shutil.rmtree(ds, ignore_errors=True)
    write_corpus(root / "sim-bench-logs", SynthConfig(num_logs=6, minutes=7.2, seed=0), "parquet")
    cfg = IngestConfig(max_agents=AGENTS - 1, test_fraction=0.0)
    ingest(root / "sim-bench-logs", ds, cfg, workers=2)
    infer_actions(ds, workers=2)
    (ds / ".complete").write_text("ok")
    return ds


def episode(scene: Scene) -> float:
    """Seconds for one full episode: expert actions, observations and rewards every step."""
    policy = ExpertPolicy()
    t0 = time.perf_counter()
    with torch.inference_mode():
        sim = Simulator(scene)
        sim.reset(with_obs=True)
        for t in range(scene.num_steps):
            res = sim.step(policy.act(scene, t, sim.ego, None), with_obs=True)
            assert res.obs is not None
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--loop-segments", type=int, default=16)
    ap.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)"
    )
    ap.add_argument("--cache", type=Path, default=None, help="keep the generated dataset here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="bcsac-simbench-") as tmp:
        root = args.cache or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        ds = make_dataset(root)
        print(f"dataset ready in {time.perf_counter() - t0:.1f} s: {ds}")
        t0 = time.perf_counter()
        scene = load_scenes(ds, "train", cfg=SimConfig(agent_slots=AGENTS - 1))
        ids = torch.arange(BATCH)
        assert scene.batch_size >= BATCH, f"only {scene.batch_size} segments"
        scene = scene.take(ids)
        print(
            f"scene build: {time.perf_counter() - t0:.1f} s for B={scene.batch_size}, "
            f"{scene.agent_xy.shape[1] + 1} agents, {scene.num_steps} steps, "
            f"torch threads {torch.get_num_threads()}"
        )
        episode(scene)  # packs the scene's step kernel and observer once
        batched = statistics.median(episode(scene) for _ in range(args.reps))
        singles = [scene.take(torch.tensor([i])) for i in range(args.loop_segments)]
        for s in singles:
            episode(s)
        loop = statistics.median(
            sum(episode(s) for s in singles) for _ in range(max(1, args.reps // 2))
        )
    rate_b = BATCH * scene.num_steps / batched
    rate_l = args.loop_segments * scene.num_steps / loop
    print(f"batched simulator : {rate_b:12,.0f} ego steps/s  (B={BATCH}, {batched:.3f} s/episode)")
    print(f"per-segment loop  : {rate_l:12,.0f} ego steps/s  ({args.loop_segments} segments)")
    print(f"ratio             : {rate_b / rate_l:12,.1f}x")
    print(
        f"targets: ratio >= 50x {'PASS' if rate_b >= 50 * rate_l else 'FAIL'}, "
        f">= 50k ego steps/s {'PASS' if rate_b >= 50_000 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
