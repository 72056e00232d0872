"""Difficulty stage throughput: scoring segments/s and labelling ego steps/s.

Builds (once, cached with ``--cache``) a hazard-rich synthetic dataset (12 logs of 2 min, 64
agents per segment), labels it with the IDM planner, trains the classifier, then measures in this
process, on the same dataset:

* scoring  : ``bcsac.difficulty.pipeline.score`` end to end, twice:
             - cached: the dataset's features are in its ``difficulty_features`` table (as after
               ``train``, an earlier ``score`` or ``bcsac difficulty features``): read them, run
               the model, write the ``difficulty`` table -> segments/s (target >= 5,000 on 2
               cores);
             - cold: no cached features: read the agents and segments tables, compute and cache
               the features, then score -> segments/s;
             and the parts on their own: features from the Parquet tables (1 and 2 workers), and
             the model on the features;
* labelling: ``bcsac.difficulty.pipeline.label`` (re-simulating every segment with IDM) -> ego
             steps/s.

Usage:  python benchmarks/difficulty.py [--reps 3] [--cache DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import torch

from bcsac.datasets.io import read_manifest, write_json_atomic
from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.feature_io import segment_features
from bcsac.difficulty.model import load_model
from bcsac.difficulty.pipeline import MODEL_PATH, label, score, train
from bcsac.difficulty.score import score_segments
from bcsac.ingest.pipeline import ingest
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import median_s  # noqa: E402


def make_dataset(root: Path) -> Path:
    ds = root / "difficulty-bench-ds"
    if (ds / ".complete").is_file():
        return ds
    shutil.rmtree(ds, ignore_errors=True)
    logs = root / "difficulty-bench-logs"
    shutil.rmtree(logs, ignore_errors=True)
    write_corpus(logs, SynthConfig(num_logs=12, minutes=2.0, seed=1, hazard_rate_per_min=6), "mcap")
    ingest(logs, ds, workers=2)
    (ds / ".complete").write_text("ok")
    return ds


def drop_table(ds: Path, name: str) -> None:
    """Forget a stage's table (the stage is named like its table) so the next call recomputes
    it."""
    manifest = read_manifest(ds)
    manifest["tables"].pop(name, None)
    stage = "difficulty_score" if name == "difficulty" else name
    manifest.get("stages", {}).pop(stage, None)
    write_json_atomic(ds / "manifest.json", manifest)
    shutil.rmtree(ds / name, ignore_errors=True)


def cold_score(ds: Path) -> None:
    drop_table(ds, "difficulty_features")
    drop_table(ds, "difficulty")
    score(ds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bcsac-diffbench-") as tmp:
        root = args.cache or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        ds = make_dataset(root)
        splits = read_manifest(ds)["splits"]
        n_seg = sum(v["segments"] for v in splits.values())
        drop_table(ds, "difficulty_labels")
        t_label = median_s(lambda: (drop_table(ds, "difficulty_labels"), label(ds)), 1)
        train(ds, DifficultyConfig())
        t_cold = median_s(lambda: cold_score(ds), args.reps)
        t_score = median_s(lambda: (drop_table(ds, "difficulty"), score(ds)), args.reps)
        t_feat = median_s(lambda: [segment_features(ds, s) for s in splits], args.reps)
        t_feat2 = median_s(lambda: [segment_features(ds, s, workers=2) for s in splits], args.reps)
        feats = [segment_features(ds, s)[2] for s in splits]
        model = load_model(ds / MODEL_PATH)
        t_model = median_s(lambda: [score_segments(model, x) for x in feats], args.reps)
    threads = torch.get_num_threads()
    print(
        f"{n_seg} segments (hazard-rich synthetic, 64 agents), torch threads {threads}, "
        f"median of {args.reps}"
    )
    print(f"scoring, features cached : {n_seg / t_score:10,.0f} segments/s")
    print(
        f"scoring, cold            : {n_seg / t_cold:10,.0f} segments/s "
        f"(computes and caches the features first)"
    )
    print(
        f"  features from Parquet  : {n_seg / t_feat:10,.0f} segments/s (1 worker), "
        f"{n_seg / t_feat2:,.0f} (2 workers)"
    )
    print(f"  model on features      : {n_seg / t_model:10,.0f} segments/s")
    print(f"labelling (IDM)          : {n_seg * 150 / t_label:10,.0f} ego steps/s")
    print(f"cached / cold scoring    : {t_cold / t_score:10.1f}x")
    ok = n_seg / t_score >= 5000
    print(f"target: scoring (features cached) >= 5,000 segments/s: {'PASS' if ok else 'FAIL'}")


if __name__ == "__main__":
    main()
