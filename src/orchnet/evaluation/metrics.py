"""Retrieval metrics: recall@N from first-positive ranks, chance level, precision-recall and max-F1.

Everything here works on small per-query arrays; the distance work lives in `retrieval.py`.
"""

from __future__ import annotations

import math

import numpy as np

#: recall@N values reported as `RetrievalResult.recall` (paper, section IV-B).
TOP_N = (1, 5, 10, 25)
#: Length of the recall@N curve (N = 1 ... CURVE_MAX).
CURVE_MAX = 25


def n_1pct(n_frames: int, window: int) -> int:
    """N of recall@1%: max(1, round((n_frames - window) / 100)), halves rounded up."""
    return max(1, int(math.floor((n_frames - window) / 100.0 + 0.5)))


def recall_at(ranks: np.ndarray, n: int) -> float:
    """Share of queries whose first positive has rank <= n (ranks start at 1)."""
    ranks = np.asarray(ranks)
    if len(ranks) == 0:
        return float("nan")
    return float(np.mean(ranks <= n))


def recall_curve(ranks: np.ndarray, n_max: int = CURVE_MAX) -> np.ndarray:
    """(n_max,) recall@1 ... recall@n_max."""
    ranks = np.asarray(ranks)
    if len(ranks) == 0:
        return np.full(n_max, np.nan)
    counts = np.bincount(np.minimum(ranks, n_max + 1), minlength=n_max + 2)[1 : n_max + 1]
    return np.cumsum(counts) / len(ranks)


def _log_comb(n: np.ndarray, k: np.ndarray) -> np.ndarray:
    """log C(n, k) for 0 <= k <= n, elementwise, through log-gamma."""
    from scipy.special import gammaln  # imported here: scipy.special costs ~0.5 s at CLI start-up

    return gammaln(n + 1.0) - gammaln(k + 1.0) - gammaln(n - k + 1.0)


def chance_hit_probability(db_size: np.ndarray, n_pos: np.ndarray, n: int | np.ndarray) -> np.ndarray:
    """Per query, P(a uniformly random ranking puts a positive in the top n) = 1 - C(M-P, n) / C(M, n).

    `db_size` M and `n_pos` P are per-query integer arrays; n is capped at M. The ratio is the
    product of K = min(P, n) factors (1 - max(P, n) / (M - i)), i < K, summed in log space with
    log1p (relative error ~1e-15); queries with K > 4096 use log-gamma (scipy.special.gammaln).
    """
    m = np.asarray(db_size, dtype=np.float64)
    p = np.asarray(n_pos, dtype=np.float64)
    k = np.minimum(np.broadcast_to(np.asarray(n, dtype=np.float64), m.shape), m)
    out = np.zeros_like(m)
    # With fewer negatives than picks, some pick is always a positive: probability 1.
    out[(m - p < k)] = 1.0
    ok = (m - p >= k) & (m > 0) & (p > 0) & (k > 0)
    terms = np.minimum(p, k)
    factor = np.maximum(p, k)
    small = ok & (terms <= 4096)
    idx = np.nonzero(small)[0]
    log_ratio = np.zeros(len(idx))
    mi, ti, fi = m[idx], terms[idx], factor[idx]
    for i in range(int(ti.max()) if len(idx) else 0):
        live = ti > i
        log_ratio[live] += np.log1p(-fi[live] / (mi[live] - i))
    out[idx] = -np.expm1(log_ratio)
    big = np.nonzero(ok & ~small)[0]
    if len(big):
        neg = m[big] - p[big]
        out[big] = -np.expm1(_log_comb(neg, k[big]) - _log_comb(m[big], k[big]))
    return out


def chance_recall(db_size: np.ndarray, n_pos: np.ndarray, n: int) -> float:
    """Expected recall@n of a random ranking: the mean of `chance_hit_probability` over queries."""
    if len(np.asarray(db_size)) == 0:
        return float("nan")
    return float(np.mean(chance_hit_probability(db_size, n_pos, n)))


def precision_recall(
    top1_distance: np.ndarray, top1_correct: np.ndarray, n_loops: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision and recall of "loop if top-1 distance < threshold" over every useful threshold.

    `top1_distance` (Q,) and `top1_correct` (Q,) bool cover every PR query (anchors and, if wanted,
    frames without a loop, whose predictions are always false positives); `n_loops` is the number
    of anchor queries (the loops there are to find). Returns (thresholds, precision, recall), one
    entry per distinct top-1 distance v, with threshold = the next float above v, so exactly the
    queries with distance <= v are predicted loops.
    """
    d = np.asarray(top1_distance, dtype=np.float64)
    c = np.asarray(top1_correct, dtype=bool)
    if len(d) == 0 or n_loops <= 0:
        return np.empty(0), np.empty(0), np.empty(0)
    order = np.argsort(d, kind="stable")
    d, c = d[order], c[order]
    tp = np.cumsum(c)
    predicted = np.arange(1, len(d) + 1)
    # Only the last query of a run of equal distances is a reachable threshold.
    last = np.r_[d[1:] != d[:-1], True]
    tp, predicted = tp[last], predicted[last]
    thresholds = np.nextafter(d[last], np.inf)
    return thresholds, tp / predicted, tp / float(n_loops)


def max_f1(precision: np.ndarray, recall: np.ndarray) -> tuple[float, int]:
    """Largest F1 = 2PR / (P + R) over the curve, and its index (-1 and F1 0 for an empty curve)."""
    p = np.asarray(precision, dtype=np.float64)
    r = np.asarray(recall, dtype=np.float64)
    if len(p) == 0:
        return 0.0, -1
    denom = p + r
    f1 = np.divide(2 * p * r, denom, out=np.zeros_like(denom), where=denom > 0)
    i = int(np.argmax(f1))
    return float(f1[i]), i
