"""Input pipeline speed: a training batch from the memory-mapped cache vs re-reading the raw scans.

Prints both times, measured in the same run on the same frames, and their ratio. Uses the simulated
tiny orchard (created in a temporary folder). Run: .venv/bin/python benchmarks/train_speed.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from orchnet.config import load_config
    from orchnet.data import load_sequence
    from orchnet.sim import simulate
    from orchnet.train.data import build_cache, frame_rng, sample_scan, to_input

    cfg = load_config("quick")
    with tempfile.TemporaryDirectory() as tmp:
        seq = load_sequence(simulate(Path(tmp) / "sim", preset="tiny", season="autumn", seed=0, progress=False)["autumn"])
        cache = build_cache(seq, cfg.model, Path(tmp) / "cache", progress=False)
        rng = np.random.default_rng(0)
        frames = rng.integers(0, len(seq), size=(20, 64))  # 20 steps of 64 inputs (8 anchors x (2 + 6))

        t0 = time.perf_counter()
        for batch in frames:
            np.stack([cache.input(int(i), rng, True) for i in batch])
        cached = (time.perf_counter() - t0) / len(frames)

        t0 = time.perf_counter()
        for batch in frames[:5]:
            np.stack([to_input(sample_scan(seq.scan(int(i)), cfg.model, frame_rng(int(i))), cfg.model, rng, True)
                      for i in batch])
        raw = (time.perf_counter() - t0) / 5

    print(f"batch of 64 PointNet inputs ({cfg.model.num_points} points): cached {1e3 * cached:.1f} ms, "
          f"from raw scans {1e3 * raw:.1f} ms -> cache is {raw / cached:.1f}x faster")


if __name__ == "__main__":
    main()
