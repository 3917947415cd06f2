"""`orchnet demo`: simulate an orchard, train ORCHNet on PointNet, evaluate both experiments, write a report."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from orchnet.errors import OutputError
from orchnet.loops.workers import take_next

if TYPE_CHECKING:
    from orchnet.evaluation.result import MethodResult


def cpu_seconds() -> float:
    """CPU seconds of this process (all threads) and of its finished child processes."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class StepClock:
    """Wall and CPU seconds of the demo's steps (each step runs from the previous lap to its own)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._start = self._last = (time.perf_counter(), cpu_seconds())

    def lap(self, name: str) -> tuple[float, float]:
        """End step `name` now; its (wall, CPU) seconds."""
        now = (time.perf_counter(), cpu_seconds())
        self.wall[name] = now[0] - self._last[0]
        self.cpu[name] = now[1] - self._last[1]
        self._last = now
        return self.wall[name], self.cpu[name]

    def total(self) -> tuple[float, float]:
        """(wall, CPU) seconds since the clock started."""
        return time.perf_counter() - self._start[0], cpu_seconds() - self._start[1]


def _took(wall: float, cpu: float) -> str:
    return f"{wall:.1f} s (CPU {cpu:.1f} s)"


def _side_work(
    conn, autumn_rx, counter, preset: str, seed: int, cache: Path, cfg, inputs: Path, scancontext: bool
) -> None:
    """The side process: the work the training does not wait for, sent over `conn` as it is done.

    First ("summer", (folder, (wall s, CPU s) or None)): summer's place frames simulated, unless cached
    (None), and their model inputs built (the cross-season evaluation's input cache in `inputs`, the
    same one it would build itself); it starts with the main process's autumn simulation. Then, once
    the main process has sent autumn's folder over `autumn_rx`, ("scancontext", [(k, MethodResult,
    wall s, CPU s), ...]): with `scancontext`, Scan Context at the radii scancontext_radii(cfg)[k] on
    the demo's test anchors (`demo_test_anchors`: the split the training draws), each radius taken
    from the shared `counter`, so that the main process, done with its own work, takes those not
    started yet. ("error", exception) instead of either when it fails.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle; it terminates us
    # Lowest CPU priority: the training's two torch threads wait for each other at every parallel region, so a
    # thread of ours taking one of their cores slowed every step ~2x; niced, we run in the cycles the training
    # leaves idle (its serial parts, and all of them once it ends). The bytes do not depend on the scheduling.
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICE)
    try:
        from orchnet.data import load_sequence
        from orchnet.train.data import build_cache
        from orchnet.train.experiments import run_scancontext, scancontext_radii, simulated_orchard

        w, c = time.perf_counter(), time.process_time()
        cached = summer_cached(preset, seed, cfg, cache)
        path = simulated_orchard(preset, seed, cache, cfg, progress=False, place_only=True, season="summer")["summer"]
        took = None
        if not cached:
            build_cache(load_sequence(path), cfg.model, inputs, progress=False)
            took = (time.perf_counter() - w, time.process_time() - c)
        conn.send(("summer", (path, took)))
        done = []
        if scancontext:
            autumn = autumn_rx.recv()
            anchors = demo_test_anchors(cfg, autumn)
            radii = scancontext_radii(cfg)
            while (k := take_next(counter, len(radii))) is not None:
                w, c = time.perf_counter(), time.process_time()
                res = run_scancontext(cfg, autumn, path, anchors, progress=False, radius=radii[k])
                done.append((k, res, time.perf_counter() - w, time.process_time() - c))
        conn.send(("scancontext", done))
    except Exception as exc:  # noqa: BLE001 - handed to the main process, which raises it there
        try:
            conn.send(("error", exc))
        except Exception:  # noqa: BLE001 - an exception that does not pickle: its text then
            conn.send(("error", OutputError(f"demo: side process: {type(exc).__name__}: {exc}")))
    finally:
        conn.close()


def summer_cached(preset: str, seed: int, cfg, cache: Path) -> bool:
    """Whether simulated_orchard(place_only=True, season="summer") finds summer in `cache` (full-rate or place-only)."""
    from orchnet.train.experiments import sim_cache_folder

    full = sim_cache_folder(preset, seed, cfg, cache)
    return any((f / "summer" / "meta.yaml").is_file() for f in (full, full.with_name(full.name + "-place")))


def demo_test_anchors(cfg, autumn: Path) -> np.ndarray:
    """The same-season test anchors the demo's training will hold out of `autumn` (train.split_anchors)."""
    from orchnet.data import load_sequence
    from orchnet.groundtruth import ground_truth_for, require_anchors
    from orchnet.train.data import split_anchors

    tc = cfg.train.model_copy(update={"split": "same-season"})  # as run_method trains it
    gt = require_anchors(ground_truth_for(load_sequence(autumn), cfg.gt), autumn, "the demo's gt settings")
    return split_anchors(gt, tc).test


class SideProcess:
    """`_side_work` in a spawned process ("spawn": no fork of a process that runs torch or OpenMP threads)."""

    def __init__(self, *args) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=False)
        autumn_rx, self._autumn_tx = ctx.Pipe(duplex=False)
        self.counter = ctx.Value("i", 0)  # the next Scan Context radius to take (see take_next)
        self._proc = ctx.Process(
            target=_side_work, args=(child, autumn_rx, self.counter, *args), name="orchnet-demo-side", daemon=True
        )
        # Started with Ctrl-C ignored, which a spawned interpreter keeps: a Ctrl-C while it imports would
        # otherwise print its traceback; the main process handles Ctrl-C and terminates it.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            self._proc.start()
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)
        child.close()
        autumn_rx.close()
        self._summer: tuple[Path, tuple[float, float] | None] | None = None
        self._sc: list[tuple[int, MethodResult, float, float]] | None = None
        self._finished = False  # its last message is in: it is only exiting

    def autumn_ready(self, folder: Path) -> None:
        """Tell the side process where autumn is, now that it is simulated (its Scan Context waits for it)."""
        self._autumn_tx.send(Path(folder))

    def _next(self, kind: str):
        try:
            got, value = self._conn.recv()
        except EOFError:
            self._proc.join()
            raise OutputError(
                f"demo: the side process (summer simulation, Scan Context) died (exit code {self._proc.exitcode})"
            ) from None
        if got == "error":
            self._finished = True
            raise value
        assert got == kind, (got, kind)
        return value

    def summer(self) -> tuple[Path, tuple[float, float] | None]:
        """Wait for summer: its folder and (wall s, CPU s) of its simulation and inputs (None: it was cached)."""
        if self._summer is None:
            self._summer = self._next("summer")
        return self._summer

    def scancontext(self) -> list[tuple[int, MethodResult, float, float]]:
        """Wait for Scan Context: (k, result, wall s, CPU s) of each radius k the side process took."""
        self.summer()
        if self._sc is None:
            self._sc = self._next("scancontext")
            self._finished = True
        return self._sc

    def stop(self) -> None:
        """Terminate the side process if it still works (an interrupted demo) and reap it; idempotent."""
        if self._finished:
            self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
        self._proc.join()
        self._conn.close()
        self._autumn_tx.close()


#: the side process's niceness (os.nice increment): it yields the cores to the training
WORKER_NICE = 19


def _link_latest(runs: Path, target: Path) -> None:
    # Replace runs/latest in one rename so it never points at a half-written folder.
    tmp = runs / f".latest.{os.getpid()}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(target.name)
    os.replace(tmp, runs / "latest")


#: The demo's model and step budget on top of the preset (so `make demo` fits in 15 minutes on a 2-core CPU):
#: the shipped CPU-sized config, the same one `orchnet bench --config bench-cpu` uses.
DEMO_CONFIG = {"quick": "bench-cpu", "tiny": None}
#: ... with the demo's 300-step budget (the bench's convergence rule may train up to 600 steps). It keeps the
#: bench's validation every epoch: on generator v3 its convergence rule stops the demo's training at step 180
#: (seed 0), which costs less than fewer validation passes and all 300 steps (benchmarks/demo_speed.py).
DEMO_TRAIN = {"quick": {"train.max_steps": 300}, "tiny": {}}


def run_demo(
    preset: str = "quick",
    runs: str | Path = "runs",
    seed: int = 0,
    device: str = "cpu",
    scancontext: bool = True,
    progress: bool = True,
    console=None,
    overrides: dict | None = None,
) -> Path:
    """Run the whole pipeline and return the report folder runs/<timestamp>/."""
    from orchnet.config import load_config
    from orchnet.train.experiments import simulated_orchard

    clock = StepClock()
    runs = Path(runs)
    cfg = load_config(
        preset,
        DEMO_CONFIG.get(preset),
        {
            **DEMO_TRAIN.get(preset, {}),
            "train.seed": seed,
            "train.device": device,
            "model.backbone": "pointnet",
            "model.aggregator": "orchnet",
            **(overrides or {}),
        },
    )
    say = console.print if console is not None else (lambda *a, **k: None)
    say(f"[bold]1/4 simulating the '{preset}' orchard (place frames; reused when cached)[/bold]")
    # The demo trains and evaluates on the place frames only: the odometry sweeps between them are not
    # cast. Training needs autumn only, so summer and Scan Context run in a side process beside the training.
    cache = runs / ".cache" / "sim"
    inputs = runs / ".cache" / "inputs"
    need_summer = not summer_cached(preset, seed, cfg, cache)
    side = None
    if need_summer or scancontext:
        # started first: its own setup (layout, scene) runs beside autumn's, and it fills the cycles autumn leaves
        side = SideProcess(preset, seed, cache, cfg, inputs, scancontext)
    try:
        seasons = simulated_orchard(preset, seed, cache, cfg, progress=progress, place_only=True, season="autumn")
        if side is not None:
            side.autumn_ready(seasons["autumn"])
        beside = [w for w, on in (("summer", need_summer), ("Scan Context", scancontext)) if on]
        say(
            f"    simulation (autumn{'' if need_summer else ' + summer'}) {_took(*clock.lap('simulation'))}"
            + (f"; {' and '.join(beside)} in a side process beside it and the training" if beside else "")
        )
        return _after_autumn(cfg, preset, seed, runs, seasons, side, clock, say, scancontext, progress)
    finally:
        if side is not None:
            side.stop()


def _after_autumn(cfg, preset, seed, runs, seasons, side, clock, say, scancontext, progress) -> Path:
    """Train on autumn, evaluate both experiments, collect summer and Scan Context from the side, write the report."""
    from rich.markup import escape  # paths are shown as typed, never read as markup

    from orchnet.config import save_config
    from orchnet.evaluation.report import experiment_table, plot_training, write_report
    from orchnet.inference import load_model
    from orchnet.train.experiments import evaluate_model, run_method, run_scancontext, scancontext_radii

    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    out = runs / stamp
    k = 1
    while out.exists():
        out = runs / f"{stamp}-{k}"
        k += 1
    out.mkdir(parents=True)
    save_config(cfg, out)
    say(
        f"[bold]2/4 training PointNet + ORCHNet[/bold] ({cfg.train.anchors_per_step} anchors x "
        f"{cfg.train.negatives} negatives a step, {cfg.model.num_points} points) -> {escape(str(out))}"
    )
    inputs = runs / ".cache" / "inputs"
    # same season here; cross season below, once summer is there (the same calls run_method makes)
    r = run_method(cfg, seasons["autumn"], None, out / "train", progress=progress, cache_dir=inputs)
    _, cpu_learned = clock.lap("training + same-season evaluation")
    say(
        f"    training {r.train_seconds:.1f} s, same-season evaluation {r.eval_seconds:.1f} s (CPU {cpu_learned:.1f} s)"
    )
    summer_sim = None
    if side is not None:
        path, summer_sim = side.summer()
        seasons = {**seasons, "summer": path}
    waited, _ = clock.lap("waiting for summer")
    if summer_sim is not None:
        say(f"    summer simulation + model inputs (beside the training) {_took(*summer_sim)}; waited {waited:.1f} s")
    t0 = time.perf_counter()
    model, mcfg = load_model(out / "train" / "best.pt")
    r.cross_season = evaluate_model(
        model,
        mcfg,
        seasons["summer"],
        cache_dir=mcfg.train.cache_dir or inputs,
        progress=progress,
        description="cross-season descriptors",
    )
    r.eval_seconds += time.perf_counter() - t0
    results = [r]
    say(f"    cross-season evaluation {_took(*clock.lap('cross-season evaluation'))}")
    sc_wall = sc_cpu = side_sc_cpu = 0.0
    if scancontext:
        # Like-for-like at the learned models' crop and at Scan Context's published radius (eval.scancontext).
        radii = scancontext_radii(cfg)
        say(f"[bold]3/4 Scan Context baseline (training-free; {' and '.join(f'{x:g} m' for x in radii)})[/bold]")
        # The radii the side process has not started yet are the main process's now (its cores are free).
        assert side is not None  # with scancontext there is always a side process
        anchors = r.same_season.anchors
        mine: dict[int, MethodResult] = {}
        while (k := take_next(side.counter, len(radii))) is not None:
            mine[k] = run_scancontext(cfg, seasons["autumn"], seasons["summer"], anchors, progress, radii[k])
            w, c = clock.lap(f"scancontext {radii[k]:g} m")
            sc_wall, sc_cpu = sc_wall + w, sc_cpu + c
            say(f"    Scan Context {radii[k]:g} m {_took(w, c)}")
        done = side.scancontext()
        waited_sc, _ = clock.lap("waiting for scancontext")
        # like-for-like: Scan Context scored on exactly the queries the learned model was scored on
        for k, res, w, c in done:
            if not np.array_equal(res.same_season.anchors, r.same_season.anchors):
                # the side process drew other test anchors (it should not, but the tables must be right)
                res = run_scancontext(cfg, seasons["autumn"], seasons["summer"], anchors, progress, radii[k])
            mine[k] = res
            sc_wall, side_sc_cpu = sc_wall + w, side_sc_cpu + c
            say(f"    Scan Context {radii[k]:g} m (beside the training) {_took(w, c)}")
        if done:
            say(f"    waited {waited_sc:.1f} s for Scan Context")
        results += [mine[k] for k in sorted(mine)]
    say("[bold]4/4 report[/bold]")
    shutil.copyfile(out / "train" / "best.pt", out / "checkpoint.pt")
    # the side process's CPU is added by hand: os.times() counts a child only once it is reaped (at the end)
    extra_cpu = (0.0 if summer_sim is None else summer_sim[1]) + side_sc_cpu
    total, total_cpu = clock.total()  # the report's own time is added to the console line below
    total_cpu += extra_cpu
    settings = {
        "preset": preset,
        "seed": seed,
        "autumn": str(seasons["autumn"]),
        "summer": str(seasons["summer"]),
        "seconds": {
            "simulation": round(clock.wall["simulation"], 1),
            "simulation_summer_beside_training": None if summer_sim is None else round(summer_sim[0], 1),
            "waiting_for_summer": round(clock.wall["waiting for summer"], 1),
            "waiting_for_scancontext": round(clock.wall.get("waiting for scancontext", 0.0), 1),
            "training": round(r.train_seconds, 1),
            "evaluation": round(r.eval_seconds, 1),
            "scancontext": round(sc_wall, 1),
            "scancontext_beside_training": bool(scancontext and side_sc_cpu > 0),
            "total": round(total, 1),
        },
        "cpu_seconds": {
            "simulation": round(clock.cpu["simulation"], 1),
            "simulation_summer_beside_training": None if summer_sim is None else round(summer_sim[1], 1),
            "training + same-season evaluation": round(cpu_learned, 1),
            "cross-season evaluation": round(clock.cpu["cross-season evaluation"], 1),
            "scancontext": round(sc_cpu + side_sc_cpu, 1),
            "total": round(total_cpu, 1),
        },
    }
    paths = write_report(results, out, f"orchnet demo ({preset} preset)", settings)
    os.replace(paths["json"], out / "metrics.json")
    plot_training(out / "train" / "metrics.csv", out / "training.png")
    _link_latest(runs, out)
    say(f"    report {_took(*clock.lap('report'))}")
    for exp, label in (("same_season", "Same season"), ("cross_season", "Cross season")):
        say(f"\n[bold]{label}[/bold]")
        say(experiment_table(results, exp), markup=False)
    total, total_cpu = clock.total()
    total_cpu += extra_cpu
    say(f"\nreport: {out / 'report.md'}  (total {total:.0f} s, CPU {total_cpu:.0f} s)", markup=False)
    return out
