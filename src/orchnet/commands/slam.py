"""`orchnet slam`: odometry + verified loops + pose graph on one dataset (orchnet.slam)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from orchnet.commands.gt_options import r_th_option, warmup_option, window_option
from orchnet.commands.options import progress_option, show_progress


def register(app: typer.Typer) -> None:
    """Add the slam command to the app."""

    @app.command()
    def slam(
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (every sweep is used for odometry)."),
        checkpoint: Optional[Path] = typer.Option(
            None, "--checkpoint", help="Loop detector model (file or run folder); default: shipped."
        ),
        odometry: str = typer.Option(
            "kiss",
            "--odometry",
            help="Odometry: kiss (kiss-icp on every sweep), kiss+wheel (kiss-icp with the wheel odometry and gyro "
            "as its motion prior) or sim (drifting simulated odometry, to test the back end).",
        ),
        wheel: Optional[Path] = typer.Option(
            None,
            "--wheel",
            help="Wheel odometry for --odometry kiss+wheel ('x y yaw' per sweep); default DATASET/wheel_odometry.txt.",
        ),
        out: Path = typer.Option(..., "--out", help="Folder for trajectories, loops, map and summary."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out folder."),
        max_frames: Optional[int] = typer.Option(None, "--max-frames", min=3, help="Only the first N place frames."),
        top_k: Optional[int] = typer.Option(None, "--top-k", min=1, help="Loop candidates verified per frame."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seed of the simulated odometry noise."),
        loop_refine: Optional[float] = typer.Option(
            None,
            "--loop-refine",
            help="Polish each loop's pose by point-to-plane ICP of the two whole scans at this voxel size, "
            "metres (default slam.loop_refine_voxel_m, 0.2; 0: off, the verified pose; docs/localize.md#slam).",
        ),
        r_th: Optional[float] = r_th_option(),
        window: Optional[int] = window_option("Frames excluded before each loop query"),
        warmup: Optional[int] = warmup_option(),
        plot: bool = typer.Option(False, "--plot", help="Also write OUT/slam.png (odometry vs SLAM vs truth)."),
        as_json: bool = typer.Option(False, "--json", help="Print the metrics as one JSON object."),
        progress: bool = progress_option(),
    ) -> None:
        """Loop-closed SLAM: odometry, loops from the detector (verified), gtsam pose graph; scored on the truth."""
        from orchnet.errors import ConfigError
        from orchnet.settings.slam import SlamConfig
        from orchnet.slam.run import run_slam, write_outputs
        from orchnet.utils.io import atomic_dir, check_output_folder, output_lock

        if odometry not in ("kiss", "kiss+wheel", "sim"):
            raise ConfigError(f"--odometry {odometry!r}: expected kiss, kiss+wheel or sim")
        if wheel is not None and odometry != "kiss+wheel":
            raise ConfigError(f"--wheel {wheel}: only with --odometry kiss+wheel")
        if checkpoint is not None and not checkpoint.exists():
            from orchnet.errors import CheckpointError

            raise CheckpointError(f"{checkpoint}: checkpoint not found (a .pt file or a training run folder)")
        update = {"odometry": odometry, "seed": seed}
        if top_k is not None:
            update["top_k"] = top_k
        if loop_refine is not None:
            if not loop_refine >= 0:
                raise ConfigError(f"--loop-refine {loop_refine}: expected a voxel size in metres >= 0 (0: off)")
            update["loop_refine_voxel_m"] = loop_refine
        cfg = SlamConfig(**update)
        check_output_folder(out, overwrite=overwrite)
        with output_lock(out):
            check_output_folder(out, overwrite=overwrite)
            result = run_slam(
                dataset,
                checkpoint=checkpoint,
                cfg=cfg,
                max_frames=max_frames,
                progress=show_progress(progress, as_json),
                r_th=r_th,
                window=window,
                warmup=warmup,
                wheel=wheel,
            )
            with atomic_dir(out, overwrite=overwrite) as tmp:
                files = write_outputs(result, tmp, cfg, plot=plot)
        m = result.metrics
        if as_json:
            keys = (
                "path_length_m",
                "ate_odometry_m",
                "ate_slam_m",
                "loops_accepted",
                "loops_wrong",
                "seconds",
                "sweeps_per_s",
            )
            typer.echo(
                json.dumps(
                    {**{k: m[k] for k in keys}, **{k: v for k, v in m.items() if k not in keys}, "out": str(out)}
                )
            )
            return
        typer.echo(
            f"{m['frames']} frames ({m['sweeps']} sweeps of {m['odometry']} odometry), path {m['path_length_m']:.1f} m"
        )
        typer.echo(
            f"ATE RMSE: odometry {m['ate_odometry_m']:.3f} m -> SLAM {m['ate_slam_m']:.3f} m; "
            f"loops accepted {m['loops_accepted']} of {m['loops_offered']} verified "
            f"(wrong: {m['loops_wrong']}); {m['seconds']:.0f} s, {m['sweeps_per_s']:.1f} sweeps/s"
        )
        typer.echo(f"wrote {out} ({', '.join(sorted(p.name for p in files))})")
