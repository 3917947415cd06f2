"""Regenerate the measured examples in docs/ from the commands that produce them.

Each generated block sits between `<!-- docs_tables: NAME -->` and `<!-- /docs_tables: NAME -->`
in a Markdown file; this script runs the block's commands with the installed `orchnet` (on the
simulator's `tiny` orchard, seed 0) and rewrites the block, so a number in the docs is always
what the command prints today.

    python scripts/docs_tables.py            # rewrite the blocks
    python scripts/docs_tables.py --check    # exit 1 naming the blocks that are out of date
    python scripts/docs_tables.py --only scancontext-tiny
    python scripts/docs_tables.py --bench runs/bench-quick   # README's bench tables from that bench's output

The bench block is not rerun here (the full quick bench takes an hour or more): `--bench DIR`
copies the tables of `DIR/report.md`, written by `orchnet bench --out DIR`, into the README.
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


BLOCKS: dict[str, tuple[str, Callable[[Path], str]]] = {
    "scancontext-tiny": ("docs/evaluation.md", scancontext_tiny),
    "demo-tiny": ("docs/training.md", demo_tiny),
}


def replace_block(text: str, name: str, body: str) -> str:
    """`text` with the block NAME's body replaced; SystemExit if the markers are missing."""
    pattern = re.compile(
        rf"(<!-- docs_tables: {re.escape(name)} -->\n)(.*?)(<!-- /docs_tables: {re.escape(name)} -->)", re.S
    )
    if not pattern.search(text):
        raise SystemExit(f"no '<!-- docs_tables: {name} -->' ... '<!-- /docs_tables: {name} -->' block")
    return pattern.sub(lambda m: m.group(1) + body.rstrip() + "\n" + m.group(3), text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only report stale blocks (exit 1 if any)")
    ap.add_argument("--only", action="append", choices=sorted(BLOCKS), help="regenerate this block only")
    ap.add_argument("--bench", type=Path, help="copy this `orchnet bench --out` folder's tables into the README")
    ap.add_argument("--block", default="bench-quick", help="README block that --bench rewrites (default bench-quick)")
    args = ap.parse_args()
    stale = []
    if args.bench is not None:
        readme = REPO / "README.md"
        text = readme.read_text()
        new = replace_block(text, args.block, bench_block(args.bench, args.block))
        if new != text:
            readme.write_text(new)
            print(f"updated: README.md: {args.block}")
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
