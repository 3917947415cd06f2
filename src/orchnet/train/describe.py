"""Global descriptors of every frame of a sequence, with the same preprocessing as training."""

from __future__ import annotations

import numpy as np
import torch

from orchnet.models.model import PlaceRecognitionNet
from orchnet.settings.model import ModelConfig
from orchnet.train.data import InputCache, frame_rng, sample_scan, to_input


def compute_descriptors(
    model: torch.nn.Module,
    seq,
    model_cfg: ModelConfig,
    batch_size: int = 16,
    progress: bool = True,
    cache: InputCache | None = None,
    device: str | torch.device | None = None,
    description: str = "descriptors",
) -> np.ndarray:
    """(N, K) float32 descriptors of all N frames of `seq` (model in eval mode, no augmentation).

    Frame i is down-sampled with the generator `frame_rng(i)`, so the result does not depend on the
    batch size or on whether the inputs come from a training cache (`cache`) or from the raw scans.
    """
    from orchnet.errors import DataError
    from orchnet.train.checkpoint import unwrap
    from orchnet.utils.progress import make_progress

    net = unwrap(model)
    if device is None:
        try:
            device = next(net.parameters()).device
        except StopIteration:
            device = torch.device("cpu")
    was_training = net.training
    net.eval()
    infer = net
    if torch.device(device).type == "cpu" and isinstance(net, PlaceRecognitionNet):
        # batch-norm folded, point-major matmuls: same descriptors (tested to 1e-5), ~2x faster on CPU
        infer = net.fuse()
    n = len(seq)
    out: np.ndarray | None = None
    starts = range(0, n, batch_size)
    progress_bar = make_progress(transient=True) if progress else None
    try:
        if progress_bar is not None:
            progress_bar.start()
            task = progress_bar.add_task(description, total=n, info="")
        with torch.inference_mode():
            for s in starts:
                idx = range(s, min(n, s + batch_size))
                if cache is not None:
                    xs = [cache.input(i) for i in idx]
                else:
                    xs = []
                    for i in idx:
                        try:
                            xs.append(to_input(sample_scan(seq.scan(i), model_cfg, frame_rng(i)), model_cfg))
                        except DataError as exc:
                            raise DataError(f"{seq.root}/{seq.scan_names[i]} (frame {i}): {exc}") from None
                x = torch.from_numpy(np.stack(xs)).to(device)
                d = infer(x).float().cpu().numpy()
                if out is None:
                    out = np.empty((n, d.shape[1]), dtype=np.float32)
                out[s:s + len(d)] = d
                if progress_bar is not None:
                    progress_bar.advance(task, len(d))
    finally:
        if progress_bar is not None:
            progress_bar.stop()
        net.train(was_training)
    if out is None:
        raise DataError(f"{seq.root}: the sequence has no frames")
    return out
