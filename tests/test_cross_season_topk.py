"""scripts/cross_season_topk.py's top-k truth against a loop over every query."""

from __future__ import annotations

import numpy as np


def test_topk_truth_matches_a_loop(rng, load_script):
    f = load_script("scripts/cross_season_topk.py").topk_truth
    md, qd = rng.normal(size=(60, 8)), rng.normal(size=(25, 8))
    mxy, qxy = rng.uniform(0, 30, (60, 2)), rng.uniform(0, 30, (25, 2))
    mr, qr = rng.integers(0, 3, 60), rng.integers(0, 3, 25)
    for radius, k in ((3.0, 1), (6.0, 5), (40.0, 60)):
        hit, has = f(md, mxy, mr, qd, qxy, qr, radius, k)
        for i in range(25):
            true = [(np.linalg.norm(qxy[i] - mxy[j]) < radius) and qr[i] == mr[j] for j in range(60)]
            ranked = sorted(range(60), key=lambda j: (float(np.sum((qd[i] - md[j]) ** 2)), j))[:k]
            assert has[i] == any(true)
            assert hit[i] == any(true[j] for j in ranked)
    hit, has = f(md, mxy, mr, qd, qxy, qr, 40.0, 60)
    assert (hit == has).all() and has.any()  # every frame ranked: a true frame is always found
