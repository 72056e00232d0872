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
import torch.nn.functional as F  # noqa: N812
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

__all__ = ["Attention", "ObservationEncoder", "TOKEN_FEATURES"]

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


class Attention(nn.Module):
    """Multi-head attention with the parameters of :class:`torch.nn.MultiheadAttention`.

    Names, shapes and seeded initialisation are those of ``nn.MultiheadAttention(d, heads,
    batch_first=True)`` (one packed ``in_proj_weight``), so checkpoints of either load into the
    other and both compute the same function. Two paths (shapes: B scenes, N queries, M context
    rows, h heads of width e = d / h):

    - **self-attention** (no context): one packed projection and
      :func:`torch.nn.functional.scaled_dot_product_attention`;
    - **cross-attention** over M >> N context rows c: the key and value projections are folded
      into the queries instead of being applied to every row. With q_h = W_q,h x + b_q,h the
      score is q_h . (W_k,h c + b_k,h) = (W_k,h^T q_h) . c + (a constant over the rows, which
      the softmax cancels), and as the weights p sum to 1, sum_m p_m (W_v,h c_m + b_v,h) =
      W_v,h (sum_m p_m c_m) + b_v,h. So no (M, d) key or value tensor is formed: the
      projection work per row (2 d^2 multiply-adds) becomes 2 h N d, the same function with
      far fewer operations at the encoder's sizes (``benchmarks/learner.py``).
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.num_heads, self.dropout = num_heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
        self.out_proj = nn.Linear(d_model, d_model)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        ignore: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, N, d) queries, (B, M, d) context (None: self-attention over ``x``) and (B, M)
        bool ``ignore`` (True = masked out; at least one row per scene kept) -> (B, N, d)."""
        if context is None:
            q, k, v = F.linear(x, self.in_proj_weight, self.in_proj_bias).chunk(3, dim=-1)
            q, k, v = (t.unflatten(-1, (self.num_heads, -1)).transpose(1, 2) for t in (q, k, v))
            p = self.dropout if self.training else 0.0
            mixed = F.scaled_dot_product_attention(q, k, v, dropout_p=p).transpose(1, 2)
            return self.out_proj(mixed.flatten(2))
        return self.out_proj(self._cross(x, context, ignore))

    def _cross(
        self, x: torch.Tensor, context: torch.Tensor, ignore: torch.Tensor | None
    ) -> torch.Tensor:
        """The folded cross-attention (class docstring) before the output projection."""
        (batch, n, d), h = x.shape, self.num_heads
        w_q, w_k, w_v = self.in_proj_weight.view(3, h, d // h, d).unbind(0)  # (h, e, d) each
        b_q, b_v = self.in_proj_bias[:d], self.in_proj_bias[2 * d :]
        q = F.linear(x, w_q.flatten(0, 1), b_q).view(batch * n, h, -1).transpose(0, 1)
        q_rows = (q @ w_k) * (d // h) ** -0.5  # (h, B N, d): queries in the context's space
        q_rows = q_rows.view(h, batch, n, d).transpose(0, 1).reshape(batch, h * n, d)
        scores = q_rows @ context.transpose(1, 2)  # (B, h N, M)
        if ignore is not None:
            scores = scores.masked_fill(ignore[:, None, :], float("-inf"))
        weights = F.dropout(scores.softmax(dim=-1), self.dropout, self.training)
        mixed = (weights @ context).view(batch, h, n, d).transpose(0, 1).flatten(1, 2)
        out = mixed @ w_v.transpose(1, 2)  # (h, B N, e)
        return out.transpose(0, 1).reshape(batch, n, d) + b_v


class _Block(nn.Module):
    """Pre-norm residual attention + MLP: x <- x + attn(ln(x), ln(ctx)); x <- x + mlp(ln(x))."""

    def __init__(self, cfg: EncoderConfig, cross: bool) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm_q = nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d) if cross else None
        self.attn = Attention(d, cfg.num_heads, cfg.dropout)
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
        if context is None or self.norm_kv is None:
            x = x + self.attn(q)
        else:
            x = x + self.attn(q, self.norm_kv(context), ignore)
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
