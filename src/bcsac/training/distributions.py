"""The actor's tanh-squashed diagonal Gaussian (docs/training.md): sampling and log-density.

Shapes: N observations, 2 unit action dimensions. :mod:`bcsac.training.networks` samples with
these; :mod:`bcsac.training.losses` only sees the log-probabilities they return.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812

__all__ = ["tanh_gaussian_log_prob", "tanh_gaussian_sample"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _log_prob_pre_tanh(mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(N,) log-density of the tanh of u, u (N, 2) pre-tanh; log(1 - tanh(u)^2) computed stably
    as 2 (log 2 - u - softplus(-2u))."""
    z = (u - mean) * torch.exp(-log_std)
    gauss = -0.5 * z * z - log_std - _LOG_SQRT_2PI
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (gauss - log_det).sum(dim=-1)


def tanh_gaussian_log_prob(
    mean: torch.Tensor, log_std: torch.Tensor, unit_action: torch.Tensor, eps: float = 1e-6
) -> torch.Tensor:
    """(N,) log pi(a) of (N, 2) unit actions a under tanh(Normal(mean, exp(log_std))), all (N, 2).

    a is clipped to [-1 + eps, 1 - eps] before u = atanh(a); then
    log pi(a) = sum_d [log Normal(u_d; mean_d, std_d) - log(1 - tanh(u_d)^2)].
    """
    u = torch.atanh(unit_action.clamp(-1.0 + eps, 1.0 - eps))
    return _log_prob_pre_tanh(mean, log_std, u)


def tanh_gaussian_sample(
    mean: torch.Tensor, log_std: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised (N, 2) unit actions tanh(mean + std * noise) and their (N,) log pi.
    ``generator`` (on the device of ``mean``) makes the noise reproducible."""
    noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
    u = mean + torch.exp(log_std) * noise
    return torch.tanh(u), _log_prob_pre_tanh(mean, log_std, u)
