"""The BC-SAC losses on tiny tensors with hand-computed values, the tanh-Gaussian log-density
against torch.distributions, and the networks' SAC steps (which parameters get gradients)."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import pytest
import torch
from torch.distributions import Independent, Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from bcsac.sim.observations import Observation
from bcsac.training.config import EncoderConfig, NetworkConfig
from bcsac.training.distributions import tanh_gaussian_log_prob, tanh_gaussian_sample
from bcsac.training.losses import (
    actor_loss,
    alpha_loss,
    bc_loss,
    critic_loss,
    imitation_loss,
    sac_step_losses,
    soft_q_target,
)
from bcsac.training.networks import Actor, BCNet, TwinCritic, polyak_update
from tests.training.test_encoder import OBS_CFG, random_obs

NET_CFG = NetworkConfig(hidden_sizes=(32, 32), encoder=EncoderConfig(d_model=16, num_latents=4))
LOG_2PI = math.log(2.0 * math.pi)


def t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


# ----------------------------------------------------------------------------- pure losses


def test_tanh_gaussian_log_prob_by_hand() -> None:
    # a = 0 under N(0, 1) per dim: log N(0; 0, 1) = -log(2 pi) / 2, Jacobian 1
    zero = torch.zeros(1, 2, dtype=torch.float64)
    torch.testing.assert_close(tanh_gaussian_log_prob(zero, zero, zero), t(-LOG_2PI))
    # dim 0: a = tanh(1), mean 0, std 2 -> z = 0.5; dim 1: a = 0, mean -1, std 1 -> z = 1
    mean, log_std = t(0.0, -1.0)[None], t(math.log(2.0), 0.0)[None]
    action = t(math.tanh(1.0), 0.0)[None]
    dim0 = -0.125 - math.log(2.0) - LOG_2PI / 2 - math.log(1.0 - math.tanh(1.0) ** 2)
    dim1 = -0.5 - LOG_2PI / 2
    torch.testing.assert_close(tanh_gaussian_log_prob(mean, log_std, action), t(dim0 + dim1))
    # a = 1 is clipped to 1 - eps = 0.9 before the atanh
    clipped = tanh_gaussian_log_prob(zero, zero, t(1.0, 0.0)[None], eps=0.1)
    u = math.atanh(0.9)
    torch.testing.assert_close(clipped, t(-0.5 * u * u - LOG_2PI - math.log(1.0 - 0.81)))


def test_tanh_gaussian_log_prob_matches_torch_distributions() -> None:
    gen = torch.Generator().manual_seed(0)
    mean = (2.0 * torch.randn(64, 2, generator=gen, dtype=torch.float64)).requires_grad_()
    log_std = (torch.rand(64, 2, generator=gen, dtype=torch.float64) * 3 - 2).requires_grad_()
    action = torch.rand(64, 2, generator=gen, dtype=torch.float64) * 1.98 - 0.99
    ours = tanh_gaussian_log_prob(mean, log_std, action)
    dist = TransformedDistribution(
        Independent(Normal(mean, log_std.exp()), 1), [TanhTransform(cache_size=1)]
    )
    ref = dist.log_prob(action)
    torch.testing.assert_close(ours, ref)
    g_ours = torch.autograd.grad(ours.sum(), (mean, log_std))
    g_ref = torch.autograd.grad(ref.sum(), (mean, log_std))
    for a, b in zip(g_ours, g_ref, strict=True):
        torch.testing.assert_close(a, b)
    assert torch.autograd.gradcheck(
        lambda m, s: tanh_gaussian_log_prob(m, s, action[:4]), (mean[:4], log_std[:4])
    )


def test_tanh_gaussian_sample_is_reparameterised_and_consistent() -> None:
    mean = t(0.3, -0.2)[None].expand(1000, 2).clone().requires_grad_()
    log_std = torch.full((1000, 2), -1.0, dtype=torch.float64)
    a1, logp1 = tanh_gaussian_sample(mean, log_std, torch.Generator().manual_seed(7))
    a2, _ = tanh_gaussian_sample(mean, log_std, torch.Generator().manual_seed(7))
    assert torch.equal(a1, a2) and a1.shape == (1000, 2) and logp1.shape == (1000,)
    assert (a1.abs() < 1).all()
    torch.testing.assert_close(logp1, tanh_gaussian_log_prob(mean, log_std, a1, eps=1e-12))
    (grad,) = torch.autograd.grad(a1.sum(), mean)
    assert (grad > 0).all()  # d tanh(mean + std * noise) / d mean = 1 - a^2
    # the sample mean of atanh(a) is the Gaussian mean
    torch.testing.assert_close(torch.atanh(a1).mean(0), t(0.3, -0.2), atol=0.03, rtol=0)


def test_soft_q_target_by_hand() -> None:
    y = soft_q_target(
        reward=t(1.0, 0.5),
        terminal=torch.tensor([False, True]),
        next_q1=t(2.0, 3.0),
        next_q2=t(1.5, 4.0),
        next_log_prob=t(-1.0, 0.5),
        alpha=0.2,
        discount=0.9,
    )
    # row 0: 1 + 0.9 * (min(2, 1.5) - 0.2 * -1) = 1 + 0.9 * 1.7; row 1 is terminal: r only
    torch.testing.assert_close(y, t(2.53, 0.5))


def test_critic_loss_by_hand_and_target_not_differentiated() -> None:
    q1, q2 = t(1.0, 2.0).requires_grad_(), t(0.0, 4.0)
    target = t(1.0, 1.0).requires_grad_()
    loss = critic_loss(q1, q2, target)
    # mean((0, 1)^2) + mean((-1, 3)^2) = 0.5 + 5
    torch.testing.assert_close(loss, torch.tensor(5.5, dtype=torch.float64))
    loss.backward()
    torch.testing.assert_close(q1.grad, t(0.0, 1.0))  # 2 (q1 - y) / 2
    assert target.grad is None


def test_actor_loss_by_hand() -> None:
    loss = actor_loss(log_prob=t(-1.0, 2.0), q1=t(3.0, 0.0), q2=t(1.0, 1.0), alpha=0.5)
    # ((0.5 * -1 - 1) + (0.5 * 2 - 0)) / 2
    torch.testing.assert_close(loss, torch.tensor(-0.25, dtype=torch.float64))


def test_alpha_loss_by_hand() -> None:
    log_alpha = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    log_prob = t(-1.0, -4.0).requires_grad_()
    loss = alpha_loss(log_alpha, log_prob, target_entropy=-2.0)
    # -(0.3 * mean(-1 - 2, -4 - 2)) = -(0.3 * -4.5)
    torch.testing.assert_close(loss, torch.tensor(1.35, dtype=torch.float64))
    loss.backward()
    torch.testing.assert_close(log_alpha.grad, torch.tensor(4.5, dtype=torch.float64))
    assert log_prob.grad is None  # entropy 2.5 above the target 2: descent lowers alpha


def test_imitation_and_bc_losses_by_hand() -> None:
    torch.testing.assert_close(imitation_loss(t(-1.0, -3.0), lam=0.5), t(1.0)[0])
    logits = t(0.0, 0.0, math.log(2.0), math.log(3.0), 0.0, 0.0).view(2, 3)
    # row 0: p(class 2) = 2 / (1 + 1 + 2); row 1: p(class 1) = 1 / (3 + 1 + 1)
    loss = bc_loss(logits, torch.tensor([2, 1]))
    torch.testing.assert_close(loss, t((math.log(2.0) + math.log(5.0)) / 2)[0])


# ----------------------------------------------------------------------------- networks


@dataclass(frozen=True)
class Batch:
    obs: Observation
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: Observation
    terminal: torch.Tensor


@pytest.fixture
def nets() -> tuple[Actor, TwinCritic, TwinCritic]:
    torch.manual_seed(0)
    actor, critic = Actor(OBS_CFG, NET_CFG), TwinCritic(OBS_CFG, NET_CFG)
    return actor, critic, copy.deepcopy(critic)


def _batch(n: int = 8) -> Batch:
    gen = torch.Generator().manual_seed(5)
    return Batch(
        obs=random_obs(n, seed=1),
        action=torch.rand(n, 2, generator=gen) * 2 - 1,
        reward=-torch.rand(n, generator=gen),
        next_obs=random_obs(n, seed=2),
        terminal=torch.arange(n) % 3 == 0,
    )


def _grads(module: torch.nn.Module) -> list[torch.Tensor | None]:
    return [p.grad for p in module.parameters()]


def test_sac_step_losses_spelled_out(nets: tuple[Actor, TwinCritic, TwinCritic]) -> None:
    actor, critic, target = nets
    batch = _batch()
    out = sac_step_losses(actor, critic, target, batch, 0.1, 0.92, torch.Generator().manual_seed(3))
    with torch.no_grad():  # the same computation spelled out, on the same parameters
        gen = torch.Generator().manual_seed(3)
        a2, logp2 = actor.sample(batch.next_obs, gen)
        nq1, nq2 = target(batch.next_obs, a2)
        y_ref = batch.reward + 0.92 * (~batch.terminal) * (torch.minimum(nq1, nq2) - 0.1 * logp2)
        q1, q2 = critic(batch.obs, batch.action)
        ref = ((q1 - y_ref) ** 2).mean() + ((q2 - y_ref) ** 2).mean()
        action, logp = actor.sample(batch.obs, gen)  # the generator's next draw
        pq1, pq2 = critic(batch.obs, action)
        actor_ref = (0.1 * logp - torch.minimum(pq1, pq2)).mean()
    torch.testing.assert_close(out.target, y_ref)
    torch.testing.assert_close(out.critic_loss, ref)
    torch.testing.assert_close(out.actor_loss, actor_ref)
    torch.testing.assert_close(out.log_prob, logp)
    assert not out.log_prob.requires_grad and not out.target.requires_grad


def test_each_sac_loss_trains_only_its_network(nets: tuple[Actor, TwinCritic, TwinCritic]) -> None:
    actor, critic, target = nets
    out = sac_step_losses(actor, critic, target, _batch(), 0.1, 0.92)
    out.critic_loss.backward(retain_graph=True)
    assert all(g is None for g in _grads(actor) + _grads(target))
    assert all(g is not None for g in _grads(critic))
    critic_grads = [g.clone() for g in _grads(critic) if g is not None]
    out.actor_loss.backward()
    assert all(g is not None for g in _grads(actor))
    assert all(g is None for g in _grads(target))  # and the critic's are unchanged:
    for before, after in zip(critic_grads, _grads(critic), strict=True):
        assert after is not None and torch.equal(before, after)


def test_actor_heads(nets: tuple[Actor, TwinCritic, TwinCritic]) -> None:
    actor = nets[0]
    obs = random_obs(16, seed=4)
    mean, log_std = actor.distribution_params(obs)
    assert mean.shape == log_std.shape == (16, 2)
    assert ((log_std > -5.0) & (log_std < 2.0)).all()
    torch.testing.assert_close(actor.mean_action(obs), torch.tanh(mean))
    action, logp = actor.sample(obs, torch.Generator().manual_seed(0))
    inside = (action.abs() < 0.99).all(dim=-1)
    torch.testing.assert_close(actor.log_prob(obs, action)[inside], logp[inside])
    demo = torch.tensor([[1.0, -1.0]]).expand(16, 2)  # at the bounds: clipped, finite
    assert torch.isfinite(actor.log_prob(obs, demo)).all()
    assert BCNet(OBS_CFG, NET_CFG)(obs).shape == (16, 217)


def test_polyak_update(nets: tuple[Actor, TwinCritic, TwinCritic]) -> None:
    _, critic, target = nets
    with torch.no_grad():
        for p in critic.parameters():
            p.add_(1.0)
    before = [p.clone() for p in target.parameters()]
    polyak_update(target, critic, 0.25)
    for old, new, src in zip(before, target.parameters(), critic.parameters(), strict=True):
        torch.testing.assert_close(new, 0.75 * old + 0.25 * src)
    polyak_update(target, critic, 1.0)
    for new, src in zip(target.parameters(), critic.parameters(), strict=True):
        torch.testing.assert_close(new, src)
