"""The BC-SAC networks: the actor, the twin critic and the BC baseline's classifier.

Each network owns its :class:`~bcsac.training.encoder.ObservationEncoder` (the paper: "each ...
has a separate Transformer observation encoder") feeding a fully connected head
(``NetworkConfig.hidden_sizes``, (256, 256) by default). The target critic is a
``copy.deepcopy`` of the critic, kept up to date with :func:`polyak_update`.

Actions here are *unit* actions in [-1, 1]^2 (:mod:`bcsac.training.actions` maps them to and
from the simulator's (steer_rad, accel_mps2)). Shapes: B observations.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from bcsac.errors import RequestError
from bcsac.sim.config import ObservationConfig
from bcsac.sim.observations import Observation
from bcsac.training.actions import ACTION_DIM, ActionGrid
from bcsac.training.config import NetworkConfig
from bcsac.training.distributions import tanh_gaussian_log_prob, tanh_gaussian_sample
from bcsac.training.encoder import ObservationEncoder

__all__ = ["Actor", "BCNet", "TwinCritic", "mlp", "polyak_update"]


def mlp(d_in: int, hidden: tuple[int, ...], d_out: int) -> nn.Sequential:
    """Linear-ReLU layers of widths ``hidden``, then a linear output layer of ``d_out``."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(d_in, width), nn.ReLU()]
        d_in = width
    layers.append(nn.Linear(d_in, d_out))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi(a | s): a tanh-squashed diagonal Gaussian over the 2 unit action dimensions."""

    def __init__(
        self, obs_cfg: ObservationConfig | None = None, cfg: NetworkConfig | None = None
    ) -> None:
        super().__init__()
        self.cfg = cfg = cfg or NetworkConfig()
        self.encoder = ObservationEncoder(obs_cfg, cfg.encoder)
        self.head = mlp(self.encoder.out_features, cfg.hidden_sizes, 2 * ACTION_DIM)

    def distribution_params(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 2) pre-tanh mean and (B, 2) log std, smoothly squashed into
        [log_std_min, log_std_max]."""
        mean, raw = self.head(self.encoder(obs)).chunk(2, dim=-1)
        lo, hi = self.cfg.log_std_min, self.cfg.log_std_max
        return mean, lo + 0.5 * (hi - lo) * (torch.tanh(raw) + 1.0)

    forward = distribution_params

    def sample(
        self, obs: Observation, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample: (B, 2) unit actions tanh(mean + std * noise) and their (B,)
        log-probabilities (exact, from the pre-tanh value; no clipping)."""
        mean, log_std = self.distribution_params(obs)
        return tanh_gaussian_sample(mean, log_std, generator)

    def log_prob(self, obs: Observation, unit_action: torch.Tensor) -> torch.Tensor:
        """(B,) log pi(unit_action | obs) for given (B, 2) unit actions (e.g. demonstrations),
        clipped to [-1 + demo_clip_eps, 1 - demo_clip_eps] before the atanh."""
        mean, log_std = self.distribution_params(obs)
        return tanh_gaussian_log_prob(mean, log_std, unit_action, self.cfg.demo_clip_eps)

    def mean_action(self, obs: Observation) -> torch.Tensor:
        """(B, 2) deterministic unit action tanh(mean)."""
        return torch.tanh(self.distribution_params(obs)[0])


class TwinCritic(nn.Module):
    """Q1(s, a), Q2(s, a): one encoder feeding two heads on [embedding, unit action]."""

    def __init__(
        self, obs_cfg: ObservationConfig | None = None, cfg: NetworkConfig | None = None
    ) -> None:
        super().__init__()
        self.cfg = cfg = cfg or NetworkConfig()
        self.encoder = ObservationEncoder(obs_cfg, cfg.encoder)
        d_in = self.encoder.out_features + ACTION_DIM
        self.q1 = mlp(d_in, cfg.hidden_sizes, 1)
        self.q2 = mlp(d_in, cfg.hidden_sizes, 1)

    def forward(
        self, obs: Observation, unit_action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 2) unit actions -> (B,) q1 and (B,) q2."""
        return self.q_values(self.encoder(obs), unit_action)

    def q_values(
        self, embedding: torch.Tensor, unit_action: torch.Tensor, frozen: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) q1 and (B,) q2 of the heads on a (B, d) encoder ``embedding`` and (B, 2) unit
        actions. ``frozen``: the heads' parameters are read detached, so gradients reach only the
        inputs (the actor's step through Q(s, pi(s)) leaves the critic alone)."""
        x = torch.cat([embedding, unit_action.to(embedding.dtype)], dim=-1)
        if not frozen:
            return self.q1(x)[:, 0], self.q2(x)[:, 0]
        return _frozen_mlp(self.q1, x)[:, 0], _frozen_mlp(self.q2, x)[:, 0]


def _frozen_mlp(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` for an :func:`mlp`, its Linear parameters read detached."""
    for layer in net:
        if isinstance(layer, nn.Linear):
            x = F.linear(x, layer.weight.detach(), layer.bias.detach())
        else:
            x = layer(x)
    return x


class BCNet(nn.Module):
    """The BC baseline: encoder + head -> logits over the :class:`ActionGrid` classes."""

    def __init__(
        self,
        obs_cfg: ObservationConfig | None = None,
        cfg: NetworkConfig | None = None,
        grid: ActionGrid | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg = cfg or NetworkConfig()
        self.grid = grid or ActionGrid()
        self.encoder = ObservationEncoder(obs_cfg, cfg.encoder)
        self.head = mlp(self.encoder.out_features, cfg.hidden_sizes, self.grid.num_classes)

    def forward(self, obs: Observation) -> torch.Tensor:
        """(B, num_classes) logits (217 by default)."""
        return self.head(self.encoder(obs))

    def act(
        self, obs: Observation, how: str = "mean", generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(B, 2) env actions from the logits: ``argmax`` (the most likely bin), ``mean`` (the
        expectation of the bins' actions under the softmax: between bins, so a 2 m/s^2 grid can
        still ask for 0.5 m/s^2) or ``sample`` (a bin drawn from the softmax)."""
        logits = self(obs)
        if how == "argmax":
            index = logits.argmax(dim=-1)
        elif how == "sample":
            index = torch.multinomial(logits.softmax(dim=-1), 1, generator=generator)[:, 0]
        elif how == "mean":
            every = self.grid.actions_of(torch.arange(self.grid.num_classes, device=logits.device))
            return logits.softmax(dim=-1) @ every.to(logits.dtype)
        else:
            raise RequestError(f"BC action must be argmax, mean or sample, not {how!r}")
        return self.grid.actions_of(index, dtype=logits.dtype)


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) * target + tau * source, parameter by parameter (in place); floating
    buffers are blended the same way. ``target`` is a deepcopy of ``source``."""
    t_params: list[torch.Tensor] = list(target.parameters())
    s_params: list[torch.Tensor] = list(source.parameters())
    if len(t_params) != len(s_params):
        raise ValueError("target and source have different parameter lists")
    torch._foreach_lerp_(t_params, s_params, tau)
    for t_buf, s_buf in zip(target.buffers(), source.buffers(), strict=True):
        if t_buf.is_floating_point():
            t_buf.lerp_(s_buf, tau)
