"""``bcsac report``: the paper's results table (Lu et al. 2022, Table 1) from evaluated runs.

Runs are grouped by (algo, train_on) over their seeds; each group gets the mean and sample
standard deviation (ddof 1; 0 with one seed) of its failure rate per slice and of its route
progress on All (in %, the ratio x 100), and the 95 % Wilson interval of its event counts pooled
over the seeds (every seed's segments counted as trials: the seeds share the segments, so this
interval is narrower than one over independent segments would be). Written to ``OUT/``:

- ``results.md``: the Markdown table (method | train | Top1 | Top10 | Top50 | All | progress All,
  ``mean ± std [pooled interval]``), the outcomes on All (failure, at-fault collision, rear-ended,
  off-road, red light, near miss, total progress), the share of policy actions at a bound, the
  seeds and the runs of each row;
- ``failure_vs_difficulty.png``: failure rate against slice, one line per method x train, error
  bars = std;
- ``actions.png``: steer and accel histograms (densities) of each method x train and of the log;
- ``report.json``: ``{"format", "version", "slices", "runs", "rows": [row]}``, a row being
  ``{"algo", "train_on", "method", "train", "seeds", "runs", "datasets", "splits",
  "failure_pct": {slice: stat}, "progress_pct_all": stat, "rates_all": {event: stat},
  "progress_total_pct_all": stat, "pooled": {slice: {event: pooled}},
  "progress_total_pooled_pct_all": float | None, "at_bound": {axis: stat},
  "actions": {"policy": {axis: counts}, "log": {axis: counts}}}``, a ``stat``
  ``{"mean", "std", "n", "values"}`` (mean and std None when no value is known) and a ``pooled``
  ``{"count", "n", "pct", "lo", "hi"}`` (None when a seed's count is unknown or no segment).
  ``event`` is one of :data:`EVENTS` (``failure`` first).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bcsac.datasets.io import write_atomic, write_json_atomic
from bcsac.errors import DataError, RequestError
from bcsac.sim.metrics import wilson_interval
from bcsac.training.checkpoint import read_run, run_config
from bcsac.training.evaluate import ACTION_NAMES, SLICES, read_eval

__all__ = ["EVENTS", "REPORT_FILES", "group_runs", "pooled", "report", "row_stats", "stat"]

log = logging.getLogger(__name__)

REPORT_FORMAT = "bcsac-report"
REPORT_VERSION = 1
REPORT_FILES = ("results.md", "failure_vs_difficulty.png", "actions.png", "report.json")
METHOD_NAMES = {"bc": "BC", "sac": "SAC", "bc-sac": "BC-SAC", "mgail": "MGAIL"}
METHOD_ORDER = ("bc", "mgail", "sac", "bc-sac")
"""Rows within a training bucket, as in the paper's Table 1."""
TRAIN_ORDER = ("all", "top10", "top1", "top50")
DASH = "–"
EVENTS = {
    "failure": "failure",
    "at_fault": "at-fault collision",
    "rear_ended": "rear-ended",
    "offroad": "off-road",
    "red_light": "red light",
    "near_miss": "near miss",
    "collision": "collision",
}
"""Event rates of ``eval.json`` reported per row (key -> column title), the paper's failure
first; collision = at-fault + rear-ended is in report.json only."""
TABLE_EVENTS = tuple(k for k in EVENTS if k != "collision")


def display(name: str) -> str:
    """``top10`` -> ``Top10``, ``all`` -> ``All``, ``bc-sac`` -> ``BC-SAC``."""
    return METHOD_NAMES.get(name, name[:1].upper() + name[1:])


def stat(values: list[float | None]) -> dict[str, Any]:
    """Mean and sample std (ddof 1; 0 for one value) of the known ``values``."""
    known = np.asarray([v for v in values if v is not None], np.float64)
    mean = float(known.mean()) if known.size else None
    std = float(known.std(ddof=1)) if known.size > 1 else (0.0 if known.size else None)
    return {"mean": mean, "std": std, "n": int(known.size), "values": values}


def _order(key: tuple[str, str]) -> tuple[int, int, str, str]:
    algo, train_on = key
    rank = (
        list(TRAIN_ORDER).index(train_on) if train_on in TRAIN_ORDER else len(TRAIN_ORDER),
        list(METHOD_ORDER).index(algo) if algo in METHOD_ORDER else len(METHOD_ORDER),
    )
    return (*rank, train_on, algo)


def group_runs(
    runs: list[Path], agents: str = "log"
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """``{(algo, train_on): [{"run", "seed", "eval"}]}`` in table order, seeds ascending, with
    each run's evaluation against ``agents`` (``log``: ``eval.json``; ``idm``: ``eval-idm.json``).

    FileNotFoundError for a run without ``run.json`` or that evaluation; ValueError for a run
    given twice."""
    if len(set(map(str, runs))) != len(runs):
        raise RequestError("a run is listed twice")
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for run in runs:
        cfg = run_config(read_run(run))
        groups.setdefault((cfg.algo, cfg.train_on), []).append(
            {"run": str(run), "seed": cfg.seed, "eval": read_eval(run, agents)}
        )
    for key, members in groups.items():
        members.sort(key=lambda m: (m["seed"], m["run"]))
        seeds = [m["seed"] for m in members]
        if len(set(seeds)) != len(seeds):
            log.warning("%s / %s: several runs share a seed (%s)", *key, seeds)
    return {k: groups[k] for k in sorted(groups, key=_order)}


def _summed_counts(evals: list[dict[str, Any]], who: str) -> dict[str, list[int]]:
    """Histogram counts of ``who`` (policy or log) summed over evaluations."""
    return {
        a: np.sum([e["actions"][who][a] for e in evals], axis=0).astype(int).tolist()
        for a in ACTION_NAMES
    }


def _slice_value(e: dict[str, Any], name: str, key: str) -> float | None:
    entry = e["slices"].get(name)
    return None if entry is None else entry["policy"].get(key)


def pooled(evals: list[dict[str, Any]], name: str, event: str) -> dict[str, Any] | None:
    """``{"count", "n", "pct", "lo", "hi"}``: the policy's ``event`` counts on slice ``name``
    summed over ``evals``, in % of the summed segments, with the 95 % Wilson interval (%); None
    when an evaluation lacks the slice or the count (written before counts were), or n = 0."""
    count, n = 0.0, 0
    for e in evals:
        value = _slice_value(e, name, f"{event}_count")
        if value is None:
            return None
        count, n = count + value, n + int(e["slices"][name]["segments"])
    if n == 0:
        return None
    lo, hi = wilson_interval(count, n)
    return {"count": count, "n": n, "pct": 100.0 * count / n, "lo": 100.0 * lo, "hi": 100.0 * hi}


def _pooled_progress_pct(evals: list[dict[str, Any]]) -> float | None:
    """100 x the policy's route progress summed over seeds on All over the expert's summed."""
    policy = [_slice_value(e, "all", "progress_m_sum") for e in evals]
    expert = [_slice_value(e, "all", "expert_progress_m_sum") for e in evals]
    if not evals or any(v is None for v in (*policy, *expert)):
        return None
    total = sum(v for v in expert if v is not None)
    return 100.0 * sum(v for v in policy if v is not None) / total if total > 0 else None


def _pct(values: list[float | None]) -> list[float | None]:
    return [None if v is None else 100.0 * v for v in values]


def row_stats(key: tuple[str, str], members: list[dict[str, Any]]) -> dict[str, Any]:
    """One table row: the statistics of a (algo, train_on) group's evaluations."""
    evals = [m["eval"] for m in members]
    progress = [_slice_value(e, "all", "progress_ratio_mean") for e in evals]
    total = [_slice_value(e, "all", "progress_total_ratio") for e in evals]
    return {
        "algo": key[0],
        "train_on": key[1],
        "method": display(key[0]),
        "train": display(key[1]),
        "seeds": [m["seed"] for m in members],
        "runs": [m["run"] for m in members],
        "datasets": sorted({e["dataset"] for e in evals}),
        "splits": sorted({e["split"] for e in evals}),
        "failure_pct": {
            s: stat([_slice_value(e, s, "failure_pct") for e in evals]) for s in SLICES
        },
        "progress_pct_all": stat(_pct(progress)),
        "rates_all": {k: stat([_slice_value(e, "all", f"{k}_pct") for e in evals]) for k in EVENTS},
        "progress_total_pct_all": stat(_pct(total)),
        "pooled": {s: {k: pooled(evals, s, k) for k in EVENTS} for s in SLICES},
        "progress_total_pooled_pct_all": _pooled_progress_pct(evals),
        "at_bound": {
            a: stat([e["actions"]["policy"]["at_bound"][a] for e in evals])
            for a in (*ACTION_NAMES, "any")
        },
        "actions": {"policy": _summed_counts(evals, "policy"), "log": _summed_counts(evals, "log")},
    }


# ----------------------------------------------------------------------------- markdown


def cell(s: dict[str, Any], scale: float = 1.0) -> str:
    """``"3.72 ± 0.31"``; ``"3.72 ± –"`` for one seed, ``"–"`` when unknown."""
    if s["mean"] is None:
        return DASH
    spread = f"{scale * s['std']:.2f}" if s["n"] > 1 else DASH
    return f"{scale * s['mean']:.2f} ± {spread}"


def rate_cell(s: dict[str, Any], pool: dict[str, Any] | None) -> str:
    """:func:`cell` and, where the pooled counts are known, their Wilson interval:
    ``"3.72 ± 0.31 [3.10, 4.40]"``."""
    text = cell(s)
    return (
        text
        if pool is None or s["mean"] is None
        else f"{text} [{pool['lo']:.2f}, {pool['hi']:.2f}]"
    )


def _outcomes(rows: list[dict[str, Any]]) -> list[str]:
    """The outcomes-on-All table (failure first)."""
    head = ["method", "train", *(EVENTS[k] for k in TABLE_EVENTS), "progress total"]
    lines = [
        "",
        "Outcomes on All (% of segments, lower is better; total route progress %: summed "
        "progress over the expert's summed, higher is better): mean ± sample std over seeds "
        "[95 % Wilson interval of the counts pooled over seeds].",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    lines += [
        f"| {r['method']} | {r['train']} | "
        + " | ".join(rate_cell(r["rates_all"][k], r["pooled"]["all"][k]) for k in TABLE_EVENTS)
        + f" | {cell(r['progress_total_pct_all'])} |"
        for r in rows
    ]
    return lines


def markdown(rows: list[dict[str, Any]]) -> str:
    """The results table, the outcomes on All, the at-bound table and the runs of each row."""
    head = ["method", "train", *(display(s) for s in SLICES), "progress All"]
    lines = [
        "# Results",
        "",
        "Failure rate % (lower is better) on the test slices and route progress % on All "
        "(higher is better); mean ± sample std over seeds [95 % Wilson interval of the failure "
        "counts pooled over seeds; the seeds share the segments, so it is narrower than an "
        "interval over independent segments].",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    lines += [
        f"| {r['method']} | {r['train']} | "
        + " | ".join(rate_cell(r["failure_pct"][s], r["pooled"][s]["failure"]) for s in SLICES)
        + f" | {cell(r['progress_pct_all'])} |"
        for r in rows
    ]
    lines += _outcomes(rows)
    lines += [
        "",
        "Policy actions at a bound (% of steps; steer | accel | either):",
        "",
        "| method | train | steer | accel | either |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['method']} | {r['train']} | "
        + " | ".join(cell(r["at_bound"][a], 100.0) for a in (*ACTION_NAMES, "any"))
        + " |"
        for r in rows
    ]
    lines += ["", "Runs:", ""]
    lines += [
        f"- {r['method']} / {r['train']}: {len(r['seeds'])} seed(s) "
        f"({', '.join(map(str, r['seeds']))}): {', '.join(r['runs'])}"
        for r in rows
    ]
    datasets = sorted({d for r in rows for d in r["datasets"]})
    splits = sorted({s for r in rows for s in r["splits"]})
    lines += ["", f"Evaluated on split {', '.join(splits)} of {', '.join(datasets)}.", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- figures


def _save(fig: Figure, path: Path) -> None:
    """Write ``fig`` as a PNG through a temporary name."""
    FigureCanvasAgg(fig)
    write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=100, bbox_inches="tight"))


def failure_figure(rows: list[dict[str, Any]]) -> Figure:
    """Failure rate % against slice (hardest first), one line per row, error bars = std."""
    fig = Figure(figsize=(6.4, 4.2))
    ax = fig.add_subplot()
    x = np.arange(len(SLICES))
    for r in rows:
        stats = [r["failure_pct"][s] for s in SLICES]
        mean = np.array([np.nan if s["mean"] is None else s["mean"] for s in stats])
        std = np.array([0.0 if s["std"] is None else s["std"] for s in stats])
        ax.errorbar(
            x, mean, yerr=std, marker="o", capsize=3, label=f"{r['method']} (train {r['train']})"
        )
    ax.set_xticks(x, [display(s) for s in SLICES])
    ax.set_xlabel("test slice (hardest first)")
    ax.set_ylabel("failure rate %")
    ax.grid(alpha=0.3)
    if rows:
        ax.legend(fontsize=8)
    return fig


def _density(counts: list[int], edges: np.ndarray) -> np.ndarray:
    """(n,) counts -> densities over bins of ``edges`` (n + 1,) (zeros without counts)."""
    c = np.asarray(counts, np.float64)
    total = c.sum()
    return c / (total * np.diff(edges)) if total > 0 else np.zeros_like(c)


def actions_figure(rows: list[dict[str, Any]], edges: dict[str, list[float]]) -> Figure:
    """Steer and accel densities of every row's policy and of the log (summed over rows)."""
    fig = Figure(figsize=(11.0, 4.0))
    axes = fig.subplots(1, len(ACTION_NAMES))
    for ax, name in zip(axes, ACTION_NAMES, strict=True):
        e = np.asarray(edges[name])
        logged = np.sum([r["actions"]["log"][name] for r in rows], axis=0) if rows else []
        ax.stairs(_density(list(logged), e), e, color="black", linewidth=2.0, label="log")
        for r in rows:
            ax.stairs(
                _density(r["actions"]["policy"][name], e),
                e,
                label=f"{r['method']} (train {r['train']})",
            )
        ax.set_xlabel(name)
        ax.set_ylabel("density")
        ax.legend(fontsize=8)
    return fig


def report(runs: list[Path], out: Path, agents: str = "log") -> dict[str, Any]:
    """Group evaluated ``runs`` by (algo, train_on), write ``OUT/`` (module docstring) and return
    the report (``{"rows": [...], ...}``, as in ``report.json``), from the evaluations with the
    other agents moving as ``agents`` (``log``, the paper's, or ``idm``: reactive)."""
    if not runs:
        raise RequestError("report needs at least one evaluated run")
    groups = group_runs([Path(r) for r in runs], agents)
    rows = [row_stats(k, m) for k, m in groups.items()]
    first = next(iter(groups.values()))[0]["eval"]
    edges = first["actions"]["bins"]
    if any(m["eval"]["actions"]["bins"] != edges for ms in groups.values() for m in ms):
        raise DataError("the runs were evaluated with different action bins; re-evaluate them")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "slices": list(SLICES),
        "runs": [str(r) for r in runs],
        "agents": agents,
        "action_bins": edges,
        "rows": rows,
    }
    (out / ".results.md.tmp").write_text(markdown(rows))
    (out / ".results.md.tmp").replace(out / "results.md")
    _save(failure_figure(rows), out / "failure_vs_difficulty.png")
    _save(actions_figure(rows, edges), out / "actions.png")
    write_json_atomic(out / "report.json", result)
    log.info("report of %d run(s) in %d row(s) written to %s", len(runs), len(rows), out)
    return result
