"""Simulator commands: ``simulate`` and ``render``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from bcsac import config
from bcsac.cli import tables
from bcsac.cli.app import app
from bcsac.cli.common import (
    DeviceOpt,
    JsonOpt,
    SetOpt,
    config_option,
    console,
    fields_epilog,
    print_json_or,
    run_with_progress,
)
from bcsac.sim.config import SimConfig

SimConfigOpt = Annotated[Path | None, config_option("sim")]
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
"""``--agents``: :class:`SimConfig`'s ``agents`` field."""
ThreadsOpt = Annotated[
    int | None,
    typer.Option("--threads", help="torch CPU threads (default 1 unless OMP_NUM_THREADS)."),
]


@app.command(epilog=fields_epilog(SimConfig))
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
    from bcsac.sim.pipeline import plan_simulation
    from bcsac.sim.pipeline import simulate as run_simulate

    cfg = config.resolve(SimConfig, cfg_file, "sim", overrides, {"agents": agents})
    ids = [s.strip() for s in segments.split(",") if s.strip()] if segments is not None else None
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
    report = run_with_progress("simulate", lambda on_progress: run_simulate(plan, on_progress))
    print_json_or(as_json, report, lambda: tables.print_sim_summary(report))


@app.command(epilog=fields_epilog(SimConfig))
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
    from bcsac.sim.pipeline import render_segment

    cfg = config.resolve(SimConfig, cfg_file, "sim", overrides, {"agents": agents})
    report = render_segment(ds, segment_id, out, policy, split, every=every, cfg=cfg, device=device)
    e = report.episode
    outcome = f"failure at step {e['first_failure_step']}" if e["failure"] else "no failure"
    console.print(
        f"wrote {report.path} ({report.frames} frame(s)): {report.segment_id} ({report.split}), "
        f"{report.policy}, {outcome}, progress ratio {e['progress_ratio']:.3f}"
    )
