"""Configuration of the difficulty stage: labels, features, model, training, buckets."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from bcsac.config import config_hash, to_dict
from bcsac.errors import ConfigError

PLANNERS = ("idm", "const-vel")
"""Reference planners that label segments by re-simulation."""


@dataclass(frozen=True)
class DifficultyConfig:
    """How segments are labelled, featurised, modelled and scored. Loadable from the
    ``[difficulty]`` table of a TOML file.

    Each stage hashes only the fields it uses (:meth:`stage_config`), so changing the learning
    rate retrains the model without re-simulating the labels.
    """

    planner: str = "idm"
    """Reference planner that re-simulates every segment to label it: ``idm`` or ``const-vel``."""
    label_on_collision: bool = True
    """A segment where the planner collides is hard (label 1)."""
    label_on_near_miss: bool = True
    """A segment where the planner comes closer than ``label_near_miss_m`` to another box is
    hard."""
    label_near_miss_m: float = 0.3
    """Near-miss distance in m for the labels (given to the simulator as its
    ``SimConfig.near_miss_m`` while labelling). 0.3 m rather than the simulator's 1 m: with
    1 m about a fifth of hazard-rich segments are hard for IDM (which passes close to traffic
    in normal driving), and a Top1 bucket can then be at most 1 / 0.21 = 4.8x richer in hard
    segments than All; see docs/difficulty.md."""
    batch_size: int = 256
    """Segments simulated at once when labelling."""
    time_stride: int = 5
    """Features use every ``time_stride``-th logged step (1: all 151 at 15 Hz; 5: 31 steps at
    3 Hz, which measured no worse and 3 times faster than 1)."""
    ttc_cap_s: float = 10.0
    """Times to collision and post-encroachment times are capped at this many s."""
    gap_cap_m: float = 100.0
    """Gaps are capped at this many m (also the value when no other agent is valid)."""
    ahead_m: float = 20.0
    """An agent crossing in front of the ego counts while it is at most this far ahead (m)."""
    path_conflict_m: float = 1.0
    """An agent is on the route ahead of the ego when its centre is closer to a route point than
    this (m) plus half the ego's and half its own width."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the MLP's hidden layers (ReLU)."""
    seed: int = 0
    """Seed of the weight initialisation and the mini-batch order."""
    max_epochs: int = 200
    """Training stops after this many epochs at the latest."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    train_batch_size: int = 256
    """Rows per mini-batch."""
    val_fraction: float = 0.2
    """Share of the training split's vehicle-days held out for validation and early stopping."""
    val_salt: str = "bcsac-difficulty-val-v1"
    """Salt of the (vehicle, day) hash that picks the validation vehicle-days."""
    patience: int = 20
    """Stop when the validation loss has not improved for this many epochs."""
    class_weighted: bool = True
    """Weigh positives by negatives / positives in the loss; the logit is shifted back by the log of
    that weight afterwards, so the scores stay calibrated probabilities."""
    device: str = "cpu"
    """Torch device for simulation and training."""

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ConfigError(f"unknown planner {self.planner!r}; choose one of {PLANNERS}")
        if not (self.label_on_collision or self.label_on_near_miss):
            raise ConfigError("label_on_collision and label_on_near_miss cannot both be False")
        if self.batch_size < 1 or self.train_batch_size < 1 or self.time_stride < 1:
            raise ConfigError("batch_size, train_batch_size and time_stride must be at least 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in (0, 1), not {self.val_fraction}")
        if self.max_epochs < 1 or self.patience < 1:
            raise ConfigError("max_epochs and patience must be at least 1")

    def stage_config(self, stage: str) -> dict[str, Any]:
        """The fields one stage uses (``label``, ``features``, ``train``), as plain JSON."""
        names = STAGE_FIELDS[stage]
        if stage == "train":
            names = STAGE_FIELDS["features"] + names
        full = to_dict(self)
        return {n: full[n] for n in names}

    def stage_hash(self, stage: str) -> str:
        """SHA-256 (16 hex digits) of :meth:`stage_config`."""
        return config_hash(self.stage_config(stage))


STAGE_FIELDS: dict[str, tuple[str, ...]] = {
    "label": ("planner", "label_on_collision", "label_on_near_miss", "label_near_miss_m", "device"),
    "features": ("time_stride", "ttc_cap_s", "gap_cap_m", "ahead_m", "path_conflict_m"),
    "train": (
        "hidden_sizes",
        "seed",
        "max_epochs",
        "lr",
        "weight_decay",
        "train_batch_size",
        "val_fraction",
        "val_salt",
        "patience",
        "class_weighted",
    ),
}
"""Which fields each stage's config hash covers (``train`` also covers ``features``)."""


def feature_config(data: dict[str, Any]) -> DifficultyConfig:
    """A config whose feature fields come from ``data`` (e.g. a saved model's config)."""
    names = {f.name for f in fields(DifficultyConfig)}
    return DifficultyConfig(
        **{k: v for k, v in data.items() if k in STAGE_FIELDS["features"] and k in names}
    )


__all__ = ["PLANNERS", "STAGE_FIELDS", "DifficultyConfig", "feature_config"]
