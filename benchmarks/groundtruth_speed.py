"""Loop ground truth on 100k frames: KD-tree build vs an O(N^2) numpy reference, in one run.

The trajectory drives 10 parallel lanes 3.5 m apart five times over at 0.1 m a frame, the
densest case an orchard run produces (every frame has hundreds of neighbours within 10 m).
The O(N^2) reference is timed on a 10k-frame prefix and scaled by (100k/10k)^2.
"""

from __future__ import annotations

import time

import numpy as np

from orchnet.groundtruth import loop_ground_truth


def trajectory(n: int) -> tuple[np.ndarray, np.ndarray]:
    s = np.arange(n) * 0.1
    x = np.mod(s, 200.0)
    lane = np.floor(s / 200.0) % 10
    return np.c_[x, lane * 3.5, np.zeros(n)], lane.astype(np.int64)


def brute(positions: np.ndarray, rows: np.ndarray, r_th: float, window: int) -> int:
    count = 0
    for j in range(len(positions)):
        lo = max(0, j - window)
        d = np.linalg.norm(positions[:lo] - positions[j], axis=1)
        count += int(np.any((d < r_th) & (rows[:lo] == rows[j])))
    return count


def main() -> None:
    positions, rows = trajectory(100_000)
    t0 = time.perf_counter()
    gt = loop_ground_truth(positions, rows, r_th=10.0, window=600)
    t_kd = time.perf_counter() - t0
    n_small = 10_000
    t0 = time.perf_counter()
    brute(positions[:n_small], rows[:n_small], 10.0, 600)
    t_brute = (time.perf_counter() - t0) * (100_000 / n_small) ** 2
    pairs = sum(len(p) for p in gt.positives)
    print(f"frames: 100000  anchors: {len(gt.anchors)}  positive pairs: {pairs}")
    print(f"kd-tree ground truth: {t_kd:.2f} s")
    print(f"O(N^2) reference (extrapolated from {n_small} frames): {t_brute:.1f} s")
    print(f"speed-up: {t_brute / t_kd:.1f}x")


if __name__ == "__main__":
    main()
