"""The difficulty classifier: log-scaled, standardised features -> MLP -> P(hard), trained with
class-weighted binary cross-entropy, validated on held-out vehicle-days, early-stopped,
deterministic per seed.

Determinism: the weights are initialised and the mini-batches shuffled from generators seeded
with ``cfg.seed`` (the global torch RNG is left as it was), and training runs on one CPU thread
with only deterministic ops, so one seed gives identical weights, metrics and scores.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bcsac.datasets.io import write_atomic
from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.evaluate import binary_metrics
from bcsac.errors import DataError, NotFoundError

log = logging.getLogger(__name__)

MODEL_FORMAT = "bcsac-difficulty-model"
MODEL_VERSION = 1
STD_FLOOR = 1e-6
"""A feature whose training standard deviation is below this is only centred (not scaled)."""
TRANSFORM = "signed_log1p"
"""Features are transformed by :func:`signed_log1p` before standardisation."""
CLIP_SIGMA = 10.0
"""Standardised features are clipped to +-this many standard deviations."""


@dataclass
class DifficultyModel:
    """A trained classifier with everything scoring needs."""

    net: nn.Sequential
    """MLP: F standardised features -> 1 logit."""
    mean: np.ndarray
    """(F,) float32 training mean of each feature's :func:`signed_log1p`."""
    std: np.ndarray
    """(F,) float32 its training standard deviation (1 where below :data:`STD_FLOOR`)."""
    feature_names: tuple[str, ...]
    """Column names the model expects, in order."""
    logit_offset: float = 0.0
    """Subtracted from the logit before the sigmoid: log(pos_weight) undoes the class weighting."""
    config: dict[str, Any] = field(default_factory=dict)
    """The training config (:meth:`DifficultyConfig.stage_config` of ``train``)."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """Training record: train / val metrics, epochs, sizes."""

    @property
    def model_id(self) -> str:
        """SHA-256 (16 hex digits) of the weights, statistics and feature names."""
        h = hashlib.sha256()
        for name, tensor in sorted(self.net.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.detach().cpu().numpy().tobytes())
        h.update(self.mean.tobytes() + self.std.tobytes())
        h.update(("|".join(self.feature_names) + f"|{self.logit_offset!r}").encode())
        return h.hexdigest()[:16]


def build_mlp(n_features: int, hidden_sizes: tuple[int, ...]) -> nn.Sequential:
    """Linear + ReLU for each hidden size, then one linear output (a logit)."""
    layers: list[nn.Module] = []
    width = n_features
    for size in hidden_sizes:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    layers.append(nn.Linear(width, 1))
    return nn.Sequential(*layers)


def signed_log1p(x: np.ndarray) -> np.ndarray:
    """sign(x) log(1 + |x|), elementwise, float32: tames counts and long-tailed gaps and times."""
    x = np.asarray(x, np.float32)
    return (np.sign(x) * np.log1p(np.abs(x))).astype(np.float32)


def standardisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, F) training rows -> mean (F,), std (F,) float32 of :func:`signed_log1p` of each feature
    (std 1 for constant features)."""
    t = signed_log1p(x)
    mean = t.mean(axis=0, dtype=np.float64)
    std = t.std(axis=0, dtype=np.float64)
    return mean.astype(np.float32), np.where(std < STD_FLOOR, 1.0, std).astype(np.float32)


def standardise(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> torch.Tensor:
    """(N, F) features -> (N, F) float32 tensor: z-scores of :func:`signed_log1p`, clipped."""
    z = (signed_log1p(x) - mean) / std
    return torch.from_numpy(np.clip(z, -CLIP_SIGMA, CLIP_SIGMA).astype(np.float32))


def key_fraction(key: str, salt: str) -> float:
    """Uniform number in [0, 1) from SHA-256 of ``salt|key`` (as ingest's split hash)."""
    digest = hashlib.sha256(f"{salt}|{key}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def validation_mask(keys: np.ndarray, fraction: float, salt: str) -> np.ndarray:
    """(N,) vehicle-day keys -> (N,) bool, True for rows of held-out vehicle-days.

    A key is held out when its hash is below ``fraction``; with at least two keys, at least one is
    held out (the lowest hash) and at least one is kept (the highest), so both sets are
    non-empty. All rows of one key fall on the same side."""
    uniq, inverse = np.unique(np.asarray(keys).astype(str), return_inverse=True)
    u = np.array([key_fraction(k, salt) for k in uniq])
    held = u < fraction
    if len(uniq) >= 2:
        held[np.argmin(u)] = True
        held[np.argmax(u)] = False
    return held[inverse]


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """Run on one intra-op thread (deterministic and faster for small ops), then restore."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def pos_weight(y: np.ndarray, weighted: bool) -> float:
    """Negatives / positives of the training labels (1 when unweighted or one class is absent)."""
    n_pos = float(np.sum(y))
    n_neg = float(len(y)) - n_pos
    return n_neg / n_pos if weighted and n_pos > 0 and n_neg > 0 else 1.0


@dataclass(frozen=True)
class _Data:
    x: torch.Tensor
    y: torch.Tensor


def _loss(net: nn.Module, data: _Data, weight: torch.Tensor) -> float:
    with torch.no_grad():
        logits = net(data.x)[:, 0]
        return float(
            nn.functional.binary_cross_entropy_with_logits(logits, data.y, pos_weight=weight)
        )


def _fit(
    net: nn.Sequential,
    train: _Data,
    val: _Data,
    weight: torch.Tensor,
    cfg: DifficultyConfig,
    on_epoch: Callable[[int, float], None] | None,
) -> dict[str, Any]:
    """Mini-batch AdamW with early stopping on the validation loss; leaves the best weights in
    ``net``; returns the epoch record."""
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    best, best_epoch, best_state, since = float("inf"), 0, copy.deepcopy(net.state_dict()), 0
    n = train.x.shape[0]
    for epoch in range(1, cfg.max_epochs + 1):
        net.train()
        for rows in torch.randperm(n, generator=gen).split(cfg.train_batch_size):
            logits = net(train.x[rows])[:, 0]
            loss = nn.functional.binary_cross_entropy_with_logits(
                logits, train.y[rows], pos_weight=weight
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        net.eval()
        val_loss = _loss(net, val if val.x.shape[0] else train, weight)
        if on_epoch is not None:
            on_epoch(epoch, val_loss)
        if val_loss < best - 1e-7:
            best, best_epoch, since = val_loss, epoch, 0
            best_state = copy.deepcopy(net.state_dict())
        else:
            since += 1
            if since >= cfg.patience:
                break
    net.load_state_dict(best_state)
    return {"epochs": epoch, "best_epoch": best_epoch, "val_loss": round(best, 6)}


def train_model(
    x: np.ndarray,
    y: np.ndarray,
    keys: np.ndarray,
    cfg: DifficultyConfig | None = None,
    feature_names: tuple[str, ...] = (),
    on_epoch: Callable[[int, float], None] | None = None,
) -> DifficultyModel:
    """Train on rows (N, F) with labels (N,) in {0, 1}, holding out the vehicle-days ``keys`` (N,)
    that :func:`validation_mask` picks. ``on_epoch(epoch, val_loss)`` after each epoch."""
    cfg = cfg or DifficultyConfig()
    x, y = np.asarray(x, np.float32), np.asarray(y).astype(np.float32)
    if x.ndim != 2 or len(x) != len(y) or len(y) != len(keys):
        raise ValueError(f"features {x.shape}, labels {y.shape} and keys {np.shape(keys)} differ")
    if len(y) < 2 or y.min() == y.max():
        raise DataError("training needs positive and negative labels")
    held = validation_mask(keys, cfg.val_fraction, cfg.val_salt)
    mean, std = standardisation(x[~held])
    weight = pos_weight(y[~held], cfg.class_weighted)
    train = _Data(standardise(x[~held], mean, std), torch.from_numpy(y[~held]))
    val = _Data(standardise(x[held], mean, std), torch.from_numpy(y[held]))
    names = tuple(feature_names) or tuple(f"f{i}" for i in range(x.shape[1]))
    with _one_thread(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        net = build_mlp(x.shape[1], tuple(cfg.hidden_sizes))
        record = _fit(net, train, val, torch.tensor(weight), cfg, on_epoch)
    model = DifficultyModel(
        net.eval(), mean, std, names, float(np.log(weight)), cfg.stage_config("train")
    )
    n_val_keys = len(np.unique(np.asarray(keys)[held]))
    model.metrics = {
        **record,
        "n_train": int((~held).sum()),
        "n_val": int(held.sum()),
        "val_vehicle_days": n_val_keys,
        "pos_weight": round(weight, 6),
        "train": binary_metrics(y[~held], probabilities(model, x[~held])),
        "val": binary_metrics(y[held], probabilities(model, x[held])),
    }
    return model


SCORE_CHUNK_ROWS = 1 << 16
"""Rows per forward pass when scoring."""


def probabilities(model: DifficultyModel, x: np.ndarray) -> np.ndarray:
    """(N, F) features -> (N,) float32 P(hard): sigmoid(logit - logit_offset), computed in
    chunks of :data:`SCORE_CHUNK_ROWS` rows on one CPU thread (scoring the same array twice
    gives the same bits)."""
    out = np.zeros(len(x), np.float32)
    with _one_thread(), torch.inference_mode():
        for start in range(0, len(x), SCORE_CHUNK_ROWS):
            z = standardise(x[start : start + SCORE_CHUNK_ROWS], model.mean, model.std)
            logits = model.net(z)[:, 0].double() - model.logit_offset
            out[start : start + SCORE_CHUNK_ROWS] = torch.sigmoid(logits).float().numpy()
    return out


def model_format() -> dict[str, Any]:
    """What makes a saved model readable by this bcsac: a model saved with another format needs
    retraining (``bcsac difficulty train`` compares this with the stored model's)."""
    return {"format": MODEL_FORMAT, "version": MODEL_VERSION, "transform": TRANSFORM}


def save_model(path: Path | str, model: DifficultyModel) -> str:
    """Write the model to one file (``torch.save`` of a plain dict) atomically; returns its
    SHA-256."""
    bundle = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "transform": TRANSFORM,
        "state_dict": model.net.state_dict(),
        "hidden_sizes": [m.out_features for m in model.net if isinstance(m, nn.Linear)][:-1],
        "mean": torch.from_numpy(model.mean),
        "std": torch.from_numpy(model.std),
        "feature_names": list(model.feature_names),
        "logit_offset": model.logit_offset,
        "config": model.config,
        "metrics": model.metrics,
        "model_id": model.model_id,
    }
    buf = io.BytesIO()
    torch.save(bundle, buf)
    data = buf.getvalue()
    write_atomic(path, lambda f: f.write(data))
    return hashlib.sha256(data).hexdigest()


def load_model(path: Path | str) -> DifficultyModel:
    """Read a model file written by :func:`save_model` (tensors and plain data only)."""
    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"no difficulty model at {path}; run bcsac difficulty train")
    bundle = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(bundle, dict) or bundle.get("format") != MODEL_FORMAT:
        raise DataError(f"{path} is not a bcsac difficulty model")
    if int(bundle.get("version", 0)) > MODEL_VERSION:
        raise DataError(
            f"{path} has model version {bundle['version']}; this bcsac reads {MODEL_VERSION}"
        )
    if bundle.get("transform") != TRANSFORM:
        raise DataError(
            f"{path} uses feature transform {bundle.get('transform')!r}, not "
            f"{TRANSFORM!r}; retrain it"
        )
    names = tuple(bundle["feature_names"])
    net = build_mlp(len(names), tuple(bundle["hidden_sizes"]))
    net.load_state_dict(bundle["state_dict"])
    return DifficultyModel(
        net=net.eval(),
        mean=bundle["mean"].numpy(),
        std=bundle["std"].numpy(),
        feature_names=names,
        logit_offset=float(bundle["logit_offset"]),
        config=dict(bundle["config"]),
        metrics=dict(bundle["metrics"]),
    )


__all__ = [
    "DifficultyModel",
    "build_mlp",
    "key_fraction",
    "load_model",
    "model_format",
    "pos_weight",
    "probabilities",
    "save_model",
    "signed_log1p",
    "standardisation",
    "standardise",
    "train_model",
    "validation_mask",
]
