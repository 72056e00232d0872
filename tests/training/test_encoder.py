"""The Perceiver-style observation encoder: shapes, masks, order invariance, batch independence."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from bcsac.config import from_mapping
from bcsac.sim.config import ObservationConfig
from bcsac.sim.observations import Observation, observation_shapes
from bcsac.training.config import EncoderConfig, NetworkConfig
from bcsac.training.encoder import Attention, ObservationEncoder

OBS_CFG = ObservationConfig(num_agents=4, num_road_points=6, num_lights=2, num_route_points=3)
ENC_CFG = EncoderConfig(d_model=16, num_latents=4, num_heads=2)


def random_obs(batch: int, seed: int = 0, cfg: ObservationConfig = OBS_CFG) -> Observation:
    """B random observations of ``cfg``'s shapes, masks about half True, padded rows zero."""
    gen = torch.Generator().manual_seed(seed)
    parts: dict[str, torch.Tensor] = {}
    for name, shape in observation_shapes(cfg).items():
        if name.endswith("_mask"):
            parts[name] = torch.rand((batch, *shape), generator=gen) < 0.5
        else:
            parts[name] = torch.randn((batch, *shape), generator=gen)
    for group in ("agents", "road", "lights", "route"):
        parts[group] = parts[group] * parts[f"{group}_mask"][..., None]
    return Observation(**parts)


@pytest.fixture
def encoder() -> ObservationEncoder:
    torch.manual_seed(0)
    return ObservationEncoder(OBS_CFG, ENC_CFG)


def test_shape_and_finite_even_when_everything_is_masked(encoder: ObservationEncoder) -> None:
    obs = random_obs(5)
    empty = dataclasses.replace(
        obs, **{f"{g}_mask": torch.zeros_like(getattr(obs, f"{g}_mask")) for g in _GROUPS}
    )
    for o in (obs, empty):
        out = encoder(o)
        assert out.shape == (5, 16) and torch.isfinite(out).all()
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in encoder.parameters() if p.grad is not None)


_GROUPS = ("agents", "road", "lights", "route")


def test_masked_tokens_do_not_matter(encoder: ObservationEncoder) -> None:
    obs = random_obs(6, seed=1)
    noise = {g: 100.0 * torch.randn_like(getattr(obs, g)) for g in _GROUPS}
    garbled = dataclasses.replace(
        obs,
        **{
            g: torch.where(getattr(obs, f"{g}_mask")[..., None], getattr(obs, g), noise[g])
            for g in _GROUPS
        },
    )
    torch.testing.assert_close(encoder(garbled), encoder(obs))
    unmasked = dataclasses.replace(obs, agents_mask=torch.ones_like(obs.agents_mask))
    assert not torch.allclose(encoder(unmasked), encoder(obs))  # masks do mask something


def test_token_order_within_a_group_does_not_matter(encoder: ObservationEncoder) -> None:
    obs = random_obs(3, seed=2)
    perm = torch.tensor([2, 0, 3, 1])
    shuffled = dataclasses.replace(
        obs, agents=obs.agents[:, perm], agents_mask=obs.agents_mask[:, perm]
    )
    torch.testing.assert_close(encoder(shuffled), encoder(obs))


def test_rows_are_independent(encoder: ObservationEncoder) -> None:
    obs = random_obs(4, seed=3)
    first = Observation(**{f.name: getattr(obs, f.name)[:1] for f in dataclasses.fields(obs)})
    torch.testing.assert_close(encoder(obs)[:1], encoder(first))


def test_any_token_counts_and_empty_groups() -> None:
    cfg = ObservationConfig(num_agents=0, num_road_points=3, num_lights=0, num_route_points=1)
    enc = ObservationEncoder(cfg, ENC_CFG)
    assert enc(random_obs(2, cfg=cfg)).shape == (2, 16)


def test_configs_validate_and_load_nested_tables() -> None:
    with pytest.raises(ValueError, match="divide"):
        EncoderConfig(d_model=10, num_heads=4)
    cfg = from_mapping(NetworkConfig, {"hidden_sizes": [8, 8], "encoder": {"d_model": 8}})
    assert cfg.hidden_sizes == (8, 8) and cfg.encoder == EncoderConfig(d_model=8)
    with pytest.raises(ValueError, match="log_std"):
        NetworkConfig(log_std_min=1.0, log_std_max=0.0)


def test_eval_mode_and_inference_mode_compute_the_same(encoder: ObservationEncoder) -> None:
    obs = random_obs(4, seed=5)
    train_out = encoder(obs)
    encoder.eval()
    with torch.inference_mode():
        eval_out = encoder(obs)
    torch.testing.assert_close(eval_out, train_out.detach(), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("d_model", "num_heads"), [(16, 2), (16, 1), (32, 4)])
def test_attention_is_torch_multihead_attention(d_model: int, num_heads: int) -> None:
    """Same parameters, same function: cross-attention (the folded key/value path) with a
    padding mask, and self-attention; checkpoints of one load into the other."""
    torch.manual_seed(0)
    reference = torch.nn.MultiheadAttention(d_model, num_heads, batch_first=True)
    torch.manual_seed(0)
    ours = Attention(d_model, num_heads)
    for name, value in reference.state_dict().items():  # the same seeded initialisation
        torch.testing.assert_close(ours.state_dict()[name], value, rtol=0, atol=0)
    with torch.no_grad():  # biases non-zero, so the folding of b_k and b_v is exercised
        ours.in_proj_bias.normal_()
        ours.out_proj.bias.normal_()
    reference.load_state_dict(ours.state_dict())
    gen = torch.Generator().manual_seed(1)
    x, context = (
        torch.randn(3, 5, d_model, generator=gen),
        torch.randn(3, 9, d_model, generator=gen),
    )
    ignore = torch.rand(3, 9, generator=gen) < 0.5
    ignore[:, 4] = False
    expected = reference(x, context, context, key_padding_mask=ignore, need_weights=False)[0]
    torch.testing.assert_close(ours(x, context, ignore), expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ours(x), reference(x, x, x, need_weights=False)[0])
    context.requires_grad_(True)
    ours(x, context, ignore).square().sum().backward()
    grad = context.grad
    context.grad = None
    reference(x, context, context, key_padding_mask=ignore)[0].square().sum().backward()
    torch.testing.assert_close(grad, context.grad, rtol=1e-4, atol=1e-5)
