"""Demo speed: the demo's simulation full-rate vs place-frames-only, and the whole `orchnet demo` from nothing.

In one run, on a fresh temporary folder: (1) simulate the preset's two seasons as the demo needs
them, only the place-recognition frames (`simulate(place_only=True)`), and (2) every sweep at full
rate (what the demo did before), after one warm-up cast so neither pays the caster's compilation;
prints the wall and CPU time of each and their ratio, and checks that the place frames' scan files
are the same bytes in both. Then (3) runs `orchnet demo --preset PRESET --runs <fresh folder>`
through the installed CLI with a fresh numba cache (as after a fresh install: it compiles the
caster) and prints each step's wall and CPU seconds from its metrics.json, the total and the CPU
model. Speeds are ratios measured in this run; other jobs on the machine inflate wall times, not
CPU times.

With --demo-only only (3) runs. To measure another version of the code in the same way (e.g. the
previous commit, unpacked with `git archive`), run this script with PYTHONPATH=<its src folder>.

Usage: python benchmarks/demo_speed.py [--preset quick] [--seed 0] [--no-demo] [--no-full] [--demo-only]
       [--warm-numba] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def cpu_model() -> str:
    """lscpu's 'Model name' (or the platform's processor string)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        out = ""
    for line in out.splitlines():
        if line.strip().startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    import platform

    return platform.processor() or "unknown CPU"


def timed(fn, *args, **kw) -> tuple[object, float, float]:
    """fn's result, wall seconds, CPU seconds (this process, all threads)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - w, time.process_time() - c


def simulation_both_ways(preset: str, seed: int, root: Path, full: bool) -> None:
    """Simulate the demo's seasons place-only and (with `full`) at full rate; print times and their ratio."""
    import numpy as np

    from orchnet.config import load_config
    from orchnet.sim import simulate
    from orchnet.sim.core import ScanCaster
    from orchnet.sim.orchard import build_layout, compile_scene
    from orchnet.sim.trajectory import make_trajectory

    sim = load_config(preset).sim
    lay = build_layout(sim.model_copy(update={"max_frames": 1}), seed)
    caster = ScanCaster(compile_scene(lay, "autumn"), sim, seed, make_trajectory(lay, "autumn", seed))
    caster.cast_batch(np.eye(4)[None], np.array([0]))  # compile (or load) the caster before timing
    runs = {}
    for kind, place_only in (("place frames only", True), ("full rate", False)):
        if kind == "full rate" and not full:
            continue
        folder = root / kind.replace(" ", "_")
        out, wall, cpu = timed(simulate, folder, preset, config=sim, seed=seed, progress=False, place_only=place_only)
        scans = sum(len(list((p / "scans").iterdir())) for p in out.values())
        runs[kind] = (out, wall, cpu, scans)
        per = 1e3 * cpu / scans
        print(f"  {kind:18s}: {scans:6d} sweeps cast, wall {wall:7.1f} s, CPU {cpu:7.1f} s ({per:.0f} CPU-ms a sweep)")
    if len(runs) == 2:
        (po, pw, pc, _), (fo, fw, fc, _) = runs["place frames only"], runs["full rate"]
        same = all(
            f.read_bytes() == (fo[s] / "scans" / f.name).read_bytes() for s in po for f in (po[s] / "scans").iterdir()
        )
        print(f"  ratio full rate / place frames only: wall {fw / pw:.2f}x, CPU {fc / pc:.2f}x")
        print(f"  place frames' scan files byte-identical in both: {'yes' if same else 'NO'}")


def whole_demo(preset: str, seed: int, root: Path, fresh_numba: bool) -> None:
    """Run `orchnet demo` from nothing (fresh --runs; fresh numba cache unless not fresh_numba) and print its times."""
    exe = str(Path(sys.executable).with_name("orchnet"))
    env = dict(os.environ)
    if fresh_numba:
        env["NUMBA_CACHE_DIR"] = str(root / "numba-cache")
    else:
        from orchnet.sim.core import warm_up

        print(f"  caster compiled (or loaded) by the install step's warm_up(): {warm_up():.1f} s, not counted")
    cmd = [exe, "demo", "--preset", preset, "--seed", str(seed), "--runs", str(root / "runs"), "--no-progress"]
    w0, t0 = time.perf_counter(), os.times()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall, t1 = time.perf_counter() - w0, os.times()
    if proc.returncode != 0:
        sys.exit(f"failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-2000:]}")
    cpu = (t1.children_user - t0.children_user) + (t1.children_system - t0.children_system)
    print("  " + proc.stdout.strip().replace("\n", "\n  "))  # its step lines and tables
    metrics = json.loads((root / "runs" / "latest" / "metrics.json").read_text())
    settings = metrics.get("settings", metrics)
    print(f"  steps (wall s): {json.dumps(settings.get('seconds'))}")
    print(f"  steps (CPU s):  {json.dumps(settings.get('cpu_seconds'))}")
    print(f"  whole demo: wall {wall:.1f} s, CPU {cpu:.1f} s (process start, compilation and imports included)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-demo", action="store_true", help="only compare the two simulations")
    ap.add_argument("--no-full", action="store_true", help="skip the full-rate simulation (no ratio)")
    ap.add_argument("--demo-only", action="store_true", help="skip both simulations: only the whole demo")
    ap.add_argument(
        "--warm-numba",
        action="store_true",
        help="run the demo with numba's usual cache, filled by orchnet.sim.core.warm_up() first (as an install "
        "step would), instead of a fresh cache that makes the demo compile the caster",
    )
    ap.add_argument("--keep", type=Path, default=None, help="work in this new folder and keep it")
    args = ap.parse_args()
    if args.keep is not None and args.keep.exists():
        ap.error(f"--keep {args.keep}: exists (pass a new folder)")
    root = Path(tempfile.mkdtemp(prefix="demo_speed-")) if args.keep is None else args.keep
    root.mkdir(parents=True, exist_ok=True)
    import orchnet

    print(f"orchnet demo speed, preset {args.preset}, seed {args.seed}, {cpu_model()}, {os.cpu_count()} cores")
    print(f"code: {Path(orchnet.__file__).parent}")
    try:
        if not args.demo_only:
            print("simulation (both seasons):")
            simulation_both_ways(args.preset, args.seed, root / "sim", not args.no_full)
        if not args.no_demo:
            what = "installed numba cache" if args.warm_numba else "fresh numba cache"
            print(f"orchnet demo from nothing (fresh --runs folder, {what}):")
            whole_demo(args.preset, args.seed, root, not args.warm_numba)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    load = os.getloadavg()[0]
    print(f"load average at the end: {load:.1f} (wall times are inflated when it exceeds {os.cpu_count()})")


if __name__ == "__main__":
    main()
