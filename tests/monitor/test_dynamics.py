"""F_θ (monitor/dynamics.py): the appendix architecture, delta prediction, the NLL of eq. 3."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from monitor.dynamics import DynamicsConfig, LatentDynamics
from monitor.equations import gaussian_nll, innovation

torch.set_num_threads(2)


def inputs(cfg: DynamicsConfig, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    lat = (batch, cfg.L, cfg.channels, cfg.grid, cfg.grid)
    return (
        torch.randn(lat, generator=g),
        torch.randn(lat, generator=g),
        torch.randn(batch, cfg.n_states, cfg.state_dim, generator=g),
        torch.randn(batch, cfg.n_actions, cfg.action_dim, generator=g),
    )


def randomize_heads(model: LatentDynamics, seed: int = 1) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for head in (model.delta_head, model.log_sigma_head):
            head.weight.copy_(torch.randn(head.weight.shape, generator=g) * 0.05)
            head.bias.copy_(torch.randn(head.bias.shape, generator=g) * 0.05)


def test_paper_config_is_the_appendix_architecture():
    cfg = DynamicsConfig.paper()
    assert cfg == DynamicsConfig()
    assert (cfg.channels, cfg.grid, cfg.L, cfg.hidden, cfg.n_res) == (128, 16, 4, 256, 4)
    assert cfg.ctx_in == 5 * 14 + 4 * 7 == 98
    assert cfg.in_channels == 4 * 128 + 4 * 128 + 64 == 1088
    m = LatentDynamics(cfg)
    first = m.stem[0]
    assert isinstance(first, torch.nn.Conv2d)
    assert first.in_channels == 1088 and first.kernel_size == (1, 1) and first.out_channels == 256
    assert [c.kernel_size for c in m.stem if isinstance(c, torch.nn.Conv2d)][1:] == [(3, 3), (3, 3)]
    assert m.ctx_mlp[0].in_features == 98
    assert m.ctx_mlp[-1].out_features == 64
    assert len(m.res) == 4
    for block in m.res:
        convs = [c for c in block.body if isinstance(c, torch.nn.Conv2d)]
        assert [c.kernel_size for c in convs] == [(3, 3), (3, 3)]
        assert all(c.in_channels == c.out_channels == 256 for c in convs)
    for head in (m.delta_head, m.log_sigma_head):
        assert head.kernel_size == (1, 1) and head.out_channels == 128


def test_light_config_builds_and_is_smaller():
    light = DynamicsConfig.light()
    assert (light.hidden, light.n_res) == (64, 2)
    assert light.in_channels == 1088
    n_light = sum(p.numel() for p in LatentDynamics(light).parameters())
    n_paper = sum(p.numel() for p in LatentDynamics(DynamicsConfig.paper()).parameters())
    assert n_light < n_paper / 3
    tiny = DynamicsConfig.light(hidden=32, n_res=1)
    assert (tiny.hidden, tiny.n_res) == (32, 1)


@pytest.mark.parametrize(
    "cfg", [DynamicsConfig.light(), DynamicsConfig.paper()], ids=["light", "paper"]
)
def test_output_shapes(cfg):
    m = LatentDynamics(cfg).eval()
    randomize_heads(m)
    with torch.inference_mode():
        mu, log_sigma = m(*inputs(cfg, batch=3))
    assert mu.shape == log_sigma.shape == (3, cfg.channels, cfg.grid, cfg.grid)
    assert torch.isfinite(mu).all() and torch.isfinite(log_sigma).all()


def test_mu_is_last_belief_plus_delta():
    cfg = DynamicsConfig.light(hidden=32, n_res=1)
    torch.manual_seed(0)  # the init below, whatever ran before in this process
    m = LatentDynamics(cfg).eval()
    randomize_heads(m)
    b_hist, zw, s, a = inputs(cfg)
    with torch.inference_mode():
        mu, _ = m(b_hist, zw, s, a)
    assert not torch.allclose(mu, b_hist[:, -1])
    with torch.no_grad():
        m.delta_head.weight.zero_()
        m.delta_head.bias.zero_()
    with torch.inference_mode():
        mu0, _ = m(b_hist, zw, s, a)
    assert torch.equal(mu0, b_hist[:, -1])  # exactly b_{t-1}, not b_{t-L}
    # an untrained model predicts persistence (the Δ head starts at zero) with log σ ≈ 0
    fresh = LatentDynamics(cfg).eval()
    with torch.inference_mode():
        mu_f, ls_f = fresh(b_hist, zw, s, a)
    assert torch.equal(mu_f, b_hist[:, -1])
    assert ls_f.abs().max() < 0.05


def test_log_sigma_stays_in_its_range():
    cfg = DynamicsConfig.light(hidden=32, n_res=1)
    m = LatentDynamics(cfg).eval()
    with torch.no_grad():
        m.log_sigma_head.weight.normal_(0, 50.0)
    with torch.inference_mode():
        _, ls = m(*inputs(cfg))
    assert ls.min() >= cfg.log_sigma_min and ls.max() <= cfg.log_sigma_max
    assert ls.min() < -4 and ls.max() > 2  # and it reaches both ends


def test_state_action_normalisation_makes_units_irrelevant():
    cfg = DynamicsConfig.light(hidden=32, n_res=1)
    torch.manual_seed(0)
    m1 = LatentDynamics(cfg).eval()
    m2 = LatentDynamics(cfg).eval()
    m2.load_state_dict(m1.state_dict())
    randomize_heads(m1)
    randomize_heads(m2)
    rng = np.random.default_rng(0)
    states = rng.normal(0.3, 0.5, (200, cfg.state_dim))
    actions = rng.normal(-1.0, 0.2, (200, cfg.action_dim))
    m1.set_normalization(states, actions)
    m2.set_normalization(states * 1000.0, actions * 1000.0)  # e.g. mrad instead of rad
    b, zw, s, a = inputs(cfg)
    with torch.inference_mode():
        mu1, ls1 = m1(b, zw, s, a)
        mu2, ls2 = m2(b, zw, s * 1000.0, a * 1000.0)
    torch.testing.assert_close(mu1, mu2, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ls1, ls2, atol=1e-5, rtol=1e-5)
    # the statistics travel in the state dict (buffers)
    sd = m1.state_dict()
    assert {"state_mean", "state_std", "action_mean", "action_std"} <= set(sd)
    np.testing.assert_allclose(sd["state_mean"].numpy(), states.mean(0), rtol=1e-5)


def test_bad_shapes_fail_clearly():
    cfg = DynamicsConfig.light(hidden=32, n_res=1)
    m = LatentDynamics(cfg)
    b, zw, s, a = inputs(cfg)
    with pytest.raises(ValueError, match="b_hist"):
        m(b[:, :3], zw, s, a)
    with pytest.raises(ValueError, match="states"):
        m(b, zw, s[:, :, :7], a)
    with pytest.raises(ValueError, match="actions"):
        m(b, zw, s, a[:, :2])


def test_gaussian_nll_and_innovation_eq3():
    g = torch.Generator().manual_seed(0)
    z, mu = torch.randn(2, 8, 3, 3, generator=g), torch.randn(2, 8, 3, 3, generator=g)
    log_sigma = 0.3 * torch.randn(2, 8, 3, 3, generator=g)
    nll = gaussian_nll(z, mu, log_sigma)
    ref = -torch.distributions.Normal(mu, log_sigma.exp()).log_prob(z)
    torch.testing.assert_close(nll, ref, atol=1e-5, rtol=1e-5)
    e = innovation(z, mu, log_sigma)
    assert e.shape == (2, 3, 3)
    torch.testing.assert_close(e, ref.mean(dim=1))
    # by hand: z = μ, σ = 1 → ½ log 2π in every patch
    zero = torch.zeros(1, 4, 2, 2)
    torch.testing.assert_close(
        innovation(zero, zero, zero), torch.full((1, 2, 2), 0.5 * math.log(2 * math.pi))
    )
    e_np = innovation(z.numpy(), mu.numpy(), log_sigma.numpy())
    assert isinstance(e_np, np.ndarray)
    np.testing.assert_allclose(e_np, e.numpy(), atol=1e-6)
