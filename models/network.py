"""The ProSIP network (Methodology / Model Implementation of ../shared/paper/ProSIP.md) in one file.

    prior      p_φ(z|X)   : E_φ(X)      -> BiLSTM M_φ -> F_φ -> (μ_φ, log σ²_φ)     (1024 + 1024)
    posterior  q_ψ(z|X,Y) : E_ψ([X, Y]) -> BiLSTM M_ψ -> F_ψ -> (μ_ψ, log σ²_ψ)     (training only)
    decoder    p_θ(Y|X,z) : E_θ([X, z]) -> BiLSTM M_θ -> residual MLP F_θ -> 15 × 6D -> 15 × 3×3

X is the normalised IMU window from prosip.features.normalize_imu (60 or 72 features per frame); Y
the 15 reduced joints' root-relative global rotations (prosip.features.pose_targets), 15 × 9.

Choices where the paper is silent or ambiguous (all configurable in ModelConfig):
  * "a bidirectional LSTM ... with an output dimension of 256": hidden size 128 per direction, so the
    concatenated forward/backward output is 256 (`lstm_hidden`).
  * E (encoders) = a linear layer to 256 followed by `encoder_blocks` residual blocks h + ReLU(W h).
  * F_θ, "a three-layer fully connected layer with residual connections": two residual 256 -> 256
    layers and a linear output layer (`mlp_layers` = 3 counts all three).
  * The decoder outputs 6D per joint (first two columns, Zhou et al. 2019) and Gram-Schmidt turns it
    into a rotation matrix, so every output is a proper rotation (TransPose does the same).
  * Reconstruction norm ‖·‖ of Eq. 4 and 6: squared L2 over the 15 × 9 matrix entries of a frame,
    averaged over frames and batch (the 1/T of Eq. 4). KL: summed over the 1024 latent dimensions of
    a frame, averaged over frames and batch (the 1/T Σ_t of Eq. 4).
  * ``prior = "fixed"``: p(z) = N(0, I) (the paper's ablation); the prior encoder does not exist and
    inference decodes z = 0.
  * ``arch = "regressor"``: the plain baseline X -> E -> BiLSTM -> MLP -> pose, same widths and depths,
    no latent variable and only the reconstruction loss.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import nn
from torch.nn import functional

from prosip.features import DEFAULT_LAYOUT, LAYOUTS, PROSIP60_PREFIX, num_features
from prosip.models import streaming
from prosip.models.rotations import matrix_to_sixd, sixd_to_matrix
from prosip.rotations import triangular_weights
from prosip.skeleton import FPS, PARENTS, REDUCED_JOINTS, ROOT_SENSOR, SENSOR_JOINTS, WINDOW_LENGTH, WINDOW_PAST

NUM_OUTPUT_JOINTS = len(REDUCED_JOINTS)  # 15
POSE_FEATURES = NUM_OUTPUT_JOINTS * 9  # Y ∈ R^{15×9}


@dataclass
class ModelConfig:
    arch: str = "prosip"  # "prosip" | "regressor"
    prior: str = "learned"  # "learned" | "fixed" (N(0, I) ablation)
    input_layout: str = DEFAULT_LAYOUT  # "prosip60" | "prosip63" | "transpose72"
    width: int = 256  # feature size of every E, of the BiLSTM output and of the MLP
    lstm_hidden: int = 128  # per direction; bidirectional output = 2 * lstm_hidden
    lstm_layers: int = 2
    latent: int = 1024  # length of μ and of σ
    encoder_blocks: int = 2  # residual blocks after the input layer of each E
    mlp_layers: int = 3  # layers of F_θ, the last one linear to 15 × 6
    lambda_kl: float = 1e-3
    lambda_exp: float = 1.0
    #: Sensored bones (forearms, lower legs, head) are output as their measured root-relative
    #: orientation times a predicted correction instead of from scratch (docs/RESULTS.md, "Sensor anchoring").
    anchor_sensors: bool = False
    #: Half-width k of the centred, triangular time filter (weights k+1-|d|, d = -k…k) the sensored bones'
    #: anchor orientations pass through before the correction (0: the raw reading of the frame). The
    #: sensors' frame-to-frame noise otherwise reaches the output as it is (docs/RESULTS.md, "Jitter").
    #: The online window holds 5 future frames, so k <= 5.
    anchor_smoothing: int = 0
    #: Weight of a reconstruction term through the inference path, decode(X, μ_φ(X)) vs Y (0: the paper's
    #: objective). The paper trains the decoder only on posterior samples and aligns the prior by KL;
    #: the added term trains exactly what inference runs (Sohn et al. 2015's hybrid CVAE/GSNN objective).
    lambda_prior_rec: float = 0.0
    #: Weights of two terms on what the daemon actually runs: every 26-frame sub-window of a training window
    #: decoded from its prior mean and read at index 20 only (the online protocol), giving consecutive online
    #: poses. `lambda_online` weighs their reconstruction error, `lambda_online_velocity` the error of their
    #: frame-to-frame change against the true one (the stream's jitter: docs/RESULTS.md, "Online training").
    lambda_online: float = 0.0
    lambda_online_velocity: float = 0.0
    #: Weight of a joint-position term on the inference path: the 24 joints' root-relative positions by
    #: forward kinematics of the predicted and the true rotations on the built-in body (the body the
    #: synthetic IMUs are made on), squared metres summed over joints. The rotation loss weighs a thigh's
    #: error like a collar's; where the feet end up is what the translation stage steps on
    #: (docs/RESULTS.md, "v5").
    lambda_joints: float = 0.0
    #: Weight of the joints' velocity term on the inference path: the change of the same root-relative joint
    #: positions over `joint_velocity_lag` frames against the true change, in m/s, squared and summed over
    #: joints. A stride is a foot's root-relative motion during its stance: the translation stage's root
    #: covers the distance the predicted feet sweep back. The lag (1/6 s by default) looks past the
    #: frame-to-frame noise, most of which is the mocap's own and cannot be predicted. Measured, not used by a
    #: shipped model: it shortened the strides (docs/RESULTS.md, "After v6: what did not help").
    lambda_joint_velocity: float = 0.0
    joint_velocity_lag: int = 10
    #: Dropout rate while training (0: none), between the BiLSTM layers and on the BiLSTM's output features
    #: of every encoder and of the decoder; inference (eval mode, the exported graph) is unchanged by it. The
    #: network fits the training people far better than the validation people (docs/RESULTS.md).
    dropout: float = 0.0
    #: Weight of a term on what the streaming deploy graph runs (`stream_online`: the forward states kept over
    #: the whole training window, the backward passes over the 6 frames of each output): the reconstruction
    #: error of its poses (after a burn-in, or from the stream's start: `stream_start`), plus `lambda_joints`
    #: times their joint-position error. The windowed terms train a function the daemon does not run
    #: (docs/RESULTS.md, "Not kept: training on the streaming schedule"). Needs windows of at least 27 frames
    #: (7 from the stream's start).
    lambda_stream: float = 0.0
    #: How many of a batch's windows the streaming term runs on (0: all), evenly spread over the batch: a batch
    #: holds each source's windows in one block (models/data.py, MixedBatches), so its first windows would all
    #: be the first source's. Each frame of a window is in six of the schedule's backward passes, so the term
    #: costs about six windowed passes per window it covers.
    stream_windows: int = 0
    #: Where the streaming term's streams begin: "burn_in" starts each from zero states at the window's first
    #: frame and scores the poses after `WINDOW_PAST` frames; "first_frame" starts each as the daemon starts a
    #: stream (`WINDOW_PAST` copies of the window's first frame before it) and scores every pose of the window,
    #: so the start-up the daemon shows first, a still calibration pose held from the first frame, is trained too.
    stream_start: str = "burn_in"

    def __post_init__(self) -> None:
        if self.arch not in ("prosip", "regressor"):
            raise ValueError(f"model field arch={self.arch!r} must be 'prosip' or 'regressor'")
        if self.prior not in ("learned", "fixed"):
            raise ValueError(f"model field prior={self.prior!r} must be 'learned' or 'fixed'")
        if self.input_layout not in LAYOUTS:
            raise ValueError(f"model field input_layout={self.input_layout!r} must be one of {', '.join(LAYOUTS)}")
        for name in ("lambda_online", "lambda_online_velocity", "lambda_prior_rec", "lambda_kl", "lambda_joints",
                     "lambda_joint_velocity", "lambda_stream"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"model field {name}={getattr(self, name)!r} must be >= 0")
        for name in ("width", "lstm_hidden", "lstm_layers", "latent", "mlp_layers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"model field {name}={getattr(self, name)!r} must be a positive integer")
        if self.encoder_blocks < 0:
            raise ValueError(f"model field encoder_blocks={self.encoder_blocks!r} must be >= 0")
        if not 0 <= int(self.anchor_smoothing) <= 5:
            raise ValueError(f"model field anchor_smoothing={self.anchor_smoothing!r} must be 0 … 5 "
                             "(the window's future)")
        if self.stream_start not in ("burn_in", "first_frame"):
            raise ValueError(f"model field stream_start={self.stream_start!r} must be 'burn_in' or 'first_frame'")
        if int(self.stream_windows) < 0:
            raise ValueError(f"model field stream_windows={self.stream_windows!r} must be >= 0")
        if int(self.joint_velocity_lag) < 1:
            raise ValueError(f"model field joint_velocity_lag={self.joint_velocity_lag!r} must be a positive integer")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"model field dropout={self.dropout!r} must be in [0, 1)")
        streamable = self.arch == "prosip" and self.prior == "learned" and self.lstm_layers == 2
        if float(self.lambda_stream) > 0 and not streamable:
            raise ValueError("model field lambda_stream > 0 needs arch 'prosip' with a learned prior and lstm_layers 2 "
                             "(the streaming graph's network)")
        if self.mlp_layers < 2:
            raise ValueError(f"model field mlp_layers={self.mlp_layers!r} must be >= 2")

    @property
    def input_features(self) -> int:
        return num_features(self.input_layout)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown model field(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return cls(**data)


class ResidualStack(nn.Module):
    """Linear(in -> width) + ReLU, then residual layers h + ReLU(W h), then an optional linear output."""

    def __init__(self, in_features: int, width: int, residual_layers: int, out_features: int | None = None):
        super().__init__()
        self.input = nn.Linear(in_features, width)
        self.residual = nn.ModuleList(nn.Linear(width, width) for _ in range(residual_layers))
        self.output = nn.Linear(width, out_features) if out_features is not None else None
        self.input_is_residual = in_features == width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = functional.relu(self.input(x))
        if self.input_is_residual:
            h = h + x
        for layer in self.residual:
            h = h + functional.relu(layer(h))
        return self.output(h) if self.output is not None else h


class SequenceEncoder(nn.Module):
    """E -> 2-layer BiLSTM: per-frame features -> temporal features of size 2 * lstm_hidden."""

    def __init__(self, in_features: int, cfg: ModelConfig):
        super().__init__()
        self.embed = ResidualStack(in_features, cfg.width, cfg.encoder_blocks)
        self.lstm = nn.LSTM(cfg.width, cfg.lstm_hidden, num_layers=cfg.lstm_layers, bidirectional=True,
                            batch_first=True, dropout=cfg.dropout if cfg.lstm_layers > 1 else 0.0)
        self.dropout = float(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.lstm(self.embed(x))[0]
        return functional.dropout(out, self.dropout, self.training) if self.dropout else out


class GaussianEncoder(nn.Module):
    """E -> BiLSTM -> F: the prior p_φ and the posterior q_ψ (same structure, different inputs)."""

    def __init__(self, in_features: int, cfg: ModelConfig):
        super().__init__()
        self.body = SequenceEncoder(in_features, cfg)
        self.head = nn.Linear(2 * cfg.lstm_hidden, 2 * cfg.latent)  # F: [μ | log σ²]
        self.latent = cfg.latent

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        stats = self.head(self.body(x))
        return stats[..., : self.latent], stats[..., self.latent :]

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Only the μ half of F (what inference needs)."""
        weight, bias = self.head.weight[: self.latent], self.head.bias[: self.latent]
        return functional.linear(self.body(x), weight, bias)


#: Where each sensored bone sits among the 15 outputs, in sensor-slot order 0..4.
ANCHORED_OUTPUTS: tuple[int, ...] = tuple(REDUCED_JOINTS.index(SENSOR_JOINTS[i]) for i in range(ROOT_SENSOR))
_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def sensor_orientations(x: torch.Tensor, layout: str) -> torch.Tensor:
    """The five root-relative sensor orientations R̃_i (…, 5, 3, 3) inside a normalised input (…, F)."""
    if layout in PROSIP60_PREFIX:
        return x[..., :60].reshape(*x.shape[:-1], 5, 12)[..., :9].reshape(*x.shape[:-1], 5, 3, 3)
    return x[..., 18 : 18 + 45].reshape(*x.shape[:-1], 5, 3, 3)  # transpose72: 18 accelerations first


def smoothing_weights(k: int) -> torch.Tensor:
    """The triangular time filter of `anchor_smoothing` = k: (2k + 1,) weights summing to 1."""
    return torch.from_numpy(triangular_weights(k)).float()


def smooth_orientations(rot: torch.Tensor, k: int) -> torch.Tensor:
    """Rotations (B, T, S, 3, 3) filtered along T (edges: the first/last frame repeated), back onto SO(3)."""
    if k == 0:
        return rot
    padded = torch.cat([rot[:, :1].expand(-1, k, -1, -1, -1), rot, rot[:, -1:].expand(-1, k, -1, -1, -1)], dim=1)
    w = smoothing_weights(k).to(rot)
    frames = rot.shape[1]
    mean = sum(w[j] * padded[:, j : j + frames] for j in range(2 * k + 1))
    return sixd_to_matrix(matrix_to_sixd(mean))


class PoseDecoder(nn.Module):
    """E_θ -> BiLSTM M_θ -> residual MLP F_θ -> 15 rotation matrices.

    With ``anchor_sensors`` the five sensored bones come out as R̃_i · ΔR_i: the network predicts only
    the correction ΔR_i (6D around the identity) to what their sensors already say, so a network that
    has learned nothing yet copies the sensors instead of doing worse than them.
    """

    def __init__(self, in_features: int, cfg: ModelConfig):
        super().__init__()
        self.body = SequenceEncoder(in_features, cfg)
        self.mlp = ResidualStack(2 * cfg.lstm_hidden, cfg.width, cfg.mlp_layers - 2, NUM_OUTPUT_JOINTS * 6)
        self.anchor = cfg.anchor_sensors
        self.anchor_smoothing = int(cfg.anchor_smoothing)
        self.layout = cfg.input_layout
        if self.anchor:
            bias = torch.zeros(NUM_OUTPUT_JOINTS, 6)
            bias[list(ANCHORED_OUTPUTS)] = torch.tensor(_IDENTITY_6D)
            self.register_buffer("anchor_bias", bias, persistent=False)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)

    def head(self, features: torch.Tensor, x: torch.Tensor | None = None, index: int | None = None) -> torch.Tensor:
        """Temporal features (…, 2H) -> rotations (…, 15, 3, 3); `x` (the input) for sensor anchoring.

        `index`: the features are those of window frame `index` of `x` alone (the per-frame deploy graph).
        """
        d6 = self.mlp(features)
        d6 = d6.reshape(*d6.shape[:-1], NUM_OUTPUT_JOINTS, 6)
        if not self.anchor:
            return sixd_to_matrix(d6)
        if x is None:
            raise ValueError("a sensor-anchored decoder needs the IMU input")
        rot = sixd_to_matrix(d6 + self.anchor_bias)
        sensors = sensor_orientations(x, self.layout)
        if self.anchor_smoothing:
            sensors = smooth_orientations(sensors, self.anchor_smoothing)
        if index is not None:
            sensors = sensors[:, index : index + 1]
        anchored = sensors @ rot[..., list(ANCHORED_OUTPUTS), :, :]
        parts = list(rot.unbind(-3))
        for slot, out in enumerate(ANCHORED_OUTPUTS):
            parts[out] = anchored[..., slot, :, :]
        return torch.stack(parts, dim=-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x), x)


def gaussian_kl(mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor) -> torch.Tensor:
    """Closed-form KL(N(μ_q, σ_q²) ‖ N(μ_p, σ_p²)) of diagonal Gaussians, summed over the last axis."""
    var_ratio = torch.exp(logvar_q - logvar_p)
    mean_term = (mu_q - mu_p).pow(2) * torch.exp(-logvar_p)
    return 0.5 * (var_ratio + mean_term - 1.0 - (logvar_q - logvar_p)).sum(dim=-1)


def reconstruction_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Squared L2 over the 15 × 9 rotation-matrix entries per frame, averaged over frames and batch."""
    return (pred - target).pow(2).flatten(-3).sum(dim=-1).mean()


def builtin_bone_offsets() -> torch.Tensor:
    """(24, 3) bone offsets of the built-in body, metres: joint j sits at its parent + R_parent · offset_j."""
    from prosip.motion.body import builtin_body

    body = builtin_body()
    rest = torch.as_tensor(body.rest_joints, dtype=torch.float32)
    return rest - rest[[max(p, 0) for p in PARENTS]]


def joint_positions(rot: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """15 root-relative rotations (..., 15, 3, 3) -> the 24 joints' root-relative positions (..., 24, 3).

    Joints the network does not predict keep their parent's orientation (identity local rotation), as
    the deploy graph and `prosip.features` fill them.
    """
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device).expand(*rot.shape[:-3], 3, 3)
    glob: list[torch.Tensor] = [eye]
    pos: list[torch.Tensor] = [rot.new_zeros(*rot.shape[:-3], 3)]
    index = {joint: i for i, joint in enumerate(REDUCED_JOINTS)}
    for j in range(1, len(PARENTS)):
        parent = PARENTS[j]
        glob.append(rot[..., index[j], :, :] if j in index else glob[parent])
        pos.append(pos[parent] + glob[parent] @ offsets[j].to(rot.dtype))
    return torch.stack(pos, dim=-2)


def joint_position_error(pred: torch.Tensor, target: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Squared distance (m²) summed over the 24 joints per frame, averaged over frames and batch."""
    return (joint_positions(pred, offsets) - joint_positions(target, offsets)).pow(2).sum(dim=(-2, -1)).mean()


def joint_velocity_error(pred: torch.Tensor, target: torch.Tensor, offsets: torch.Tensor, lag: int = 1) -> torch.Tensor:
    """Squared velocity error ((m/s)²) of the 24 root-relative joints over `lag` frames, summed over joints,
    averaged over frame pairs and batch; rotations (B, T, 15, 3, 3) at FPS, T > lag."""
    error = joint_positions(pred, offsets) - joint_positions(target, offsets)
    velocity = (error[:, lag:] - error[:, :-lag]) * (FPS / lag)
    return velocity.pow(2).sum(dim=(-2, -1)).mean()


def online_windows(x: torch.Tensor) -> torch.Tensor:
    """(B, T, F) -> (B · (T - 25), 26, F): every online window inside x, consecutive ones of a row together."""
    if x.shape[1] < WINDOW_LENGTH:
        raise ValueError(f"online terms need training windows of at least {WINDOW_LENGTH} frames, got {x.shape[1]}")
    windows = x.unfold(1, WINDOW_LENGTH, 1)  # (B, T - 25, F, 26)
    return windows.permute(0, 1, 3, 2).reshape(-1, WINDOW_LENGTH, x.shape[-1])


class ProSIP(nn.Module):
    """ProSIP (arch="prosip") or the plain BiLSTM regressor baseline (arch="regressor").

    Shapes: x (B, T, F) normalised IMU input; y (B, T, 15, 3, 3) targets; outputs (B, T, 15, 3, 3).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        feats = cfg.input_features
        # not in the state dict: a fixed property of the body, and checkpoints from before it load as they are
        self.register_buffer("bone_offsets", builtin_bone_offsets(), persistent=False)
        if cfg.arch == "regressor":
            self.prior_encoder = None
            self.posterior_encoder = None
            self.decoder = PoseDecoder(feats, cfg)
            return
        self.prior_encoder = GaussianEncoder(feats, cfg) if cfg.prior == "learned" else None
        self.posterior_encoder = GaussianEncoder(feats + POSE_FEATURES, cfg)
        self.decoder = PoseDecoder(feats + cfg.latent, cfg)

    @property
    def has_latent(self) -> bool:
        return self.cfg.arch == "prosip"

    # --- the three modules ----------------------------------------------------------------------
    def prior(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(μ_φ, log σ²_φ) per frame; N(0, I) for the fixed-prior ablation."""
        if self.prior_encoder is None:
            zeros = x.new_zeros(*x.shape[:-1], self.cfg.latent)
            return zeros, zeros
        return self.prior_encoder(x)

    def prior_mean(self, x: torch.Tensor) -> torch.Tensor:
        if self.prior_encoder is None:
            return x.new_zeros(*x.shape[:-1], self.cfg.latent)
        return self.prior_encoder.mean(x)

    def posterior(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        assert self.posterior_encoder is not None, "the regressor has no posterior"
        return self.posterior_encoder(torch.cat([x, y.flatten(-3)], dim=-1))

    def decoder_input(self, x: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        return x if z is None else torch.cat([x, z], dim=-1)

    def decode(self, x: torch.Tensor, z: torch.Tensor | None) -> torch.Tensor:
        return self.decoder(self.decoder_input(x, z))

    # --- inference ------------------------------------------------------------------------------
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Inference: decode the prior mean (the paper's test-time rule)."""
        return self.decode(x, self.prior_mean(x) if self.has_latent else None)

    @torch.no_grad()
    def sample(self, x: torch.Tensor, num_samples: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Poses decoded from z ~ p_φ(z|X) (paper Fig. 7): (num_samples, B, T, 15, 3, 3)."""
        if not self.has_latent:
            raise ValueError("the regressor architecture has no latent variable to sample")
        mu, logvar = self.prior(x)
        std = torch.exp(0.5 * logvar)
        out = []
        for _ in range(num_samples):
            eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
            out.append(self.decode(x, mu + std * eps))
        return torch.stack(out)

    def online(self, x: torch.Tensor) -> torch.Tensor:
        """The poses the online protocol outputs for frames 20 … T-6 of x (B, T, F): (B, T - 25, 15, 3, 3)."""
        steps = x.shape[1] - WINDOW_LENGTH + 1
        poses = self(online_windows(x))[:, WINDOW_PAST]
        return poses.reshape(x.shape[0], steps, *poses.shape[1:])

    def stream_online(self, x: torch.Tensor) -> torch.Tensor:
        """The poses the streaming deploy graph (models/stream_graph.py) outputs for frames 0 … L-6 of x (B, L, F),
        started from zero states: (B, L - 5, 15, 3, 3).

        Every forward direction runs over the whole sequence (its state is kept in the graph), every backward
        direction over the 6 frames t … t+5 of each output frame t; prior layer 2 and decoder layer 1 also run
        forward over t+1 … t+5 from the kept state at t, on that window's inputs (prosip.models.streaming).
        """
        if self.prior_encoder is None or self.cfg.lstm_layers != 2:
            raise ValueError("the streaming schedule needs a ProSIP model with a learned prior and 2-layer LSTMs")
        batch, outputs = x.shape[0], x.shape[1] - streaming.SPAN + 1
        count, hidden = batch * outputs, self.cfg.lstm_hidden
        rate = float(self.cfg.dropout) if self.training else 0.0

        def drop(h: torch.Tensor) -> torch.Tensor:  # where the BiLSTMs drop out in training
            return functional.dropout(h, rate, True) if rate else h

        def run_ahead(lstm: nn.LSTM, layer: int, inputs: torch.Tensor) -> torch.Tensor:
            """Kept forward states over each window's first frame, then its 5 frames ahead from there: [N, 6, H]."""
            h, c = streaming.forward_states(lstm, layer, inputs[:, 0].reshape(batch, outputs, -1))
            h, c = h.reshape(count, hidden), c.reshape(count, hidden)
            return torch.cat([h[:, None], streaming.forward(lstm, layer, inputs[:, 1:], (h, c))], dim=1)

        prior = self.prior_encoder
        lstm = prior.body.lstm
        e = prior.body.embed(x)
        e_windows = streaming.windows(e)
        in2 = drop(torch.cat([streaming.windows(streaming.forward(lstm, 0, e)), streaming.backward(lstm, 0, e_windows)],
                             dim=-1))
        prior_out = drop(torch.cat([run_ahead(lstm, 1, in2), streaming.backward(lstm, 1, in2)], dim=-1))
        mu = functional.linear(prior_out, prior.head.weight[: self.cfg.latent], prior.head.bias[: self.cfg.latent])
        decoder = self.decoder.body
        lstm = decoder.lstm
        ed = decoder.embed(torch.cat([streaming.windows(x), mu], dim=-1))
        in2 = drop(torch.cat([run_ahead(lstm, 0, ed), streaming.backward(lstm, 0, ed)], dim=-1))
        kept = streaming.forward(lstm, 1, in2[:, 0].reshape(batch, outputs, -1))
        ahead = streaming.backward(lstm, 1, in2)[:, 0].reshape(batch, outputs, -1)
        features = drop(torch.cat([kept, ahead], dim=-1))
        # the head anchors on the whole sequence's sensors, filtered over t-k … t+k as the graph's ring holds them
        padded = torch.cat([features, features.new_zeros(batch, streaming.SPAN - 1, features.shape[-1])], dim=1)
        return self.decoder.head(padded, x)[:, :outputs]

    def online_terms(self, x: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """Reconstruction and velocity error of the online poses (empty when both weights are 0)."""
        if self.cfg.lambda_online <= 0 and self.cfg.lambda_online_velocity <= 0:
            return {}
        pred = self.online(x)
        target = y[:, WINDOW_PAST : WINDOW_PAST + pred.shape[1]]
        terms = {"online_rec": reconstruction_error(pred, target)}
        if pred.shape[1] > 1:
            terms["online_vel"] = reconstruction_error(pred.diff(dim=1), target.diff(dim=1))
        return terms

    def stream_terms(self, x: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """Reconstruction and joint-position error of the streaming schedule's poses (after the burn-in, or from the
        stream's start: `stream_start`; empty when `lambda_stream` is 0)."""
        if self.cfg.lambda_stream <= 0:
            return {}
        burn_in = WINDOW_PAST if self.cfg.stream_start == "burn_in" else 0
        if x.shape[1] < burn_in + streaming.SPAN + 1:
            raise ValueError(f"lambda_stream needs training windows of at least {burn_in + streaming.SPAN + 1} "
                             f"frames (a burn-in of {burn_in}), got {x.shape[1]}")
        count = min(int(self.cfg.stream_windows) or x.shape[0], x.shape[0])
        chosen = torch.arange(count, device=x.device) * x.shape[0] // count  # spread over the batch's source blocks
        x, y = x[chosen], y[chosen]
        if burn_in:
            pred = self.stream_online(x)[:, burn_in:]
        else:  # the daemon's fill: the first frame's WINDOW_PAST copies go in before it
            pred = self.stream_online(torch.cat([x[:, :1].expand(-1, WINDOW_PAST, -1), x], dim=1))[:, WINDOW_PAST:]
        target = y[:, burn_in : burn_in + pred.shape[1]]
        terms = {"stream_rec": reconstruction_error(pred, target)}
        if self.cfg.lambda_joints > 0:
            terms["stream_joints"] = joint_position_error(pred, target, self.bone_offsets)
        return terms

    def _with_window_terms(self, x: torch.Tensor, y: torch.Tensor, total: torch.Tensor,
                           terms: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """`total` and `terms` with the streaming-schedule and online terms of the window added (each when weighted)."""
        stream = self.stream_terms(x, y)
        if stream:
            total = total + self.cfg.lambda_stream * (stream["stream_rec"]
                                                      + self.cfg.lambda_joints * stream.get("stream_joints", 0.0))
            terms = {**terms, **stream}
        online = self.online_terms(x, y)
        if online:
            total = total + self.cfg.lambda_online * online["online_rec"]
            if "online_vel" in online:
                total = total + self.cfg.lambda_online_velocity * online["online_vel"]
        return {"total": total, **terms, **online}

    # --- training objective (Eq. 4-7) -------------------------------------------------------------
    def loss(self, x: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        """Loss terms; "total" = rec + λ_KL · kl + λ_exp · exp (+ λ_prior · prior_rec, + λ_joints · joints,
        + λ_joint_velocity · joint_vel, + the online terms).

        Noise: torch's global RNG.
        """
        if not self.has_latent:
            pred = self.decode(x, None)
            terms = {"rec": reconstruction_error(pred, y)}
            total = terms["rec"]
            total = self._joint_terms(pred, y, total, terms)
            return self._with_window_terms(x, y, total, terms)
        mu_q, logvar_q = self.posterior(x, y)
        mu_p, logvar_p = self.prior(x)
        z = mu_q + torch.exp(0.5 * logvar_q) * torch.randn_like(mu_q)  # reparameterisation trick
        rec = reconstruction_error(self.decode(x, z), y)
        kl = gaussian_kl(mu_q, logvar_q, mu_p, logvar_p).mean()
        exp = reconstruction_error(self.decode(x, mu_q), y)
        total = rec + self.cfg.lambda_kl * kl + self.cfg.lambda_exp * exp
        terms = {"rec": rec, "kl": kl, "exp": exp}
        if self.cfg.lambda_prior_rec > 0 or self.cfg.lambda_joints > 0 or self.cfg.lambda_joint_velocity > 0:
            inferred = self.decode(x, mu_p)
            if self.cfg.lambda_prior_rec > 0:
                terms["prior_rec"] = reconstruction_error(inferred, y)
                total = total + self.cfg.lambda_prior_rec * terms["prior_rec"]
            total = self._joint_terms(inferred, y, total, terms)
        return self._with_window_terms(x, y, total, terms)

    def _joint_terms(self, pred: torch.Tensor, y: torch.Tensor, total: torch.Tensor,
                     terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """The joint-position and joint-velocity terms of the inference path's poses (added to `terms`)."""
        if self.cfg.lambda_joints > 0:
            terms["joints"] = joint_position_error(pred, y, self.bone_offsets)
            total = total + self.cfg.lambda_joints * terms["joints"]
        lag = int(self.cfg.joint_velocity_lag)
        if self.cfg.lambda_joint_velocity > 0 and pred.shape[1] > lag:
            terms["joint_vel"] = joint_velocity_error(pred, y, self.bone_offsets, lag)
            total = total + self.cfg.lambda_joint_velocity * terms["joint_vel"]
        return total
