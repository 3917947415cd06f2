"""`run_slam`: odometry -> verified loops from the loop detector -> pose graph -> metrics and outputs."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from orchnet.errors import ConfigError
from orchnet.settings.slam import SlamConfig
from orchnet.slam.odometry import FrontEnd
from orchnet.slam.posegraph import LoopEdge, PoseGraph
from orchnet.slam.refine import refine_loop
from orchnet.slam.stream import kiss_settings

if TYPE_CHECKING:
    from orchnet.slam.detector import GatedDetector


class LoopSource(Protocol):
    """What the back end needs from a loop detector (orchnet.LoopDetector fits)."""

    def add(self, points: np.ndarray, pose: np.ndarray | None = None, timestamp: float | None = None) -> list[Any]: ...


@dataclass
class SlamResult:
    """A SLAM run: poses of the place frames (K, 4, 4), the loops offered to the graph, the metrics."""

    front: FrontEnd
    slam: np.ndarray
    loops: list[LoopEdge]
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def accepted(self) -> list[LoopEdge]:
        return [e for e in self.loops if e.accepted]


def make_detector(checkpoint: str | os.PathLike | None, cfg: SlamConfig, window: int | None = None) -> GatedDetector:
    """The loop detector with geometric verification (the shipped model when checkpoint is None).

    `window` (frames) is the dataset's ground-truth window (run_slam resolves it); cfg.window, when
    set, wins; with neither, the checkpoint's gt.window.
    """
    from orchnet.slam.detector import GatedDetector

    w = cfg.window if cfg.window is not None else window
    return GatedDetector.from_checkpoint(checkpoint, verify=True, top_k=cfg.top_k, window=w)


def loop_radius(meta: dict[str, Any]) -> float:
    """The dataset's loop radius r_th (metres): its meta.yaml gt settings, else its preset's, else paper's."""
    from orchnet.evaluation.gt_settings import resolve_gt

    return resolve_gt(meta)[1].r_th


def loop_metrics(loops: list[LoopEdge], reference: np.ndarray, r_th: float, cfg: SlamConfig) -> dict[str, Any]:
    """Scores of the accepted loops against the true poses `reference` (K, 4, 4) of the graph's nodes.

    `loops_wrong`: accepted loops that are not a true revisit (true distance > r_th metres) or whose
    relative pose is off the true one by more than cfg.wrong_loop_m metres or cfg.wrong_loop_deg
    degrees; `loops_beyond_radius`: only the first kind (what `loops_wrong` counted before).
    """
    from orchnet.slam.metrics import loop_is_wrong, relative_pose_error

    ref = reference
    acc = [e for e in loops if e.accepted]
    errs = [relative_pose_error(e.relative_pose, ref[e.match], ref[e.query]) for e in acc]
    far = [float(np.linalg.norm(ref[e.query, :3, 3] - ref[e.match, :3, 3])) > r_th for e in acc]
    wrong = [
        loop_is_wrong(e.relative_pose, ref[e.match], ref[e.query], r_th, cfg.wrong_loop_m, cfg.wrong_loop_deg)
        for e in acc
    ]
    return {
        "loops_accepted": len(acc),
        "loops_wrong": int(sum(wrong)),
        "loops_beyond_radius": int(sum(far)),
        "loop_radius_m": r_th,
        "loops_pose_error_max_m": round(max(t for t, _ in errs), 3) if errs else None,
        "loops_pose_error_rms_m": round(float(np.sqrt(np.mean([t * t for t, _ in errs]))), 3) if errs else None,
        "loops_refined": int(sum(e.refined for e in acc)),
        "loops_pose_error_over_1m": int(sum(t > 1.0 for t, _ in errs)),
        "loops_rotation_error_max_deg": round(max(r for _, r in errs), 2) if errs else None,
    }


def run_slam(
    dataset: str | os.PathLike,
    checkpoint: str | os.PathLike | None = None,
    cfg: SlamConfig | None = None,
    detector: LoopSource | None = None,
    max_frames: int | None = None,
    progress: bool = False,
    r_th: float | None = None,
    window: int | None = None,
    warmup: int | None = None,
    wheel: str | os.PathLike | None = None,
) -> SlamResult:
    """Loop-closed SLAM on a dataset folder; the returned metrics are those `orchnet slam --json` prints.

    The ground truth is the dataset's (orchnet.evaluation.gt_settings): r_th, window and warmup
    override its meta.yaml. The window is also the detector's (unless cfg.window is set); r_th
    (metres) tells a wrong loop; warmup is the first frame that may close a loop. `wheel`: the
    wheel odometry file of cfg.odometry "kiss+wheel" (default: the dataset's wheel_odometry.txt).

    kiss-icp runs in a worker process over every sweep while this process takes the place frames
    as their poses arrive: describe, search, screen against the gate, verify, pose graph
    (orchnet.slam.stream). Torch runs on one thread here (two threads on a busy 2-core machine
    are many times slower per forward pass than one).
    """
    from orchnet.data import load_sequence
    from orchnet.errors import DataError
    from orchnet.evaluation.gt_settings import resolve_gt
    from orchnet.localize.odometry import all_sweeps, reference_poses
    from orchnet.slam.metrics import ate_rmse, path_length
    from orchnet.slam.stream import prefetch
    from orchnet.utils.progress import track

    cfg = cfg or SlamConfig()
    if not isinstance(cfg, SlamConfig):
        raise ConfigError(f"run_slam: cfg must be a SlamConfig, got {type(cfg).__name__}")
    t0 = time.perf_counter()
    path = Path(dataset)
    place = load_sequence(path)
    if max_frames is not None:
        place = place.subset(np.arange(min(max_frames, len(place))))
    if len(place) < 3:
        raise DataError(f"{path}: {len(place)} frames: SLAM needs at least 3")
    _, idx = all_sweeps(place)
    ref = reference_poses(place)
    _, gt = resolve_gt(place.meta, None, r_th, window, warmup)
    odometry = _odometry_source(path, place, idx, ref, cfg, wheel)
    times = {"open_s": time.perf_counter() - t0}
    gated = None
    try:
        if detector is None:
            # an explicit window wins over cfg.window, which wins over the dataset's
            det_cfg = cfg if window is None else cfg.model_copy(update={"window": window})
            det = gated = make_detector(checkpoint, det_cfg, gt.window)
        else:
            det = detector
        times["model_s"] = time.perf_counter() - t0 - times["open_s"]
        graph = PoseGraph(cfg)
        aliasing = getattr(det, "aliasing", None)
        if aliasing is not None:  # lane shifts of the dataset's own row spacing
            from orchnet.loops.aliasing import row_spacing_of

            spacing = row_spacing_of(place.meta) or aliasing.row_spacing
            # the graph checks each loop against its optimised estimate (may_accept), not the raw odometry the
            # detector's own-pose test would use: a drifting odometry is what the loops are there to correct
            det.set_aliasing(dataclasses.replace(aliasing, row_spacing=spacing, pose_check=False))
        if gated is not None:
            max_t = gated.verifier.max_translation
            gated.keep = lambda m, q: graph.may_accept(m, q, max_t)
            gated.reset_times()
        t_read, t_graph, t_det, t_refine = [0.0], 0.0, 0.0, 0.0

        def read(k: int) -> np.ndarray:
            t = time.thread_time()
            pts = place.scan(k)[:, :3]
            t_read[0] += time.thread_time() - t
            return pts

        frames = prefetch(read, range(len(place)), depth=4)
        world = None  # the odometry frame expressed at the first true pose (display; the metrics align anyway)
        with _torch_threads(1):
            for k, pts in track(enumerate(frames), "slam", total=len(place), enabled=progress):
                o = odometry.pose(k)
                if world is None:
                    world = ref[0] @ np.linalg.inv(o)
                t = time.perf_counter()
                graph.add_node(world @ o)
                t_graph += time.perf_counter() - t
                # the odometry pose lets the detector check each loop against the others (aliasing)
                cands = det.add(pts, pose=world @ o, timestamp=float(place.timestamps[k]))
                t_det += time.perf_counter() - t
                t = time.perf_counter()
                for c in cands:
                    if c.relative_pose is None or int(c.query) < gt.warmup:
                        continue  # unverified candidates, and loops before the warm-up, never enter the graph
                    verified = np.asarray(c.relative_pose, dtype=np.float64)
                    edge = LoopEdge(
                        query=int(c.query),
                        match=int(c.match),
                        relative_pose=verified,
                        fitness=float(c.fitness if c.fitness is not None else 1.0),
                        distance=float(c.distance),
                        verified_pose=verified,
                    )
                    if cfg.loop_refine_voxel_m > 0:
                        r = time.perf_counter()
                        # a loop confirmed late (the sequence test) belongs to a query before frame k
                        qpts = pts if edge.query == k else place.scan(edge.query)[:, :3]
                        edge.relative_pose, edge.refined = refine_loop(
                            place.scan(edge.match)[:, :3], qpts, verified, voxel=cfg.loop_refine_voxel_m
                        )
                        t_refine += time.perf_counter() - r
                    graph.offer_loop(edge)
                t_graph += time.perf_counter() - t
        odom = world @ odometry.finish()
        t = time.perf_counter()
        slam = graph.optimise()
        t_graph += time.perf_counter() - t
    finally:
        odometry.close()
    seconds = time.perf_counter() - t0
    n_sweeps = odometry.n_sweeps
    times.update(
        {
            "read_place_cpu_s": t_read[0],
            "detector_s": t_det - (sum(gated.times.values()) if gated else 0.0),
            "graph_s": t_graph - t_refine,
            "refine_s": t_refine,
            "odometry_wait_s": odometry.wait_s,
            **odometry.stats,
        }
    )
    if gated is not None:
        times.update({f"{k}_s": v for k, v in gated.times.items()})
        times["detector_s"] = max(0.0, times["detector_s"])
    front = FrontEnd(place=place, sweep_index=idx, odom=odom, reference=ref, n_sweeps=n_sweeps, kind=cfg.odometry)
    metrics = {
        "dataset": str(dataset),
        "odometry": cfg.odometry,
        "frames": len(place),
        "sweeps": int(n_sweeps),
        "path_length_m": round(path_length(ref), 2),
        "ate_odometry_m": round(ate_rmse(odom, ref), 3),
        "ate_slam_m": round(ate_rmse(slam, ref), 3),
        "loops_offered": len(graph.loops),
        "candidates_skipped_by_gate": int(gated.skipped) if gated is not None else 0,
        **loop_metrics(graph.loops, ref, gt.r_th, cfg),
        "gt": {**gt.to_dict(), "source": gt.source},
        "odometry_seconds": round(float(odometry.stats.get("kiss_s", times.get("odometry_s", 0.0))), 1),
        "seconds": round(seconds, 1),
        "sweeps_per_s": round(n_sweeps / max(seconds, 1e-9), 2),
        "timings_s": {k: round(float(v), 2) for k, v in times.items()},
    }
    return SlamResult(front=front, slam=slam, loops=graph.loops, metrics=metrics)


class _Odometry(Protocol):
    n_sweeps: int
    wait_s: float
    stats: dict[str, float]

    def pose(self, k: int) -> np.ndarray: ...
    def finish(self) -> np.ndarray: ...
    def close(self) -> None: ...


@dataclass
class _Known:
    """Odometry poses of the place frames known up front (simulated, or kiss-icp's from the cache)."""

    poses: np.ndarray  # (K, 4, 4)
    n_sweeps: int
    stats: dict[str, float] = field(default_factory=dict)
    wait_s: float = 0.0

    def pose(self, k: int) -> np.ndarray:
        return self.poses[k]

    def finish(self) -> np.ndarray:
        return self.poses

    def close(self) -> None:
        pass


class _Streamed:
    """kiss-icp's poses of the place frames as the worker process delivers them (written to the cache at the end)."""

    def __init__(self, stream: Any, idx: np.ndarray, cache: Path | None) -> None:
        self.stream, self.idx, self.cache = stream, idx, cache
        self.n_sweeps = stream.n

    @property
    def wait_s(self) -> float:
        return self.stream.wait_s

    @property
    def stats(self) -> dict[str, float]:
        return self.stream.stats

    def pose(self, k: int) -> np.ndarray:
        return self.stream.pose(int(self.idx[k]))

    def finish(self) -> np.ndarray:
        poses = self.stream.finish()
        if self.cache is not None:
            self.cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.cache.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, poses)
            os.replace(tmp, self.cache)
        return poses[self.idx]

    def close(self) -> None:
        self.stream.close()


def _odometry_source(
    path: Path, place: Any, idx: np.ndarray, ref: np.ndarray, cfg: SlamConfig, wheel: str | os.PathLike | None
) -> _Odometry:
    """The odometry of cfg.odometry: simulated, kiss-icp's cached poses, or a kiss-icp worker process."""
    from orchnet.localize.odometry import _kiss_cache_path, all_sweeps, simulated_odometry_se3
    from orchnet.settings.localize import LocalizeConfig
    from orchnet.slam.stream import OdometryStream
    from orchnet.utils.optional import require

    if cfg.odometry == "sim":
        rng = np.random.default_rng([cfg.seed, 11])
        return _Known(simulated_odometry_se3(ref, LocalizeConfig(), rng), n_sweeps=len(idx))
    require("kiss_icp", "kiss-icp odometry")
    full, _ = all_sweeps(place)
    n = int(idx[-1]) + 1
    settings = kiss_settings(cfg)  # every kiss_* setting (the odometry cache is keyed on them)
    prior = None
    if cfg.odometry == "kiss+wheel":
        from orchnet.data.wheel import WHEEL_FILE, read_wheel_odometry

        file = Path(wheel) if wheel is not None else Path(full.root) / WHEEL_FILE
        prior = read_wheel_odometry(file, len(full))[:n]
        settings["wheel"] = [str(file.resolve()), file.stat().st_size, file.stat().st_mtime_ns]
    # the stream's poses are at each sweep's first point (slam.stream.sweep_start_poses): cached under their own key
    cache = _kiss_cache_path(full, n, {**settings, "pose_at": "first point"})
    if cache is not None and cache.is_file():
        return _Known(np.load(cache)[idx], n_sweeps=n)
    stream = OdometryStream(full.root, n, settings, wheel=prior, threads=cfg.kiss_threads)
    return _Streamed(stream, idx, cache)


class _torch_threads:
    """Context: torch on `n` intra-op threads, restored on exit."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __enter__(self) -> None:
        import torch

        self.before = torch.get_num_threads()
        torch.set_num_threads(self.n)

    def __exit__(self, *exc: Any) -> None:
        import torch

        torch.set_num_threads(self.before)


def write_outputs(result: SlamResult, out: str | os.PathLike, cfg: SlamConfig, plot: bool = False) -> list[Path]:
    """Write trajectories (KITTI, TUM), loops.json, map.ply, summary.json (and slam.png) into out."""
    from orchnet.slam.io import write_kitti, write_tum
    from orchnet.slam.mapping import voxel_map, write_ply
    from orchnet.utils.io import atomic_path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    f = result.front
    ts = f.place.timestamps
    files = [
        write_kitti(out / "slam_kitti.txt", result.slam),
        write_tum(out / "slam_tum.txt", ts, result.slam),
        write_kitti(out / "odometry_kitti.txt", f.odom),
        write_tum(out / "odometry_tum.txt", ts, f.odom),
        write_tum(out / "reference_tum.txt", ts, f.reference),
    ]
    loops = [
        {
            "query": e.query,
            "match": e.match,
            "query_sweep": int(f.sweep_index[e.query]),
            "match_sweep": int(f.sweep_index[e.match]),
            "fitness": e.fitness,
            "distance": e.distance,
            "accepted": e.accepted,
            "reason": e.reason,
            "relative_pose": e.relative_pose.tolist(),
            "verified_pose": (e.verified_pose if e.verified_pose is not None else e.relative_pose).tolist(),
            "refined": e.refined,
        }
        for e in result.loops
    ]
    with atomic_path(out / "loops.json") as tmp:
        tmp.write_text(json.dumps(loops, indent=1))
    files.append(out / "loops.json")
    stride = cfg.map_frame_stride
    pts = voxel_map(
        ((f.place.scan(k), result.slam[k]) for k in range(0, len(f.place), stride)),
        cfg.map_voxel_m,
        cfg.map_max_range_m,
    )
    with atomic_path(out / "map.ply") as tmp:
        write_ply(tmp, pts)
    files.append(out / "map.ply")
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps({**result.metrics, "settings": cfg.model_dump(mode="json")}, indent=1))
    files.append(out / "summary.json")
    if plot:
        from orchnet.slam.plots import plot_slam

        m = result.metrics
        title = (
            f"{Path(m['dataset']).name}: {m['odometry']} odometry ATE {m['ate_odometry_m']} m -> "
            f"SLAM {m['ate_slam_m']} m ({m['loops_accepted']} loops, {m['path_length_m']:.0f} m path)"
        )
        files.append(
            plot_slam(
                out / "slam.png",
                f.reference,
                f.odom,
                result.slam,
                [(e.query, e.match) for e in result.accepted],
                title=title,
                map_points=pts,
            )
        )
    return files
