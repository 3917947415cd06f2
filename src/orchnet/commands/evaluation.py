"""Evaluation commands: eval (a checkpoint), eval-descriptors (any method's descriptors) and eval-scancontext."""

from __future__ import annotations

import json
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Optional

import typer

from orchnet.commands.gt_options import protocol_option, r_th_option, warmup_option, window_option


def _held_out_test(meta: dict, dataset: Path) -> tuple[Any, bool]:
    """(test anchors, whether the run trained on `dataset`): a run over several datasets keeps one split per
    dataset (meta "datasets" / "splits"); a single-dataset run keeps "dataset" / "split"."""
    import numpy as np

    target = str(Path(dataset).resolve())
    names = meta.get("datasets") or ([meta["dataset"]] if meta.get("dataset") else [])
    splits = meta.get("splits") or [meta.get("split", {})]
    for name, split in zip(names, splits):
        if name == target:
            return np.asarray((split or {}).get("test", []), dtype=np.int64), True
    return np.zeros(0, dtype=np.int64), False


def _gt(seq: Any, dataset: Path, preset: Optional[str], r_th, window, warmup, protocol: str = "orchnet"):
    """(gt, config, GtSettings) of a dataset under the ground-truth flags."""
    from orchnet.commands.gt_options import ground_truth

    return ground_truth(seq, dataset, preset, r_th, window, warmup, protocol=protocol)


def _ground_truth(
    seq: Any,
    dataset: Path,
    preset: Optional[str],
    r_th: Optional[float],
    window: Optional[int],
    warmup: Optional[int],
    overrides: Optional[dict[str, Any]] = None,
    protocol: str = "orchnet",
):
    """(gt, config, where the gt settings came from): the one resolution in commands/gt_options.py."""
    from orchnet.commands.gt_options import ground_truth

    gt, cfg, settings = ground_truth(seq, dataset, preset, r_th, window, warmup, overrides=overrides, protocol=protocol)
    return gt, cfg, settings.source


def gt_info(gt: Any) -> dict[str, Any]:
    """What a report says of the ground truth that scored it (protocol, radius, window, warm-up, notes)."""
    info: dict[str, Any] = {"protocol": gt.protocol, "r_th": gt.r_th, "window": gt.window, "warmup": gt.warmup}
    if gt.notes:
        info["notes"] = gt.notes
    return info


def _read_anchor_file(path: Path, gt: Any):
    """Anchor frames, one integer a line ('#' comments allowed), each checked against the ground truth."""
    import numpy as np

    from orchnet.errors import DataError

    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(f"{path}: anchor file not found") from None
    frames = []
    anchor_set = set(gt.anchors.tolist())
    for lineno, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            frame = int(text)
        except ValueError:
            raise DataError(f"{path}:{lineno}: expected one integer frame index, got {text!r}") from None
        if frame not in anchor_set:
            raise DataError(
                f"{path}:{lineno}: frame {frame} is not an anchor of the ground truth "
                f"(r_th={gt.r_th:g} m, window={gt.window}, {len(gt.anchors)} anchors)"
            )
        frames.append(frame)
    if not frames:
        raise DataError(f"{path}: no anchor frames listed (expected one integer a line)")
    return np.array(frames, dtype=np.int64)


def _load_descriptors(path: Path, n_frames: int, dataset: Path):
    import numpy as np

    from orchnet.errors import DataError

    if not path.is_file():
        raise DataError(f"{path}: descriptor file not found")
    with open(path, "rb") as fh:
        magic = fh.read(6)
    expected = f"expected a .npy array of shape ({n_frames}, K) written by numpy.save"
    if magic.startswith(b"PK"):
        raise DataError(f"{path}: a zip (.npz) archive: {expected}")
    if magic != b"\x93NUMPY":
        raise DataError(f"{path}: not a .npy file (no NUMPY header; a text or other file?): {expected}")
    try:
        desc = np.load(path, allow_pickle=False)
    except ValueError as exc:
        what = "holds Python objects (pickled)" if "pickle" in str(exc) else f"unreadable ({exc})"
        raise DataError(f"{path}: .npy file {what}: {expected}") from None
    if not isinstance(desc, np.ndarray):
        raise DataError(f"{path}: expected one .npy array of shape ({n_frames}, K), got an archive")
    if desc.ndim != 2 or desc.shape[0] != n_frames or desc.shape[1] < 1:
        raise DataError(
            f"{path}: expected descriptors of shape ({n_frames}, K) for the {n_frames} frames "
            f"of {dataset}, got {desc.shape}"
        )
    if not np.issubdtype(desc.dtype, np.floating):
        raise DataError(
            f"{path}: expected real floating-point descriptors (float32 or float64) of shape ({n_frames}, K), "
            f"got dtype {desc.dtype}"
        )
    bad = ~np.isfinite(desc).all(axis=1)
    if bad.any():
        raise DataError(f"{path}: row {int(np.argmax(bad))} has NaN or inf values")
    return desc


def _emit(result: Any, name: str, info: dict[str, Any], as_json: bool, out: Optional[Path]) -> None:
    from orchnet.evaluation.report import ANY_BACKBONE, rich_result_table, write_tables

    result.meta.update(info)
    payload = result.to_dict()
    if out is not None:
        from orchnet.utils.io import atomic_write_text

        paths = write_tables({name: {ANY_BACKBONE: result}}, out, title=f"{name} on {info['dataset']}")
        metrics = out / "metrics.json"
        atomic_write_text(metrics, json.dumps(result.to_dict(include_pr=True, include_ranks=True), indent=2) + "\n")
        payload["written"] = [str(p) for p in [*paths.values(), metrics]]
    if as_json:
        typer.echo(json.dumps(payload))
        return
    from orchnet.utils.progress import console

    gt = info["gt"]
    console().print(
        rich_result_table(
            result,
            title=f"{name} on {info['dataset']} (r_th={gt['r_th']:g} m, window={gt['window']}, "
            f"preset {info['preset']})",
        )
    )
    for p in payload.get("written", []):
        typer.echo(f"wrote {p}")


def register(app: typer.Typer) -> None:
    """Add the evaluation commands to the app."""

    @app.command("eval")
    def eval_cmd(
        checkpoint: Path = typer.Option(..., "--checkpoint", help="Checkpoint file or run folder."),
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder."),
        anchors: str = typer.Option(
            "auto",
            "--anchors",
            help="Queries: test (the run's held-out anchors) | all | auto (test on the training dataset).",
        ),
        preset: Optional[str] = typer.Option(
            None,
            "--preset",
            help="Preset whose gt section gives the defaults (default: the dataset's meta 'preset', else paper).",
        ),
        r_th: Optional[float] = r_th_option(),
        window: Optional[int] = window_option(),
        warmup: Optional[int] = warmup_option(),
        gt_protocol: str = protocol_option(),
        as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", min=1, help="Scans per forward pass."),
        device: str = typer.Option("cpu", "--device", help="Device: cpu | cuda | auto."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
    ) -> None:
        """Score a checkpoint with the growing-database retrieval protocol (recall with chance level).

        The ground truth is the dataset's (flags > --preset > its meta.yaml > paper), never the
        checkpoint's training config, so `describe` + `eval-descriptors` give the same numbers.
        """
        import numpy as np

        from orchnet.data import load_sequence
        from orchnet.errors import ConfigError
        from orchnet.evaluation.protocol import evaluate_model
        from orchnet.inference import load_model, read_checkpoint, resolve_device

        if anchors not in ("test", "all", "auto"):
            raise ConfigError(f"--anchors {anchors}: expected test, all or auto")
        state = read_checkpoint(checkpoint)
        model, cfg = load_model(state["path"], device=resolve_device(device))
        if batch_size is not None:
            cfg.train.eval_batch_size = batch_size
        meta = state.get("meta", {})
        test, same_data = _held_out_test(meta, dataset)
        if anchors == "test" and (not same_data or len(test) == 0):
            raise ConfigError(
                f"--anchors test: {state['path']} has no held-out test anchors for {dataset} "
                "(trained on another dataset or with --split none); use --anchors all"
            )
        seq = load_sequence(dataset)
        gt, _, settings = _gt(seq, dataset, preset, r_th, window, warmup, gt_protocol)
        query = test if anchors == "test" or (anchors == "auto" and same_data and len(test)) else None
        dropped = 0
        if query is not None:
            # the split was drawn under the training gt; only frames that are anchors here can be queried
            kept = query[np.isin(query, gt.anchors)]
            dropped = len(query) - len(kept)
            if len(kept) == 0:
                raise ConfigError(
                    f"--anchors {anchors}: none of the {len(query)} held-out test anchors of {state['path']} is an "
                    f"anchor of {dataset} with r_th={gt.r_th:g} m, window={gt.window}; use --anchors all"
                )
            query = kept
        res = evaluate_model(model, cfg, seq, anchors=query, progress=progress, gt=gt)
        which = "test anchors" if query is not None else "all anchors"
        res.meta.update(
            {
                "checkpoint": state["path"],
                "dataset": str(dataset),
                "queries": which,
                "preset": settings.source,
                "gt": gt_info(gt),
            }
        )
        if dropped:
            res.meta["test_anchors_not_anchors"] = dropped
        if as_json:
            typer.echo(json.dumps(res.to_dict(), indent=2))
        else:
            from orchnet.evaluation.report import rich_result_table
            from orchnet.utils.progress import console

            console().print(
                rich_result_table(
                    res,
                    title=f"{cfg.model.backbone} + {cfg.model.aggregator} on {dataset} ({which}; "
                    f"r_th={gt.r_th:g} m, window={gt.window}, preset {settings.source})",
                )
            )

    @app.command("eval-descriptors")
    def eval_descriptors(
        descriptors: Path = typer.Option(
            ..., "--descriptors", help="Descriptors: an (N, K) .npy array, row i = frame i."
        ),
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (any supported format)."),
        preset: Optional[str] = typer.Option(
            None,
            "--preset",
            help="Preset whose gt section gives the defaults (default: the dataset's meta 'preset', else paper).",
        ),
        r_th: Optional[float] = r_th_option(),
        window: Optional[int] = window_option(),
        warmup: Optional[int] = warmup_option(),
        gt_protocol: str = protocol_option(),
        anchors: Optional[Path] = typer.Option(
            None, "--anchors", help="Text file of anchor frames to query, one a line (e.g. a test split)."
        ),
        pr_queries: str = typer.Option("all", "--pr-queries", help="PR queries: all frames or anchors only."),
        name: Optional[str] = typer.Option(None, "--name", help="Method name in reports (default: file stem)."),
        format: str = typer.Option("auto", "--format", help="Dataset format (auto-detected by default)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
        out: Optional[Path] = typer.Option(None, "--out", help="Write Markdown, JSON and PNG reports here."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace the reports of an existing --out folder."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars (none with --json)."),
    ) -> None:
        """Score descriptors of any method with the paper's growing-database protocol."""
        from orchnet.data import load_sequence
        from orchnet.evaluation import evaluate_retrieval
        from orchnet.utils.io import check_output_folder, output_lock

        if out is not None:
            check_output_folder(out, overwrite=overwrite)
        with output_lock(out) if out is not None else nullcontext():
            if out is not None:
                check_output_folder(out, overwrite=overwrite)  # again, now that the folder is ours
            seq = load_sequence(dataset, format=format)
            gt, cfg, used = _ground_truth(seq, dataset, preset, r_th, window, warmup, protocol=gt_protocol)
            desc = _load_descriptors(descriptors, len(seq), dataset)
            subset = None if anchors is None else _read_anchor_file(anchors, gt)
            result = evaluate_retrieval(
                desc,
                gt,
                anchors=subset,
                pr_queries=pr_queries,
                top_n=tuple(cfg.eval.top_n),
                chunk_elems=cfg.eval.chunk_elems,
            )
            info = {
                "dataset": str(dataset),
                "descriptors": str(descriptors),
                "preset": used,
                "gt": gt_info(gt),
                "anchors_file": None if anchors is None else str(anchors),
            }
            _emit(result, name or descriptors.stem, info, as_json, out)

    @app.command("eval-scancontext")
    def eval_scancontext(
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (any supported format)."),
        preset: Optional[str] = typer.Option(
            None,
            "--preset",
            help="Preset for the gt and eval.scancontext defaults (default: dataset meta, else paper).",
        ),
        r_th: Optional[float] = r_th_option(),
        window: Optional[int] = window_option(),
        warmup: Optional[int] = warmup_option(),
        gt_protocol: str = protocol_option(),
        max_radius: Optional[float] = typer.Option(None, "--max-radius", help="Scan Context radius in metres."),
        candidates: Optional[int] = typer.Option(None, "--candidates", help="Ring-key candidates to match."),
        anchors: Optional[Path] = typer.Option(None, "--anchors", help="Text file of anchor frames to query."),
        pr_queries: str = typer.Option("all", "--pr-queries", help="PR queries: all frames or anchors only."),
        format: str = typer.Option("auto", "--format", help="Dataset format (auto-detected by default)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
        out: Optional[Path] = typer.Option(None, "--out", help="Write Markdown, JSON and PNG reports here."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars (none with --json)."),
    ) -> None:
        """Score the training-free Scan Context baseline with the same protocol."""
        from orchnet.data import load_sequence
        from orchnet.evaluation.scancontext import ScanContext, evaluate_scancontext

        seq = load_sequence(dataset, format=format)
        # the Scan Context flags go through the config schema, so a bad value is a one-line error
        gt, cfg, used = _ground_truth(
            seq,
            dataset,
            preset,
            r_th,
            window,
            warmup,
            overrides={"eval.scancontext.max_radius": max_radius, "eval.scancontext.candidates": candidates},
            protocol=gt_protocol,
        )
        sc = ScanContext.from_config(cfg.eval.scancontext)
        subset = None if anchors is None else _read_anchor_file(anchors, gt)
        result = evaluate_scancontext(
            seq,
            gt,
            sc=sc,
            anchors=subset,
            pr_queries=pr_queries,
            progress=progress and not as_json,
            chunk_elems=cfg.eval.chunk_elems,
        )
        info = {
            "dataset": str(dataset),
            "preset": used,
            "gt": gt_info(gt),
            "anchors_file": None if anchors is None else str(anchors),
        }
        _emit(result, "Scan Context", info, as_json, out)
