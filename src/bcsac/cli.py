"""The ``bcsac`` command line. It parses arguments and delegates; the work lives in the stages."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.console import Console
from rich.logging import RichHandler
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from bcsac import __version__, config

app = typer.Typer(
    name="bcsac",
    help=(
        "Driving logs -> segments -> expert actions -> difficulty buckets -> BC-SAC policies.\n\n"
        "Start with:  bcsac synth logs/ --logs 8   then   bcsac ingest logs/ --out ds/   "
        "then   bcsac info ds/"
    ),
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)
console = Console(stderr=True, soft_wrap=True)
out_console = Console()

ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config", help="TOML file; its \\[ingest] or \\[synth] table sets config fields."
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override one config field, e.g. --set max_agents=32 (repeatable)."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON on stdout.")]


def _fields_epilog(cls: type) -> str:
    """The config fields of ``cls`` with their defaults and docs, for a command's --help."""
    import dataclasses

    docs = config.field_docs(cls)
    lines = ["Config fields (--set NAME=VALUE, or the TOML table):\n\n"]
    for f in dataclasses.fields(cls):
        lines.append(f"{f.name} = {f.default!r}: {docs.get(f.name, '')}\n\n")
    return "".join(lines)


def _ingest_config_cls() -> type:
    from bcsac.ingest.config import IngestConfig

    return IngestConfig


def _synth_config_cls() -> type:
    from bcsac.synth.config import SynthConfig

    return SynthConfig


def _actions_config_cls() -> type:
    from bcsac.inverse_dynamics.config import InverseDynamicsConfig

    return InverseDynamicsConfig


def _sim_config_cls() -> type:
    from bcsac.sim.config import SimConfig

    return SimConfig


@app.callback()
def _main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug details.")] = False,
    version: Annotated[bool, typer.Option("--version", help="Print the version and exit.")] = False,
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(message)s",
        handlers=[RichHandler(console=console, show_path=False)],
    )
    if version:
        out_console.print(f"bcsac {__version__}")
        raise typer.Exit()


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


def _fail(message: str, code: int = 2) -> typer.Exit:
    console.print(f"[red]error:[/red] {message}")
    return typer.Exit(code)


def _config(cls: type, cfg_file: Path | None, table: str, overrides: list[str]) -> Any:
    """``cls`` from the TOML ``table`` of ``cfg_file`` with ``--set`` overrides; exit 2 if bad."""
    try:
        return config.replace_from(config.load(cls, cfg_file, table), overrides)
    except (KeyError, ValueError, TypeError) as exc:
        raise _fail(str(exc)) from exc


def _run_with_progress(name: str, run: Callable[[Callable[[int, int], None]], Any]) -> Any:
    """Call ``run(on_progress)`` under a progress bar over shards; stage errors exit 2."""
    with _progress() as progress:
        task = progress.add_task(name, total=None)

        def on_progress(done: int, total: int) -> None:
            progress.update(task, completed=done, total=max(total, 1))

        try:
            return run(on_progress)
        except (FileExistsError, FileNotFoundError, ValueError) as exc:
            raise _fail(str(exc)) from exc


@app.command(epilog=_fields_epilog(_synth_config_cls()))
def synth(
    out: Annotated[Path, typer.Argument(help="Folder to write the logs into (created).")],
    logs: Annotated[int, typer.Option("--logs", help="Number of logs.")] = 8,
    minutes: Annotated[float, typer.Option("--minutes", help="Length of each log.")] = 1.0,
    fmt: Annotated[str, typer.Option("--format", help="mcap or parquet.")] = "mcap",
    seed: Annotated[int, typer.Option("--seed", help="Same seed, same logs.")] = 0,
    rate_hz: Annotated[float, typer.Option("--rate-hz", help="Native rate of the logs.")] = 10.0,
    hazards: Annotated[
        float | None, typer.Option("--hazard-rate", help="Designed hazards per minute.")
    ] = None,
    workers: Annotated[
        int, typer.Option("--workers", "-j", min=1, help="Processes generating logs (same logs).")
    ] = 1,
    cfg_file: ConfigOpt = None,
    overrides: SetOpt = None,
) -> None:
    """Generate synthetic driving logs (roads, lights, traffic, rare hazards) in bcsac's formats.

    Example:  bcsac synth logs/ --logs 8 --minutes 1 --format parquet --seed 3 --workers 2
    """
    from bcsac.synth import SynthConfig
    from bcsac.synth.corpus import write_corpus

    cfg = config.load(SynthConfig, cfg_file, "synth")
    extra = {"num_logs": logs, "minutes": minutes, "seed": seed, "rate_hz": rate_hz}
    if hazards is not None:
        extra["hazard_rate_per_min"] = hazards
    cfg = config.replace_from(cfg, [f"{k}={v}" for k, v in extra.items()] + (overrides or []))
    with _progress() as progress:
        task = progress.add_task("synth", total=cfg.num_logs)
        files = write_corpus(
            out, cfg, fmt, lambda done, total: progress.update(task, completed=done), workers
        )
    console.print(f"wrote {len(files)} file(s) for {cfg.num_logs} log(s) under {out}")


@app.command(epilog=_fields_epilog(_ingest_config_cls()))
def ingest(
    logs: Annotated[
        Path, typer.Argument(help="A log file or a folder tree of logs (any mix of formats).")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder to create.")],
    workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes.")] = 1,
    engine: Annotated[str, typer.Option("--engine", help="local or ray.")] = "local",
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing dataset made differently.")
    ] = False,
    strict: Annotated[
        bool, typer.Option("--strict", help="Exit 1 if any input is rejected.")
    ] = False,
    cfg_file: ConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Resample logs to 15 Hz, cut 10 s segments, split train/test by vehicle-day, write DS.

    Formats are detected per file: bcsac MCAP, bcsac long Parquet, Argoverse 2 scenarios.
    Bad inputs are listed with a reason and skipped. A killed run resumes; a rerun is a no-op.

    Example:  bcsac ingest logs/ --out ds/ --workers 2
    """
    from bcsac.ingest.config import IngestConfig
    from bcsac.ingest.pipeline import ingest as run_ingest

    if not logs.exists():
        raise _fail(f"{logs} does not exist")
    cfg = _config(IngestConfig, cfg_file, "ingest", overrides or [])
    report = _run_with_progress(
        "ingest",
        lambda on_progress: run_ingest(
            logs,
            out,
            cfg,
            workers=workers,
            engine=engine,
            overwrite=overwrite,
            on_progress=on_progress,
        ),
    )
    m = report.manifest
    summary = {
        "out": report.out,
        "up_to_date": report.up_to_date,
        "resumed_shards": report.resumed_shards,
        "segments": {s: v["segments"] for s, v in m["splits"].items()},
        "logs_read": m.get("logs_read", 0),
        "rejects": m.get("rejects", []),
    }
    if as_json:
        out_console.print_json(json.dumps(summary))
    else:
        _print_ingest_summary(summary)
    if strict and summary["rejects"]:
        raise typer.Exit(1)


def _print_ingest_summary(summary: dict[str, Any]) -> None:
    if summary["up_to_date"]:
        console.print(f"{summary['out']} is up to date; nothing to do.")
    table = Table(title=f"ingest -> {summary['out']}")
    table.add_column("split")
    table.add_column("segments", justify="right")
    for split, n in summary["segments"].items():
        table.add_row(split, str(n))
    table.add_row("logs read", str(summary["logs_read"]))
    table.add_row("rejected inputs", str(len(summary["rejects"])))
    out_console.print(table)
    _print_rejects(summary["rejects"])


def _print_rejects(rejects: list[dict[str, str]], title: str = "rejected inputs") -> None:
    if not rejects:
        return
    table = Table(title=title, title_style="yellow")
    table.add_column("input")
    table.add_column("reason")
    for r in rejects:
        table.add_row(r["path"], r["reason"])
    out_console.print(table)


@app.command("infer-actions", epilog=_fields_epilog(_actions_config_cls()))
def infer_actions(
    ds: Annotated[Path, typer.Argument(help="A dataset folder made by bcsac ingest.")],
    mode: Annotated[
        str | None, typer.Option("--mode", help="smooth (whole-track fit) or per-step.")
    ] = None,
    agents: Annotated[
        str | None, typer.Option("--agents", help="ego, or vehicles (ego + every vehicle).")
    ] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Worker processes.")] = 1,
    engine: Annotated[str, typer.Option("--engine", help="local or ray.")] = "local",
    cfg_file: Annotated[
        Path | None,
        typer.Option("--config", help="TOML file; its \\[infer_actions] table sets config fields."),
    ] = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Fit expert actions (steer, accel) of the kinematic bicycle to the logged agents of DS.

    Writes DS/actions and a quality summary (corner residuals, open-loop replay drift) into the
    manifest. A killed run resumes; a rerun with the same config is a no-op.

    Example:  bcsac infer-actions ds/ --agents vehicles --workers 2
    """
    from bcsac.inverse_dynamics.config import InverseDynamicsConfig
    from bcsac.inverse_dynamics.pipeline import infer_actions as run_infer

    extra = [f"{k}={v}" for k, v in (("mode", mode), ("agents", agents)) if v is not None]
    cfg = _config(InverseDynamicsConfig, cfg_file, "infer_actions", extra + (overrides or []))
    report = _run_with_progress(
        "infer-actions",
        lambda on_progress: run_infer(
            ds, cfg, workers=workers, engine=engine, on_progress=on_progress
        ),
    )
    summary = {
        "ds": report.ds,
        "up_to_date": report.up_to_date,
        "resumed_shards": report.resumed_shards,
        "rows": report.rows,
        "quality": report.summary,
    }
    if as_json:
        out_console.print_json(json.dumps(summary))
        return
    if report.up_to_date:
        console.print(f"{report.ds} actions are up to date; nothing to do.")
    _print_actions_quality(report.summary, f"infer-actions -> {report.ds}/actions")


_QUALITY_ROWS = (
    ("tracks", "tracks"),
    ("actions", "actions (valid steps)"),
    ("corner_rmse_p50_m", "corner RMSE p50 (m)"),
    ("corner_rmse_p95_m", "corner RMSE p95 (m)"),
    ("replay_drift_p50_m", "replay drift p50 (m)"),
    ("replay_drift_p95_m", "replay drift p95 (m)"),
    ("replay_drift_max_m", "replay drift max (m)"),
    ("at_bound_share", "actions at a bound"),
    ("infeasible", "infeasible tracks"),
)


def _quality_cell(key: str, value: Any) -> str:
    if value is None:
        return "-"
    if key == "at_bound_share":
        return f"{100 * value:.2f} %"
    return str(value) if isinstance(value, int) else f"{value:.4g}"


def _print_actions_quality(q: dict[str, Any], title: str) -> None:
    """The actions quality block of a manifest as a table, with rejects and infeasible egos."""
    table = Table(title=f"{title} ({q['mode']}, {q['agents']})")
    table.add_column("")
    for name in q["groups"]:
        table.add_column(name, justify="right")
    for key, label in _QUALITY_ROWS:
        table.add_row(label, *(_quality_cell(key, g[key]) for g in q["groups"].values()))
    out_console.print(table)
    out_console.print(f"skipped tracks (too few valid steps): {q['skipped_tracks']}")
    if q["infeasible_ego_count"]:
        shown = ", ".join(q["infeasible_ego_segments"][:10])
        more = q["infeasible_ego_count"] - min(10, len(q["infeasible_ego_segments"]))
        tail = f" (+{more} more)" if more > 0 else ""
        out_console.print(f"segments with an infeasible ego: {shown}{tail}")
    _print_rejects(q["rejects"], "agents files not fitted")


@app.command()
def info(
    ds: Annotated[Path, typer.Argument(help="A dataset folder made by bcsac ingest.")],
    as_json: JsonOpt = False,
) -> None:
    """Counts, durations, agents, tables and rejects of a dataset.

    Example:  bcsac info ds/ --json
    """
    from bcsac.datasets.inspect import dataset_info

    try:
        data = dataset_info(ds)
    except FileNotFoundError as exc:
        raise _fail(str(exc)) from exc
    if as_json:
        out_console.print_json(json.dumps(data))
        return
    table = Table(
        title=f"dataset {ds}  (bcsac {data['bcsac_version']}, config {data['config_hash']})"
    )
    for col in ("split", "segments", "hours", "logs", "vehicle-days", "agents mean", "agents max"):
        table.add_column(col, justify="right" if col != "split" else "left")
    for split, s in data["splits"].items():
        table.add_row(
            split,
            str(s["segments"]),
            f"{s['hours']:.3f}",
            str(s["logs"]),
            str(s["vehicle_days"]),
            f"{s['agents_mean']:.1f}",
            str(s["agents_max"]),
        )
    out_console.print(table)
    tables = Table(title="tables (rows)")
    tables.add_column("table")
    tables.add_column("train", justify="right")
    tables.add_column("test", justify="right")
    for name, rows in data["tables"].items():
        tables.add_row(name, str(rows.get("train", 0)), str(rows.get("test", 0)))
    out_console.print(tables)
    out_console.print(f"sources: {data['sources']}   rejected inputs: {len(data['rejects'])}")
    _print_rejects(data["rejects"])
    if data["quality"].get("actions"):
        _print_actions_quality(data["quality"]["actions"], "actions quality")


@app.command()
def validate(
    ds: Annotated[Path, typer.Argument(help="A dataset folder.")],
    as_json: JsonOpt = False,
) -> None:
    """Check schemas, checksums, NaNs, ego validity and split leakage; exit 1 on problems.

    Example:  bcsac validate ds/
    """
    from bcsac.datasets.inspect import validate_dataset

    try:
        problems = validate_dataset(ds)
    except FileNotFoundError as exc:
        raise _fail(str(exc)) from exc
    if as_json:
        out_console.print_json(json.dumps({"ok": not problems, "problems": problems}))
    elif problems:
        for p in problems:
            out_console.print(f"[red]✗[/red] {p}")
    else:
        out_console.print(f"[green]✓[/green] {ds} is valid")
    if problems:
        raise typer.Exit(1)


SimConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="TOML file; its \\[sim] table sets config fields."),
]
DeviceOpt = Annotated[
    str, typer.Option("--device", help="auto (cuda when a GPU is present, else cpu), cpu or cuda.")
]
PoliciesOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--policy",
        "-p",
        help="expert, const-vel, idm or tracker (repeatable; default: expert, const-vel, idm).",
    ),
]
BucketOpt = Annotated[
    str | None,
    typer.Option("--bucket", help="Only this difficulty bucket's segments (e.g. top10)."),
]
SegmentsOpt = Annotated[
    str | None, typer.Option("--segments", help="Only these segment ids, comma-separated.")
]
AgentsOpt = Annotated[
    str | None,
    typer.Option(
        "--agents",
        help=(
            "How the other agents move: log (replay their log exactly, the paper's setting) or "
            "idm (replay it until the log would drive one into the simulated ego, then brake "
            "behind the ego along its logged path; docs/simulator.md, Reactive agents). "
            "Default: the config's agents field, log."
        ),
    ),
]
ThreadsOpt = Annotated[
    int | None,
    typer.Option("--threads", help="torch CPU threads (default 1 unless OMP_NUM_THREADS)."),
]
_SUMMARY_RATES = (
    ("failure", "failure %"),
    ("collision", "collision %"),
    ("at_fault", "at-fault collision %"),
    ("rear_ended", "rear-ended %"),
    ("offroad", "off-road %"),
    ("red_light", "red-light running %"),
    ("near_miss", "near-miss %"),
)
"""Rates of :func:`bcsac.sim.metrics.summarize` in the summary tables (key, row label), the
paper's failure first; each row is followed by its 95 % Wilson interval."""
_SUMMARY_PROGRESS = (
    ("progress_ratio_mean", "progress ratio, mean"),
    ("progress_total_ratio", "progress ratio, total"),
    ("expert_static", "expert-static segments"),
)
_CI_LABEL = "  95 % interval"
_CAPTION = "% of segments; intervals: 95 % Wilson over segments"


def _number(value: Any, digits: int) -> str | None:
    """``value`` with ``digits`` decimals, None when missing or NaN."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return f"{value:.{digits}f}"


def _summary_rows(summaries: list[dict[str, Any]]) -> list[list[str]]:
    """Rows (label, one cell per summary) of the rates, each with its 95 % interval row, then
    the route-progress figures and the policy-moved share of expert-static segments."""

    def rate_rows(key: str, label: str) -> list[list[str]]:
        values = [_number(s.get(f"{key}_pct"), 1) or "n/a" for s in summaries]
        spans = []
        for s in summaries:
            lo, hi = _number(s.get(f"{key}_pct_lo"), 1), _number(s.get(f"{key}_pct_hi"), 1)
            spans.append("n/a" if lo is None or hi is None else f"{lo}–{hi}")
        return [[label, *values], [_CI_LABEL, *spans]]

    rows = [row for key, label in _SUMMARY_RATES for row in rate_rows(key, label)]
    for key, label in _SUMMARY_PROGRESS:
        digits = 0 if key == "expert_static" else 3
        rows.append([label, *(_number(s.get(key), digits) or "n/a" for s in summaries)])
    return rows + rate_rows("expert_static_moved", "  of which moved %")


@app.command(epilog=_fields_epilog(_sim_config_cls()))
def simulate(
    ds: Annotated[Path, typer.Argument(help="A dataset folder made by bcsac ingest.")],
    policies: PoliciesOpt = None,
    split: Annotated[str, typer.Option("--split", help="train or test.")] = "train",
    bucket: BucketOpt = None,
    segments: SegmentsOpt = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Segments at once.")] = 256,
    device: DeviceOpt = "auto",
    threads: ThreadsOpt = None,
    agents: AgentsOpt = None,
    cfg_file: SimConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run policies closed-loop over a split and compare their failure rates with the log.

    Every segment is driven by each policy (the other agents replay their log, or react to the
    ego with --agents idm) and judged by collision, off-road, near miss and route progress; the
    row "log (as recorded)" judges the logged ego the same way, against the logged agents.

    Example:  bcsac simulate ds/ --policy idm --policy const-vel --split test --agents idm
    """
    from bcsac.sim.config import SimConfig
    from bcsac.sim.pipeline import plan_simulation
    from bcsac.sim.pipeline import simulate as run_simulate

    cfg = _with_agents(_config(SimConfig, cfg_file, "sim", overrides or []), agents)
    ids = [s.strip() for s in segments.split(",") if s.strip()] if segments is not None else None
    try:
        plan = plan_simulation(
            ds,
            policies or ["expert", "const-vel", "idm"],
            split,
            segment_ids=ids,
            bucket=bucket,
            batch_size=batch_size,
            device=device,
            cfg=cfg,
            threads=threads,
        )
    except (FileNotFoundError, ValueError) as exc:
        raise _fail(str(exc)) from exc
    report = _run_with_progress("simulate", lambda on_progress: run_simulate(plan, on_progress))
    if as_json:
        out_console.print_json(json.dumps(report))
        return
    _print_sim_summary(report)


def _with_agents(cfg: Any, agents: str | None) -> Any:
    """``cfg`` (a SimConfig) with ``agents`` when the flag was given; exit 2 for a bad one."""
    if agents is None:
        return cfg
    import dataclasses

    try:
        return dataclasses.replace(cfg, agents=agents)
    except ValueError as exc:
        raise _fail(str(exc)) from exc


def _print_sim_summary(report: dict[str, Any]) -> None:
    agents = "" if report.get("agents", "log") == "log" else f", agents {report['agents']}"
    title = f"simulate {report['ds']} ({report['split']}, {report['segments']} segments{agents})"
    table = Table(title=title, caption=_CAPTION, box=box.SIMPLE_HEAD)  # 80 columns: 4 policies
    table.add_column("metric")
    summaries = list(report["summaries"].items())
    for name, _ in summaries:
        table.add_column("log (as recorded)" if name == "log" else name, justify="right")
    for row in _summary_rows([s for _, s in summaries]):
        table.add_row(*row)
    table.add_row("episodes", *(str(int(s["episodes"])) for _, s in summaries))
    out_console.print(table)


@app.command(epilog=_fields_epilog(_sim_config_cls()))
def render(
    ds: Annotated[Path, typer.Argument(help="A dataset folder made by bcsac ingest.")],
    segment_id: Annotated[str, typer.Argument(help="The segment to simulate and draw.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="scene.png (a figure) or scene.gif.")],
    policy: Annotated[
        str, typer.Option("--policy", "-p", help="expert, const-vel, idm or tracker.")
    ] = "idm",
    split: Annotated[
        str | None, typer.Option("--split", help="train or test (default: found).")
    ] = None,
    every: Annotated[int, typer.Option("--every", help="GIF: one frame every N steps.")] = 3,
    device: DeviceOpt = "auto",
    agents: AgentsOpt = None,
    cfg_file: SimConfigOpt = None,
    overrides: SetOpt = None,
) -> None:
    """Simulate one segment and draw it: map, agents, route, logged vs simulated ego, failures.

    A .png shows the agents at the first failure (or the last step) with faded boxes before it;
    a .gif plays the episode. Collisions are red crosses, off-road steps orange dots.

    Example:  bcsac render ds/ 0a1b2c3d_000000 --policy idm --out scene.gif
    """
    from bcsac.sim.config import SimConfig
    from bcsac.sim.pipeline import render_segment

    cfg = _with_agents(_config(SimConfig, cfg_file, "sim", overrides or []), agents)
    try:
        report = render_segment(
            ds, segment_id, out, policy, split, every=every, cfg=cfg, device=device
        )
    except (FileNotFoundError, ValueError) as exc:
        raise _fail(str(exc)) from exc
    e = report.episode
    outcome = f"failure at step {e['first_failure_step']}" if e["failure"] else "no failure"
    console.print(
        f"wrote {report.path} ({report.frames} frame(s)): {report.segment_id} ({report.split}), "
        f"{report.policy}, {outcome}, progress ratio {e['progress_ratio']:.3f}"
    )


# ----------------------------------------------------------------------------- difficulty


def _difficulty_config_cls() -> type:
    from bcsac.difficulty.config import DifficultyConfig

    return DifficultyConfig


difficulty_app = typer.Typer(
    help=(
        "Difficulty labels and model: label by re-simulation (or import labels), train the "
        "classifier on the logged scenes, score any dataset.\n\n"
        "Order:  bcsac difficulty label ds/  ->  train ds/  ->  score ds/  ->  bcsac bucket ds/"
        "  (train and score compute and cache the features: difficulty features ds/)"
    ),
    no_args_is_help=True,
)
app.add_typer(difficulty_app, name="difficulty")
DifficultyConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="TOML file; its \\[difficulty] table sets config fields."),
]


def _difficulty_cfg(cfg_file: Path | None, overrides: list[str]) -> Any:
    return _config(_difficulty_config_cls(), cfg_file, "difficulty", overrides)


def _print_json_or(as_json: bool, data: Any, show: Callable[[], None]) -> None:
    if as_json:
        out_console.print_json(json.dumps(data, default=str))
    else:
        show()


@difficulty_app.command("label", epilog=_fields_epilog(_difficulty_config_cls()))
def difficulty_label(
    ds: Annotated[Path, typer.Argument(help="A dataset folder (ingested; actions not needed).")],
    planner: Annotated[
        str | None, typer.Option("--planner", help="Reference planner: idm or const-vel.")
    ] = None,
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Re-simulate every segment with the reference planner; a collision or near miss is hard.

    Writes table difficulty_labels (label, source, collision, near_miss) for both splits.

    Example:  bcsac difficulty label ds/ --planner idm --set near_miss_m=0.5
    """
    from bcsac.difficulty.pipeline import label

    extra = [f"planner={planner}"] if planner is not None else []
    cfg = _difficulty_cfg(cfg_file, extra + (overrides or []))
    report = _run_with_progress(
        "label", lambda on_progress: label(ds, cfg, on_progress=on_progress)
    )
    _print_json_or(as_json, report, lambda: _print_label_report(report, ds))


@difficulty_app.command("import-labels")
def difficulty_import_labels(
    ds: Annotated[Path, typer.Argument(help="A dataset folder.")],
    labels: Annotated[
        Path, typer.Argument(help="Parquet or CSV with columns segment_id and label (0/1).")
    ],
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Use your own labels: they win over planner labels where both exist.

    Example:  bcsac difficulty import-labels ds/ my_labels.parquet
    """
    from bcsac.difficulty.pipeline import label

    if not labels.is_file():
        raise _fail(f"{labels} does not exist")
    cfg = _difficulty_cfg(cfg_file, overrides or [])
    report = _run_with_progress(
        "label",
        lambda on_progress: label(ds, cfg, on_progress=on_progress, import_path=labels),
    )
    _print_json_or(as_json, report, lambda: _print_label_report(report, ds))


_LABEL_COLUMNS = (
    ("segments", "segments"),
    ("positives", "hard"),
    ("label_rate", "rate"),
    ("collisions", "collisions"),
    ("near_misses", "near misses"),
    ("user_labels", "user labels"),
)


def _print_label_report(report: dict[str, Any], ds: Path) -> None:
    if report.get("up_to_date"):
        console.print(f"{ds} labels are up to date; nothing to do.")
    table = Table(title=f"difficulty labels -> {ds}")
    table.add_column("split")
    for _, head in _LABEL_COLUMNS:
        table.add_column(head, justify="right")
    for split, counts in report.get("splits", {}).items():
        table.add_row(split, *(_fmt(counts.get(k)) for k, _ in _LABEL_COLUMNS))
    out_console.print(table)


@difficulty_app.command("train", epilog=_fields_epilog(_difficulty_config_cls()))
def difficulty_train(
    ds: Annotated[Path, typer.Argument(help="A labelled dataset (bcsac difficulty label).")],
    workers: DifficultyWorkersOpt = 1,
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Train the classifier on the logged scenes of the train split (it never sees a rollout).

    Validation holds out whole vehicle-days; early stopping on the validation loss. Saves
    DS/models/difficulty.pt and reports ROC-AUC, PR-AUC, calibration error and the base rate.

    Example:  bcsac difficulty train ds/ --set seed=1
    """
    from bcsac.difficulty.pipeline import train

    cfg = _difficulty_cfg(cfg_file, overrides or [])
    report = _run_with_progress(
        "train", lambda on_progress: train(ds, cfg, on_progress=on_progress, workers=workers)
    )
    _print_json_or(as_json, report, lambda: _print_train_report(report, ds))


def _print_train_report(report: dict[str, Any], ds: Path) -> None:
    table = Table(title=f"difficulty model -> {ds}/models/difficulty.pt")
    table.add_column("rows")
    for col in ("segments", "base rate", "ROC-AUC", "PR-AUC", "ECE"):
        table.add_column(col, justify="right")
    for name in ("train", "val", "test"):
        block = report.get(name)
        if not isinstance(block, dict):
            continue
        table.add_row(
            name,
            str(block.get("n", "")),
            *(_fmt(block.get(k)) for k in ("base_rate", "roc_auc", "pr_auc", "ece")),
        )
    out_console.print(table)


def _fmt(value: Any) -> str:
    return "n/a" if value is None else f"{value:.3f}" if isinstance(value, float) else str(value)


DifficultyWorkersOpt = Annotated[
    int, typer.Option("--workers", min=1, help="Processes computing the features (per shard).")
]


@difficulty_app.command("features", epilog=_fields_epilog(_difficulty_config_cls()))
def difficulty_features(
    ds: Annotated[Path, typer.Argument(help="Any ingested dataset.")],
    workers: DifficultyWorkersOpt = 1,
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Compute the logged-scene features once and cache them (table difficulty_features).

    train and score run this step themselves when the cache is missing or stale; run it on its
    own to spread the work over processes. Scoring from the cache reads one small table.

    Example:  bcsac difficulty features ds/ --workers 2
    """
    from bcsac.difficulty.pipeline import features

    cfg = _difficulty_cfg(cfg_file, overrides or [])
    report = _run_with_progress(
        "features", lambda on_progress: features(ds, cfg, on_progress=on_progress, workers=workers)
    )
    _print_json_or(
        as_json,
        report,
        lambda: console.print(
            f"{'up to date: ' if report.get('up_to_date') else ''}features of "
            f"{report.get('rows')} segments -> {ds}/difficulty_features"
        ),
    )


@difficulty_app.command("score")
def difficulty_score(
    ds: Annotated[Path, typer.Argument(help="Any ingested dataset, seen by the model or not.")],
    model: Annotated[
        Path | None, typer.Option("--model", help="Model file (default DS/models/difficulty.pt).")
    ] = None,
    workers: DifficultyWorkersOpt = 1,
    as_json: JsonOpt = False,
) -> None:
    """Score every segment (predicted probability that it is hard): writes table difficulty.

    Reads the cached features (table difficulty_features), computing them first when missing.

    Example:  bcsac difficulty score new_ds/ --model ds/models/difficulty.pt
    """
    from bcsac.difficulty.pipeline import score

    report = _run_with_progress(
        "score", lambda on_progress: score(ds, model, on_progress=on_progress, workers=workers)
    )
    _print_json_or(
        as_json,
        report,
        lambda: console.print(
            f"{'up to date: ' if report.get('up_to_date') else ''}scored {report.get('rows')} "
            f"with model {report.get('model_id')} -> {ds}/difficulty"
        ),
    )


@app.command("bucket")
def bucket_cmd(
    ds: Annotated[Path, typer.Argument(help="A scored dataset (bcsac difficulty score).")],
    top: Annotated[
        list[float] | None,
        typer.Option("--top", help="Top-N %% bucket (repeatable); 1, 10 and 50 always come too."),
    ] = None,
    reference: Annotated[
        Path | None,
        typer.Option("--reference", help="Scored dataset whose scores set the percentiles."),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Cut Top1 / Top10 / Top50 (and any --top N) buckets by score percentile; writes buckets.

    Percentile thresholds come from the reference set (default: DS's own train split). Prints
    counts and label rates per bucket and split, and saves DS/plots/buckets.png.

    Example:  bcsac bucket ds/ --top 10   then   bcsac simulate ds/ --bucket top10
    """
    from bcsac.difficulty.pipeline import bucket

    tops = tuple(sorted({1.0, 10.0, 50.0, *(top or [])}))
    try:
        rows = bucket(ds, tops, reference)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise _fail(str(exc)) from exc
    _print_json_or(as_json, rows, lambda: _print_buckets(rows, ds))


def _print_buckets(rows: list[dict[str, Any]], ds: Path) -> None:
    table = Table(title=f"difficulty buckets -> {ds}  (plot: {ds}/plots/buckets.png)")
    cols = ("split", "bucket", "segments", "labelled", "positives", "label rate", "x all")
    for col in cols:
        table.add_column(col, justify="left" if col in ("split", "bucket") else "right")
    for r in rows:
        rate = r.get("label_rate")
        table.add_row(
            r["split"],
            r["bucket"],
            str(r["segments"]),
            str(r["labelled"]),
            str(r["positives"]),
            "n/a" if rate is None else f"{100 * rate:.1f} %",
            _fmt(r.get("rate_vs_all")),
        )
    out_console.print(table)


# ----------------------------------------------------------------------------- train / evaluate


def _train_config_cls() -> type:
    from bcsac.training.config import TrainConfig

    return TrainConfig


TrainConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config",
        help="TOML file; its \\[train] table (and \\[train.network]) sets config fields.",
    ),
]


def _train_progress(progress: Progress, task: Any) -> Callable[[int, int, dict[str, float]], None]:
    keys = (
        ("critic_loss", "critic"),
        ("actor_loss", "actor"),
        ("il_loss", "il"),
        ("bc_loss", "bc"),
        ("alpha", "alpha"),
        ("rollout_failure_pct", "fail%"),
        ("time/updates_per_s", "upd/s"),
        ("time/env_steps_per_s", "env/s"),
    )

    def on_progress(done: int, total: int, row: dict[str, float]) -> None:
        shown = "  ".join(f"{label} {row[k]:.3g}" for k, label in keys if row.get(k) is not None)
        progress.update(task, completed=done, total=total, info=shown)

    return on_progress


@app.command("train", epilog=_fields_epilog(_train_config_cls()))
def train_cmd(
    ds: Annotated[
        Path, typer.Argument(help="A dataset with actions (and buckets for --train-on top*).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Run folder to create (or --resume).")],
    algo: Annotated[str, typer.Option("--algo", help="bc-sac, sac or bc.")] = "bc-sac",
    train_on: Annotated[str, typer.Option("--train-on", help="all, top1, top10 or top50.")] = "all",
    steps: Annotated[int, typer.Option("--steps", min=1, help="Learner updates.")] = 2000,
    seed: Annotated[int, typer.Option("--seed", help="One seed, one run.")] = 0,
    engine: Annotated[str, typer.Option("--engine", help="local (worker processes) or ray.")] = (
        "local"
    ),
    workers: Annotated[
        int, typer.Option("--workers", min=0, help="Rollout workers (0: in the learner's process).")
    ] = 1,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the run in --out from its latest checkpoint.")
    ] = False,
    cfg_file: TrainConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Train a driving policy: BC-SAC (SAC + imitation), SAC or BC, on a difficulty bucket.

    Rollout workers drive the current policy in the simulator on the training bucket; demo
    workers replay the logged segments with their inferred actions; the learner samples both
    replays (sample-to-insert ratio 8; one imitation update per 8 RL updates). Writes
    checkpoints, metrics.jsonl and TensorBoard events (OUT/tb) into --out.

    Example:  bcsac train ds/ --algo bc-sac --train-on top10 --steps 5000 --seed 1 --out runs/a
    """
    from bcsac.training.trainer import train

    flags = [
        f"algo={algo}",
        f"train_on={train_on}",
        f"steps={steps}",
        f"seed={seed}",
        f"engine={engine}",
        f"num_workers={workers}",
        f"device={device}",
    ]
    cfg = _config(_train_config_cls(), cfg_file, "train", flags + (overrides or []))
    progress = Progress(*_progress().columns, TextColumn("{task.fields[info]}"), console=console)
    with progress:
        task = progress.add_task(f"train {cfg.algo}", total=cfg.steps, info="")
        try:
            info = train(ds, cfg, out, resume=resume, on_progress=_train_progress(progress, task))
        except (FileExistsError, FileNotFoundError, ValueError, KeyError) as exc:
            raise _fail(str(exc)) from exc
    _print_json_or(as_json, info, lambda: _print_train_summary(info, out))


def _print_train_summary(info: dict[str, Any], out: Path) -> None:
    table = Table(title=f"bcsac train -> {out}", box=box.SIMPLE_HEAD)
    table.add_column("metric")
    table.add_column("value", justify="right")
    cfg = info.get("config", {})
    for key in ("algo", "train_on", "seed"):
        table.add_row(key, str(cfg.get(key)))
    table.add_row("updates", str(info.get("step")))
    for key, value in (info.get("final") or {}).items():
        if key != "step" and value is not None:
            table.add_row(key, _fmt(float(value)))
    out_console.print(table)


@app.command("evaluate")
def evaluate_cmd(
    run: Annotated[Path, typer.Argument(help="A run folder made by bcsac train.")],
    on: Annotated[str, typer.Option("--on", help="Test slices, comma-separated.")] = (
        "top1,top10,top50,all"
    ),
    split: Annotated[str, typer.Option("--split", help="test or train.")] = "test",
    ds: Annotated[
        Path | None, typer.Option("--ds", help="Evaluate on another dataset (default: the run's).")
    ] = None,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    agents: AgentsOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Drive a trained policy over the test slices: failure, collision, off-road, progress.

    Writes RUN/eval.json (also the policy's and the log's action histograms for bcsac report);
    with --agents idm (other agents that react to the ego) RUN/eval-idm.json instead, so the
    non-reactive evaluation that bcsac report reads stays as it is.

    Example:  bcsac evaluate runs/a --on top1,top10,all --json
    """
    from bcsac.sim.config import SimConfig
    from bcsac.sim.pipeline import check_device
    from bcsac.training.evaluate import evaluate

    mode = _with_agents(SimConfig(), agents).agents
    slices = tuple(s.strip() for s in on.split(",") if s.strip())
    try:
        dev = check_device(device)
        result = _run_with_progress(
            "evaluate",
            lambda on_progress: evaluate(
                run,
                on=slices,
                split=split,
                ds=ds,
                device=dev,
                on_progress=on_progress,
                agents=mode,
            ),
        )
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise _fail(str(exc)) from exc
    _print_json_or(as_json, result, lambda: _print_eval(result, run))


def _print_eval(result: dict[str, Any], run: Path) -> None:
    slices = result.get("slices", {})
    agents = "" if result.get("agents", "log") == "log" else f", agents {result['agents']}"
    for who, label in (("policy", "policy"), ("log", "log (as recorded)")):
        title = f"bcsac evaluate {run} ({result.get('split')}{agents}): {label}"
        table = Table(title=title, caption=_CAPTION, box=box.SIMPLE_HEAD)
        table.add_column(who)
        for name in slices:
            table.add_column(name, justify="right")
        for row in _summary_rows([block.get(who) or {} for block in slices.values()]):
            table.add_row(*row)
        table.add_row("segments", *(str(block.get("segments", "")) for block in slices.values()))
        out_console.print(table)


@app.command("report")
def report_cmd(
    runs: Annotated[
        list[Path], typer.Argument(help="Evaluated run folders (seeds of one method are averaged).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder for results.md and the plots.")] = (
        Path("report")
    ),
    agents: Annotated[
        str,
        typer.Option(
            "--agents",
            help="Which evaluation to read: log (eval.json, the paper's replayed agents) or idm "
            "(eval-idm.json, from bcsac evaluate RUN --agents idm).",
        ),
    ] = "log",
    as_json: JsonOpt = False,
) -> None:
    """The paper's table from evaluated runs: methods x training bucket x test slice.

    Writes OUT/results.md (mean ± std over seeds), OUT/failure_vs_difficulty.png,
    OUT/actions.png (policies' actions against the logs') and OUT/report.json.

    Example:  bcsac report runs/* --out report/
              bcsac report runs/* --agents idm --out report-idm/   (reactive agents)
    """
    from bcsac.training.report import report

    try:
        result = report(runs, out, agents)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise _fail(str(exc)) from exc
    if as_json:
        out_console.print_json(json.dumps(result, default=str))
        return
    out_console.print((out / "results.md").read_text())
