"""Online loop detector speed: LoopDetector.add() with the shipped model, verifying the top 5, in scans/s.

    .venv/bin/python benchmarks/detector_speed.py [--dataset D] [--start S] [--frames 200] [--top-k 5]
        [--passes previous before before+worker current current+worker current+worker/serial-lanes]
        [--checkpoint C]

Streams scans of D (default: simulate the `tiny` orchard into a temporary folder) through
LoopDetector(verify=True, top_k=5), once per pass, in the same process on the same scans:

  previous         the Verifier before the looser GICP convergence (0.1 degree / 1 mm steps), one process
  previous2        the same with small_gicp's num_threads=2 (the earlier way to use a second core)
  before           the current settings on the path before the overlap (Verifier._fast = False: the scan
                   prepared in this process after describing it, the aliasing tests' proposals registered
                   one by one after the candidates, Scan Context columns re-derived per pair; the ground
                   removal of then, remove_ground_rows), one process
  before+worker    the same with one registration worker process
  current          the current Verifier, one process
  current+worker   the current Verifier with one registration worker process (Verifier(workers=1))
  current/threads2, current+worker/threads2
                   the current Verifier with small_gicp on two threads (its OpenMP sums may differ in the
                   last bits: compare the decisions)
  current/fine-all, current/threads2/fine-all
                   the same as current (current/threads2) but the fine GICP stage run on every candidate, also
                   those whose coarse stage ends off the stream's own pose (LoopDetector.off_pose_margin_m =
                   None, how it ran before; with --poses): same decisions expected, see docs/loops.md
  current+worker/serial-lanes
                   the same, but the lane-shifted alternatives of the aliasing tests registered one by
                   one in this process (how they ran before they went through Verifier.refine_many)

Frames before `--start` are added without searching (prepared and stored only: the database a
revisit needs, without registering it); the `--frames` frames from `--start` on are timed. The
passes run in lockstep, each frame fed to every detector in turn (the order rotating), so that a
change in the machine's load hits every pass alike. Per
pass it prints the wall time and the CPU time per add() (this process, all threads, plus the
workers' processes), scans/s and the ratio to the sensor's 10 Hz rate, the share of the wall time
spent describing, preparing, registering the candidates and registering the lane-shifted
alternatives (aliasing tests), then the speed-up of every pass over `previous` (wall and CPU) and
whether the accepted loops agree (the worker passes must equal `current` exactly; `previous` within
the registration's noise). With both worker passes it prints the lane alternatives' time per add()
of one over the other and whether every candidate's fitness, pose and decision are identical.
With `before` or `before+worker` it prints current / before and current+worker / before+worker: the
wall and CPU ratios and on how many adds every candidate's and proposal's match, fitness, pose bits,
reason and alternative fitness are identical (they must be: the overlap changes no number). With a
worker on the overlapped path the scan is prepared in the worker while this process describes it,
so the `prepare` share is the time this process waits for it.
torch and numba run one thread in every pass. The CPU model and the load average are printed:
other jobs on the cores slow every wall-time figure down, and the CPU time is then the better
estimate of an idle machine.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

SENSOR_HZ = 10.0
#: pass name -> Verifier keyword arguments
PASSES = {
    "previous": {"convergence_deg": 0.1, "convergence_m": 0.001},
    "previous2": {"convergence_deg": 0.1, "convergence_m": 0.001, "num_threads": 2},
    "before": {},
    "before+worker": {"workers": 1},
    "current": {},
    "current+worker": {"workers": 1},
    "current+worker/serial-lanes": {"workers": 1},
    "current/threads2": {"num_threads": 2},
    "current+worker/threads2": {"workers": 1, "num_threads": 2},
    "current/register-all": {},
    "current+worker/register-all": {"workers": 1},
    "current/fine-all": {},
    "current/threads2/fine-all": {"num_threads": 2},
}
#: passes whose lane-shifted alternatives run one by one in this process (lanes_one_by_one)
SERIAL_LANES = {"current+worker/serial-lanes"}
#: passes on the path before the overlap (Verifier._fast = False); the other passes run the current path
BEFORE = {"previous", "previous2", "before", "before+worker"}
#: passes that register every candidate, also those the own-pose test rules out unregistered (with --poses)
REGISTER_ALL = {"current/register-all", "current+worker/register-all"}
#: passes that run the fine stage on every candidate, also those whose coarse stage ends off the stream's own pose
#: (LoopDetector.off_pose_margin_m = None; with --poses)
FINE_ALL = {"current/fine-all", "current/threads2/fine-all"}


def lanes_one_by_one(verifier, query, match, t_match_query, settings):
    """The aliasing tests' lane alternatives as they ran before the batched path: each seed registered
    here with register_from, then its shared fitness (the same numbers, without the workers)."""
    from orchnet.loops import aliasing

    out = []
    for label, seed in aliasing.lane_shift_seeds(t_match_query, settings.row_spacing, settings.lane_shifts):
        _, t = aliasing.register_from(verifier, query, match, seed)
        ref, fit = aliasing.shared_fitness(verifier, query, match, t_match_query, t)
        out.append(aliasing.Alternative(fitness=fit, relative_pose=t, label=label, reference=ref))
    return out


def remove_ground_rows(points: np.ndarray, cell: float = 2.0, height: float = 0.3) -> np.ndarray:
    """verify.remove_ground as it was before the overlap (the cells' minimum over (N, 2) rows, ten times slower
    than per column; the same points), used by the BEFORE passes."""
    ij = np.floor(points[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    zmin = np.full(int(key.max()) + 1, np.inf)
    np.minimum.at(zmin, key, points[:, 2])
    return points[points[:, 2] > zmin[key] + height]


def cpu_model() -> str:
    """lscpu's 'Model name' (or 'unknown CPU')."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown CPU"
    return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.strip().startswith("Model name:")), "?")


def set_threads(n: int) -> None:
    """torch's and numba's threads. numba first: launching its threading layer resets the OpenMP thread
    count torch reads (torch then ran 2 threads in the '1 thread' passes, which under load made a
    descriptor 50 ms instead of 3)."""
    import numba
    import torch

    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(n)
    if torch.get_num_threads() != n:
        raise SystemExit(f"torch runs {torch.get_num_threads()} threads, expected {n}")


class Pass:
    """One detector of the comparison, fed the same scans as the others, frame by frame."""

    def __init__(self, args: argparse.Namespace, name: str, spent_now: dict) -> None:
        from orchnet.loops import LoopDetector
        from orchnet.loops.verify import Verifier

        self.name = name
        self.ver = Verifier(**PASSES[name])
        self.ver._fast = name not in BEFORE
        self.det = LoopDetector.from_checkpoint(
            args.checkpoint, verify=True, top_k=args.top_k, window=args.window, verifier=self.ver
        )
        self.det.skip_out_of_reach = name not in REGISTER_ALL
        if name in FINE_ALL:
            self.det.off_pose_margin_m = None
        self.spent = {"describe": 0.0, "prepare": 0.0, "register": 0.0, "lanes": 0.0}
        self.counting = False
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.loops: list[list] = []
        self.decisions: list[list] = []  # every candidate of every add(): match, fitness, pose bytes, reason
        self.full: list[list] = []  # every candidate and proposal of every add(), every field, and the loops
        self.proposals = 0
        self.lane_calls = 0
        self.serial_lanes = name in SERIAL_LANES
        self.regs = 0
        self.worker_cpu = 0.0
        self.shared = None
        self._spent_now = spent_now  # the lane-shift timer (a module function) charges the active pass

        depth: dict[str, int] = {}

        def timed(key, fn):
            def wrapped(*a, **k):
                depth[key] = depth.get(key, 0) + 1  # a timed call inside another of the same part counts once
                t0 = time.perf_counter()
                try:
                    return fn(*a, **k)
                finally:
                    depth[key] -= 1
                    if self.counting and depth[key] == 0:
                        self.spent[key] += time.perf_counter() - t0

            return wrapped

        start_prepare = self.ver.prepare_async

        def prepare_async(points):
            # the scan's preparation as this process sees it: handing it over, then waiting for (or making) it
            pending = start_prepare(points)
            pending.result = timed("prepare", pending.result)
            return pending

        # time the parts by wrapping the detector's collaborators (same calls, same order)
        self.det._describer = timed("describe", self.det._describer)
        self.ver.prepare_async = timed("prepare", prepare_async)
        self.ver.register_many = timed("register", self.ver.register_many)
        self.ver.register_many_with = timed("register", self.ver.register_many_with)

    def _add(self, points: np.ndarray, pose: np.ndarray | None = None) -> list:
        """det.add, with the ground removal of before the overlap on the BEFORE passes (they prepare here)."""
        from orchnet.loops import verify

        current = verify.remove_ground
        if self.name in BEFORE:
            verify.remove_ground = remove_ground_rows
        try:
            return self.det.add(points, pose=pose)
        finally:
            verify.remove_ground = current

    def warm(self, points: np.ndarray, pose: np.ndarray | None = None) -> None:
        """Add a frame without searching (stored for later frames, nothing registered)."""
        self.det.search = lambda d, frame: []
        try:
            self._add(points, pose)
        finally:
            del self.det.search

    def start(self, frame: int) -> None:
        self.det._sync_index(frame)  # the frames that left the window enter the index before the clock starts
        pool = self.ver.pool
        if pool is not None:
            self.worker_cpu = -pool.cpu_seconds()  # waits until the worker has built every pushed scan
        self.counting = True

    def add(self, points: np.ndarray, pose: np.ndarray | None = None) -> None:
        self._spent_now["pass"] = self
        t0, c0 = time.perf_counter(), time.process_time()
        out = self._add(points, pose)
        self.wall.append(time.perf_counter() - t0)
        self.cpu.append(time.process_time() - c0)
        self.regs += sum(c.fitness is not None for c in self.det.last_candidates)
        self.loops.append([(c.match, c.fitness) for c in out])
        self.decisions.append(
            [
                (c.match, c.fitness, None if c.relative_pose is None else c.relative_pose.tobytes(), c.reason)
                for c in self.det.last_candidates
            ]
        )
        # the proposals too, and every field a decision sets (current / before must agree on all of them)
        self.full.append(
            [
                (
                    c.match,
                    c.source,
                    c.fitness,
                    None if c.relative_pose is None else c.relative_pose.tobytes(),
                    c.accepted,
                    c.reason,
                    c.alternative_fitness,
                    c.confirmed_at,
                )
                for c in self.det.last_candidates + self.det.last_proposals
            ]
            + [("loop", c.query, c.match) for c in out]
        )
        self.proposals += len(self.det.last_proposals)

    def finish(self) -> dict:
        pool = self.ver.pool
        if pool is not None:
            self.worker_cpu += pool.cpu_seconds()
            self.shared = (pool.worker_tasks, pool.caller_tasks)
        self.ver.close()
        return {
            "wall": np.array(self.wall),
            "cpu": np.array(self.cpu),
            "worker_cpu": self.worker_cpu,
            "spent": self.spent,
            "loops": self.loops,
            "decisions": self.decisions,
            "full": self.full,
            "proposals": self.proposals,
            "lane_calls": self.lane_calls,
            "regs": self.regs,
            "shared": self.shared,
        }


def run(scans: list, args: argparse.Namespace, names: list[str], poses: list | None = None) -> tuple[dict, int, int]:
    """Every pass over the same scans in lockstep (the order rotating per frame, so that a change of
    the machine's load hits every pass alike): {name: result}, the first timed frame, the window."""
    import orchnet.loops.aliasing as aliasing

    set_threads(1)
    active: dict = {}
    passes = [Pass(args, name, active) for name in names]
    window = passes[0].det.window
    start = max(window + 1, args.start)
    if len(scans) <= start:
        raise SystemExit(f"{len(scans)} frames; need more than the first timed one, {start}")
    lanes = aliasing.lane_alternatives

    def timed_lanes(*a, **k):
        p = active.get("pass")
        fn = lanes_one_by_one if p is not None and p.serial_lanes else lanes
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            if p is not None and p.counting:
                p.spent["lanes"] += time.perf_counter() - t0
                p.lane_calls += 1

    aliasing.lane_alternatives = timed_lanes
    try:
        poses = poses if poses is not None else [None] * len(scans)
        for i in range(start):
            for p in passes:
                p.warm(scans[i], poses[i])
        for p in passes:
            p.start(start)
        for i in range(start, len(scans)):
            k = i % len(passes)
            for p in passes[k:] + passes[:k]:
                p.add(scans[i], poses[i])
        return {p.name: p.finish() for p in passes}, start, window
    finally:
        aliasing.lane_alternatives = lanes
        for p in passes:
            p.ver.close()


def report(name: str, r: dict) -> None:
    w = r["wall"]
    total = w.sum()
    cpu = (r["cpu"].sum() + r["worker_cpu"]) / len(w)
    rate = len(w) / total
    shared = "" if r["shared"] is None else f"; tasks worker/caller {r['shared'][0]}/{r['shared'][1]}"
    print(
        f"  {name:15s}: wall {1e3 * w.mean():6.1f} ms/add (median {1e3 * np.median(w):.1f}) -> {rate:5.1f} scans/s "
        f"= {rate / SENSOR_HZ:.2f}x the sensor; CPU {1e3 * cpu:6.1f} ms/add "
        f"(workers {1e3 * r['worker_cpu'] / len(w):.1f}) -> {1 / cpu:5.1f} scans/s per core; shares "
        + ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in r["spent"].items())
        + f"; {1e3 * r['spent']['register'] / max(r['regs'], 1):.1f} ms wall a candidate; lanes "
        + f"{1e3 * r['spent']['lanes'] / len(w):.1f} ms/add over {r['lane_calls']} calls{shared}"
    )


def speedup(before: dict, after: dict) -> str:
    """'wall X -> Y ms/add = Rx faster (A -> B scans/s)' of two passes' results over the same adds."""
    n, wb, wa = len(after["wall"]), before["wall"], after["wall"]
    return (
        f"wall {1e3 * wb.mean():.1f} -> {1e3 * wa.mean():.1f} ms/add = {wb.sum() / wa.sum():.2f}x faster "
        f"({n / wb.sum():.1f} -> {n / wa.sum():.1f} scans/s)"
    )


def same_decisions(a: list, b: list) -> int:
    """How many add() calls differ in any candidate's match, fitness, pose bits or reason (0: identical)."""
    return sum(x != y for x, y in zip(a, b)) + abs(len(a) - len(b))


def variant_pairs(res: dict, names, suffix: str):
    """(pass, variant, its results, the variant's) for each variant pass in `names` that ran beside the pass it
    varies (the variant's name without `suffix`)."""
    for name in names:
        skip = name.replace(suffix, "")
        if name in res and skip in res:
            yield skip, name, res[skip], res[name]


def compare_loops(a: list, b: list) -> tuple[int, int, float]:
    """(frames whose accepted matches agree, frames with loops in either, max |fitness difference| over agreeing)."""
    agree = with_loops = 0
    worst = 0.0
    for x, y in zip(a, b):
        if not (x or y):
            continue
        with_loops += 1
        if [m for m, _ in x] == [m for m, _ in y]:
            agree += 1
            worst = max([worst] + [abs(f - g) for (_, f), (_, g) in zip(x, y)])
    return agree, with_loops, worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None, help="default: simulate the tiny orchard")
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped model")
    ap.add_argument("--start", type=int, default=0, help="first timed frame (default: the first after the window)")
    ap.add_argument("--frames", type=int, default=200, help="timed frames from --start on")
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--window", type=int, default=None, help="default: the checkpoint's gt.window")
    ap.add_argument("--passes", nargs="+", default=["previous", "current", "current+worker"], choices=list(PASSES))
    ap.add_argument(
        "--poses",
        action="store_true",
        help="give add() the dataset's poses (what `orchnet detect --dataset` does): the odometry and own-pose tests",
    )
    args = ap.parse_args()

    from orchnet.data import load_sequence

    tmp = None
    dataset = args.dataset
    if dataset is None:
        from orchnet.sim import simulate

        tmp = tempfile.TemporaryDirectory()
        dataset = simulate(Path(tmp.name), preset="tiny", season="autumn", seed=0)["autumn"]
    seq = load_sequence(dataset)
    from orchnet.loops.detector import _resolve_checkpoint

    window = args.window
    if window is None:
        from orchnet.inference import load_model

        window = load_model(_resolve_checkpoint(args.checkpoint))[1].gt.window
    args.window = window
    n = min(len(seq), max(args.start, window + 1) + args.frames)
    scans = [seq.scan(i) for i in range(n)]  # read first: disk time is not the detector's
    poses = [np.asarray(seq.poses[i], dtype=np.float64) for i in range(n)] if args.poses else None
    load0 = os.getloadavg()
    print(f"detector speed on {dataset}, frames 0..{n - 1}, top_k {args.top_k}; {cpu_model()}, {os.cpu_count()} cores")
    print(f"load average at the start {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    print(f"  add() {'with the dataset poses' if poses is not None else 'without poses'}")
    res, start, window = run(scans, args, args.passes, poses)
    first = res[args.passes[0]]
    print(
        f"  {len(first['wall'])} timed add() calls per pass (frames {start}..{n - 1}; frames before {start} stored "
        f"without searching), {first['regs']} candidates registered, window {window}; passes in lockstep"
    )
    for name, r in res.items():
        report(name, r)
    base = "previous" if "previous" in res else args.passes[0]
    b = res[base]
    for name, r in res.items():
        if name == base:
            continue
        agree, with_loops, worst = compare_loops(r["loops"], b["loops"])
        cb, cr = b["cpu"].sum() + b["worker_cpu"], r["cpu"].sum() + r["worker_cpu"]
        print(
            f"  {name} / {base}: wall {b['wall'].sum() / r['wall'].sum():.2f}x faster, CPU {cb / cr:.2f}x less; "
            f"same accepted loops on {agree} of the {with_loops} frames with loops (largest fitness difference "
            f"{worst:.2e})"
        )
    if base != "current" and "current" in res and "current+worker" in res:
        c, w = res["current"], res["current+worker"]
        agree, with_loops, worst = compare_loops(w["loops"], c["loops"])
        print(
            f"  current+worker / current: wall {c['wall'].sum() / w['wall'].sum():.2f}x faster; same accepted loops "
            f"on {agree} of the {with_loops} frames with loops (largest fitness difference {worst:.2e})"
        )
    if "current+worker" in res and "current+worker/serial-lanes" in res:
        w, s = res["current+worker"], res["current+worker/serial-lanes"]
        lw, ls = w["spent"]["lanes"], s["spent"]["lanes"]
        n = len(w["wall"])
        print(
            f"  lane alternatives, batched (current+worker) / one by one (current+worker/serial-lanes): "
            f"{1e3 * lw / n:.1f} / {1e3 * ls / n:.1f} ms/add = {ls / max(lw, 1e-12):.2f}x faster "
            f"({w['lane_calls']} / {s['lane_calls']} calls); whole add() {s['wall'].sum() / w['wall'].sum():.2f}x "
            f"faster; candidates identical on {n - same_decisions(w['decisions'], s['decisions'])} of {n} adds"
        )
    for new_name, old_name in (("current", "before"), ("current+worker", "before+worker")):
        if new_name in res and old_name in res:
            r, b = res[new_name], res[old_name]
            n = len(r["wall"])
            differ = same_decisions(r["full"], b["full"])
            cb, cr = b["cpu"].sum() + b["worker_cpu"], r["cpu"].sum() + r["worker_cpu"]
            print(
                f"  {new_name} / {old_name} (overlapped path / the path before it): wall "
                f"{1e3 * b['wall'].mean():.1f} -> {1e3 * r['wall'].mean():.1f} ms/add = "
                f"{b['wall'].sum() / r['wall'].sum():.2f}x faster ({n / b['wall'].sum():.1f} -> "
                f"{n / r['wall'].sum():.1f} scans/s), CPU {cb / cr:.2f}x less; every candidate and proposal "
                f"(match, fitness, pose bits, reason, alternative fitness) and every loop identical on "
                f"{n - differ} of {n} adds ({r['proposals']} proposals)"
            )
    if "current" in res:
        for name, r in res.items():
            if name.startswith("current+"):
                differ = same_decisions(r["decisions"], res["current"]["decisions"])
                print(
                    f"  {name} / current: every candidate's fitness, pose bits and reason identical on "
                    f"{len(r['wall']) - differ} of {len(r['wall'])} adds"
                )
    for name in ("current/threads2", "current+worker/threads2"):
        if name in res and "current" in res:
            a, b = res[name]["decisions"], res["current"]["decisions"]
            same = sum(
                len(x) == len(y) and all((p[0], p[3]) == (q[0], q[3]) for p, q in zip(x, y, strict=True))
                for x, y in zip(a, b)
            )
            fit = [
                abs(p[1] - q[1]) for x, y in zip(a, b) for p, q in zip(x, y) if p[1] is not None and q[1] is not None
            ]
            print(
                f"  {name} / current: every candidate's match and decision (reason) the same on {same} of "
                f"{len(a)} adds; largest fitness difference {max(fit, default=0.0):.2e}"
            )
    for skip, name, r, a in variant_pairs(res, REGISTER_ALL, "/register-all"):
        n = len(r["wall"])
        agree, with_loops, worst = compare_loops(r["loops"], a["loops"])
        differ = sum(
            any(x != y for x, y in zip(dr, da) if x[1] is not None) for dr, da in zip(r["decisions"], a["decisions"])
        )
        print(
            f"  {skip} / {name} (out-of-reach candidates refused unregistered / all registered): "
            f"{speedup(a, r)}, {a['regs']} -> {r['regs']} candidates registered; same accepted "
            f"loops on {agree} of the {with_loops} frames with loops; every registered candidate identical on "
            f"{n - differ} of {n} adds"
        )
    for skip, name, r, a in variant_pairs(res, FINE_ALL, "/fine-all"):
        n = len(r["wall"])
        agree, with_loops, worst = compare_loops(r["loops"], a["loops"])
        # a decision: the candidate's match and the kind of its reason (the text before ':'; the figures in it
        # are the coarse stage's where the fine one was skipped)
        kind = lambda c: (c[0], None if c[3] is None else c[3].split(":")[0])  # noqa: E731
        same = sum([kind(c) for c in x] == [kind(c) for c in y] for x, y in zip(r["decisions"], a["decisions"]))
        moved = sum(c != d for x, y in zip(r["decisions"], a["decisions"]) for c, d in zip(x, y))
        print(
            f"  {skip} / {name} (off-pose candidates without their fine stage / every fine stage run): "
            f"{speedup(a, r)}; same accepted loops on {agree} of the {with_loops} frames with "
            f"loops; every candidate's match and decision the same on {same} of {n} adds ({moved} candidates "
            f"with another fitness or pose)"
        )
    load = os.getloadavg()
    print(f"load average now {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
