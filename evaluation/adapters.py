"""Training checkpoints seen through the evaluator's WindowModel interface (needs torch).

Exported ONNX models need no adapter: `prosip.poser.OnnxPoser` is the interface. A checkpoint is
run with the same windowing (`prosip.evaluation.protocol.online_window_indices`) and the same
input normalisation, through the network's inference rule (the prior mean decoded).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prosip.contract import ModelContract
from prosip.evaluation.protocol import online_window_indices
from prosip.features import ACC_SCALE, normalize_imu, reduced_to_full_local
from prosip.skeleton import FPS, ROOT_SENSOR, WINDOW_FUTURE, WINDOW_PAST


class CheckpointWindowModel:
    """A prosip-train checkpoint, evaluated in torch with the contract an export of it would carry."""

    def __init__(self, path: str | Path, threads: int = 1, batch_windows: int = 256) -> None:
        import torch

        from prosip.models.checkpoint import model_from_state, read_checkpoint

        torch.set_num_threads(max(1, int(threads)))
        self.path = Path(path)
        state = read_checkpoint(self.path)
        self.model, self.cfg = model_from_state(state, self.path)
        self.contract = ModelContract(input_layout=self.cfg.input_layout, acc_scale=ACC_SCALE, fps=FPS,
                                      window_past=WINDOW_PAST, window_future=WINDOW_FUTURE,
                                      graph="checkpoint", model=self.cfg.to_dict(),
                                      training=dict(state.get("summary") or {}))
        self.batch_windows = batch_windows

    def features(self, ori: np.ndarray, acc: np.ndarray) -> np.ndarray:
        return normalize_imu(ori, acc, self.contract.input_layout, self.contract.acc_scale)

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        import torch

        feats = self.features(ori, acc)
        with torch.no_grad():
            if not online:
                return self.model(torch.from_numpy(feats)[None])[0].numpy()
            index = online_window_indices(len(feats), self.contract.window_past, self.contract.window_future)
            out = []
            for start in range(0, len(index), self.batch_windows):
                windows = torch.from_numpy(feats[index[start : start + self.batch_windows]])
                out.append(self.model(windows)[:, self.contract.window_past].numpy())
        return np.concatenate(out, axis=0)


def sample_prior_poses(path: str | Path, seq, frame: int, num_samples: int, threads: int = 1,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Poses at `frame` decoded from the prior mean and from `num_samples` draws z ~ p_φ(z|X).

    The whole sequence is the context (offline), as the latent is drawn per frame over it.
    Returns the mean pose (24, 3, 3) and the samples (S, 24, 3, 3), SMPL local rotations.
    """
    import torch

    from prosip.errors import ProsipError

    wrapped = CheckpointWindowModel(path, threads=threads)
    if not wrapped.model.has_latent:
        raise ProsipError(f"{path}: --prior-samples needs a ProSIP model with a latent (this one is a regressor)")
    x = torch.from_numpy(wrapped.features(seq.ori, seq.acc))[None]
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        mean = wrapped.model(x)[0, frame].numpy()
        samples = wrapped.model.sample(x, num_samples, generator=generator)[:, 0, frame].numpy()
    root = np.asarray(seq.ori[frame, ROOT_SENSOR], dtype=np.float64)
    return reduced_to_full_local(mean, root), reduced_to_full_local(samples, np.broadcast_to(root, (num_samples, 3, 3)))
