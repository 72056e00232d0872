"""Configuration of the BC-SAC networks (and, later, of their training).

Frozen dataclasses with a docstring under every field, loadable with :func:`bcsac.config.load`
from a TOML table: ``[network]`` for :class:`NetworkConfig`, whose ``encoder`` field may be a
nested ``[network.encoder]`` table (a mapping there becomes an :class:`EncoderConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from bcsac.config import from_mapping


@dataclass(frozen=True)
class EncoderConfig:
    """The Perceiver-style observation encoder (:class:`bcsac.training.encoder.ObservationEncoder`).
    Loadable from the ``[network.encoder]`` table of a TOML file."""

    d_model: int = 64
    """Width of every token, latent and the output embedding."""
    num_latents: int = 16
    """Learned latent vectors that cross-attend to the observation tokens."""
    num_heads: int = 4
    """Attention heads (must divide ``d_model``)."""
    num_cross_layers: int = 1
    """Cross-attention blocks (latents attend to the tokens), each followed by an MLP."""
    num_self_layers: int = 1
    """Self-attention blocks over the latents after the cross-attention, each with an MLP."""
    mlp_ratio: int = 2
    """Hidden width of each block's MLP, as a multiple of ``d_model``."""
    dropout: float = 0.0
    """Dropout inside attention and MLPs (0: train and eval modes compute the same)."""

    def __post_init__(self) -> None:
        if self.d_model < 1 or self.num_heads < 1 or self.d_model % self.num_heads:
            raise ValueError(f"num_heads={self.num_heads} must divide d_model={self.d_model}")
        if self.num_latents < 1 or self.num_cross_layers < 1 or self.num_self_layers < 0:
            raise ValueError("num_latents and num_cross_layers must be >= 1, num_self_layers >= 0")
        if self.mlp_ratio < 1 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("mlp_ratio must be >= 1 and dropout in [0, 1)")


@dataclass(frozen=True)
class NetworkConfig:
    """The actor, twin critic and BC networks (:mod:`bcsac.training.networks`). Loadable from
    the ``[network]`` table of a TOML file."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    """Widths of the fully connected head's hidden layers (ReLU) on top of the encoder."""
    log_std_min: float = -5.0
    """Lower bound of the actor's pre-tanh log standard deviation (squashed smoothly into
    [log_std_min, log_std_max] with a tanh)."""
    log_std_max: float = 2.0
    """Upper bound of the actor's pre-tanh log standard deviation."""
    demo_clip_eps: float = 1e-3
    """:meth:`Actor.log_prob` clips unit actions to [-1 + eps, 1 - eps] before the atanh, so that
    demonstrations at the action bounds get a finite log-probability."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """The observation encoder (each network has its own copy of it)."""

    def __post_init__(self) -> None:
        enc: Any = self.encoder
        if isinstance(enc, dict):  # a nested TOML table
            object.__setattr__(self, "encoder", from_mapping(EncoderConfig, enc))
        if isinstance(self.hidden_sizes, list):
            object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        if any(h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive, not {self.hidden_sizes}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError("log_std_min must be below log_std_max")
        if not 0.0 < self.demo_clip_eps < 1.0:
            raise ValueError(f"demo_clip_eps must be in (0, 1), not {self.demo_clip_eps}")
