"""A training run's folder: its description, checkpoints and the policy they hold.

Layout of ``RUN/``::

    run.json                  what was trained: dataset, config (and its hash), status, step
    checkpoints/step-NNNNNNNN.pt   torch.save of plain dicts and tensors (weights_only loadable)
    checkpoints/latest.json   {"step": N, "path": "checkpoints/step-NNNNNNNN.pt"}
    metrics.jsonl             one JSON row per ``log_every`` updates
    tb/                       TensorBoard event files
    eval.json                 ``bcsac evaluate`` results

Every file is written to a temporary name and renamed into place, so a killed run leaves the
previous checkpoint intact.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from bcsac.config import from_mapping
from bcsac.datasets.io import write_atomic, write_json_atomic
from bcsac.errors import DataError, NotFoundError
from bcsac.sim.config import ObservationConfig
from bcsac.training.config import TrainConfig
from bcsac.training.networks import Actor, BCNet
from bcsac.training.policy import NetworkPolicy

RUN_FORMAT = "bcsac-run"
RUN_VERSION = 2
"""2: the observation layout is recorded in the config (``observation``, version 2); runs of
version 1 were trained on observation layout 1, which this bcsac no longer computes."""
RUN_FILE = "run.json"
CHECKPOINT_DIR = "checkpoints"
LATEST = "latest.json"

__all__ = [
    "RUN_FILE",
    "latest_checkpoint",
    "load_checkpoint",
    "load_policy",
    "policy_network",
    "read_run",
    "run_config",
    "save_checkpoint",
    "write_run",
]


def write_run(run: Path, info: dict[str, Any]) -> None:
    """Write ``RUN/run.json`` (atomically) with the format and version added."""
    run.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run / RUN_FILE, {"format": RUN_FORMAT, "version": RUN_VERSION, **info})


def read_run(run: Path | str) -> dict[str, Any]:
    """``RUN/run.json``; FileNotFoundError / ValueError name what is wrong."""
    path = Path(run) / RUN_FILE
    if not path.is_file():
        raise NotFoundError(f"{run} is not a training run (no {RUN_FILE}); see bcsac train")
    info = json.loads(path.read_text())
    if info.get("format") != RUN_FORMAT or int(info.get("version", 0)) > RUN_VERSION:
        raise DataError(f"{path} is not a run this bcsac reads")
    return dict(info)


def run_config(info: dict[str, Any]) -> TrainConfig:
    """The :class:`TrainConfig` recorded in a run's ``run.json`` (ValueError for a run trained
    on an observation layout this bcsac does not compute)."""
    if int(info.get("version", 0)) < 2 or "observation" not in info["config"]:
        raise DataError(
            "this run was trained on observation layout 1 (bcsac before observation v2); "
            "this bcsac cannot drive it: train it again"
        )
    return from_mapping(TrainConfig, info["config"])


def _atomic_torch_save(obj: Any, path: Path) -> None:
    write_atomic(path, lambda f: torch.save(obj, f))


def save_checkpoint(run: Path, step: int, state: dict[str, Any], keep: int = 3) -> Path:
    """Write ``state`` as checkpoint ``step``, point ``latest.json`` at it and keep the newest
    ``keep`` checkpoints (0: every one)."""
    rel = Path(CHECKPOINT_DIR) / f"step-{step:08d}.pt"
    _atomic_torch_save({"step": step, **state}, run / rel)
    write_json_atomic(run / CHECKPOINT_DIR / LATEST, {"step": step, "path": rel.as_posix()})
    if keep > 0:
        for old in sorted((run / CHECKPOINT_DIR).glob("step-*.pt"))[:-keep]:
            old.unlink(missing_ok=True)
    return run / rel


def latest_checkpoint(run: Path | str) -> Path | None:
    """The newest complete checkpoint of a run, or None."""
    pointer = Path(run) / CHECKPOINT_DIR / LATEST
    if not pointer.is_file():
        return None
    path = Path(run) / json.loads(pointer.read_text())["path"]
    return path if path.is_file() else None


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """A checkpoint's state (tensors on ``device``)."""
    return dict(torch.load(path, map_location=device, weights_only=True))


def policy_network(cfg: TrainConfig, obs_cfg: ObservationConfig | None = None) -> Actor | BCNet:
    """A fresh (untrained) network of the kind ``cfg.algo`` drives with, for ``obs_cfg``
    (default: the config's ``observation``)."""
    obs_cfg = obs_cfg or cfg.observation
    if cfg.algo == "bc":
        return BCNet(obs_cfg, cfg.network)
    return Actor(obs_cfg, cfg.network)


def load_policy(
    run: Path | str,
    device: torch.device | str = "cpu",
    deterministic: bool = True,
    checkpoint: Path | None = None,
) -> NetworkPolicy:
    """The policy of a run's latest checkpoint (or ``checkpoint``), named after its algorithm,
    in eval mode on ``device``."""
    info = read_run(run)
    cfg = run_config(info)
    path = checkpoint or latest_checkpoint(run)
    if path is None:
        raise NotFoundError(f"{run} has no checkpoint yet")
    state = load_checkpoint(path, device)
    net = policy_network(cfg).to(device)
    net.load_state_dict(state["policy"])
    net.eval()
    return NetworkPolicy(
        net,
        name=cfg.algo,
        sim_cfg=cfg.sim,
        deterministic=deterministic,
        seed=cfg.seed,
        bc_action=cfg.bc_action,
    )
