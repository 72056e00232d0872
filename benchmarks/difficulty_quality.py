"""Difficulty model quality and speed on a hazard-rich synthetic corpus.

Generates (once; reused from ``--cache``) ``--logs`` synthetic logs of ``--minutes`` with
``--hazards`` designed hazards per minute, one vehicle-day per log, ingests them with
``--test-fraction`` of the vehicle-days in the test split, then runs the difficulty stages:

* label  : re-simulate every segment with the reference planner (``bcsac.difficulty.label``);
* train  : features of the train split, MLP, validation on held-out train vehicle-days;
* score  : both splits (features from Parquet + the model);
* bucket : Top1 / Top10 / Top50 thresholds from the train split's scores.

It prints the acceptance numbers on the TEST split (vehicle-days the model never saw): ROC-AUC,
PR-AUC, ECE, and the label rate of each bucket against the split's overall rate; plus the feature
throughput (segments/s from the Parquet files, one process and ``--workers``) and the scoring
throughput (segments/s from features). Targets: ROC-AUC >= 0.85, Top1 rate >= 5x and Top10
rate >= 3x the overall rate (a bucket's rate is at most 1, so Top1 >= 5x needs an overall rate
below 20 %).

Usage:
  python benchmarks/difficulty_quality.py --cache /tmp/dq [--logs 240] [--minutes 5]
      [--set label_on_near_miss=False] [--workers 2] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bcsac.config import replace_from
from bcsac.datasets.io import read_manifest
from bcsac.difficulty import pipeline as stages
from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.feature_io import segment_features
from bcsac.difficulty.model import load_model
from bcsac.difficulty.score import score_segments
from bcsac.ingest.config import IngestConfig
from bcsac.ingest.formats import write_parquet
from bcsac.ingest.pipeline import ingest
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import log_path
from bcsac.synth.generate import generate_log


def _write_one(args: tuple[SynthConfig, int, Path]) -> None:
    cfg, index, out = args
    log = generate_log(cfg, index)
    stem = log_path(out, log.vehicle_id, log.day, log.log_id)
    stem.parent.mkdir(parents=True, exist_ok=True)
    write_parquet([log], stem)


def make_dataset(root: Path, a: argparse.Namespace) -> Path:
    """The corpus and its ingested dataset under ``root`` (kept for reruns)."""
    ds = root / "DS"
    if (root / ".complete").is_file():
        return ds
    root.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(ds, ignore_errors=True)
    logs = Path(a.logs_dir) if a.logs_dir else root / "logs"
    if not a.logs_dir:
        _generate(logs, a)
    ingest(
        logs,
        ds,
        IngestConfig(max_agents=a.max_agents, test_fraction=a.test_fraction),
        workers=a.workers,
    )
    (root / ".complete").write_text("ok")
    return ds


def _generate(out: Path, a: argparse.Namespace) -> None:
    shutil.rmtree(out, ignore_errors=True)
    cfg = SynthConfig(
        seed=a.seed,
        num_logs=a.logs,
        minutes=a.minutes,
        hazard_rate_per_min=a.hazards,
        num_vehicles=a.vehicles,
        num_days=-(-a.logs // a.vehicles),
    )
    t = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as pool:
        list(pool.map(_write_one, [(cfg, i, out) for i in range(a.logs)]))
    print(f"generated {a.logs} logs in {time.perf_counter() - t:.0f} s")


def _timed(fn: Any, *args: Any, **kwargs: Any) -> tuple[Any, float]:
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def throughput(ds: Path, cfg: DifficultyConfig, workers: int) -> dict[str, float]:
    """Features from Parquet (test split; one process and ``workers``) and scoring from features,
    in segments/s."""
    (ids, _, x), t_feat = _timed(segment_features, ds, "test", cfg)
    _, t_par = _timed(segment_features, ds, "test", cfg, workers=workers)
    model = load_model(ds / stages.MODEL_PATH)
    big = np.tile(x, (max(1, 100_000 // max(len(x), 1)), 1))
    score_segments(model, big[:1000])
    _, t_score = _timed(score_segments, model, big)
    return {
        "feature_segments_per_s": round(len(ids) / t_feat, 1),
        f"feature_segments_per_s_{workers}_workers": round(len(ids) / t_par, 1),
        "score_segments_per_s": round(len(big) / t_score, 1),
    }


def run(a: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(a.threads)
    ds = make_dataset(Path(a.cache), a)
    cfg = replace_from(DifficultyConfig(), a.set)
    label, t_label = _timed(stages.label, ds, cfg)
    metrics, t_train = _timed(stages.train, ds, cfg)
    _, t_score = _timed(stages.score, ds)
    rows, t_bucket = _timed(stages.bucket, ds)
    splits = read_manifest(ds)["splits"]
    return {
        "segments": {s: v["segments"] for s, v in splits.items()},
        "labels": label["splits"],
        "validation": {
            k: metrics[k]
            for k in (
                "roc_auc",
                "pr_auc",
                "ece",
                "base_rate",
                "n_train",
                "n_val",
                "val_vehicle_days",
            )
        },
        "test": metrics.get("test"),
        "buckets": rows,
        "seconds": {
            "label": round(t_label, 1),
            "train": round(t_train, 1),
            "score": round(t_score, 1),
            "bucket": round(t_bucket, 1),
        },
        "throughput": throughput(ds, cfg, a.workers),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", default="/tmp/bcsac-difficulty-quality")
    p.add_argument("--logs", type=int, default=240)
    p.add_argument("--logs-dir", help="ingest these logs instead of generating them")
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--hazards", type=float, default=8.0)
    p.add_argument("--vehicles", type=int, default=12)
    p.add_argument("--test-fraction", type=float, default=0.4)
    p.add_argument("--max-agents", type=int, default=64)
    p.add_argument("--seed", type=int, default=21)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--set", action="append", default=[], help="DifficultyConfig field=value")
    out = run(p.parse_args())
    print(json.dumps(out, indent=1))
    print("\nTEST split (held-out vehicle-days):")
    test = out["test"] or {}
    print(f"  ROC-AUC {test.get('roc_auc')}  PR-AUC {test.get('pr_auc')}  ECE {test.get('ece')}")
    print(
        f"  base rate {test.get('base_rate')}  n={test.get('n')}  positives={test.get('positives')}"
    )
    for r in out["buckets"]:
        print(
            f"  {r['split']:5s} {r['bucket']:6s} segments {r['segments']:5d}  label rate "
            f"{r['label_rate']}  x{r['rate_vs_all']}"
        )
    print(f"  throughput: {out['throughput']}")


if __name__ == "__main__":
    main()
