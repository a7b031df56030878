"""The ProSIP network: shapes, the Eq. 4-7 loss terms, the fixed-prior and regressor switches, sampling."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from prosip.models.network import ModelConfig, ProSIP, gaussian_kl, reconstruction_error
from prosip.models.rotations import sixd_to_matrix

TINY = {"width": 16, "lstm_hidden": 8, "latent": 6, "encoder_blocks": 1}


def batch(features: int = 60, b: int = 3, t: int = 12) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(b, t, features, generator=g)
    y = sixd_to_matrix(torch.randn(b, t, 15, 6, generator=g))
    return x, y


def test_kl_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(1)
    mu_q, mu_p = torch.randn(4, 7, 32, generator=g), torch.randn(4, 7, 32, generator=g)
    lv_q, lv_p = 2 * torch.randn(4, 7, 32, generator=g), 2 * torch.randn(4, 7, 32, generator=g)
    expected = kl_divergence(Normal(mu_q, torch.exp(0.5 * lv_q)), Normal(mu_p, torch.exp(0.5 * lv_p))).sum(-1)
    assert torch.allclose(gaussian_kl(mu_q, lv_q, mu_p, lv_p), expected, rtol=1e-5, atol=1e-5)


def test_learned_prior_loss_is_eq_7() -> None:
    torch.manual_seed(0)
    model = ProSIP(ModelConfig(**TINY, lambda_kl=0.5, lambda_exp=2.0))
    x, y = batch()
    terms = model.loss(x, y)
    assert set(terms) == {"total", "rec", "kl", "exp"}
    assert torch.allclose(terms["total"], terms["rec"] + 0.5 * terms["kl"] + 2.0 * terms["exp"], rtol=1e-4, atol=1e-4)
    # L_exp is the reconstruction decoded from the posterior mean; the KL is per frame, averaged over time
    mu_q, lv_q = model.posterior(x, y)
    mu_p, lv_p = model.prior(x)
    assert torch.allclose(terms["exp"], reconstruction_error(model.decode(x, mu_q), y), rtol=1e-4, atol=1e-4)
    assert torch.allclose(terms["kl"], gaussian_kl(mu_q, lv_q, mu_p, lv_p).mean(), rtol=1e-4, atol=1e-4)
    # the reparameterised sample differs from the mean, so rec != exp, and the gradient reaches every module
    assert not torch.allclose(terms["rec"], terms["exp"], rtol=1e-4, atol=1e-4)
    terms["total"].backward()
    for name in ("prior_encoder", "posterior_encoder", "decoder"):
        grads = [p.grad for p in getattr(model, name).parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads), name


def test_inference_decodes_the_prior_mean_and_outputs_rotations() -> None:
    torch.manual_seed(0)
    model = ProSIP(ModelConfig(**TINY)).eval()
    x, _ = batch(t=26)
    out = model(x)
    assert out.shape == (3, 26, 15, 3, 3)
    assert torch.allclose(out, model.decode(x, model.prior(x)[0]), rtol=1e-4, atol=1e-4)
    eye = torch.eye(3).expand_as(out)
    assert torch.allclose(out @ out.transpose(-1, -2), eye, atol=1e-5)


def test_sampling_from_the_prior() -> None:
    torch.manual_seed(0)
    model = ProSIP(ModelConfig(**TINY)).eval()
    x, _ = batch(t=10)
    a = model.sample(x, 4, generator=torch.Generator().manual_seed(3))
    b = model.sample(x, 4, generator=torch.Generator().manual_seed(3))
    assert a.shape == (4, 3, 10, 15, 3, 3)
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)  # same seed, same draws
    assert (a[0] - a[1]).abs().max() > 1e-4  # different z, different poses


def test_fixed_prior_ablation() -> None:
    torch.manual_seed(0)
    model = ProSIP(ModelConfig(**TINY, prior="fixed"))
    assert model.prior_encoder is None
    x, y = batch()
    terms = model.loss(x, y)
    mu_q, lv_q = model.posterior(x, y)
    standard = kl_divergence(Normal(mu_q, torch.exp(0.5 * lv_q)), Normal(0.0, 1.0)).sum(-1).mean()
    assert torch.allclose(terms["kl"], standard, rtol=1e-5, atol=1e-5)
    model.eval()
    assert torch.allclose(model(x), model.decode(x, torch.zeros(*x.shape[:-1], TINY["latent"])), rtol=1e-4, atol=1e-4)


def test_regressor_baseline() -> None:
    torch.manual_seed(0)
    model = ProSIP(ModelConfig(**TINY, arch="regressor"))
    assert model.prior_encoder is None and model.posterior_encoder is None
    x, y = batch()
    terms = model.loss(x, y)
    assert set(terms) == {"total", "rec"}
    assert torch.allclose(terms["total"], reconstruction_error(model(x), y), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="no latent"):
        model.sample(x, 2)


def test_transpose72_layout_and_bad_config() -> None:
    model = ProSIP(ModelConfig(**TINY, input_layout="transpose72"))
    x, y = batch(features=72)
    assert model(x).shape == (3, 12, 15, 3, 3)
    for bad in ({"arch": "gan"}, {"prior": "flow"}, {"input_layout": "x"}, {"latent": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ModelConfig(**bad)


def test_paper_sizes() -> None:
    model = ProSIP(ModelConfig())
    assert model.prior_encoder.head.out_features == 2048  # F outputs μ and σ, 1024 each
    assert model.prior_encoder.body.lstm.hidden_size * 2 == 256
    assert model.decoder.body.embed.input.in_features == 60 + 1024
    assert model.posterior_encoder.body.embed.input.in_features == 60 + 135
