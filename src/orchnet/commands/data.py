"""Dataset commands: info, import-bag, convert-rows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    """Add the dataset commands to the app."""

    @app.command()
    def info(
        dataset: Path = typer.Argument(..., help="Dataset folder (any supported format)."),
        r_th: float = typer.Option(10.0, "--r-th", help="Loop radius in metres."),
        window: int = typer.Option(600, help="Frames excluded before each anchor."),
        warmup: int = typer.Option(0, help="First frame that may be an anchor."),
        format: str = typer.Option("auto", "--format", help="Dataset format (auto-detected by default)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
        plot: Optional[Path] = typer.Option(None, "--plot", help="Write ground-truth and histogram PNGs here."),
        allow_pickle: bool = typer.Option(False, "--allow-pickle", help="Trust a pickled row-label file."),
    ) -> None:
        """Frames, points per frame, path length, rows and anchors of a dataset."""
        from orchnet.data import load_sequence
        from orchnet.info import dataset_stats, plot_groundtruth

        opts = {"allow_pickle": True} if allow_pickle else {}
        seq = load_sequence(dataset, format=format, **opts)
        stats, counts, gt = dataset_stats(seq, r_th=r_th, window=window, warmup=warmup, progress=not as_json)
        if plot is not None:
            stats["plots"] = [str(p) for p in plot_groundtruth(seq, gt, counts, plot)]
            extra = _plot_hook()
            if extra is not None:
                stats["plots"] += [str(p) for p in extra(seq, plot)]
        if as_json:
            typer.echo(json.dumps(stats))
            return
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"{dataset} ({stats['format']})")
        table.add_column("statistic")
        table.add_column("value", justify="right")
        table.add_row("frames", str(stats["frames"]))
        table.add_row("points per frame", f"{stats['points_per_frame_mean']:.0f} ± {stats['points_per_frame_std']:.0f}")
        table.add_row("path length [m]", f"{stats['path_length_m']:.1f}")
        table.add_row("rows", str(stats["rows"]))
        table.add_row(f"anchors (r_th={r_th:g} m, window={window})", str(stats["anchors"]))
        Console().print(table)
        for p in stats.get("plots", []):
            typer.echo(f"wrote {p}")

    register_import(app)


def _plot_hook():
    """Extra `info --plot` pictures from the simulator (scan bird's-eye views), if available."""
    try:
        from orchnet.sim.plots import info_plots
    except ImportError:
        return None
    return info_plots


def register_import(app: typer.Typer) -> None:
    """import-bag and convert-rows (see orchnet.data.bag and orchnet.data.rows)."""

    @app.command("import-bag")
    def import_bag_cmd(
        bag: Path = typer.Argument(..., help="ROS 1 .bag file or ROS 2 bag folder."),
        cloud_topic: str = typer.Option(..., "--cloud-topic", help="sensor_msgs/PointCloud2 topic."),
        pose_topic: str = typer.Option(
            ..., "--pose-topic", help="nav_msgs/Odometry or geometry_msgs/PoseStamped topic."
        ),
        out: Path = typer.Option(..., "--out", help="Output folder (native orchnet format)."),
        max_gap: float = typer.Option(0.05, "--max-gap", help="Largest cloud-to-pose time gap in seconds."),
        bag_time: bool = typer.Option(False, "--bag-time", help="Use recording times instead of header stamps."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output folder."),
    ) -> None:
        """Convert a ROS bag's point clouds and poses (nearest-time sync) into the native format."""
        from orchnet.data.bag import import_bag

        rep = import_bag(bag, cloud_topic, pose_topic, out, max_gap=max_gap, overwrite=overwrite,
                         use_bag_time=bag_time, progress=True)
        typer.echo(
            f"wrote {rep.frames} frames to {rep.out} ({rep.clouds} clouds; dropped {rep.dropped_no_pose} "
            f"without a pose within {rep.max_gap:g} s, {rep.dropped_empty} empty; "
            f"{rep.nonfinite_points} NaN/inf points removed; largest gap {rep.largest_gap * 1e3:.1f} ms)"
        )

    @app.command("convert-rows")
    def convert_rows_cmd(
        file: Path = typer.Argument(..., help="Pickled row-label file (.pkl)."),
        out: Path = typer.Option(..., "--out", help="rows.txt to write (one integer a line)."),
        allow_pickle: bool = typer.Option(
            False, "--allow-pickle", help="Confirm you trust FILE: unpickling can run code."
        ),
    ) -> None:
        """Convert a pickled row-label file once into a plain rows.txt."""
        from orchnet.data.rows import convert_rows

        n = convert_rows(file, out, allow_pickle=allow_pickle)
        typer.echo(f"wrote {n} row labels to {out}")
