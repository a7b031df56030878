"""The ProSIP network: shapes, the Eq. 4-7 loss terms, the fixed-prior and regressor switches, sampling."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from prosip.models.network import (
    ModelConfig,
    ProSIP,
    builtin_bone_offsets,
    gaussian_kl,
    joint_position_error,
    joint_positions,
    reconstruction_error,
)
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
    # float32 Gram-Schmidt of the 6D outputs: orthonormal to some hundred ulps; one CPU gave 1.1e-5, so the
    # bound leaves room for other instruction sets
    assert torch.allclose(out @ out.transpose(-1, -2), eye, atol=1e-4)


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


def test_sensor_anchored_decoder_starts_from_the_sensors() -> None:
    """With a zero correction, the sensored bones are exactly their root-relative sensor orientations."""
    import numpy as np

    from prosip.models.network import ANCHORED_OUTPUTS, sensor_orientations
    from prosip.rotations import random_rotations
    from prosip.skeleton import REDUCED_JOINTS, SENSOR_JOINTS

    assert [REDUCED_JOINTS[k] for k in ANCHORED_OUTPUTS] == list(SENSOR_JOINTS[:5])
    torch.manual_seed(0)
    for layout in ("prosip60", "transpose72"):
        cfg = ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1, anchor_sensors=True,
                          input_layout=layout)
        model = ProSIP(cfg).eval()
        with torch.no_grad():
            model.decoder.mlp.output.weight.zero_()
            model.decoder.mlp.output.bias.zero_()
        rots = torch.from_numpy(random_rotations(2 * 7 * 5, np.random.default_rng(1))).float().reshape(2, 7, 5, 3, 3)
        x = torch.randn(2, 7, cfg.input_features)
        if layout == "prosip60":
            x = x.reshape(2, 7, 5, 12)
            x[..., :9] = rots.reshape(2, 7, 5, 9)
            x = x.reshape(2, 7, 60)
        else:
            x[..., 18:63] = rots.reshape(2, 7, 45)
        assert torch.allclose(sensor_orientations(x, layout), rots, atol=1e-6)
        with torch.no_grad():
            out = model(x)
        assert torch.allclose(out[..., list(ANCHORED_OUTPUTS), :, :], rots, atol=1e-5)


def test_inference_path_reconstruction_term() -> None:
    """lambda_prior_rec adds ||decode(X, mu_prior) - Y||² to the paper's objective (0 keeps the paper's)."""
    torch.manual_seed(0)
    cfg = ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1, lambda_prior_rec=0.5)
    model = ProSIP(cfg)
    x, y = torch.randn(2, 6, cfg.input_features), torch.randn(2, 6, 15, 3, 3)
    torch.manual_seed(1)
    terms = model.loss(x, y)
    expected = reconstruction_error(model.decode(x, model.prior_mean(x)), y)
    assert torch.allclose(terms["prior_rec"], expected, atol=1e-5)
    paper = terms["rec"] + cfg.lambda_kl * terms["kl"] + cfg.lambda_exp * terms["exp"]
    assert torch.allclose(terms["total"], paper + 0.5 * expected, atol=1e-4)
    assert "prior_rec" not in ProSIP(ModelConfig(width=16, lstm_hidden=8, latent=8)).loss(x, y)


def test_joint_positions_are_the_bodys_forward_kinematics() -> None:
    """The loss's forward kinematics on 15 root-relative rotations = the built-in body's FK of the same pose
    (unpredicted joints keep their parent's orientation), with the pelvis at the origin."""
    import numpy as np

    from prosip.features import pose_targets
    from prosip.motion.body import builtin_body
    from prosip.rotations import axis_angle_to_matrix
    from prosip.skeleton import REDUCED_JOINTS

    rng = np.random.default_rng(0)
    axis_angle = rng.normal(0.0, 0.5, (4, 24, 3))
    axis_angle[:, [j for j in range(24) if j not in REDUCED_JOINTS]] = 0.0
    local = axis_angle_to_matrix(axis_angle)
    _, expected = builtin_body().forward(local)
    rot = torch.as_tensor(np.asarray(pose_targets(local)), dtype=torch.float64).reshape(4, 15, 3, 3)
    got = joint_positions(rot, builtin_bone_offsets().double())
    assert got.shape == (4, 24, 3)
    assert torch.allclose(got, torch.as_tensor(expected), atol=1e-6)
    assert float(joint_position_error(rot, rot, builtin_bone_offsets().double())) == 0.0


def test_joint_position_term_joins_the_inference_path_loss() -> None:
    """lambda_joints adds the joints' squared position error of decode(X, mu_prior) (0: no such term); the
    body's offsets are not in the state dict, so older checkpoints load unchanged."""
    torch.manual_seed(0)
    cfg = ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1, lambda_joints=3.0)
    model = ProSIP(cfg)
    x, y = batch(cfg.input_features, b=2, t=6)
    torch.manual_seed(1)
    terms = model.loss(x, y)
    expected = joint_position_error(model.decode(x, model.prior_mean(x)), y, model.bone_offsets)
    assert torch.allclose(terms["joints"], expected, atol=1e-6)
    paper = terms["rec"] + cfg.lambda_kl * terms["kl"] + cfg.lambda_exp * terms["exp"]
    assert torch.allclose(terms["total"], paper + 3.0 * expected, atol=1e-4)
    assert "prior_rec" not in terms
    plain = ProSIP(ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1))
    assert "joints" not in plain.loss(x, y)
    assert "bone_offsets" not in model.state_dict()
    plain.load_state_dict(model.state_dict())
    regressor = ProSIP(ModelConfig(arch="regressor", width=16, lstm_hidden=8, encoder_blocks=1, lambda_joints=3.0))
    terms = regressor.loss(x, y)
    assert torch.allclose(terms["total"], terms["rec"] + 3.0 * terms["joints"], atol=1e-5)
    with pytest.raises(ValueError, match="lambda_joints"):
        ModelConfig(lambda_joints=-1.0)


def test_joint_velocity_term_weighs_the_change_of_the_joint_error_over_its_lag() -> None:
    """lambda_joint_velocity adds the root-relative joints' velocity error over joint_velocity_lag frames
    of decode(X, mu_prior); a constant position error costs nothing, a growing one does."""
    from prosip.models.network import joint_velocity_error
    from prosip.skeleton import FPS

    offsets = builtin_bone_offsets().double()
    torch.manual_seed(0)
    y = sixd_to_matrix(torch.randn(2, 12, 15, 6, dtype=torch.float64))
    tilt = sixd_to_matrix(torch.randn(1, 1, 15, 6, dtype=torch.float64) * 0.1 + torch.tensor([1.0, 0, 0, 0, 1, 0]))
    assert float(joint_velocity_error(tilt.expand(2, 12, 15, 3, 3) @ y[:, :1], y[:, :1].expand(2, 12, 15, 3, 3),
                                      offsets, lag=4)) < 1e-20  # the same wrong pose on every frame
    moved = torch.cat([y[:, :6], y[:, 6:] @ tilt.expand(2, 6, 15, 3, 3)], dim=1)  # wrong from frame 6 on
    error = joint_positions(moved, offsets) - joint_positions(y, offsets)
    for lag in (1, 4):
        expected = ((error[:, lag:] - error[:, :-lag]) * FPS / lag).pow(2).sum(dim=(-2, -1)).mean()
        assert torch.allclose(joint_velocity_error(moved, y, offsets, lag), expected, rtol=1e-6, atol=1e-9)
        assert float(expected) > 0
    cfg = ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1, lambda_joint_velocity=0.5,
                      joint_velocity_lag=2)
    model = ProSIP(cfg)
    x, y = batch(cfg.input_features, b=2, t=6)
    torch.manual_seed(1)
    terms = model.loss(x, y)
    expected = joint_velocity_error(model.decode(x, model.prior_mean(x)), y, model.bone_offsets, lag=2)
    assert torch.allclose(terms["joint_vel"], expected, atol=1e-6)
    paper = terms["rec"] + cfg.lambda_kl * terms["kl"] + cfg.lambda_exp * terms["exp"]
    assert torch.allclose(terms["total"], paper + 0.5 * expected, atol=1e-4)
    assert "joints" not in terms and "prior_rec" not in terms
    short = ProSIP(ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1, lambda_joint_velocity=0.5,
                               joint_velocity_lag=6))
    assert "joint_vel" not in short.loss(x, y)  # windows no longer than the lag: no pair to compare
    with pytest.raises(ValueError, match="joint_velocity_lag"):
        ModelConfig(joint_velocity_lag=0)
    with pytest.raises(ValueError, match="lambda_joint_velocity"):
        ModelConfig(lambda_joint_velocity=-1.0)


def test_dropout_acts_in_training_only() -> None:
    """With dropout the training forward pass is random and inference (eval) equals the same weights without
    it: the exported graph needs no change."""
    torch.manual_seed(0)
    model = ProSIP(ModelConfig(**TINY, dropout=0.3))
    plain = ProSIP(ModelConfig(**TINY))
    plain.load_state_dict(model.state_dict())
    x, _ = batch(model.cfg.input_features)
    model.train()
    assert not torch.allclose(model(x), model(x))
    model.eval()
    plain.eval()
    with torch.no_grad():
        assert torch.allclose(model(x), plain(x))
    with pytest.raises(ValueError, match="dropout"):
        ModelConfig(dropout=1.0)


def test_online_terms_train_what_the_daemon_runs() -> None:
    """The online poses are index 20 of each 26-frame sub-window, decoded from the prior mean; their error
    and the error of their frame-to-frame change join the total with their weights."""
    torch.manual_seed(0)
    cfg = ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1, lambda_online=0.5,
                      lambda_online_velocity=2.0)
    model = ProSIP(cfg)
    x, y = torch.randn(2, 29, cfg.input_features), torch.randn(2, 29, 15, 3, 3)
    online = model.online(x)
    assert online.shape == (2, 4, 15, 3, 3)
    for step in range(4):  # the same as running each online window on its own
        alone = model(x[1:, step : step + 26])[:, 20]
        assert torch.allclose(online[1, step], alone[0], atol=1e-5)
    torch.manual_seed(1)
    terms = model.loss(x, y)
    target = y[:, 20:24]
    assert torch.allclose(terms["online_rec"], reconstruction_error(online, target), atol=1e-5)
    assert torch.allclose(terms["online_vel"], reconstruction_error(online.diff(dim=1), target.diff(dim=1)),
                          atol=1e-5)
    paper = terms["rec"] + cfg.lambda_kl * terms["kl"] + cfg.lambda_exp * terms["exp"]
    assert torch.allclose(terms["total"], paper + 0.5 * terms["online_rec"] + 2.0 * terms["online_vel"], atol=1e-4)
    assert "online_rec" not in ProSIP(ModelConfig(width=16, lstm_hidden=8, latent=8)).loss(x, y)
    with pytest.raises(ValueError, match="at least 26 frames"):
        model.online(x[:, :20])
    with pytest.raises(ValueError, match="lambda_online_velocity"):
        ModelConfig(lambda_online_velocity=-1.0)


def test_anchor_smoothing_filters_the_sensor_noise_and_keeps_rotations() -> None:
    """A still bone seen through white orientation noise: the filtered anchor moves less from frame to frame,
    stays a rotation, and a noiseless constant reading passes unchanged (k = 0: the raw reading)."""
    from prosip.models.network import smooth_orientations, smoothing_weights
    from prosip.models.rotations import axis_angle_to_matrix

    assert torch.allclose(smoothing_weights(2), torch.tensor([1.0, 2.0, 3.0, 2.0, 1.0]) / 9.0)
    torch.manual_seed(0)
    base = axis_angle_to_matrix(torch.tensor([0.3, -0.5, 0.2]))
    noise = axis_angle_to_matrix(torch.randn(1, 60, 5, 3) * 0.01)  # ≈ 0.6° per axis, every frame anew
    noisy = base @ noise
    smooth = smooth_orientations(noisy, 2)
    assert smooth_orientations(noisy, 0) is noisy
    eye = torch.eye(3).expand_as(smooth)
    assert torch.allclose(smooth @ smooth.transpose(-1, -2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(smooth), torch.ones(1, 60, 5), atol=1e-5)

    def step(r: torch.Tensor) -> float:
        return float((r[:, 1:] - r[:, :-1]).norm(dim=(-1, -2)).mean())

    assert step(smooth) < 0.5 * step(noisy)
    still = base.expand(1, 10, 5, 3, 3)
    assert torch.allclose(smooth_orientations(still, 2), still, atol=1e-5)
    with pytest.raises(ValueError, match="anchor_smoothing"):
        ModelConfig(anchor_smoothing=6)
