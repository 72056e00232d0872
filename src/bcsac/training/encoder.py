"""A Perceiver-style encoder of an :class:`~bcsac.sim.observations.Observation` (torch).

Each token type (ego, agents, road points, lights, route points) has its own two-layer MLP
embedding to ``d_model`` plus a learned type vector. The tokens, ``1 + K + P + L + R`` per scene
(the ego token always valid, padded rows masked out), are attended to by ``num_latents`` learned
latents (pre-norm cross-attention blocks), the latents then attend to each other (pre-norm
self-attention blocks), and their mean is the (B, d_model) embedding. There is no positional
encoding: the result does not depend on the order of the tokens within a group, and masked tokens
do not influence it at all.
"""

from __future__ import annotations

import torch
from torch import nn

from bcsac.sim.config import ObservationConfig
from bcsac.sim.observations import (
    AGENT_FEATURES,
    EGO_FEATURES,
    LIGHT_FEATURES,
    ROAD_FEATURES,
    ROUTE_FEATURES,
    Observation,
    ego_features,
)
from bcsac.training.config import EncoderConfig

__all__ = ["ObservationEncoder", "TOKEN_FEATURES"]

TOKEN_FEATURES = {
    "ego": EGO_FEATURES,
    "agents": AGENT_FEATURES,
    "road": ROAD_FEATURES,
    "lights": LIGHT_FEATURES,
    "route": ROUTE_FEATURES,
}
"""Input features of each token type, in token order (the ego's with the default config; see
:func:`~bcsac.sim.observations.ego_features`)."""


def _mlp(d_in: int, d_hidden: int, d_out: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, d_hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(d_hidden, d_out)
    )


class _Block(nn.Module):
    """Pre-norm residual attention + MLP: x <- x + attn(ln(x), ln(ctx)); x <- x + mlp(ln(x))."""

    def __init__(self, cfg: EncoderConfig, cross: bool) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d) if cross else None
        self.attn = nn.MultiheadAttention(d, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.norm_mlp = nn.LayerNorm(d)
        self.mlp = _mlp(d, cfg.mlp_ratio * d, d, cfg.dropout)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        ignore: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, N, d) queries, (B, M, d) context (None: self-attention), (B, M) True = ignored."""
        q = self.norm_q(x)
        kv = q if context is None or self.norm_kv is None else self.norm_kv(context)
        attended, _ = self.attn(q, kv, kv, key_padding_mask=ignore, need_weights=False)
        x = x + attended
        return x + self.mlp(self.norm_mlp(x))


class ObservationEncoder(nn.Module):
    """Observation (B scenes) -> (B, d_model) embedding; see the module docstring."""

    def __init__(
        self, obs_cfg: ObservationConfig | None = None, cfg: EncoderConfig | None = None
    ) -> None:
        super().__init__()
        self.obs_cfg = obs_cfg or ObservationConfig()
        self.cfg = cfg = cfg or EncoderConfig()
        d = cfg.d_model
        widths = {**TOKEN_FEATURES, "ego": ego_features(self.obs_cfg)}
        self.embed = nn.ModuleDict({k: _mlp(n, d, d, 0.0) for k, n in widths.items()})
        self.type_embedding = nn.Parameter(0.02 * torch.randn(len(TOKEN_FEATURES), d))
        self.latents = nn.Parameter(0.02 * torch.randn(cfg.num_latents, d))
        self.cross = nn.ModuleList([_Block(cfg, True) for _ in range(cfg.num_cross_layers)])
        self.self_attn = nn.ModuleList([_Block(cfg, False) for _ in range(cfg.num_self_layers)])
        self.norm_out = nn.LayerNorm(d)

    @property
    def out_features(self) -> int:
        """Width of the embedding (d_model)."""
        return self.cfg.d_model

    def tokens(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1 + K + P + L + R, d_model) embedded tokens and (B, 1 + K + P + L + R) bool mask
        (True = valid; the ego token always is)."""
        ego = obs.ego[:, None]
        groups = [ego, obs.agents, obs.road, obs.lights, obs.route]
        valid = torch.ones_like(ego[..., 0], dtype=torch.bool)
        masks = [valid, obs.agents_mask, obs.road_mask, obs.lights_mask, obs.route_mask]
        embedded = [
            self.embed[name](x) + self.type_embedding[i]
            for i, (name, x) in enumerate(zip(TOKEN_FEATURES, groups, strict=True))
        ]
        return torch.cat(embedded, dim=1), torch.cat(masks, dim=1)

    def forward(self, obs: Observation) -> torch.Tensor:
        """(B, d_model) embedding of ``obs``."""
        tokens, valid = self.tokens(obs)
        ignore = ~valid
        x = self.latents.expand(tokens.shape[0], -1, -1)
        for block in self.cross:
            x = block(x, tokens, ignore)
        for block in self.self_attn:
            x = block(x)
        return self.norm_out(x).mean(dim=1)
