"""scripts/compare_benches.py: one method's R@1 in two benches, paired by seed and anchor."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from orchnet.evaluation.result import MethodResult, RetrievalResult

SCRIPT = Path(__file__).parents[1] / "scripts" / "compare_benches.py"


def _result(ranks: list[int]) -> RetrievalResult:
    r = np.asarray(ranks, dtype=np.int64)
    hit = float(np.mean(r == 1))
    return RetrievalResult(
        recall={1: hit},
        recall_1pct=hit,
        n_1pct=1,
        chance={1: 0.01},
        max_f1=0.0,
        curve=np.zeros(1),
        chance_curve=np.zeros(1),
        n_queries=len(r),
        window=10,
        n_frames=100,
        anchors=np.arange(len(r), dtype=np.int64) + 50,
        ranks=r,
    )


def _bench(folder: Path, per_seed: list[list[int]]) -> Path:
    runs = []
    for seed, ranks in enumerate(per_seed):
        m = MethodResult("pointnet", "orchnet", _result(ranks), None, None, seed=seed)
        m.new_orchard = _result(ranks)
        runs.append(m.to_dict(include_ranks=True))
    folder.mkdir()
    (folder / "bench.json").write_text(json.dumps({"runs": runs}))
    return folder


def test_difference_and_interval_come_from_the_paired_queries(tmp_path):
    rng = np.random.default_rng(3)
    base = [list(rng.integers(1, 4, 40)) for _ in range(3)]
    other = [[1 if k % 2 else v for k, v in enumerate(b)] for b in base]  # every second query made a hit
    a, b = _bench(tmp_path / "a", base), _bench(tmp_path / "b", other)
    out = subprocess.run([sys.executable, SCRIPT, a, b], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    line = next(x for x in out.stdout.splitlines() if x.strip().startswith("same_season"))
    r1 = [[np.mean(np.asarray(x) == 1) for x in runs] for runs in (base, other)]
    want = 100 * (np.mean(r1[1]) - np.mean(r1[0]))
    diff = float(line.split("difference ")[1].split()[0])
    lo, hi = (float(v) for v in line.split("[")[1].split("]")[0].split(","))
    assert abs(diff - want) < 0.051 and lo <= diff <= hi and lo > 0  # the other is never worse on a query
    assert "3 seeds, 120 paired queries" in line


def test_a_folder_without_bench_json_is_one_error_line(tmp_path):
    out = subprocess.run([sys.executable, SCRIPT, tmp_path, tmp_path], capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.startswith("error: ") and "bench.json" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
