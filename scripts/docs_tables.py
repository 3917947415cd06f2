"""Regenerate the measured examples in docs/ from the commands that produce them.

Each generated block sits between `<!-- docs_tables: NAME -->` and `<!-- /docs_tables: NAME -->`
in a Markdown file; this script runs the block's commands with the installed `orchnet` (on the
simulator's `tiny` orchard, seed 0) and rewrites the block, so a number in the docs is always
what the command prints today.

    python scripts/docs_tables.py            # rewrite the blocks
    python scripts/docs_tables.py --check    # exit 1 naming the blocks that are out of date
    python scripts/docs_tables.py --only scancontext-tiny
    python scripts/docs_tables.py --bench runs/bench-quick   # README's bench tables from that bench's output
    python scripts/docs_tables.py --targets OUT1 OUT2 ...     # the "how hard" tables from sim_ablation --train runs
    python scripts/docs_tables.py --ablation OUT1 OUT2 ...    # docs/sim.md's one-factor ablation table

The bench block is not rerun here (the full quick bench takes an hour or more): `--bench DIR`
copies the tables of `DIR/report.md`, written by `orchnet bench --out DIR`, into the README.
Likewise `--targets` builds the README's and docs/sim.md's "how hard is the orchard" tables from the
`results.jsonl` of `benchmarks/sim_ablation.py --train STEPS --cross summer --out OUT` runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ORCHNET = str(Path(sys.executable).with_name("orchnet"))


def run(*args: str, cwd: Path) -> str:
    """stdout of `orchnet ARGS` run in `cwd` (raises with stderr when it fails)."""
    env = {**os.environ, "COLUMNS": "100"}
    proc = subprocess.run([ORCHNET, *args], capture_output=True, text=True, cwd=cwd, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"orchnet {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    # progress bars print their last state when stdout is not a terminal: not part of the result
    bar = re.compile(r"\d+/\d+\s+\d+:\d\d:\d\d")
    return "\n".join(line.rstrip() for line in proc.stdout.splitlines() if not bar.search(line)) + "\n"


def _tiny(work: Path) -> Path:
    if not (work / "sim" / "autumn").is_dir():
        run("simulate", "--out", "sim", "--preset", "tiny", "--seed", "0", cwd=work)
    return work / "sim"


def _pct(v: float) -> str:
    return f"{100 * v:.1f}"


def scancontext_tiny(work: Path) -> str:
    """eval-scancontext on the tiny autumn run: the table at 30 m and R@1 / R@1% at 80 and 30 m, random baseline."""
    _tiny(work)
    table = run("eval-scancontext", "--dataset", "sim/autumn", "--max-radius", "30", cwd=work)
    res = {
        r: json.loads(run("eval-scancontext", "--dataset", "sim/autumn", "--max-radius", str(r), "--json", cwd=work))
        for r in (80, 30)
    }
    import numpy as np

    n = res[80]["n_frames"]
    np.save(work / "random.npy", np.random.default_rng(0).normal(size=(n, 256)).astype(np.float32))
    rnd = json.loads(
        run("eval-descriptors", "--descriptors", "random.npy", "--dataset", "sim/autumn", "--json", cwd=work)
    )
    a = res[80]
    gt = a["meta"]["gt"]
    lines = [
        f"The simulator's `tiny` autumn run (seed 0: {n} frames, r_th {gt['r_th']:g} m, window {gt['window']} "
        f"from its meta.yaml, {a['n_queries']} anchors), Scan Context with a 30 m radius:",
        "",
        "```",
        "$ orchnet simulate --out sim --preset tiny --seed 0",
        "$ orchnet eval-scancontext --dataset sim/autumn --max-radius 30",
        table.rstrip(),
        "```",
        "",
        "| Scan Context radius | recall@1 [%] | recall@1% [%] | chance @1 / @1% [%] |",
        "|---|---|---|---|",
    ]
    for r, v in res.items():
        lines.append(
            f"| {r} m | {_pct(v['recall']['1'])} | {_pct(v['recall_1pct'])} | "
            f"{_pct(v['chance']['1'])} / {_pct(v['chance']['1pct'])} |"
        )
    lines.append(
        f"| random 256-d descriptors (`eval-descriptors`) | {_pct(rnd['recall']['1'])} | "
        f"{_pct(rnd['recall_1pct'])} | {_pct(rnd['chance']['1'])} / {_pct(rnd['chance']['1pct'])} |"
    )
    lines.append("")
    lines.append("Random descriptors score at chance, as they must.")
    return "\n".join(lines)


def demo_tiny(work: Path) -> str:
    """`orchnet demo --preset tiny`: its report table (same season and cross season)."""
    runs = work / "demo_runs"
    run("demo", "--preset", "tiny", "--runs", str(runs), "--no-progress", cwd=work)
    report = (runs / "latest" / "report.md").read_text()
    # the report's own title goes; its sections become sub-headings of the docs page
    lines = [line for line in report.strip().splitlines() if not line.startswith("# ")]
    lines = [("###" + line[2:]) if line.startswith("## ") else line for line in lines]
    return "\n".join(
        [
            "```",
            "$ orchnet demo --preset tiny",
            "```",
            "",
            "\n".join(lines).strip(),
            "",
            "(`runs/latest/report.md` of that command.)",
        ]
    )


def bench_block(bench_dir: Path, block: str = "bench-quick") -> str:
    """The tables of `orchnet bench`'s report.md in BENCH_DIR, with the run's command, size and cost."""
    data = json.loads((bench_dir / "bench.json").read_text())
    if data.get("complete") is not True:
        done = data.get("runs_done", len(data.get("runs", [])))
        asked = data.get("runs_requested", "?")
        why = (
            "does not say it is complete (written by an older orchnet)"
            if "complete" not in data
            else f"is an unfinished bench ({done} of {asked} requested runs)"
        )
        raise SystemExit(
            f"error: {bench_dir / 'bench.json'}: {why}; README tables are built from a complete bench only: "
            f"rerun the same `orchnet bench` command with --out {bench_dir} (finished runs are reused)"
        )
    report = (bench_dir / "report.md").read_text().split("\n## Timing")[0]  # per-run timing and settings stay there
    lines = [line for line in report.strip().splitlines() if not line.startswith("# ")]
    lines = [("###" + line[2:]) if line.startswith("## ") else line for line in lines]
    runs = data["runs"]
    trained = [r for r in runs if r.get("backbone") != "none"]
    seconds = sum(float(r.get("train_seconds", 0.0) or 0.0) for r in trained)
    settings = data["settings"]
    return "\n".join(
        [
            f"Training seeds {settings['training_seeds']}, one shared anchor split (seed {settings['split_seed']}); "
            f"{len(trained)} trained runs, {seconds / 60:.0f} min of training in all "
            f"(`{bench_dir.name}/bench.json`).",
            "",
            "\n".join(lines).strip(),
            "",
            f"(`{bench_dir.name}/report.md`, copied by `python scripts/docs_tables.py --bench {bench_dir}"
            + ("" if block == "bench-quick" else f" --block {block}")
            + "`.)",
        ]
    )


def _layout_name(r: dict) -> str:
    """'quick, 4 rows × 60 m' (the preset's layout unless the run named one), with the frame limit."""
    from orchnet.config import load_config

    sim = load_config(r["preset"]).sim
    if r.get("layout", "preset") != "preset":
        rows, length = r["layout"].lower().split("x")
        name = f"long rows, {rows} × {float(length):g} m (`{r['preset']}` settings)"
    else:
        name = f"{r['preset']}, {sim.rows} rows × {sim.row_length_m:g} m"
    if r.get("max_frames"):
        name += f", first {r['max_frames']:,} frames"
    return name


def targets_block(dirs: list[Path]) -> str:
    """Scan Context at 15 / 80 m and the trained PointNet + ORCHNet against chance, per layout, both seasons."""
    rows = []
    for d in dirs:
        for line in (d / "results.jsonl").read_text().splitlines():
            r = json.loads(line)
            if r["variant"] == "full" and "learned_r1" in r:
                rows.append(r)
    if not rows:
        raise SystemExit(f"no trained 'full' rows in {', '.join(str(d / 'results.jsonl') for d in dirs)}")

    def ratio(v: float, chance: float) -> str:
        return f"{v / chance:.1f}×" if chance > 0 else "-"

    steps = sorted({(r.get("train_config", "bench-cpu"), r.get("train_steps")) for r in rows})
    out = [
        "Same season (autumn; Scan Context over all anchors, the model over the 40 % test anchors):",
        "",
        "| layout | place frames | Scan Context 15 m | Scan Context 80 m | chance (SC) | training steps "
        "| PointNet + ORCHNet | chance (model) | model / chance |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def name(r: dict) -> str:
        # several training seeds on one layout: say which row is which
        same = [q for q in rows if _layout_name(q) == _layout_name(r) and q.get("preset") == r.get("preset")]
        return _layout_name(r) + (f", training seed {r.get('train_seed', 0)}" if len(same) > 1 else "")

    for r in rows:
        out.append(
            f"| {name(r)} | {r['n_frames']:,} | {_pct(r['sc15_r1'])} | {_pct(r['sc80_r1'])} | "
            f"{_pct(r['chance_r1'])} | {r.get('train_steps')} | "
            f"{_pct(r['learned_r1'])} ({r['learned_queries']:,} queries) | "
            f"{_pct(r['learned_chance_r1'])} | {ratio(r['learned_r1'], r['learned_chance_r1'])} |"
        )
    cross = [r for r in rows if "cross_learned_r1" in r]
    if cross:
        out += [
            "",
            "Cross season (the autumn-trained model and Scan Context on the summer run, all anchors):",
            "",
            "| layout | place frames | Scan Context 15 m | Scan Context 80 m | training steps | PointNet + ORCHNet "
            "| chance | model / chance |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in cross:
            out.append(
                f"| {name(r)} | {r['cross_n_frames']:,} | {_pct(r['cross_sc15_r1'])} | "
                f"{_pct(r['cross_sc80_r1'])} | {r.get('train_steps')} | "
                f"{_pct(r['cross_learned_r1'])} ({r['cross_learned_queries']:,} queries) "
                f"| {_pct(r['cross_learned_chance_r1'])} | "
                f"{ratio(r['cross_learned_r1'], r['cross_learned_chance_r1'])} |"
            )
    cmds = sorted(
        {
            "python benchmarks/sim_ablation.py --preset {p}{fast}{layout}{mf} --train {st} --train-config {tc}{cr} "
            "--only full --out OUT".format(
                p=r["preset"],
                fast=(" --fast --azimuth " + str(r["n_azimuth"])) if r.get("fast") else "",
                layout=f" --layout {r['layout']}" if r.get("layout", "preset") != "preset" else "",
                mf=f" --max-frames {r['max_frames']}" if r.get("max_frames") else "",
                st=r.get("train_steps"),
                tc=r.get("train_config", "bench-cpu"),
                cr=f" --cross {r['cross_season']}" if r.get("cross_season") else "",
            )
            for r in rows
        }
    )
    versions = sorted({str(r.get("generator_version", 2)) for r in rows})
    out += [
        "",
        f"Generator v{'/'.join(versions)}. Seed-0 orchard per layout; models trained with "
        + ", ".join(sorted({f"`{tc}`" for tc, _ in steps}))
        + " for the steps shown (8 anchors a step). `--fast` casts only the place-recognition frames "
        "(every sweep of the run at rate / keep_every, the same spacing and window), without motion "
        "distortion, at the azimuth steps shown. Commands "
        "(one OUT folder each):",
        "",
        "```",
        *cmds,
        "```",
        "",
        "(copied from each OUT/results.jsonl by `python scripts/docs_tables.py --targets "
        + " ".join(d.name for d in dirs)
        + "`.)",
    ]
    return "\n".join(out)


#: What each variant of benchmarks/sim_ablation.py changes, in table order (generator v2 = `full`).
ABLATION_ROWS = {
    "v1_all": "`v1_all`: every `v1_` factor below as in v1, on the v2 quick layout",
    "full": "**`full`: generator v2**",
    "v1_driving_line": "`v1_driving_line`: every pass on the lane centre at one speed",
    "v1_surround": "`v1_surround`: no undriven rows beyond the outer lanes",
    "v1_individuality": (
        "`v1_individuality`: heights U(2.5, 3.5) m, clumps ±20 %, spacing 0.9-1.2 m, 5 % gaps + 5 % replants"
    ),
    "v1_foliage_per_visit": "`v1_foliage_per_visit`: identical clumps on every visit",
    "v1_clutter": "`v1_clutter`: no movable objects",
    "v1_sensor_effects": "`v1_sensor_effects`: no beam divergence, no GNSS mast (motion distortion is off in `--fast`)",
    "v1_gnss": "`v1_gnss`: exact positions",
    "no_headland_structures": "`no_headland_structures`: no hedge, fence, windbreak, poles, shed",
    "canopy_x0.5": "`canopy_x0.5`: half the leaf area density",
    "canopy_x2": "`canopy_x2`: twice the leaf area density",
    "range_noise_0": "`range_noise_0`: no range noise, no base dropout",
    "range_noise_x2": "`range_noise_x2`: twice the range noise (6 cm)",
    "max_range_30m": "`max_range_30m`: the sensor sees 30 m instead of 100 m",
}


#: The one-factor variants of generator v3 (`full`): each v3 change reverted to v2, and one more setting.
ABLATION_V3_ROWS = {
    "v2_all": "`v2_all`: every v3 factor reverted to generator v2 (= generator v2)",
    "full": "**`full`: generator v3**",
    "v2_detection": "`v2_detection`: v2's soft range falloff instead of the lidar range equation with footprint fill",
    "v2_terrain": "`v2_terrain`: no micro-relief under the wheels (pitch and roll from the ground waves only)",
    "v2_neighbours": "`v2_neighbours`: no neighbouring blocks across the headlands",
    "v2_lane_clearance": "`v2_lane_clearance`: pass lines bounded by ±0.7 m only, not by the canopy",
    "neighbours_always": "`neighbours_always`: a neighbouring block at both row ends (chance 1 instead of 0.5)",
}


def ablation_block(
    dirs: list[Path], table: dict[str, str] | None = None, base: str = "generator v2", partial: bool = False
) -> str:
    """docs/sim.md's ablation table: Scan Context at 15 / 80 m and the learned model (mean ± std over its
    training seeds, each seed once: the last row of a variant and seed wins) per variant."""
    import numpy as np

    table = ABLATION_ROWS if table is None else table

    found: dict[str, dict] = {}
    learned: dict[str, dict[int, dict]] = {}
    for d in dirs:
        for line in (d / "results.jsonl").read_text().splitlines():
            r = json.loads(line)
            if r.get("preset", "quick") != "quick" or r.get("layout", "preset") != "preset":
                continue
            found.setdefault(r["variant"], r)
            if "learned_r1" in r:
                learned.setdefault(r["variant"], {})[int(r.get("train_seed", r.get("seed", 0)))] = r
    missing = [v for v in table if v not in found]
    if missing and partial and "full" in found:
        table = {k: v for k, v in table.items() if k in found}
    elif missing:
        raise SystemExit(f"no results for variant(s) {', '.join(missing)} in {', '.join(map(str, dirs))}")

    def stats(name: str) -> tuple[float, float, int] | None:
        runs = learned.get(name)
        if not runs:
            return None
        v = np.array([100 * r["learned_r1"] for r in runs.values()])
        return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, len(v)

    out = [
        f"| variant (one factor changed from {base}) | Scan Context R@1 15 m | Scan Context R@1 80 m "
        "| chance (SC) | PointNet + ORCHNet R@1 | training seeds | chance (model) | model − `full`, same seeds |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, text in table.items():
        r, st = found[name], stats(name)
        if st is None:
            model = "- | - | -"
            delta = ""
        else:
            mean, sd, n = st
            chance = next(iter(learned[name].values()))["learned_chance_r1"]
            model = (f"{mean:.1f} ± {sd:.1f}" if n > 1 else f"{mean:.1f}") + f" | {n} | {_pct(chance)}"
            base = learned.get("full", {})
            diffs = [100 * (learned[name][k]["learned_r1"] - base[k]["learned_r1"]) for k in learned[name] if k in base]
            delta = "" if name == "full" or not diffs else f"{np.mean(diffs):+.1f}"
        out.append(
            f"| {text} | {_pct(r['sc15_r1'])} | {_pct(r['sc80_r1'])} | {_pct(r['chance_r1'])} | {model} | {delta} |"
        )
    rows = [r for runs in learned.values() for r in runs.values()]
    steps = sorted({(r.get("train_config"), r.get("train_steps")) for r in rows})
    first = found["full"]
    out += [
        "",
        f"Quick layout (4 × 60 m), seed 0, autumn, `--fast` frames at {first.get('n_azimuth')} azimuth steps; "
        f"{first['n_queries']} Scan Context queries over all anchors; the model trained "
        + ", ".join(f"{st} steps with `{tc}`" for tc, st in steps)
        + " on each variant's own run and scored on its 40 % test anchors (one anchor split per variant, shared "
        "by its training seeds; mean ± std over the seeds; the change against `full` is the mean of the "
        "per-seed differences over the seeds both have). Copied from the OUT/results.jsonl files by "
        "`python scripts/docs_tables.py --ablation " + " ".join(d.name for d in dirs) + "`.",
    ]
    if missing and partial:
        out += ["", "Not measured yet: " + ", ".join(f"`{v}`" for v in missing) + "."]
    return "\n".join(out)


DEMO_NAMES = {
    "orchnet": "PointNet + ORCHNet",
    "scancontext-15m": "Scan Context 15 m (training-free, the networks' crop)",
    "scancontext-80m": "Scan Context 80 m (training-free, its published radius)",
}


def demo_block(run: Path) -> str:
    """The README's demo table from an `orchnet demo` run folder (its metrics.json): R@1 and R@1 % per method."""
    d = json.loads((run / "metrics.json").read_text())
    out = [
        "| Method | same season R@1 | same season R@1% | cross season R@1 | cross season R@1% |",
        "|---|---:|---:|---:|---:|",
    ]
    chance = None
    for r in d["results"]:
        name = DEMO_NAMES.get(r["aggregator"], f"{r['backbone']} + {r['aggregator']}")
        ss, cs = r["same_season"], r.get("cross_season") or {}
        cells = [_pct(ss["recall"]["1"]), _pct(ss["recall_1pct"])]
        cells += [_pct(cs["recall"]["1"]), _pct(cs["recall_1pct"])] if cs else ["-", "-"]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
        chance = chance or (ss["chance"], cs.get("chance"))
    if chance:
        sc, cc = chance
        cells = [_pct(sc["1"]), _pct(sc["1pct"])] + ([_pct(cc["1"]), _pct(cc["1pct"])] if cc else ["-", "-"])
        out.append("| *chance level* | " + " | ".join(f"*{c}*" for c in cells) + " |")
    sec = d["settings"].get("seconds", {})
    timed = {k: v for k, v in sec.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    steps = ", ".join(f"{k.replace('_', ' ')} {v:g} s" for k, v in timed.items())
    note = f"(Copied from the run's metrics.json by `python scripts/docs_tables.py --demo RUN`; its steps: {steps}.)"
    out += ["", note]
    return "\n".join(out)


LOCALIZE_FILTERS = (("amcl", "AMCL"), ("amcl_recovery", "AMCL + recovery"), ("amcl_orchnet", "AMCL + ORCHNet"))


def _fmt(v, unit: str = "", pct: bool = False) -> str:
    if v is None:
        return "never" if unit == " s" else "–"
    return f"{100 * v:.0f} %" if pct else f"{v:.2f}{unit}" if unit == " m" else f"{v:.1f}{unit}"


def localize_block(folder: Path) -> str:
    """docs/localize.md's v3 table: every `orchnet localize --json` output (*.json) in `folder`, one column a filter."""
    out = []
    for path in sorted(folder.glob("*.json")):
        d = json.loads(path.read_text())
        out += [
            f"`{path.stem}` ({d['odometry_mode']} odometry, {d['frames']} query frames, kidnapping at frame "
            f"{d['kidnap_at']}; verified proposals: {d['verification']['accepted']} of "
            f"{d['verification']['registrations']} registrations accepted):",
            "",
            "| metric | " + " | ".join(name for _, name in LOCALIZE_FILTERS) + " |",
            "|---|" + "---:|" * len(LOCALIZE_FILTERS),
        ]
        rows = [
            ("time localised (< 2 m)", "localized_share", "", True),
            ("localised after convergence", "localized_share_after_convergence", "", True),
            ("converged after", "converge_time_s", " s", False),
            ("largest jump from a localised estimate", "max_jump_m", " m", False),
            ("recovered after the kidnapping", "recovery_time_s", " s", False),
            ("ATE RMSE while tracking", "ate_rmse_tracking_m", " m", False),
            ("final error", "final_error_m", " m", False),
        ]
        for label, key, unit, pct in rows:
            cells = [_fmt(d[f].get(key), unit, pct) for f, _ in LOCALIZE_FILTERS]
            out.append(f"| {label} | " + " | ".join(cells) + " |")
        odo = d["odometry"]
        out += ["", f"(odometry alone: ATE RMSE {odo['ate_rmse_m']:.2f} m, final {odo['final_error_m']:.2f} m)", ""]
    out.append(f"(Copied from the JSON files by `python scripts/docs_tables.py --localize {folder.name}`.)")
    return "\n".join(out)


BLOCKS: dict[str, tuple[str, Callable[[Path], str]]] = {
    "scancontext-tiny": ("docs/evaluation.md", scancontext_tiny),
    "demo-tiny": ("docs/training.md", demo_tiny),
}


def crop_block(folder: Path) -> str:
    """docs/training.md's crop-ablation block: FOLDER/crop_table.md (scripts/crop_ablation.py) and its crops."""
    table = folder / "crop_table.md"
    if not table.is_file():
        raise SystemExit(f"{table}: no crop table (run scripts/crop_ablation.py ... --out {folder} first)")
    body = table.read_text().strip()
    rows = [line for line in body.splitlines() if line.startswith("| pointnet")]
    if not rows:
        raise SystemExit(f"{table}: expected rows of learned methods ('| pointnet + ...'), found none")
    crops = []
    for line in rows:
        crop = line.split("|")[2].strip()
        if crop not in crops:
            crops.append(crop)
    return (
        body
        + f"\n\nCrops: {', '.join(crops)} (copied from {folder.name}/crop_table.md by `python scripts/docs_tables.py "
        + "--crop OUT`, OUT the `scripts/crop_ablation.py --out` folder).\n"
    )


def detect_block(files: list[Path]) -> str:
    """docs/loops.md's detect-v3 block: one row per `orchnet detect --json` output (NAME.json: run NAME); the
    fitness threshold column is the scene-relative rule's factor where it was on, else the fixed threshold.
    "pose-wrong" counts loops off the runs' own (GNSS) poses by more than 1 m or 5 degrees (the JSON's
    metrics); "true" the same against a simulated run's true poses, from NAME.true.json beside it (the
    output of `python scripts/loop_pose_errors.py NAME.csv --dataset ... --json`; "-" when absent)."""

    def pct(v) -> str:
        return "-" if v is None else f"{100 * v:.1f} %"

    lines = [
        "| run | odometry (drift) | fitness threshold | frames | accepted | precision | loop recall (anchors) "
        "| pose-wrong (GNSS / true) | scans/s |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for f in files:
        try:
            d = json.loads(f.read_text())
        except (OSError, ValueError) as exc:
            raise SystemExit(f"{f}: not an `orchnet detect --json` output ({exc})") from None
        m = d.get("metrics")
        if not isinstance(m, dict) or "precision" not in m:
            raise SystemExit(f"{f}: no metrics (run detect on a dataset with poses)")
        drift = (d.get("aliasing") or {}).get("odometry_drift")
        odo = d.get("odometry", "dataset") + ("" if drift is None else f" ({drift:g})")
        false = m["accepted"] - m["true_positives"]
        prec = pct(m["precision"]) + (f" ({false} false)" if false else "")
        recall = f"{pct(m['recall'])} ({m['anchors_with_true_loop']:,} / {m['anchors']:,})"
        wrong = "-" if m.get("pose_wrong") is None else str(m["pose_wrong"])
        true_file = f.with_name(f.stem + ".true.json")
        if true_file.is_file():
            try:
                wrong += f" / {json.loads(true_file.read_text())['pose_wrong']}"
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise SystemExit(f"{true_file}: not a `loop_pose_errors.py --json` output ({exc})") from None
        rel, fixed = d.get("relative_threshold") or 0.0, d.get("threshold")
        thr = f"relative {rel:g}" if rel else ("-" if fixed is None else f"{fixed:g}")
        lines.append(
            f"| {f.stem} | {odo} | {thr} | {d['frames']:,} | {d['accepted']:,} | {prec} | {recall} | "
            f"{wrong} | {d['scans_per_s']:.1f} |"
        )
    return "\n".join(lines) + (
        "\n\n(one `orchnet detect --json` output per row, the file named after the run; copied by "
        "`python scripts/docs_tables.py --detect FILE...`.)\n"
    )


def peer_block(files: list[Path]) -> str:
    """The README's peer-slam block: the rows of `python benchmarks/peer_kiss_slam.py ... --json FILE` outputs."""
    lines = [
        "| dataset | system | ATE RMSE | share of path | loops accepted | wrong loops | seconds |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    reused = late = False
    for f in files:
        try:
            d = json.loads(f.read_text())
            name, n, length, rows = Path(d["dataset"]).name, d["sweeps"], d["path_length_m"], d["rows"]
            if d.get("seed") is not None:
                name = f"{name}, seed {d['seed']}"
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"{f}: not a `peer_kiss_slam.py --json` output ({exc})") from None
        for r in rows:
            reused = reused or bool(r.get("reused_from"))
            old_time = str(r.get("pose_time", "first point")).startswith("last point")
            late = late or old_time
            system = r["system"] + (" \\*" if r.get("reused_from") else "") + (" †" if old_time else "")
            lines.append(
                f"| {name} ({n:,} sweeps, {length:.0f} m) | {system} | {r['ate_m']:.3f} m | "
                f"{100 * r['ate_m'] / max(length, 1e-9):.2f} % | {r['loops_accepted']} | {r['loops_wrong']} | "
                f"{r['seconds']:.0f} |"
            )
    return "\n".join(lines) + (
        "\n\n(one `python benchmarks/peer_kiss_slam.py DATASET --json FILE` output per dataset; copied by "
        "`python scripts/docs_tables.py --peer FILE...`.)\n"
        + (
            "\n\\* the row of an earlier run of the same command on the same dataset (`--peer-from`): the peer's "
            "result does not depend on orchnet's code.\n"
            if reused
            else ""
        )
        + (
            "\n† scored with each sweep at its last point (kiss-icp's own pose time), one sweep period after the "
            "reference: the score before the sweep-time fix; the other rows take each sweep at its first point.\n"
            if late
            else ""
        )
    )


def replace_block(text: str, name: str, body: str) -> str:
    """`text` with the block NAME's body replaced; SystemExit if the markers are missing."""
    pattern = re.compile(
        rf"(<!-- docs_tables: {re.escape(name)} -->\n)(.*?)(<!-- /docs_tables: {re.escape(name)} -->)", re.S
    )
    if not pattern.search(text):
        raise SystemExit(f"no '<!-- docs_tables: {name} -->' ... '<!-- /docs_tables: {name} -->' block")
    return pattern.sub(lambda m: m.group(1) + body.rstrip() + "\n" + m.group(3), text)


def rewrite_block(doc: str, name: str, body: str) -> None:
    """Replace block NAME of REPO/doc with `body`, writing the file (and saying so) only when it changes."""
    path = REPO / doc
    text = path.read_text()
    new = replace_block(text, name, body)
    if new != text:
        path.write_text(new)
        print(f"updated: {doc}: {name}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only report stale blocks (exit 1 if any)")
    ap.add_argument("--only", action="append", choices=sorted(BLOCKS), help="regenerate this block only")
    ap.add_argument("--bench", type=Path, help="copy this `orchnet bench --out` folder's tables into the README")
    ap.add_argument("--block", default="bench-quick", help="README block that --bench rewrites (default bench-quick)")
    ap.add_argument(
        "--targets",
        type=Path,
        nargs="+",
        help="sim_ablation --train output folders: rewrite the sim-targets block of README.md and docs/sim.md",
    )
    ap.add_argument(
        "--ablation",
        type=Path,
        nargs="+",
        help="sim_ablation output folders (all variants between them): rewrite docs/sim.md's sim-ablation block",
    )
    ap.add_argument(
        "--ablation-v3",
        type=Path,
        nargs="+",
        help="sim_ablation output folders with the v3 variants: rewrite docs/sim.md's sim-ablation-v3 block",
    )
    ap.add_argument("--demo", type=Path, help="an `orchnet demo` run folder: rewrite the README's demo-quick block")
    ap.add_argument("--localize", type=Path, help="folder of `orchnet localize --json` outputs: docs/localize.md block")
    ap.add_argument("--crop", type=Path, help="a scripts/crop_ablation.py --out folder: docs/training.md crop block")
    ap.add_argument("--detect", type=Path, nargs="+", help="`orchnet detect --json` outputs: docs/loops.md block")
    ap.add_argument("--detect-block", default="detect-v3", help="docs/loops.md block that --detect rewrites")
    ap.add_argument("--peer", type=Path, nargs="+", help="peer_kiss_slam.py --json outputs: the README's peer-slam")
    args = ap.parse_args()
    stale = []
    if args.peer:
        rewrite_block("README.md", "peer-slam", peer_block(args.peer))
        return
    if args.detect:
        rewrite_block("docs/loops.md", args.detect_block, detect_block(args.detect))
        return
    if args.crop:
        rewrite_block("docs/training.md", "crop-ablation", crop_block(args.crop))
        return
    if args.localize:
        rewrite_block("docs/localize.md", "localize-v3", localize_block(args.localize))
        return
    if args.demo:
        rewrite_block("README.md", "demo-quick", demo_block(args.demo))
        return
    if args.ablation_v3:
        body = ablation_block(args.ablation_v3, ABLATION_V3_ROWS, "generator v3", partial=True).replace(
            "--ablation ", "--ablation-v3 "
        )
        rewrite_block("docs/sim.md", "sim-ablation-v3", body)
        return
    if args.ablation:
        rewrite_block("docs/sim.md", "sim-ablation", ablation_block(args.ablation))
        return
    if args.targets:
        body = targets_block(args.targets)
        for doc in ("README.md", "docs/sim.md"):
            rewrite_block(doc, "sim-targets", body)
        return
    if args.bench is not None:
        rewrite_block("README.md", args.block, bench_block(args.bench, args.block))
        return
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only or BLOCKS:
            doc, make = BLOCKS[name]
            path = REPO / doc
            text = path.read_text()
            new = replace_block(text, name, make(Path(tmp)))
            if new != text:
                stale.append(f"{doc}: {name}")
                if not args.check:
                    path.write_text(new)
    for s in stale:
        print(("stale: " if args.check else "updated: ") + s)
    if args.check and stale:
        sys.exit(1)


if __name__ == "__main__":
    main()
