"""Widen a trained ProSIP checkpoint to a larger network that computes exactly the same function.

    python -m prosip.tools.widen_checkpoint models/default.pt -o runs/wide/init.pt \\
        --width 256 --lstm-hidden 128 --latent 1024          # the paper's widths
    prosip-train --config experiments/paper_widths.toml --init runs/wide/init.pt
    python -m prosip.tools.widen_checkpoint models/default.pt -o runs/tilt/init.pt \\
        --input-layout prosip63                               # three more inputs: the pelvis tilt

Training the paper's widths from scratch costs days of CPU; starting them from the shipped weights does
not (Net2Net, Chen et al. 2016, in its simplest form). Every unit the small network has keeps its weights
and reads nothing new: a new unit's outgoing weights into an old unit (and into the outputs) are zero,
so the old units, the latent the decoder reads and the pose are what they were. The new units start
from PyTorch's default initialisation of the larger network (seeded), so they are not silent: their
outgoing weights get gradients from the first step and training decides what they become. New latent
dimensions are read by the decoder through zero weights too, and so are new input values (`--input-layout`
prosip63: prosip60's values, then the pelvis tilt; prosip.features).

The output checkpoint holds the weights and the larger configuration, no optimiser state: it is a start
for `prosip-train --init`, not a run to resume.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from prosip.cli import add_version_argument
from prosip.errors import InputFileError, ProsipError, cli_entry
from prosip.features import PROSIP60_PREFIX
from prosip.outputs import check_output_file


def _positions(kind: str, old, new, features: int) -> list[int]:
    """Where the old network's indices of one tensor axis sit in the new one (see `axis_kinds`)."""
    if kind == "fixed":
        return list(range(features))
    if kind == "imu":  # the IMU features (a new layout appends values after the old ones)
        return list(range(old.input_features))
    if kind == "imu+pose":  # the posterior's input: the IMU features, then the true pose
        from prosip.models.network import POSE_FEATURES

        return list(range(old.input_features)) + [new.input_features + j for j in range(POSE_FEATURES)]
    if kind == "width":
        return list(range(old.width))
    if kind == "hidden":
        return list(range(old.lstm_hidden))
    if kind == "gates":  # PyTorch's LSTM rows: 4 gate blocks (i, f, g, o) of lstm_hidden each
        return [g * new.lstm_hidden + j for g in range(4) for j in range(old.lstm_hidden)]
    if kind == "bilstm":  # a BiLSTM output: [forward | backward], lstm_hidden each
        return [d * new.lstm_hidden + j for d in range(2) for j in range(old.lstm_hidden)]
    if kind == "stats":  # a Gaussian head's rows: [μ | log σ²], latent each
        return [d * new.latent + j for d in range(2) for j in range(old.latent)]
    if kind == "imu+latent":  # the decoder's input: the IMU features, then z
        return list(range(old.input_features)) + [new.input_features + j for j in range(old.latent)]
    raise ValueError(kind)


def axis_kinds(name: str, cfg) -> tuple[str, ...]:
    """What each axis of parameter `name` indexes: one of the kinds `_positions` knows."""
    module, _, leaf = name.rpartition(".")
    if ".lstm" in "." + module:
        layer = int(leaf.split("_l")[1].split("_")[0])
        if leaf.startswith("weight_ih"):
            return ("gates", "width" if layer == 0 else "bilstm")
        if leaf.startswith("weight_hh"):
            return ("gates", "hidden")
        return ("gates",)
    if module.endswith("head"):  # GaussianEncoder's F
        return ("stats", "bilstm") if leaf == "weight" else ("stats",)
    # The decoder's MLP adds its input to its first layer's output when the two have one size (a BiLSTM
    # output as wide as the MLP): its features are then laid out as the BiLSTM's.
    mlp = module.startswith("decoder.mlp")
    features = "bilstm" if mlp and 2 * cfg.lstm_hidden == cfg.width else "width"
    out_kind = "fixed" if module.endswith(".output") else features
    if module.endswith(".input"):
        if mlp:
            in_kind = "bilstm"
        elif module.startswith("decoder.") and cfg.arch == "prosip":
            in_kind = "imu+latent"
        elif module.startswith("posterior_encoder."):
            in_kind = "imu+pose"
        else:  # the prior's input, the regressor's decoder
            in_kind = "imu"
    else:
        in_kind = features
    return (out_kind, in_kind) if leaf == "weight" else (out_kind,)


def widen_checkpoint(path: Path, width: int | None = None, lstm_hidden: int | None = None, latent: int | None = None,
                     seed: int = 0, input_layout: str | None = None) -> dict:
    """The widened checkpoint as a dict (module docstring); one-line errors for what cannot be widened.
    A size or layout left as None stays the checkpoint's own."""
    import torch

    from prosip.models.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, read_checkpoint
    from prosip.models.network import ModelConfig, ProSIP

    state = read_checkpoint(path)
    old = ModelConfig.from_dict(dict(state["model_config"]))
    sizes = {"width": width, "lstm_hidden": lstm_hidden, "latent": latent}
    sizes = {field: getattr(old, field) if value is None else value for field, value in sizes.items()}
    for field, value in sizes.items():
        if value < getattr(old, field):
            raise InputFileError(path, f"its {field} is {getattr(old, field)}: widening cannot shrink it to {value}")
    layout = old.input_layout if input_layout is None else input_layout
    if layout != old.input_layout and not (old.input_layout == "prosip60" and layout in PROSIP60_PREFIX):
        raise InputFileError(path, f"its input layout is {old.input_layout}: widening can only append values to "
                                   f"prosip60 ({', '.join(PROSIP60_PREFIX[1:])}), not make it {layout}")
    new = ModelConfig.from_dict({**old.to_dict(), **sizes, "input_layout": layout})
    if (2 * old.lstm_hidden == old.width) != (2 * new.lstm_hidden == new.width):
        raise ProsipError("the decoder's MLP adds its input to its output only when 2 x lstm_hidden = width: "
                          f"widen both or neither ({path}: width {old.width}, lstm_hidden {old.lstm_hidden})")
    torch.manual_seed(seed)
    wide = ProSIP(new)
    fresh = wide.state_dict()
    widened = {}
    for name, small in state["model_state"].items():
        if name not in fresh:
            raise InputFileError(path, f"its tensor {name} is not part of a ProSIP network")
        target = fresh[name].clone()
        kinds = axis_kinds(name, old)
        if len(kinds) != small.dim():
            raise InputFileError(path, f"its tensor {name} has {small.dim()} axes, expected {len(kinds)}")
        index = [torch.tensor(_positions(k, old, new, n)) for k, n in zip(kinds, small.shape, strict=True)]
        if any(len(i) != n for i, n in zip(index, small.shape, strict=True)):
            raise InputFileError(path, f"its tensor {name} {tuple(small.shape)} does not match its configuration")
        if small.dim() == 2:
            # old units read nothing new: zero the new inputs of every old output row
            rows, cols = index
            new_cols = torch.ones(target.shape[1], dtype=torch.bool)
            new_cols[cols] = False
            target[rows[:, None], new_cols.nonzero().flatten()[None, :]] = 0.0
            target[rows[:, None], cols[None, :]] = small
        else:
            target[index[0]] = small
        widened[name] = target
    out = {k: v for k, v in state.items() if k not in ("optimizer_state", "model_state", "model_config")}
    out.update(format=CHECKPOINT_FORMAT, format_version=CHECKPOINT_VERSION, model_config=new.to_dict(),
               model_state=widened, widened_from=str(path))
    return out


@cli_entry("widen_checkpoint")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m prosip.tools.widen_checkpoint",
                                     description=__doc__.splitlines()[0])
    add_version_argument(parser)
    parser.add_argument("checkpoint", type=Path, help="a prosip-train checkpoint")
    parser.add_argument("-o", "--output", type=Path, required=True, help="the widened checkpoint to write")
    parser.add_argument("--width", type=int, help="feature width of every E and of the MLP (default: the checkpoint's)")
    parser.add_argument("--lstm-hidden", type=int, help="LSTM units per direction (default: the checkpoint's)")
    parser.add_argument("--latent", type=int, help="length of the latent z (default: the checkpoint's)")
    parser.add_argument("--input-layout", choices=PROSIP60_PREFIX,
                        help="input layout: prosip63 appends the pelvis tilt to prosip60 (default: the checkpoint's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the new units' initialisation")
    args = parser.parse_args(argv)
    if args.output.resolve() == args.checkpoint.resolve():
        raise ProsipError(f"{args.output}: would overwrite the checkpoint being widened")
    check_output_file(args.output, "a checkpoint")  # a folder or an unwritable path fails before the widening
    from prosip.models.checkpoint import save_state

    widened = widen_checkpoint(args.checkpoint, args.width, args.lstm_hidden, args.latent, args.seed,
                               args.input_layout)
    save_state(args.output, widened)
    cfg = widened["model_config"]
    print(f"{args.output}: width {cfg['width']}, lstm_hidden {cfg['lstm_hidden']}, latent {cfg['latent']}, "
          f"input layout {cfg['input_layout']}, from {args.checkpoint}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
