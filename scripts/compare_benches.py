"""R@1 of one method in two `orchnet bench` runs, with the paired bootstrap 95 % interval of the difference.

    python scripts/compare_benches.py BASE_DIR OTHER_DIR [--backbone pointnet] [--aggregator orchnet]

Both benches must share the test queries (same orchards, same anchor split) and training seeds, e.g. the
same bench with and without `--orchards N`: the runs are paired by training seed and the queries by
anchor id, as the bench pairs methods (orchnet.evaluation.stats).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from orchnet.evaluation.result import EXPERIMENT_KEYS, MethodResult
from orchnet.evaluation.stats import bootstrap_ci, by_method, mean_std, paired_differences


def load(folder: Path) -> list[MethodResult]:
    path = folder / "bench.json"
    try:
        data = json.loads(path.read_text())
        return [MethodResult.from_dict(r) for r in data["runs"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"error: {path}: expected an `orchnet bench` bench.json ({type(exc).__name__}: {exc})", file=sys.stderr)
        sys.exit(2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base", type=Path)
    ap.add_argument("other", type=Path)
    ap.add_argument("--backbone", default="pointnet")
    ap.add_argument("--aggregator", default="orchnet")
    args = ap.parse_args()
    key = (args.backbone, args.aggregator)
    base, other = load(args.base), load(args.other)
    print(f"{args.backbone} + {args.aggregator}: R@1 % mean over seeds; difference = other - base, 95 % interval")
    for exp in EXPERIMENT_KEYS:
        a, b = by_method(base, exp).get(key), by_method(other, exp).get(key)
        if not a or not b:
            continue
        diffs = paired_differences(b, a)
        if not diffs:
            print(f"  {exp}: no shared seeds and queries")
            continue
        ci = bootstrap_ci(diffs)
        ma, _ = mean_std([r.recall[1] for r in a.values()])
        mb, _ = mean_std([r.recall[1] for r in b.values()])
        lo, hi = (100 * ci[0], 100 * ci[1]) if ci else (float("nan"), float("nan"))
        n_q = sum(len(d) for d in diffs)
        print(
            f"  {exp}: base {100 * ma:.1f}, other {100 * mb:.1f}, difference {100 * (mb - ma):+.1f} "
            f"[{lo:+.1f}, {hi:+.1f}] over {len(diffs)} seeds, {n_q} paired queries"
        )


if __name__ == "__main__":
    main()
