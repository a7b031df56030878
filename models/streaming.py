"""The streaming graphs' schedule in torch, for training what the daemon runs.

A windowed network restarts every LSTM direction at its window's edge. The streaming graphs
(`prosip.models.stream_graph`, the translation network's `build_translation_stream_graph`) keep each
forward direction's state over the whole stream and run the backward directions over the 6 frames t … t+5
of each output frame t only. These helpers run one direction of one layer of a bidirectional `nn.LSTM`
over whole sequences or over every 6-frame window of them, sharing the module's parameters (so gradients
reach them), which is all the two schedules are made of.
"""

from __future__ import annotations

import weakref

import torch
from torch import nn

from prosip.skeleton import WINDOW_FUTURE

SPAN = WINDOW_FUTURE + 1  # frames t … t+5 of an output frame t

_MODULES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _shared(lstm: nn.LSTM, layer: int, reverse: bool, kind: str) -> nn.Module:
    """A one-direction nn.LSTM ("lstm") or nn.LSTMCell ("cell") whose parameters are `lstm`'s own."""
    cached = _MODULES.setdefault(lstm, {})
    key = (layer, reverse, kind)
    if key not in cached:
        in_size = lstm.input_size if layer == 0 else 2 * lstm.hidden_size
        with torch.random.fork_rng(devices=[]):  # its own initial weights are replaced at once
            module = nn.LSTM(in_size, lstm.hidden_size, batch_first=True) if kind == "lstm" \
                else nn.LSTMCell(in_size, lstm.hidden_size)
        suffix = f"_l{layer}" + ("_reverse" if reverse else "")
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            setattr(module, f"{name}_l0" if kind == "lstm" else name, getattr(lstm, name + suffix))
        cached[key] = module
    return cached[key]


def windows(seq: torch.Tensor) -> torch.Tensor:
    """[B, L, C] -> [B·(L-5), 6, C]: the frames t … t+5 of every output frame t, a row's windows together."""
    batch, length, channels = seq.shape
    return seq.unfold(1, SPAN, 1).permute(0, 1, 3, 2).reshape(batch * (length - SPAN + 1), SPAN, channels)


def forward(lstm: nn.LSTM, layer: int, seq: torch.Tensor,
            state: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """The forward direction over [N, T, C] from zeros or `state` ([N, H] each): its outputs [N, T, H]."""
    module = _shared(lstm, layer, False, "lstm")
    if state is None:
        return module(seq)[0]
    return module(seq, (state[0][None].contiguous(), state[1][None].contiguous()))[0]


def forward_states(lstm: nn.LSTM, layer: int, seq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The forward direction over [B, T, C] from zeros, step by step: (h, c) after every step, [B, T, H] each
    (a stream continues from the kept state of any frame, so each one's cell state is needed)."""
    cell = _shared(lstm, layer, False, "cell")
    h = c = seq.new_zeros(seq.shape[0], lstm.hidden_size)
    hs, cs = [], []
    for step in seq.unbind(1):
        h, c = cell(step, (h, c))
        hs.append(h)
        cs.append(c)
    return torch.stack(hs, 1), torch.stack(cs, 1)


def backward(lstm: nn.LSTM, layer: int, seq: torch.Tensor) -> torch.Tensor:
    """The backward direction over each row of [N, T, C] from zeros: its outputs at every position [N, T, H]."""
    module = _shared(lstm, layer, True, "lstm")
    return torch.flip(module(torch.flip(seq, [1]))[0], [1])
