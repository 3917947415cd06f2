"""Model commands: export-onnx."""

from __future__ import annotations

from pathlib import Path

import typer

#: largest |torch - onnxruntime| descriptor difference accepted by `export-onnx --check`
PARITY_TOL = 1e-4


def load_model_checkpoint(path: Path):
    """(model in eval mode, Config) from a training checkpoint, via orchnet.train.checkpoint when present."""
    try:
        from orchnet.train.checkpoint import load_checkpoint
    except ImportError:
        load_checkpoint = _load_checkpoint_dict
    return load_checkpoint(path)


def _load_checkpoint_dict(path: Path):
    """Fallback reader of {"model_state", "config"} saved with torch.save, loaded with weights_only=True."""
    import pickle

    import torch
    from pydantic import ValidationError

    from orchnet.config import Config
    from orchnet.errors import CheckpointError
    from orchnet.models import build_model_from_config

    if not Path(path).is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(state, dict) or "model_state" not in state or "config" not in state:
        raise CheckpointError(f"{path}: expected a dict with 'model_state' and 'config'")
    try:
        cfg = Config.model_validate(state["config"])
    except ValidationError as err:
        raise CheckpointError(f"{path}: stored config is invalid ({err.errors()[0]['msg']})") from None
    model = build_model_from_config(cfg.model)
    try:
        model.load_state_dict(state["model_state"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit the stored model config ({str(exc).splitlines()[0][:160]})") from None
    return model.eval(), cfg


def register(app: typer.Typer) -> None:
    """Add the model commands to the app."""

    @app.command("export-onnx")
    def export_onnx_cmd(
        checkpoint: Path = typer.Argument(..., help="Training checkpoint (.pt) or run folder (best.pt, else last.pt)."),
        out: Path = typer.Argument(..., help="ONNX file to write."),
        check: bool = typer.Option(True, "--check/--no-check", help="Compare onnxruntime with torch on a random batch."),
    ) -> None:
        """Export a trained model to ONNX (input "input": (B, N, 3) points or (B, 3, S, S) BEV; output "descriptor": (B, K))."""
        from orchnet.errors import OrchnetError
        from orchnet.models.onnx import example_input, export_onnx, onnx_parity

        model, cfg = load_model_checkpoint(checkpoint)
        export_onnx(model, example_input(model, 1), out)
        shape = "(B, N, 3) points" if cfg.model.backbone == "pointnet" else f"(B, 3, {cfg.model.bev_size}, {cfg.model.bev_size}) BEV"
        typer.echo(f"wrote {out}: {cfg.model.backbone} + {cfg.model.aggregator}, input {shape} -> descriptor (B, {cfg.model.out_dim})")
        if check:
            diff = onnx_parity(model, out, example_input(model, 2))
            if diff >= PARITY_TOL:
                raise OrchnetError(f"{out}: onnxruntime output differs from torch by {diff:.2e} (tolerance {PARITY_TOL:g})")
            typer.echo(f"onnxruntime parity: max |diff| = {diff:.2e}")
