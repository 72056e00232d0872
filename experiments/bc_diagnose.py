"""Why a BC policy fails: where the ego is against its log, and what it reacts to.

For a trained run, drives the test split of a dataset (default: the run's) and prints, on the
All slice:

* the outcomes (failure, at fault, rear-ended) with 95 % Wilson intervals, and for the
  rear-ended and at-fault episodes how far the ego was behind its logged position along the
  route when the collision began (negative: ahead of it) and its speed against the log's then;
* the same outcomes when the policy is *blinded* to one input: the traffic-light groups (the
  ego token's light-on-route features and the light tokens), or the pedestrians among the agent
  tokens. An input a policy relies on correctly makes it fail more when hidden; a failure mode
  that disappears when an input is hidden points at a spurious cue.

Usage:
  python experiments/bc_diagnose.py RUN [--ds DS] [--blind none lights pedestrians]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from bcsac.schema import AgentType
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.env import route_position
from bcsac.sim.load import iter_scene_batches
from bcsac.sim.metrics import wilson_interval
from bcsac.sim.observations import AGENT_FEATURES, NUM_AGENT_TYPES, Observation, ego_layout
from bcsac.sim.rollout import run_episodes
from bcsac.sim.scene import Scene
from bcsac.training.checkpoint import load_policy, read_run, run_config
from bcsac.training.policy import NetworkPolicy


def blind(obs: Observation, what: str, cfg: ObservationConfig) -> Observation:
    """``obs`` with the input ``what`` hidden: as the policy sees a scene without it."""
    if what == "none":
        return obs
    if what == "pedestrians":
        kind = obs.agents[..., AGENT_FEATURES - NUM_AGENT_TYPES :].argmax(-1)
        return dataclasses.replace(
            obs, agents_mask=obs.agents_mask & (kind != AgentType.PEDESTRIAN)
        )
    if what == "lights":
        ego = obs.ego.clone()
        light = ego_layout(cfg)["light"]
        absent = ego.new_zeros(light.stop - light.start)
        absent[1] = cfg.horizon_m / cfg.position_scale_m  # as observed without a light
        ego[:, light] = absent
        return dataclasses.replace(obs, ego=ego, lights_mask=torch.zeros_like(obs.lights_mask))
    raise ValueError(f"unknown input {what!r}")


class Blinded:
    """A policy that drives ``policy`` on observations with ``what`` hidden."""

    needs_observation = True

    def __init__(self, policy: NetworkPolicy, what: str, cfg: ObservationConfig) -> None:
        self.policy, self.what, self.cfg, self.name = policy, what, cfg, what

    def act(self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None) -> torch.Tensor:
        assert obs is not None
        return self.policy.act(scene, t, ego, blind(obs, self.what, self.cfg))


def drive(run: Path, ds: Path, what: str) -> dict[str, np.ndarray]:
    """Per test segment: outcomes, and lag behind the log (m) and speeds at the first failure."""
    cfg = run_config(read_run(run))
    policy = Blinded(load_policy(run), what, cfg.observation)
    parts: dict[str, list[np.ndarray]] = {}
    for scene in iter_scene_batches(ds, "test", 256, None, SimConfig(), cfg.observation):
        roll = run_episodes(scene, policy, SimConfig(), obs_cfg=cfg.observation)
        ep = roll.episode
        step = ep.first_failure_step.clamp(min=0)
        rows = torch.arange(scene.batch_size)
        ego_at, log_at = roll.ego[rows, step], scene.ego_log[rows, step]
        lag = route_position(scene, log_at) - route_position(scene, ego_at)
        for name, value in (
            ("failure", ep.failure),
            ("at_fault", ep.at_fault_collision),
            ("rear_ended", ep.rear_ended),
            ("lag_m", lag),
            ("speed_mps", ego_at[:, 3]),
            ("log_speed_mps", log_at[:, 3]),
        ):
            parts.setdefault(name, []).append(value.cpu().numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}


def describe(what: str, out: dict[str, np.ndarray]) -> list[str]:
    n = len(out["failure"])
    lines = [f"blind {what}: {n} segments"]
    for event in ("failure", "at_fault", "rear_ended"):
        k = int(out[event].sum())
        lo, hi = wilson_interval(k, n)
        lines.append(f"  {event:10s} {100 * k / n:5.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]")
    for event in ("rear_ended", "at_fault"):
        sel = out[event].astype(bool)
        if sel.any():
            lag, v, v_log = out["lag_m"][sel], out["speed_mps"][sel], out["log_speed_mps"][sel]
            lines.append(
                f"  {event}: behind the log by {np.median(lag):.1f} m (median; 10-90 %: "
                f"{np.percentile(lag, 10):.1f} to {np.percentile(lag, 90):.1f}); speed "
                f"{np.median(v):.1f} m/s against the log's {np.median(v_log):.1f} (medians); "
                f"ego at < 0.5 m/s while the log moves > 2 m/s: "
                f"{100 * np.mean((v < 0.5) & (v_log > 2.0)):.0f} %"
            )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--ds", type=Path, default=None, help="default: the run's dataset")
    ap.add_argument(
        "--blind", nargs="+", default=["none", "lights", "pedestrians"], help="inputs to hide"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = args.ds or Path(read_run(args.run)["dataset"])
    for what in args.blind:
        print("\n".join(describe(what, drive(args.run, ds, what))), flush=True)


if __name__ == "__main__":
    main()
