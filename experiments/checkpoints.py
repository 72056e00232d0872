"""Failure against training budget: evaluate earlier checkpoints of finished runs.

A run trained for N updates keeps its last three checkpoints (``checkpoint_every`` apart); with
a constant learning rate the checkpoint at update n is the state an n-update run of the same
seed ends in, so one long run gives the curve. Each checkpoint is evaluated on the All slice of
the run's test split (``RUN@n/eval.json``, a folder holding the run's ``run.json`` and that one
checkpoint), and the table pools the seeds of each step: failure, at-fault and rear-ended rates
with their 95 % Wilson intervals over the pooled counts.

Usage:
  python experiments/checkpoints.py RUN [RUN ...] [--agents log] [--ds DS] [--out table.md]

``--ds`` evaluates on another dataset's test split (a development corpus held out from the one
the runs trained on). Runs trained with ``--set keep_checkpoints=0`` keep every checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from bcsac.sim.metrics import wilson_interval
from bcsac.training.checkpoint import CHECKPOINT_DIR, LATEST
from bcsac.training.evaluate import eval_file, evaluate

EVENTS = ("failure", "at_fault", "rear_ended")


def checkpoint_view(run: Path, pt: Path) -> Path:
    """``RUN@step``: the run's ``run.json`` and the one checkpoint ``pt``, as a run folder."""
    step = int(pt.stem.split("-")[1])
    view = run.parent / f"{run.name}@{step}"
    (view / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    shutil.copy2(run / "run.json", view / "run.json")
    target = view / CHECKPOINT_DIR / pt.name
    if not target.exists():
        os.link(pt, target)
    pointer = {"step": step, "path": f"{CHECKPOINT_DIR}/{pt.name}"}
    (view / CHECKPOINT_DIR / LATEST).write_text(json.dumps(pointer))
    return view


def evaluated(run: Path, agents: str, ds: Path | None = None) -> dict[int, dict[str, Any]]:
    """{step: the All slice of the evaluation of that checkpoint} for every kept checkpoint, on
    the test split of ``ds`` (default: the run's dataset); an evaluation already in the view is
    reused when it is of the same dataset."""
    out = {}
    want = str((ds or Path(json.loads((run / "run.json").read_text())["dataset"])).resolve())
    for pt in sorted((run / CHECKPOINT_DIR).glob("step-*.pt")):
        view = checkpoint_view(run, pt)
        file = view / eval_file(agents)
        result = json.loads(file.read_text()) if file.is_file() else None
        if result is None or str(Path(result["dataset"]).resolve()) != want:
            result = evaluate(view, on=["all"], ds=want, device="cpu", agents=agents)
        out[int(pt.stem.split("-")[1])] = result["slices"]["all"]
    return out


def table(per_run: list[dict[int, dict[str, Any]]]) -> list[str]:
    """Markdown rows: per step, the seeds' pooled counts as rates with Wilson intervals."""
    rows = [
        "| updates | runs | segments | failure % | at fault % | rear-ended % | progress total % |",
        "|---|---|---|---|---|---|---|",
    ]
    for step in sorted({s for r in per_run for s in r}):
        slices = [r[step] for r in per_run if step in r]
        n = sum(int(s["segments"]) for s in slices)
        cells = []
        for event in EVENTS:
            k = sum(int(s["policy"][f"{event}_count"]) for s in slices)
            lo, hi = wilson_interval(k, n)
            cells.append(f"{100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
        moved = sum(s["policy"]["progress_m_sum"] for s in slices)
        expert = sum(s["policy"]["expert_progress_m_sum"] for s in slices)
        rows.append(
            f"| {step} | {len(slices)} | {n} | {' | '.join(cells)} | {100 * moved / expert:.1f} |"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--agents", default="log", choices=("log", "idm"))
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    ap.add_argument("--ds", type=Path, default=None, help="evaluate on this dataset's test split")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = table([evaluated(run, args.agents, args.ds) for run in args.runs])
    print("\n".join(rows))
    if args.out is not None:
        args.out.write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
