"""Average the weights of several checkpoints of one run (stochastic weight averaging after the fact).

    python -m prosip.tools.average_checkpoints runs/default_stage7/step{1750,2000,2250}.pt -o runs/avg.pt
    prosip-export runs/avg.pt -o avg.onnx

Every floating-point tensor of the model is the mean of the inputs' (in float64, stored back in its own
dtype); the configuration, summary and trainer state are the last input's, without its optimiser state
(averaged weights are a model to evaluate or export, not a run to resume). The checkpoints must be of
one network: the same configuration fields that fix its shape, the same tensors.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from prosip.cli import add_version_argument
from prosip.errors import InputFileError, ProsipError, cli_entry


def average_checkpoints(paths: list[Path]) -> dict:
    """The averaged checkpoint as a dict (see the module's docstring); one-line errors for foreign inputs."""
    from prosip.models.checkpoint import read_checkpoint
    from prosip.models.train import SHAPE_FIELDS

    states = [read_checkpoint(p) for p in paths]
    base = states[-1]
    shape = {k: base["model_config"].get(k) for k in SHAPE_FIELDS}
    for path, state in zip(paths, states, strict=True):
        theirs = {k: state["model_config"].get(k) for k in SHAPE_FIELDS}
        if theirs != shape:
            differ = ", ".join(k for k in SHAPE_FIELDS if theirs[k] != shape[k])
            raise InputFileError(path, f"not the network of {paths[-1]} ({differ} differ)")
        if set(state["model_state"]) != set(base["model_state"]):
            raise InputFileError(path, f"its tensors are not those of {paths[-1]}")
    averaged = {}
    for name, tensor in base["model_state"].items():
        if tensor.is_floating_point():
            mean = sum(s["model_state"][name].double() for s in states) / len(states)
            averaged[name] = mean.to(tensor.dtype)
        else:
            averaged[name] = tensor
    out = {k: v for k, v in base.items() if k != "optimizer_state"}
    out["model_state"] = averaged
    out["averaged_from"] = [str(p) for p in paths]
    return out


@cli_entry("average_checkpoints")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m prosip.tools.average_checkpoints",
                                     description=__doc__.splitlines()[0])
    add_version_argument(parser)
    parser.add_argument("checkpoints", nargs="+", type=Path, help="prosip-train checkpoints of one network")
    parser.add_argument("-o", "--output", type=Path, required=True, help="the averaged checkpoint to write")
    args = parser.parse_args(argv)
    if len(args.checkpoints) < 2:
        raise ProsipError("give at least two checkpoints to average")
    if args.output.resolve() in {p.resolve() for p in args.checkpoints}:
        raise ProsipError(f"{args.output}: would overwrite one of the checkpoints being averaged")
    from prosip.models.checkpoint import save_state

    save_state(args.output, average_checkpoints(args.checkpoints))
    print(f"average_checkpoints: {len(args.checkpoints)} checkpoints -> {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
