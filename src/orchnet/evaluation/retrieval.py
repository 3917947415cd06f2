"""The growing-database retrieval protocol of the ORCHNet paper (Barros et al., section IV-B).

For query frame j the database is frames 0 ... j - window - 1. Candidates are ranked by distance
(L2 between descriptors for learned methods). The work is one masked distance matrix, computed in
chunks of queries sorted by frame so each chunk only touches its own (shorter) database.

Tie rule (pessimistic): a negative at exactly the same distance as the closest positive is ranked
before it. The rank of the first positive is therefore 1 + #{negatives with d <= min positive d},
and recall@N counts a hit when that rank is <= N. A collapsed model (all descriptors equal) scores
recall 0, never the lucky index order. `topk` (label-free) breaks ties by frame index instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from orchnet.errors import DataError
from orchnet.evaluation import metrics
from orchnet.groundtruth import LoopGroundTruth

#: (query frames (Q,), database ends (Q,)) -> (Q, max end) distances; entries at or beyond a row's
#: database end are ignored. Distances only need to be monotone in the method's dissimilarity.
DistanceRows = Callable[[np.ndarray, np.ndarray], np.ndarray]

PR_QUERIES = ("all", "anchors")


@dataclass
class RetrievalResult:
    """Scores of one method on one ground truth; recall values are fractions in [0, 1]."""

    recall: dict[int, float]
    recall_1pct: float
    n_1pct: int
    chance: dict[int | str, float]
    max_f1: float
    curve: np.ndarray
    chance_curve: np.ndarray
    n_queries: int
    window: int
    n_frames: int
    f1_threshold: float = float("nan")
    pr_queries: str = "all"
    n_pr_queries: int = 0
    anchors: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64), repr=False)
    ranks: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64), repr=False)
    pr_thresholds: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    pr_precision: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    pr_recall: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self, include_pr: bool = False, include_ranks: bool = False) -> dict[str, Any]:
        """JSON-able summary (keys of recall and chance become strings, e.g. "1", "1pct")."""

        def num(x: float) -> float | None:
            return None if x is None or not np.isfinite(x) else float(x)

        out: dict[str, Any] = {
            "recall": {str(k): num(v) for k, v in self.recall.items()},
            "recall_1pct": num(self.recall_1pct),
            "n_1pct": int(self.n_1pct),
            "chance": {str(k): num(v) for k, v in self.chance.items()},
            "max_f1": num(self.max_f1),
            "f1_threshold": num(self.f1_threshold),
            "curve": [num(v) for v in self.curve],
            "chance_curve": [num(v) for v in self.chance_curve],
            "n_queries": int(self.n_queries),
            "window": int(self.window),
            "n_frames": int(self.n_frames),
            "pr_queries": self.pr_queries,
            "n_pr_queries": int(self.n_pr_queries),
            "meta": dict(self.meta),
        }
        if include_pr:
            out["pr"] = {
                "threshold": [num(v) for v in self.pr_thresholds],
                "precision": [float(v) for v in self.pr_precision],
                "recall": [float(v) for v in self.pr_recall],
            }
        if include_ranks:
            out["anchors"] = [int(a) for a in self.anchors]
            out["ranks"] = [int(r) for r in self.ranks]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RetrievalResult":
        """Inverse of `to_dict` (PR arrays and ranks only when they were included)."""

        def key(k: str) -> int | str:
            return int(k) if k.isdigit() else k

        def val(v: float | None) -> float:
            return float("nan") if v is None else float(v)

        pr = data.get("pr", {})
        return cls(
            recall={int(k): val(v) for k, v in data["recall"].items()},
            recall_1pct=val(data["recall_1pct"]),
            n_1pct=int(data["n_1pct"]),
            chance={key(k): val(v) for k, v in data["chance"].items()},
            max_f1=val(data["max_f1"]),
            f1_threshold=val(data.get("f1_threshold")),
            curve=np.array([val(v) for v in data["curve"]]),
            chance_curve=np.array([val(v) for v in data["chance_curve"]]),
            n_queries=int(data["n_queries"]),
            window=int(data["window"]),
            n_frames=int(data["n_frames"]),
            pr_queries=data.get("pr_queries", "all"),
            n_pr_queries=int(data.get("n_pr_queries", 0)),
            anchors=np.asarray(data.get("anchors", []), dtype=np.int64),
            ranks=np.asarray(data.get("ranks", []), dtype=np.int64),
            pr_thresholds=np.array([val(v) for v in pr.get("threshold", [])]),
            pr_precision=np.asarray(pr.get("precision", []), dtype=np.float64),
            pr_recall=np.asarray(pr.get("recall", []), dtype=np.float64),
            meta=dict(data.get("meta", {})),
        )


def _select_anchors(gt: LoopGroundTruth, anchors: np.ndarray | None) -> np.ndarray:
    """Positions in gt.anchors of the requested anchor frames (all when None)."""
    if anchors is None:
        return np.arange(len(gt.anchors))
    req = np.unique(np.asarray(anchors, dtype=np.int64).ravel())
    pos = np.searchsorted(gt.anchors, req)
    bad = (pos >= len(gt.anchors)) | (gt.anchors[np.minimum(pos, len(gt.anchors) - 1)] != req) \
        if len(gt.anchors) else np.ones(len(req), dtype=bool)
    if np.any(bad):
        frame = int(req[np.argmax(bad)])
        raise DataError(f"anchors: frame {frame} is not an anchor of the ground truth "
                        f"(r_th={gt.r_th:g} m, window={gt.window}, {len(gt.anchors)} anchors)")
    return pos


def evaluate_distances(
    distance_rows: DistanceRows,
    gt: LoopGroundTruth,
    window: int | None = None,
    anchors: np.ndarray | None = None,
    top_n: tuple[int, ...] | list[int] = metrics.TOP_N,
    pr_queries: str = "all",
    chunk_elems: int = 4_000_000,
    top1_transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> RetrievalResult:
    """Run the protocol for any dissimilarity given as `distance_rows` (see `DistanceRows`).

    Queries are the anchors (or the given subset of gt.anchors); an anchor whose positives all fall
    inside a larger evaluation window is dropped. For precision-recall, `pr_queries="all"` adds every
    frame j >= gt.warmup with a non-empty database that is not a ground-truth anchor (its top-1 is
    always a false positive); "anchors" uses the anchor queries only. `top1_transform` maps the
    top-1 distances to the scale the PR thresholds are reported in (e.g. sqrt of squared L2).
    """
    # recall@1 is always reported: the tables and the paper's headline number need it.
    top_n = tuple(sorted({1, *(int(n) for n in top_n)}))
    if top_n[0] < 1:
        raise DataError(f"top_n: expected positive N values, got {list(top_n)}")
    if pr_queries not in PR_QUERIES:
        raise DataError(f"pr_queries: expected one of {', '.join(PR_QUERIES)}, got {pr_queries!r}")
    n_frames = gt.n_frames
    window = gt.window if window is None else int(window)
    if window < 0:
        raise DataError(f"window: expected a non-negative frame count, got {window}")
    sel = _select_anchors(gt, anchors)
    frames = gt.anchors[sel]
    ends = frames - window
    # Positives must lie inside the evaluated database (matters only when window > gt.window).
    pos = [gt.positives[i][gt.positives[i] < e] for i, e in zip(sel, ends)]
    n_pos = np.array([len(p) for p in pos], dtype=np.int64)
    keep = n_pos > 0
    frames, ends, n_pos = frames[keep], ends[keep], n_pos[keep]
    pos = [p for p, k in zip(pos, keep) if k]
    if len(frames) == 0:
        raise DataError(f"no anchors to evaluate: {len(sel)} requested, none has a positive "
                        f"in its database (window={window})")

    # Frames without a loop that still get a top-1 candidate (false positives for PR).
    if pr_queries == "all":
        others = np.arange(max(gt.warmup, window + 1), n_frames, dtype=np.int64)
        others = others[~np.isin(others, gt.anchors)]
    else:
        others = np.empty(0, np.int64)
    q_frames = np.concatenate([frames, others])
    q_is_anchor = np.r_[np.ones(len(frames), bool), np.zeros(len(others), bool)]
    q_anchor_id = np.r_[np.arange(len(frames)), np.full(len(others), -1)]
    order = np.argsort(q_frames, kind="stable")
    q_frames, q_is_anchor, q_anchor_id = q_frames[order], q_is_anchor[order], q_anchor_id[order]
    q_ends = q_frames - window

    ranks = np.zeros(len(frames), dtype=np.int64)
    top1 = np.empty(len(q_frames), dtype=np.float64)
    top1_ok = np.zeros(len(q_frames), dtype=bool)
    pos_counts = n_pos
    pos_starts = np.r_[0, np.cumsum(pos_counts)[:-1]]
    pos_flat = np.concatenate(pos)

    # A provider may compute fast approximate distances with a per-query error bound
    # (`tolerance`) and an `exact` pairwise function; only entries near a decision are recomputed.
    tolerance = getattr(distance_rows, "tolerance", None)
    exact = getattr(distance_rows, "exact", None)
    start = 0
    while start < len(q_frames):
        # Chunks grow until rows x (largest database) reaches chunk_elems; sorted ends make this tight.
        stop = start + 1
        while stop < len(q_frames) and (stop + 1 - start) * q_ends[stop] <= chunk_elems:
            stop += 1
        qf, qe = q_frames[start:stop], q_ends[start:stop]
        width = int(qe.max())
        d = np.asarray(distance_rows(qf, qe))[:, :width]
        if d.shape != (len(qf), width):
            raise DataError(f"distance rows: expected shape {(len(qf), width)}, got {d.shape}")
        d = d.copy() if not d.flags.writeable else d
        d[np.arange(width)[None, :] >= qe[:, None]] = np.inf
        if tolerance is None:
            tol = np.zeros(len(qf))

            def exact_at(r: np.ndarray, c: np.ndarray) -> np.ndarray:
                return d[r, c].astype(np.float64)
        else:
            tol = np.asarray(tolerance(qf), dtype=np.float64)

            def exact_at(r: np.ndarray, c: np.ndarray) -> np.ndarray:
                return exact(qf[r], c)

        # Top-1: only entries within 2 tol of the approximate minimum can be the exact minimum.
        amin = d.min(axis=1).astype(np.float64)
        r, c = np.nonzero(d <= _round_up(amin + 2 * tol, d.dtype)[:, None])
        best = np.full(len(qf), np.inf)
        np.minimum.at(best, r, exact_at(r, c))
        top1[start:stop] = best

        rows = np.nonzero(q_is_anchor[start:stop])[0]
        if len(rows):
            aid = q_anchor_id[start:stop][rows]
            cnt = pos_counts[aid]
            rep_rows = np.repeat(rows, cnt)
            cols = np.concatenate([pos_flat[pos_starts[a]:pos_starts[a] + c] for a, c in zip(aid, cnt)])
            seg = np.r_[0, np.cumsum(cnt)[:-1]]
            rtol = np.repeat(tol[rows], cnt)
            dpos = d[rep_rows, cols].astype(np.float64)
            # Exact distances of the positives that can be the closest one.
            cand = dpos <= np.repeat(np.minimum.reduceat(dpos, seg), cnt) + 2 * rtol
            dpos_ex = np.full(len(dpos), np.inf)
            dpos_ex[cand] = exact_at(rep_rows[cand], cols[cand])
            dmin = np.minimum.reduceat(dpos_ex, seg)
            pos_le = np.add.reduceat((dpos_ex <= np.repeat(dmin, cnt)).astype(np.int64), seg)
            # Entries certainly closer than dmin, plus the exact check of the ambiguous band.
            # Thresholds rounded outwards to d's dtype: comparisons stay in float32, still rigorous.
            lo = _round_down(dmin - tol[rows], d.dtype)[:, None]
            hi = _round_up(dmin + tol[rows], d.dtype)[:, None]
            sub = d if len(rows) == len(d) else d[rows]
            all_le = np.count_nonzero(sub < lo, axis=1)
            if tolerance is None:
                all_le += np.count_nonzero(sub == dmin[:, None], axis=1)
            else:
                ar, ac = np.nonzero((sub >= lo) & (sub <= hi))
                np.add.at(all_le, ar, exact_at(rows[ar], ac) <= dmin[ar])
            rk = all_le - pos_le + 1
            ranks[aid] = rk
            top1_ok[start + rows] = rk == 1
        start = stop

    curve = metrics.recall_curve(ranks, metrics.CURVE_MAX)
    n1 = metrics.n_1pct(n_frames, window)
    db_size = ends
    chance = {n: metrics.chance_recall(db_size, n_pos, n) for n in top_n}
    chance["1pct"] = metrics.chance_recall(db_size, n_pos, n1)
    chance_curve = np.array([metrics.chance_recall(db_size, n_pos, n) for n in range(1, metrics.CURVE_MAX + 1)])
    dist_for_pr = top1 if top1_transform is None else top1_transform(top1)
    thr, prec, rec = metrics.precision_recall(dist_for_pr, top1_ok, len(frames))
    f1, i = metrics.max_f1(prec, rec)
    return RetrievalResult(
        recall={n: metrics.recall_at(ranks, n) for n in top_n},
        recall_1pct=metrics.recall_at(ranks, n1),
        n_1pct=n1,
        chance=chance,
        max_f1=f1,
        f1_threshold=float(thr[i]) if i >= 0 else float("nan"),
        curve=curve,
        chance_curve=chance_curve,
        n_queries=len(frames),
        window=window,
        n_frames=n_frames,
        pr_queries=pr_queries,
        n_pr_queries=len(q_frames),
        anchors=frames,
        ranks=ranks,
        pr_thresholds=thr,
        pr_precision=prec,
        pr_recall=rec,
    )


def _round_up(x: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Smallest values of `dtype` that are >= x."""
    y = np.asarray(x).astype(dtype)
    return np.where(y < x, np.nextafter(y, np.asarray(np.inf, dtype)), y)


def _round_down(x: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Largest values of `dtype` that are <= x."""
    y = np.asarray(x).astype(dtype)
    return np.where(y > x, np.nextafter(y, np.asarray(-np.inf, dtype)), y)


def _check_descriptors(descriptors: np.ndarray, n_frames: int, name: str = "descriptors") -> np.ndarray:
    x = np.asarray(descriptors)
    if x.ndim != 2 or x.shape[0] != n_frames or x.shape[1] < 1:
        raise DataError(f"{name}: expected an array of shape ({n_frames}, K) (one row per frame), got {x.shape}")
    if not np.issubdtype(x.dtype, np.number):
        raise DataError(f"{name}: expected numbers, got dtype {x.dtype}")
    bad = ~np.isfinite(x).all(axis=1)
    if np.any(bad):
        raise DataError(f"{name}: row {int(np.argmax(bad))} has NaN or inf values")
    return x


class L2Distances:
    """Squared L2 distance rows: a float32 GEMM (||a||^2 + ||b||^2 - 2 a.b) with a rigorous error
    bound, and exact float64 distances (direct differences) for the entries near a decision."""

    def __init__(self, descriptors: np.ndarray) -> None:
        self.x64 = np.ascontiguousarray(descriptors, dtype=np.float64)
        self.x32 = self.x64.astype(np.float32)
        self.sq64 = np.einsum("ij,ij->i", self.x64, self.x64)
        self.sq32 = self.sq64.astype(np.float32)
        k = self.x64.shape[1]
        u = float(np.finfo(np.float32).eps) / 2
        # |float32 result - exact| <= (gamma_K + 7u)(|a|^2 + |b|^2); twice that for margin.
        self._rel = 2.0 * (k + 8) * u
        self._max_sq = float(self.sq64.max()) if len(self.sq64) else 0.0

    def __call__(self, q: np.ndarray, ends: np.ndarray) -> np.ndarray:
        width = int(ends.max())
        d = self.x32[q] @ self.x32[:width].T
        d *= -2.0
        d += self.sq32[q, None]
        d += self.sq32[None, :width]
        np.maximum(d, 0.0, out=d)
        return d

    def tolerance(self, q: np.ndarray) -> np.ndarray:
        """(Q,) bound on the error of a row's float32 entries."""
        return self._rel * (self.sq64[q] + self._max_sq) + 1e-30

    def exact(self, qi: np.ndarray, li: np.ndarray, block: int = 8192) -> np.ndarray:
        """Squared distances of the frame pairs (qi[n], li[n]) from float64 differences."""
        out = np.empty(len(qi))
        for a in range(0, len(qi), block):
            diff = self.x64[qi[a:a + block]] - self.x64[li[a:a + block]]
            out[a:a + block] = np.einsum("ij,ij->i", diff, diff)
        return out


def l2_distance_rows(descriptors: np.ndarray, dtype: type = np.float64) -> DistanceRows:
    """Plain squared L2 distance rows in `dtype` through ||a||^2 + ||b||^2 - 2 a.b (one GEMM per chunk)."""
    x = np.ascontiguousarray(descriptors, dtype=dtype)
    sq = np.einsum("ij,ij->i", x, x)

    def rows(q: np.ndarray, ends: np.ndarray) -> np.ndarray:
        width = int(ends.max())
        d = x[q] @ x[:width].T
        d *= -2.0
        d += sq[q, None]
        d += sq[None, :width]
        np.maximum(d, 0.0, out=d)
        return d

    return rows


def evaluate_retrieval(
    descriptors: np.ndarray,
    gt: LoopGroundTruth,
    window: int | None = None,
    anchors: np.ndarray | None = None,
    top_n: tuple[int, ...] | list[int] = metrics.TOP_N,
    pr_queries: str = "all",
    chunk_elems: int = 4_000_000,
) -> RetrievalResult:
    """Score (N, K) descriptors with the growing-database protocol; window defaults to gt.window.

    `anchors` restricts the queries to a subset of gt.anchors (e.g. the 40 % test split). Ranking is
    by L2 distance: a float32 GEMM pass, then exact float64 distances for every entry within its
    error bound of a decision, so the result equals an all-float64 evaluation. PR thresholds are
    plain L2 distances.
    """
    x = _check_descriptors(descriptors, gt.n_frames)
    res = evaluate_distances(L2Distances(x), gt, window=window, anchors=anchors, top_n=top_n,
                             pr_queries=pr_queries, chunk_elems=chunk_elems, top1_transform=np.sqrt)
    res.meta.update({"method": "l2", "dim": int(x.shape[1])})
    return res


def topk(
    descriptors: np.ndarray,
    queries: np.ndarray,
    k: int,
    window: int,
    chunk_elems: int = 4_000_000,
) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest earlier frames (database 0 ... q - window - 1) of each query frame, by L2.

    Returns (indices (Q, k) int64, distances (Q, k) float64), nearest first; equal distances are
    ordered by frame index; rows with fewer than k database frames are padded with -1 and inf.
    """
    x = np.asarray(descriptors, dtype=np.float64)
    q = np.asarray(queries, dtype=np.int64).ravel()
    return masked_topk(l2_distance_rows(x), q, q - int(window), int(k), chunk_elems, np.sqrt)


def topk_rows(d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Column indices and values of the k smallest entries of each row of d (inf = excluded).

    Returns ((R, min(k, C)) int64, float64), smallest first, equal values ordered by column index;
    slots that only found inf hold column -1.
    """
    width = d.shape[1]
    kk = min(k, width)
    if kk < width:
        kth = np.partition(d, kk - 1, axis=1)[:, kk - 1]
    else:
        kth = d.max(axis=1)
    lt = d < kth[:, None]
    eq = d == kth[:, None]
    need = kk - lt.sum(axis=1)
    # Among the entries equal to the k-th value, the lowest column indices fill the free slots.
    chosen = lt | (eq & (np.cumsum(eq, axis=1) <= need[:, None]))
    r, c = np.nonzero(chosen)
    cols = c.reshape(len(d), kk)
    vals = d[r, c].reshape(len(d), kk)
    srt = np.lexsort((cols, vals), axis=1)
    cols = np.take_along_axis(cols, srt, axis=1)
    vals = np.take_along_axis(vals, srt, axis=1)
    cols[~np.isfinite(vals)] = -1
    return cols, vals


def masked_topk(
    distance_rows: DistanceRows,
    queries: np.ndarray,
    ends: np.ndarray,
    k: int,
    chunk_elems: int = 4_000_000,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-k of `distance_rows` over columns [0, ends[i]) per query, ties by column index."""
    nq = len(queries)
    idx_out = np.full((nq, k), -1, dtype=np.int64)
    dist_out = np.full((nq, k), np.inf)
    if nq == 0 or k <= 0:
        return idx_out, dist_out
    ends = np.asarray(ends, dtype=np.int64)
    order = np.argsort(ends, kind="stable")
    valid = order[ends[order] > 0]
    start = 0
    while start < len(valid):
        stop = start + 1
        while stop < len(valid) and (stop + 1 - start) * ends[valid[stop]] <= chunk_elems:
            stop += 1
        rows = valid[start:stop]
        e = ends[rows]
        width = int(e.max())
        d = np.array(distance_rows(queries[rows], e), dtype=np.float64)[:, :width]
        d[np.arange(width)[None, :] >= e[:, None]] = np.inf
        cols, vals = topk_rows(d, k)
        kk = cols.shape[1]
        idx_out[rows, :kk] = cols
        dist_out[rows, :kk] = vals
        start = stop
    if transform is not None:
        fin = np.isfinite(dist_out)
        dist_out[fin] = transform(dist_out[fin])
    return idx_out, dist_out
