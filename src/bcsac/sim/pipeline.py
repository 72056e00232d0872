"""What ``bcsac simulate`` and ``bcsac render`` run: check the request against the dataset, then
simulate a split batch by batch (:func:`simulate`) or one segment into a picture
(:func:`render_segment`). Every bad request raises a :class:`bcsac.errors.UserError` with a
message meant for the user, before any scene is built."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.compute as pc

from bcsac.datasets.api import read_table
from bcsac.datasets.io import read_manifest
from bcsac.device import check_device, cpu_threads
from bcsac.errors import DataError, NotFoundError, RequestError
from bcsac.sim.config import SimConfig
from bcsac.sim.policies import POLICIES, make_policy
from bcsac.sim.rollout import Rollout, run_episodes, simulate_split
from bcsac.sim.selection import check_segments, find_split, select_segments

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".gif")


def require_actions(ds: Path | str, split: str, segment_ids: Sequence[str]) -> None:
    """ValueError unless ``ds`` has expert actions; warns about selected egos without any."""
    if "actions" not in read_manifest(Path(ds)).get("tables", {}):
        raise DataError(
            f"the expert policy replays inferred actions, and {ds} has none yet: "
            f"run `bcsac infer-actions {ds}` first (or pick --policy const-vel / idm)"
        )
    table = read_table(ds, "actions", split, columns=["segment_id", "agent_index"])
    fitted = set(table.filter(pc.equal(table["agent_index"], 0))["segment_id"].to_pylist())
    missing = [s for s in segment_ids if s not in fitted]
    if missing:
        log.warning(
            "%d segment(s) have no fitted ego actions; the expert holds steer and accel at 0 "
            "there: %s",
            len(missing),
            ", ".join(missing[:5]),
        )


def check_policies(names: Sequence[str]) -> tuple[str, ...]:
    """Unique built-in policy names in the given order; ValueError for an unknown one."""
    unknown = [n for n in names if n not in POLICIES]
    if unknown or not names:
        raise RequestError(
            f"unknown policy {', '.join(map(repr, unknown)) or '(none)'}; "
            f"choose from {', '.join(POLICIES)}"
        )
    return tuple(dict.fromkeys(names))


@dataclass(frozen=True)
class SimulationPlan:
    """A checked ``bcsac simulate`` request."""

    ds: Path
    split: str
    segment_ids: list[str]
    policies: tuple[str, ...]
    batch_size: int
    device: str
    cfg: SimConfig
    threads: int | None = None


def plan_simulation(
    ds: Path | str,
    policies: Sequence[str] = POLICIES,
    split: str = "train",
    *,
    segment_ids: Sequence[str] | None = None,
    bucket: str | None = None,
    batch_size: int = 256,
    device: str = "cpu",
    cfg: SimConfig | None = None,
    threads: int | None = None,
) -> SimulationPlan:
    """Check everything a simulation needs before it starts (ValueError with a message if not)."""
    if not Path(ds).exists():
        raise NotFoundError(f"{ds} does not exist")
    names = check_policies(policies)
    if batch_size < 1:
        raise RequestError(f"batch size must be at least 1, not {batch_size}")
    ids = select_segments(ds, split, segment_ids, bucket)
    if not ids:
        raise DataError(f"split {split!r} of {ds} has no segments")
    if "expert" in names:
        require_actions(ds, split, ids)
    device = check_device(device)
    return SimulationPlan(
        Path(ds), split, ids, names, batch_size, device, cfg or SimConfig(), threads
    )


def simulate(
    plan: SimulationPlan, on_progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """Run ``plan``: every policy and the log over its segments -> a summary for printing.

    ``{"ds", "split", "device", "threads", "agents", "segments", "summaries": {name:
    summary}}``, the summaries as :func:`bcsac.sim.rollout.simulate_split` gives them (``log``:
    the logged ego), ``agents`` the plan's ``SimConfig.agents``.
    """
    with cpu_threads(plan.device, plan.threads) as threads:
        summaries = simulate_split(
            plan.ds,
            [make_policy(n) for n in plan.policies],
            plan.split,
            batch_size=plan.batch_size,
            segment_ids=plan.segment_ids,
            sim_cfg=plan.cfg,
            device=plan.device,
            on_batch=on_progress,
        )
    return {
        "ds": str(plan.ds),
        "split": plan.split,
        "device": plan.device,
        "threads": threads,
        "agents": plan.cfg.agents,
        "segments": len(plan.segment_ids),
        "summaries": summaries,
    }


@dataclass(frozen=True)
class RenderReport:
    """What :func:`render_segment` wrote."""

    path: Path
    segment_id: str
    split: str
    policy: str
    frames: int
    episode: dict[str, Any]


def render_segment(
    ds: Path | str,
    segment_id: str,
    out: Path | str,
    policy: str = "idm",
    split: str | None = None,
    *,
    every: int = 3,
    cfg: SimConfig | None = None,
    device: str = "cpu",
) -> RenderReport:
    """Simulate one segment under ``policy`` and draw it: a PNG (one figure) or a GIF (a frame
    every ``every`` steps), chosen by the suffix of ``out``. The split is found when not given."""
    from bcsac.sim import render
    from bcsac.sim.load import load_scenes

    out = Path(out)
    if out.suffix.lower() not in IMAGE_SUFFIXES:
        raise RequestError(f"the output must end in .png or .gif, not {out.name!r}")
    if every < 1:
        raise RequestError(f"every must be at least 1 step, not {every}")
    (name,) = check_policies([policy])
    if not Path(ds).exists():
        raise NotFoundError(f"{ds} does not exist")
    split = split or find_split(ds, segment_id)
    check_segments(ds, split, [segment_id])
    if name == "expert":
        require_actions(ds, split, [segment_id])
    device = check_device(device)
    with cpu_threads(device):
        scene = load_scenes(ds, split, [segment_id], cfg, device=device)
        rollout = run_episodes(scene, make_policy(name), cfg)
    if out.suffix.lower() == ".gif":
        animation = render.animate(rollout.scene, rollout, 0, name, every=every)
        render.write_gif(animation, out)
        frames = len(animation.states)
    else:
        render.write_png(render.figure(rollout.scene, rollout, 0, name), out)
        frames = 1
    return RenderReport(out, segment_id, split, name, frames, _episode_summary(rollout))


def _episode_summary(rollout: Rollout) -> dict[str, Any]:
    e = rollout.episode
    return {
        "failure": bool(e.failure[0]),
        "collision": bool(e.collision[0]),
        "offroad": bool(e.offroad[0]),
        "first_failure_step": int(e.first_failure_step[0]),
        "progress_ratio": float(e.progress_ratio[0]),
    }
