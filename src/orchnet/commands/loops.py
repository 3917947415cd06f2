"""Loop-closure commands: describe (descriptors of a dataset) and detect (stream a dataset through the detector)."""

from __future__ import annotations

import json
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Optional

import typer

from orchnet.commands.gt_options import r_th_option, warmup_option, window_option
from orchnet.commands.options import progress_option

_CKPT_HELP = "Checkpoint file or run folder (default: the small model shipped with orchnet)."

#: CSV columns of `orchnet detect --out`: the relative pose is the top 3 rows of the 4x4 T_match_query.
CSV_HEADER = ["query", "match", "distance", "fitness"] + [f"t{r}{c}" for r in range(3) for c in range(4)]


def loops_csv(cands: list[Any]) -> str:
    """CSV text of accepted loops (header + one line each; fitness and pose 'nan' when not verified)."""
    lines = [",".join(CSV_HEADER)]
    for c in cands:
        pose = ["nan"] * 12 if c.relative_pose is None else [f"{v:.6f}" for v in c.relative_pose[:3].ravel()]
        fit = "nan" if c.fitness is None else f"{c.fitness:.4f}"
        lines.append(",".join([str(c.query), str(c.match), f"{c.distance:.6f}", fit, *pose]))
    return "\n".join(lines) + "\n"


#: what `orchnet detect --odometry` gives the detector's add(pose=...): the dataset's poses, its wheel
#: odometry (wheel_odometry.txt) or nothing (the odometry-based aliasing rules off)
ODOMETRY_CHOICES = ("dataset", "wheel", "none")


def planar_poses(track: Any) -> Any:
    """(N, 4, 4) float64 poses of (N, 3) planar x, y (metres), yaw (radians); z = 0, no roll or pitch."""
    import numpy as np

    track = np.asarray(track, dtype=np.float64).reshape(-1, 3)
    c, s = np.cos(track[:, 2]), np.sin(track[:, 2])
    poses = np.tile(np.eye(4), (len(track), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, 0, 3], poses[:, 1, 3] = track[:, 0], track[:, 1]
    return poses


def detect_poses(seq: Any, choice: str, wheel_file: Optional[Path] = None) -> Any:
    """(N, 4, 4) float64 poses `orchnet detect --odometry choice` gives the detector for seq's N frames, or None.

    "dataset": seq.poses (a non-finite one is later passed as no pose); "wheel": the wheel odometry
    (wheel_file, default the dataset's wheel_odometry.txt, one 'x y yaw' line per sweep of
    timestamps.txt) at each frame's sweep, as planar poses in the odometry frame (z = 0); "none": None.
    A missing wheel file or one with a line count other than the sweeps' is a DataError naming it.
    """
    from orchnet.errors import ConfigError

    if choice not in ODOMETRY_CHOICES:
        raise ConfigError(f"--odometry {choice}: expected one of {', '.join(ODOMETRY_CHOICES)}")
    if choice == "none":
        return None
    if choice == "dataset":
        return seq.poses
    from orchnet.data.wheel import WHEEL_FILE, read_wheel_odometry
    from orchnet.localize.odometry import all_sweeps

    # a simulated dataset's place frames (place_frames.txt) are a subset of its sweeps: row k of the
    # wheel file is sweep k, so each frame takes the row of its own sweep
    full, sweep_of = all_sweeps(seq)
    track = read_wheel_odometry(Path(full.root) / WHEEL_FILE if wheel_file is None else wheel_file, len(full))
    return planar_poses(track[sweep_of])


def loop_metrics(accepted: list[Any], seq: Any, settings: Any) -> dict[str, Any] | None:
    """Precision and loop recall of accepted loops against the dataset's ground truth (None without finite poses).

    `settings` is the resolved GtSettings (orchnet.evaluation.gt_settings).
    """
    import numpy as np

    from orchnet.evaluation.gt_settings import ground_truth

    if not np.isfinite(seq.positions).all():
        return None
    gt = ground_truth(seq, settings)
    return {
        **score_loops(accepted, gt),
        "r_th": settings.r_th,
        "window": settings.window,
        "warmup": settings.warmup,
    }


def map_ground_truth(map_poses: Any, query_poses: Any, r_th: float, row_spacing: float) -> Any:
    """LoopGroundTruth of queries against a map from another run (both poses in one world frame).

    A map frame is a positive of query j when it lies closer than r_th metres and less than half a
    row spacing across the query's heading (its sensor y axis): the same lane, not the look-alike
    one next to it (the two runs' row labels need not be known). Anchors are the queries with at
    least one positive; positives are map frame indices.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    from orchnet.groundtruth import LoopGroundTruth, check_positions

    mp = check_positions(np.asarray(map_poses)[:, :3, 3], "map positions")
    qposes = np.asarray(query_poses, dtype=np.float64)
    qp = check_positions(qposes[:, :3, 3], "query positions")
    radius = float(np.nextafter(r_th, 0.0))
    anchors, positives = [], []
    tree = cKDTree(mp) if len(mp) else None
    for j in range(len(qp)):
        if tree is None:
            break
        near = np.sort(np.asarray(tree.query_ball_point(qp[j], radius), dtype=np.int64))
        if len(near):
            across = np.abs((mp[near] - qp[j]) @ qposes[j, :3, 1])
            near = near[across < row_spacing / 2]
        if len(near):
            anchors.append(j)
            positives.append(near)
    rows = np.zeros(len(qp), dtype=np.int64)
    return LoopGroundTruth(np.asarray(anchors, dtype=np.int64), positives, qp, rows, float(r_th), 0, 0)


def score_loops(accepted: list[Any], gt: Any) -> dict[str, Any]:
    """Precision (true accepted / accepted) and loop recall (anchors with a true accepted loop / anchors)."""
    true_anchors = {c.query for c in accepted if c.match in set(gt.positives_of(c.query).tolist())}
    tp = sum(1 for c in accepted if c.match in set(gt.positives_of(c.query).tolist()))
    n = len(accepted)
    return {
        "accepted": n,
        "true_positives": tp,
        "anchors": len(gt.anchors),
        "anchors_with_true_loop": len(true_anchors),
        "precision": tp / n if n else None,
        "recall": len(true_anchors) / len(gt.anchors) if len(gt) else None,
    }


#: a loop whose registered relative pose is off the poses' by more than this is pose-wrong (orchnet slam's rule)
POSE_WRONG_M, POSE_WRONG_DEG = 1.0, 5.0


def pose_scores(accepted: list[Any], match_poses: Any, query_poses: Any) -> dict[str, Any]:
    """How far accepted loops' registered relative poses lie from those the two runs' poses imply.

    The ground truth's place rule (same lane, within r_th) counts a loop registered a few trees along
    the row as true; a pose graph does not. `pose_wrong`: loops off by more than POSE_WRONG_M metres or
    POSE_WRONG_DEG degrees (the dataset's poses carry their own error: a simulated run's GNSS noise is
    centimetres, with float episodes of ~0.3 m). `precision_pose`: loops that are a true place and
    pose-right, over the accepted ones. Loops without a relative pose (no verification) or without
    finite poses are left out (`pose_checked`).
    """
    import numpy as np

    from orchnet.slam.metrics import relative_pose_error

    errs = []
    for c in accepted:
        if c.relative_pose is None:
            continue
        pm, pq = np.asarray(match_poses[c.match]), np.asarray(query_poses[c.query])
        if not (np.isfinite(pm).all() and np.isfinite(pq).all()):
            continue
        errs.append((c, *relative_pose_error(c.relative_pose, pm, pq)))
    wrong = [c for c, t, r in errs if t > POSE_WRONG_M or r > POSE_WRONG_DEG]
    return {
        "pose_checked": len(errs),
        "pose_wrong": len(wrong),
        "pose_error_median_m": round(float(np.median([t for _, t, _ in errs])), 3) if errs else None,
        "pose_error_max_m": round(float(max(t for _, t, _ in errs)), 3) if errs else None,
        "_pose_wrong_ids": {(c.query, c.match) for c in wrong},
    }


def _with_pose_scores(metrics: dict[str, Any], accepted: list[Any], match_poses: Any, query_poses: Any, gt: Any):
    """metrics plus pose_scores and precision_pose (true place and pose-right / accepted)."""
    ps = pose_scores(accepted, match_poses, query_poses)
    bad = ps.pop("_pose_wrong_ids")
    good = sum(
        1 for c in accepted if c.match in set(gt.positives_of(c.query).tolist()) and (c.query, c.match) not in bad
    )
    n = len(accepted)
    precision_pose = good / n if n and ps["pose_checked"] == n else None
    return {**metrics, **ps, "precision_pose": precision_pose}


def register(app: typer.Typer) -> None:
    """Add the loop-closure commands to the app."""

    @app.command("describe")
    def describe_cmd(
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (any supported format)."),
        out: Path = typer.Option(..., "--out", help="Output .npy file: (N, K) float32, row i = frame i."),
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help=_CKPT_HELP),
        batch_size: int = typer.Option(16, "--batch-size", help="Scans per forward pass (does not change results)."),
        format: str = typer.Option("auto", "--format", help="Dataset format (auto-detected by default)."),
        device: str = typer.Option("cpu", "--device", help="Device of the model: cpu, cuda, cuda:N or auto."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
        progress: bool = progress_option(),
    ) -> None:
        """Write the descriptors `orchnet eval` uses (score them with `orchnet eval-descriptors`)."""
        import numpy as np

        from orchnet.data import load_sequence
        from orchnet.inference import describe, load_model
        from orchnet.loops.detector import _resolve_checkpoint
        from orchnet.utils.io import check_output_file, guarded_output_file

        check_output_file(out, overwrite=overwrite)  # before the work, and again under the lock
        model, cfg = load_model(_resolve_checkpoint(checkpoint), device=device)
        seq = load_sequence(dataset, format=format)
        desc = describe(model, seq, cfg.model, batch_size=batch_size, progress=progress, device=device)
        with guarded_output_file(out, overwrite=overwrite) as tmp, open(tmp, "wb") as f:
            np.save(f, desc)
        typer.echo(f"wrote {out} ({desc.shape[0]} x {desc.shape[1]} float32)")

    @app.command("detect")
    def detect_cmd(
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (any supported format)."),
        out: Path = typer.Option(..., "--out", help="Output CSV: one accepted loop a line."),
        checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help=_CKPT_HELP),
        verify: bool = typer.Option(False, "--verify", help="Register each candidate (small_gicp) before accepting."),
        threshold: Optional[float] = typer.Option(
            None,
            "--threshold",
            help="With --verify: minimum fitness (default 0.8); without: maximum descriptor "
            "distance (default: accept every top-1).",
        ),
        relative_threshold: Optional[float] = typer.Option(
            None,
            "--relative-threshold",
            help="With --verify: a candidate needs min(threshold, max(0.7, R x the scan's fitness against its own "
            "scan a metre back) (0: the fixed threshold only; default 0.95 within a run, 0 with --map: measured "
            "in docs/loops.md).",
        ),
        top_k: int = typer.Option(5, "--top-k", help="Candidates searched (and verified) per scan."),
        index: str = typer.Option("exact", "--index", help="Index: exact, hnsw or ivf (faiss, for large maps)."),
        r_th: Optional[float] = r_th_option(),
        window: Optional[int] = window_option("Frames excluded before each scan and anchor"),
        warmup: Optional[int] = warmup_option(),
        database: Optional[Path] = typer.Option(
            None,
            "--database",
            help="Also save the detector database here. Its poses.npy holds the dataset's own poses whatever "
            "--odometry, so a later --map run scores against them (with --odometry wheel or none every streamed "
            "frame needs a finite one).",
        ),
        map_db: Optional[Path] = typer.Option(
            None,
            "--map",
            help="Query a database saved by an earlier `detect --database` (e.g. last season's run) with "
            "the dataset's scans; nothing is inserted.",
        ),
        no_aliasing: bool = typer.Option(
            False, "--no-aliasing", help="With --verify: turn the aliasing tests off (registration alone)."
        ),
        margin: Optional[float] = typer.Option(
            None, "--margin", help="Fitness margin over the best lane-shifted or other alternative (default 0.05)."
        ),
        sequence_length: Optional[int] = typer.Option(
            None, "--sequence-length", help="Consecutive agreeing queries that confirm a loop (0: off; default 3)."
        ),
        row_spacing: Optional[float] = typer.Option(
            None, "--row-spacing", help="Row spacing, metres (default: the dataset's meta.yaml, else 3.5)."
        ),
        cumulative: Optional[bool] = typer.Option(
            None,
            "--cumulative/--no-cumulative",
            help="With --verify: a candidate that leads its alternatives by less than --margin is still unique when "
            "the previous queries' leaders agree with it and the leads add up to the margin (default on).",
        ),
        workers: int = typer.Option(
            0,
            "--workers",
            min=0,
            help="Extra processes that share each scan's registrations (--verify; same results, uses more cores).",
        ),
        threads: int = typer.Option(
            1,
            "--threads",
            min=1,
            help="Threads of each registration (--verify, small_gicp): 2 on a two-core robot is as fast as "
            "--workers 1 or faster, same decisions measured (docs/loops.md); do not combine with --workers there.",
        ),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file and --database."),
        max_frames: Optional[int] = typer.Option(None, "--max-frames", help="Stream only the first N frames."),
        format: str = typer.Option("auto", "--format", help="Dataset format (auto-detected by default)."),
        odometry: str = typer.Option(
            "dataset",
            "--odometry",
            help="Poses the detector's odometry rules get: dataset (its poses), wheel (its wheel_odometry.txt, "
            "drifting as a robot's) or none (rules off). Scoring always uses the dataset's poses. With --map "
            "the queries' odometry may lie in its own frame (the map-to-odometry offset comes from the accepted "
            "loops). --database saves the dataset's poses.",
        ),
        pose_drift: Optional[float] = typer.Option(
            None,
            "--pose-drift",
            help="With --verify: how far the poses the odometry rules get may drift, as a share of the path "
            "driven (default: 0 for a dataset's own GNSS poses, meta.yaml 'pose_source: gnss' or a simulated run; "
            "else 0.02).",
        ),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
        progress: bool = progress_option(),
    ) -> None:
        """Stream a dataset through the online loop detector; with poses, score the accepted loops.

        The window and the ground truth are the dataset's (flags > its meta.yaml > paper), not the checkpoint's.
        """
        import numpy as np

        from orchnet.errors import ConfigError
        from orchnet.loops.detector import check_database_folder
        from orchnet.utils.io import check_output_file, output_lock

        if threshold is not None and not np.isfinite(threshold):
            raise ConfigError(f"--threshold {threshold}: expected a finite number")
        if verify and threshold is not None and not 0 <= threshold <= 1:
            raise ConfigError(f"--threshold {threshold}: with --verify it is a fitness in [0, 1]")
        if relative_threshold is not None and not 0 <= relative_threshold <= 1:
            raise ConfigError(f"--relative-threshold {relative_threshold}: expected a share in [0, 1] (0: off)")
        if max_frames is not None and max_frames < 1:
            raise ConfigError(f"--max-frames {max_frames}: expected >= 1")
        if map_db is not None and database is not None:
            raise ConfigError(
                "--map and --database: a map is only queried (nothing is inserted), so there is nothing to save"
            )
        if odometry not in ODOMETRY_CHOICES:
            raise ConfigError(f"--odometry {odometry}: expected one of {', '.join(ODOMETRY_CHOICES)}")
        if pose_drift is not None and not (np.isfinite(pose_drift) and 0 <= pose_drift <= 1):
            raise ConfigError(f"--pose-drift {pose_drift}: expected a share of the path in [0, 1]")
        alias_flags = {
            "margin": margin,
            "sequence_length": sequence_length,
            "row_spacing": row_spacing,
            "cumulative_margin": cumulative,
        }
        if pose_drift is not None:
            alias_flags["odometry_drift"] = float(pose_drift)
        alias_flags = {k: v for k, v in alias_flags.items() if v is not None}
        if no_aliasing:
            alias_flags["enabled"] = False
        if alias_flags:
            from orchnet.loops.aliasing import AliasingSettings

            try:
                AliasingSettings.from_dict({k: v for k, v in alias_flags.items() if k != "enabled"})
            except ConfigError as exc:
                flag = {"margin": "--margin", "sequence_length": "--sequence-length", "row_spacing": "--row-spacing"}
                key = next((k for k in flag if k in str(exc)), "")
                raise ConfigError(f"{flag.get(key, '--margin/--sequence-length/--row-spacing')}: {exc}") from None
        check_output_file(out, overwrite=overwrite)
        if database is not None:
            check_database_folder(database, overwrite)
        # the database's lock is held from the first check to the last file
        with output_lock(database, flag="--database") if database is not None else nullcontext():
            summary = _detect(
                dataset,
                out,
                checkpoint,
                verify,
                threshold,
                top_k,
                index,
                (r_th, window, warmup),
                database,
                overwrite,
                max_frames,
                format,
                as_json,
                progress,
                map_db,
                alias_flags,
                workers,
                odometry,
                relative_threshold,
                threads,
            )
        if as_json:
            typer.echo(json.dumps(summary))
            return
        n, metrics = summary["frames"], summary["metrics"]
        odo = "" if odometry == "dataset" else f", odometry: {odometry}"
        typer.echo(
            f"{summary['accepted']} loops accepted in {n} frames ({summary['scans_per_s']} scans/s{odo}); wrote {out}"
        )
        if metrics is not None:

            def pct(v: Optional[float]) -> str:
                return "n/a" if v is None else f"{100 * v:.1f} %"

            typer.echo(
                f"vs ground truth (r_th={metrics['r_th']:g} m, window {metrics['window']}): precision "
                f"{pct(metrics['precision'])} ({metrics['true_positives']}/{metrics['accepted']}), "
                f"loop recall {pct(metrics['recall'])} "
                f"({metrics['anchors_with_true_loop']}/{metrics['anchors']} anchors)"
            )
        rejected = {k: v for k, v in summary["reasons"].items() if k not in ("accepted", "unverified")}
        if rejected:
            typer.echo("candidates rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())))
        if database is not None:
            typer.echo(f"saved the database to {database}")


def _detect(
    dataset: Path,
    out: Path,
    checkpoint: Optional[Path],
    verify: bool,
    threshold: Optional[float],
    top_k: int,
    index: str,
    gt_flags: tuple[Optional[float], Optional[int], Optional[int]],
    database: Optional[Path],
    overwrite: bool,
    max_frames: Optional[int],
    format: str,
    as_json: bool,
    progress: bool,
    map_db: Optional[Path] = None,
    alias_flags: Optional[dict[str, Any]] = None,
    workers: int = 0,
    odometry: str = "dataset",
    relative_threshold: Optional[float] = None,
    threads: int = 1,
) -> dict[str, Any]:
    """The work of `orchnet detect`; returns the JSON summary."""
    import numpy as np

    from orchnet.commands.gt_options import resolve
    from orchnet.data import load_sequence
    from orchnet.errors import ConfigError
    from orchnet.loops.detector import LoopDetector, check_database_folder
    from orchnet.utils.io import guarded_output_file
    from orchnet.utils.progress import track

    if database is not None:
        check_database_folder(database, overwrite)  # again, now that the folder is locked
    from orchnet.loops.aliasing import AliasingSettings, pose_drift_of, row_spacing_of

    seq = load_sequence(dataset, format=format)
    odo_poses = detect_poses(seq, odometry)  # a bad wheel file fails here, before any work or output
    if verify and relative_threshold is None:
        from orchnet.loops.verify import MEASURED_RELATIVE_THRESHOLD

        # within a run with poses the scene-relative rule (the own-pose test keeps two-lane aliases out); across
        # runs or without poses the fixed threshold, whatever a saved database carries (docs/loops.md,
        # "Scene-relative fitness")
        posed = odo_poses is not None and bool(np.isfinite(np.asarray(odo_poses)).all(axis=(1, 2)).any())
        within = map_db is None and posed
        relative_threshold = MEASURED_RELATIVE_THRESHOLD if within else 0.0
    verifier = None
    if verify:
        from orchnet.loops.verify import Verifier

        given = {"threshold": threshold, "relative_threshold": relative_threshold}
        verifier = Verifier(workers=workers, num_threads=threads, **{k: v for k, v in given.items() if v is not None})
    n = len(seq) if max_frames is None else min(len(seq), max_frames)
    db_poses = None
    if database is not None and odometry != "dataset":
        # a saved map keeps the dataset's poses, not the odometry the detector ran on: a later --map
        # run scores its loops against the map's poses
        db_poses = np.asarray(seq.poses[:n], dtype=np.float64)
        bad = ~np.isfinite(db_poses).all(axis=(1, 2))
        if bad.any():
            raise ConfigError(
                f"--database with --odometry {odometry}: {dataset}: frame {int(np.argmax(bad))} has no finite "
                "pose, and a saved map keeps the dataset's poses (later --map runs score against them); "
                "save it with --odometry dataset"
            )
    _, gt = resolve(seq, None, *gt_flags)
    flags = dict(alias_flags or {})
    if "row_spacing" not in flags:
        flags["row_spacing"] = row_spacing_of(seq.meta) or AliasingSettings().row_spacing
    if "odometry_drift" not in flags:
        # the drift is the streamed poses' own (a --map database may have been saved from GNSS poses):
        # GNSS poses do not drift with the path, an odometry does
        gnss = pose_drift_of(seq.meta) if odometry == "dataset" else None
        flags["odometry_drift"] = AliasingSettings().odometry_drift if gnss is None else gnss
    if map_db is not None:
        det = LoopDetector.load(map_db, checkpoint, index=index, verify=True if verify else None, top_k=top_k)
        if verify and threshold is not None and det.verifier is not None:
            det.verifier.threshold = float(threshold)
        if verify and relative_threshold is not None and det.verifier is not None:
            det.verifier.relative_threshold = float(relative_threshold)
        if det.verifier is not None:
            det.verifier.workers = int(workers)  # not saved with a database: a run-time choice
            det.verifier.num_threads = int(threads)  # a map saved with other threads registers the same
        verify = det.verify
        if not verify and threshold is not None:
            det.max_distance = float(threshold)
    else:
        det = LoopDetector.from_checkpoint(
            checkpoint,
            index=index,
            window=gt.window,
            top_k=top_k,
            verify=verify,
            verifier=verifier,
            max_distance=None if verify else threshold,
        )
    det.set_aliasing(det.aliasing.replace(**flags))
    accepted = []
    reasons: dict[str, int] = {}
    mode = "query" if map_db is not None else "insert"
    t0 = time.perf_counter()
    try:
        for i in track(range(n), "detecting loops", enabled=progress and not as_json):
            pose = None if odo_poses is None or not np.isfinite(odo_poses[i]).all() else odo_poses[i]
            cands = det.add(seq.scan(i), pose=pose, timestamp=float(seq.timestamps[i]), mode=mode)
            if verify:
                # the query's loop first, then any earlier queries' loops its sequence confirmed (confirmed_at)
                accepted.extend(c for c in cands if c.accepted)
            elif cands:
                accepted.append(cands[0])
            for c in [*det.last_candidates, *det.last_proposals]:
                key = (c.reason or "unverified").split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
    finally:
        if det.verifier is not None:
            det.verifier.close()  # stops any registration workers
    seconds = time.perf_counter() - t0
    with guarded_output_file(out, overwrite=overwrite) as tmp:
        tmp.write_text(loops_csv(accepted))
    run_aliasing = det.aliasing  # what this run used, reported below (a saved database keeps the default drift)
    if database is not None:
        # the drift belongs to the poses a run streams, and a later --map run sets its own: the map keeps
        # the default, so it does not depend on --odometry
        det.set_aliasing(det.aliasing.replace(odometry_drift=AliasingSettings().odometry_drift))
        det.save(database, overwrite=overwrite, lock=False, poses=db_poses)
    part = seq.subset(np.arange(n)) if n < len(seq) else seq
    if map_db is None:
        metrics = loop_metrics(accepted, part, gt)
        if metrics is not None and verify:
            from orchnet.evaluation.gt_settings import ground_truth

            metrics = _with_pose_scores(metrics, accepted, part.poses, part.poses, ground_truth(part, gt))
    elif np.isfinite(det.poses).all() and np.isfinite(part.poses).all() and len(det):
        mgt = map_ground_truth(det.poses, part.poses, gt.r_th, det.aliasing.row_spacing)
        rule = "same lane (across the heading < row spacing / 2)"
        metrics = {**score_loops(accepted, mgt), "r_th": gt.r_th, "window": None, "warmup": None, "rule": rule}
        if verify:
            metrics = _with_pose_scores(metrics, accepted, det.poses, part.poses, mgt)
    else:
        metrics = None
    return {
        "dataset": str(dataset),
        "map": None if map_db is None else str(map_db),
        "frames": n,
        "accepted": len(accepted),
        "out": str(out),
        "verify": verify,
        "threshold": threshold if threshold is not None else (det.verifier.threshold if verify else None),
        "relative_threshold": det.verifier.relative_threshold if verify and det.verifier is not None else None,
        "index": index,
        "top_k": top_k,
        "odometry": odometry,
        "window": det.window,
        "gt": {**gt.to_dict(), "source": gt.source},
        "seconds": round(seconds, 2),
        "scans_per_s": round(n / seconds, 2),
        "metrics": metrics,
        "database": None if database is None else str(database),
        "aliasing": run_aliasing.to_dict() if verify else None,
        "reasons": reasons,
        "loops": [
            {
                "query": c.query,
                "match": c.match,
                "fitness": c.fitness,
                "distance": c.distance,
                "reason": c.reason,
                "source": c.source,
                "confirmed_at": c.confirmed_at,
            }
            for c in accepted
        ],
    }
