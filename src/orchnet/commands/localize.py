"""`orchnet localize`: plain AMCL vs AMCL + ORCHNet loop proposals on one query run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from orchnet.commands.gt_options import r_th_option, warmup_option, window_option

_ROWS = [
    ("ATE RMSE [m]", "ate_rmse_m", "{:.2f}"),
    ("ATE max [m]", "ate_max_m", "{:.2f}"),
    ("ATE RMSE after convergence [m]", "ate_rmse_tracking_m", "{:.2f}"),
    ("time localised (error < converged_m) [%]", "localized_share", "pct"),
    ("time in a tree row [%]", "in_row_share", "pct"),
    ("converged after [s]", "converge_time_s", "{:.1f}"),
    ("recovered after kidnapping [s]", "recovery_time_s", "{:.1f}"),
    ("final error [m]", "final_error_m", "{:.2f}"),
    ("mean particles", "mean_particles", "{:.0f}"),
    ("filter rate [updates/s]", "filter_hz", "{:.0f}"),
]


def _fmt(value, fmt: str, missing: str) -> str:
    if value is None:
        return missing
    if fmt == "pct":
        return f"{100.0 * value:.1f}"
    return fmt.format(value)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the app."""

    @app.command()
    def localize(
        map_run: Path = typer.Option(
            ..., "--map-run", help="Run whose scans and reference poses build the map and the descriptor database."
        ),
        query_run: Path = typer.Option(
            ..., "--query-run", help="Run to localise (its reference poses are only used for scoring)."
        ),
        checkpoint: Path = typer.Option(
            ..., "--checkpoint", help="Trained model (file or run folder) that proposes loops."
        ),
        odometry: Optional[str] = typer.Option(
            None,
            "--odometry",
            help="Odometry: kiss (kiss-icp LiDAR odometry), kiss+wheel (kiss-icp guided by the query run's "
            "wheel_odometry.txt) or sim (noisy reference increments).",
        ),
        init: Optional[str] = typer.Option(
            None, "--init", help="Start: global (unknown start) or known (start at the reference pose)."
        ),
        kidnap_at: Optional[int] = typer.Option(
            None, "--kidnap-at", help="Query frame at which the belief is moved kidnap_m metres away."
        ),
        map_range: Optional[str] = typer.Option(
            None, "--map-range", help="START:STOP frames of the map run to use (e.g. 0:800)."
        ),
        query_range: Optional[str] = typer.Option(
            None, "--query-range", help="START:STOP frames of the query run to use (e.g. 800:)."
        ),
        map_file: Optional[Path] = typer.Option(
            None, "--map", help="Use this saved map (YAML) instead of building one."
        ),
        out: Path = typer.Option(Path("runs/localize"), "--out", help="Folder for trajectories, map, results.json."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out folder."),
        plot: Optional[Path] = typer.Option(None, "--plot", help="Write trajectories.png into this folder."),
        preset: str = typer.Option("quick", "--preset", help="Config preset: tiny, quick or paper."),
        config: Optional[Path] = typer.Option(None, "--config", help="YAML file with config overrides."),
        seed: Optional[int] = typer.Option(None, "--seed", min=0, help="Seed of both filters (same for both)."),
        particles: Optional[int] = typer.Option(None, "--particles", help="Most particles (localize.max_particles)."),
        r_th: Optional[float] = r_th_option(),
        window: Optional[int] = window_option("With one run as map and query: map frames this close are no proposal"),
        warmup: Optional[int] = warmup_option(),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
        show_progress: bool = typer.Option(
            True, "--progress/--no-progress", help="Show progress bars (none with --json)."
        ),
    ) -> None:
        """Localise a query run on a map run: plain AMCL, AMCL with ROS recovery, AMCL + ORCHNet loop proposals."""
        import numpy as np

        from orchnet.config import load_config, save_config
        from orchnet.data import load_sequence
        from orchnet.errors import ConfigError
        from orchnet.evaluation.gt_settings import resolve_gt
        from orchnet.localize.gridmap import load_map, save_map
        from orchnet.localize.metrics import proposal_metrics, write_kitti, write_tum
        from orchnet.localize.run import checkpoint_proposer, parse_range, run_experiment
        from orchnet.utils.io import atomic_dir, atomic_write_text, check_output_folder, output_lock

        cfg = load_config(
            preset,
            config,
            {
                "localize.odometry": odometry,
                "localize.init": init,
                "localize.kidnap_at": kidnap_at,
                "localize.seed": seed,
                "localize.max_particles": particles,
            },
        )
        lc = cfg.localize
        if lc.min_particles > lc.max_particles:
            lc = lc.model_copy(update={"min_particles": lc.max_particles})
        progress = show_progress and not as_json
        # cheap checks first: a bad flag must not cost a descriptor pass
        check_output_folder(out, overwrite=overwrite)
        with output_lock(out):  # held from the first check to the last file
            check_output_folder(out, overwrite=overwrite)  # again, now that no other job can write it
            map_seq = load_sequence(map_run)
            query_seq = load_sequence(query_run)
            map_seq = map_seq.subset(parse_range(map_range, len(map_seq), "--map-range"))
            query_seq = query_seq.subset(parse_range(query_range, len(query_seq), "--query-range"))
            if lc.kidnap_at is not None and not 0 < lc.kidnap_at < len(query_seq):
                raise ConfigError(
                    f"kidnap_at {lc.kidnap_at}: expected a frame in 1..{len(query_seq) - 1} of the query run"
                )
            if lc.odometry == "kiss+wheel":
                # the wheel file is checked before the map and the descriptors cost anything
                from orchnet.localize.odometry import recording_wheel_odometry

                recording_wheel_odometry(query_seq)
            # the query run's ground truth scores the proposals (flags > its meta.yaml > paper)
            _, gt = resolve_gt(query_seq.meta, None, r_th, window, warmup)
            grid = load_map(map_file) if map_file is not None else None
            proposer, info = checkpoint_proposer(checkpoint, map_seq, query_seq, lc, progress=progress)
            result = run_experiment(map_seq, query_seq, lc, proposer, "orchnet", grid=grid, progress=progress)
            summary = result["summary"]
            same_run = Path(map_run).resolve() == Path(query_run).resolve()
            summary["proposals"] = proposal_metrics(
                proposer, map_seq.positions, query_seq.positions, gt, same_run=same_run
            )
            summary.update(
                {
                    "map_run": str(map_run),
                    "query_run": str(query_run),
                    "map_range": map_range,
                    "query_range": query_range,
                    "proposer": info,
                    "preset": preset,
                }
            )
            files = []
            with atomic_dir(out, overwrite=overwrite) as tmp:
                save_map(result["grid"], tmp / "map.yaml")
                ts = query_seq.timestamps
                tracks = {"reference": result["reference"], "odometry": result["odometry"]}
                tracks.update({k: r.estimates for k, r in result["runs"].items()})
                for name, poses in tracks.items():
                    write_kitti(tmp / f"{name}.kitti", poses)
                    write_tum(tmp / f"{name}.tum", ts, poses)
                np.savetxt(tmp / "timestamps.txt", ts, fmt="%.6f")
                save_config(cfg.model_copy(update={"localize": lc}), tmp)
                files = sorted(p.name for p in tmp.iterdir())
                summary["files"] = [str(out / f) for f in files]
                atomic_write_text(tmp / "results.json", json.dumps(summary, indent=2))
        summary["files"].append(str(out / "results.json"))
        if plot is not None:
            from orchnet.localize.plots import plot_trajectories

            title = f"{query_run.name} on map {map_run.name} ({lc.odometry} odometry, {lc.init} start)"
            png = plot_trajectories(
                plot / "trajectories.png",
                result["grid"],
                result["reference"],
                result["odometry"],
                {
                    "AMCL": result["runs"]["amcl"].estimates,
                    "AMCL + recovery": result["runs"]["amcl_recovery"].estimates,
                    "AMCL + ORCHNet": result["runs"]["amcl_orchnet"].estimates,
                },
                title=title,
                kidnap_at=lc.kidnap_at,
            )
            summary["plot"] = str(png)
        if as_json:
            typer.echo(json.dumps(summary))
            return
        from rich.table import Table

        from orchnet.utils.progress import console as make_console

        table = Table(
            title=f"localisation: {query_run} on {map_run} ({summary['frames']} frames, "
            f"{lc.odometry} odometry, {lc.init} start"
            + (f", kidnapped at frame {lc.kidnap_at})" if lc.kidnap_at is not None else ")")
        )
        table.add_column("metric")
        for col in ("odometry", "AMCL", "AMCL + recovery", "AMCL + ORCHNet"):
            table.add_column(col, justify="right")
        for label, key, fmt in _ROWS:
            if key in ("recovery_time_s",) and lc.kidnap_at is None:
                continue
            odo = summary["odometry"].get(key)
            table.add_row(
                label,
                _fmt(odo, fmt, "-"),
                _fmt(summary["amcl"].get(key), fmt, "never"),
                _fmt(summary["amcl_recovery"].get(key), fmt, "never"),
                _fmt(summary["amcl_orchnet"].get(key), fmt, "never"),
            )
        console = make_console()
        console.print(table)
        console.print(
            f"reference in a tree row: {100 * summary['reference_in_row_share']:.1f} % (map check); "
            f"{summary['points_per_update']:.0f} points per update"
        )
        typer.echo(f"wrote {out}" + (f" and {summary['plot']}" if "plot" in summary else ""))
