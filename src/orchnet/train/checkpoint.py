"""Checkpoints: written atomically, read with torch.load(weights_only=True) only.

A checkpoint holds nothing but tensors and plain Python values (dicts, lists, numbers, strings), so
the restricted unpickler can read it and a crafted file can never run code on load.
"""

from __future__ import annotations

import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orchnet.errors import CheckpointError
from orchnet.utils.io import atomic_path

FORMAT = "orchnet-checkpoint"
VERSION = 1


def rng_state() -> dict[str, Any]:
    """The global numpy, torch and Python RNG states as tensors and plain lists."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
        "python": {"version": int(version), "internal": [int(v) for v in internal], "gauss_next": gauss_next},
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what rng_state() returned."""
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss_next"]))


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare module inside a DistributedDataParallel wrapper (or the model itself)."""
    return getattr(model, "module", model)


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    config: Any,
    optimizer: torch.optim.Optimizer | None = None,
    step: int = 0,
    epoch: int = 0,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write model, optimiser, RNG states, step/epoch and the resolved Config to `path` atomically."""
    path = Path(path)
    state = {
        "format": FORMAT,
        "version": VERSION,
        "model_state": {k: v.detach().cpu() for k, v in unwrap(model).state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "rng": rng_state(),
        "step": int(step),
        "epoch": int(epoch),
        "config": config.model_dump(mode="json") if hasattr(config, "model_dump") else dict(config),
        "meta": dict(meta or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, loaded with weights_only=True; CheckpointError if missing, corrupt or unsafe."""
    path = Path(path)
    if path.is_dir():
        for name in ("best.pt", "last.pt"):
            if (path / name).is_file():
                path = path / name
                break
        else:
            raise CheckpointError(f"{path}: no best.pt or last.pt in this run folder")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: refused to load: the file holds objects other than tensors and plain values ({first[:160]})"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {str(exc)[:160]})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an orchnet checkpoint (missing format marker '{FORMAT}')")
    for key in ("model_state", "config", "step", "epoch"):
        if key not in state:
            raise CheckpointError(f"{path}: checkpoint lacks '{key}'")
    state["path"] = str(path)
    return state


def config_of(state: dict[str, Any]):
    """The Config stored in a checkpoint dict (validated)."""
    from pydantic import ValidationError

    from orchnet.config import Config

    try:
        return Config.model_validate(state["config"])
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise CheckpointError(f"{state.get('path', 'checkpoint')}: stored config key '{where}': {first['msg']}") from None


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu"):
    """(model in eval mode, Config) from a checkpoint file or a run folder (best.pt, else last.pt)."""
    from orchnet.models import build_model_from_config

    state = read_checkpoint(path)
    cfg = config_of(state)
    model = build_model_from_config(cfg.model)
    try:
        model.load_state_dict(state["model_state"])
    except RuntimeError as exc:
        raise CheckpointError(
            f"{state['path']}: weights do not fit the stored model config ({str(exc).splitlines()[0][:160]})"
        ) from None
    return model.to(device).eval(), cfg
