"""Loop proposals for AMCL: poses of the database frames a place-recognition descriptor retrieves for a query.

Any source works as long as it follows `LoopProposer`: ORCHNet or a baseline network through
`DescriptorProposer`, Scan Context, or an oracle in tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from orchnet.errors import DataError


@runtime_checkable
class LoopProposer(Protocol):
    """Anything that maps a query (frame index or (M, >=3) points) to candidate poses and scores."""

    def propose(self, query: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k, 3) candidate poses x, y (metres), theta (radians) and (k,) non-negative scores (higher = more likely)."""
        ...


def distance_scores(distances: np.ndarray, temperature: float) -> np.ndarray:
    """(k,) ascending L2 descriptor distances -> (k,) scores summing to 1: softmax of -(d / d_best - 1) / temp."""
    d = np.asarray(distances, dtype=np.float64)
    if len(d) == 0:
        return d
    best = max(float(d.min()), 1e-12)
    z = -(d / best - 1.0) / temperature
    w = np.exp(z - z.max())
    return w / w.sum()


class DescriptorProposer:
    """Top-N retrieval by L2 over database descriptors (faiss flat index), returning the database poses.

    `db_descriptors` (D, K), `db_poses` (D, 3) x, y, theta of the database frames; `query_descriptors`
    (Q, K) precomputed per query frame (optional); `encoder` maps (M, >=3) points to a (K,)
    descriptor for online use. `exclude_window` drops database frames within that many indices of
    the query index (for a database built from the same run).
    """

    def __init__(
        self,
        db_descriptors: np.ndarray,
        db_poses: np.ndarray,
        query_descriptors: np.ndarray | None = None,
        top_n: int = 5,
        temperature: float = 0.1,
        encoder: Callable[[np.ndarray], np.ndarray] | None = None,
        exclude_window: int = 0,
        use_faiss: bool = True,
    ) -> None:
        db = np.ascontiguousarray(db_descriptors, dtype=np.float32)
        poses = np.asarray(db_poses, dtype=np.float64)
        if db.ndim != 2 or len(db) == 0:
            raise DataError(f"database descriptors: expected a non-empty (D, K) array, got shape {db.shape}")
        if poses.shape != (len(db), 3):
            raise DataError(
                f"database poses: expected shape ({len(db)}, 3) to match the descriptors, got {poses.shape}"
            )
        if query_descriptors is not None:
            q = np.ascontiguousarray(query_descriptors, dtype=np.float32)
            if q.ndim != 2 or q.shape[1] != db.shape[1]:
                raise DataError(f"query descriptors: expected (Q, {db.shape[1]}), got shape {q.shape}")
            self.query_descriptors: np.ndarray | None = q
        else:
            self.query_descriptors = None
        if top_n < 1:
            raise DataError(f"top_n must be >= 1, got {top_n}")
        self.db = db
        self.db_poses = poses
        self.top_n = int(top_n)
        self.temperature = float(temperature)
        self.encoder = encoder
        self.exclude_window = int(exclude_window)
        self._index = None
        if use_faiss:
            try:
                import faiss

                self._index = faiss.IndexFlatL2(db.shape[1])
                self._index.add(db)
            except ImportError:  # numpy fallback below
                self._index = None

    def descriptor(self, query: int | np.ndarray) -> np.ndarray:
        """(K,) descriptor of a query frame index or of raw points (through the encoder)."""
        if isinstance(query, (int, np.integer)):
            if self.query_descriptors is None:
                raise DataError("DescriptorProposer: a frame index needs query_descriptors")
            if not 0 <= int(query) < len(self.query_descriptors):
                raise IndexError(f"query index {query} out of range for {len(self.query_descriptors)} descriptors")
            return self.query_descriptors[int(query)]
        arr = np.asarray(query)
        if arr.ndim == 1 and arr.shape[0] == self.db.shape[1]:
            return arr.astype(np.float32)
        if self.encoder is None:
            raise DataError("DescriptorProposer: raw points need an encoder")
        return np.asarray(self.encoder(arr), dtype=np.float32).reshape(-1)

    def search(self, desc: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """L2 distances (k,) ascending and database indices (k,) of the k nearest descriptors."""
        k = min(k, len(self.db))
        q = np.ascontiguousarray(desc.reshape(1, -1), dtype=np.float32)
        if self._index is not None:
            d2, idx = self._index.search(q, k)
            d2, idx = d2[0], idx[0]
        else:
            d2_all = ((self.db - q) ** 2).sum(axis=1)
            idx = np.argpartition(d2_all, k - 1)[:k]
            idx = idx[np.argsort(d2_all[idx], kind="stable")]
            d2 = d2_all[idx]
        return np.sqrt(np.maximum(d2, 0.0)).astype(np.float64), idx.astype(np.int64)

    def candidates(self, query: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Database indices (k,) of the top-N frames for the query and their L2 distances (k,), best first."""
        desc = self.descriptor(query)
        extra = 2 * self.exclude_window + 1 if (self.exclude_window and isinstance(query, (int, np.integer))) else 0
        dist, idx = self.search(desc, self.top_n + extra)
        if extra:
            keep = np.abs(idx - int(query)) > self.exclude_window
            dist, idx = dist[keep], idx[keep]
        return idx[: self.top_n], dist[: self.top_n]

    def propose(self, query: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses (k, 3) of the top-N database frames for the query and their scores (k,), best first."""
        desc = self.descriptor(query)
        extra = 2 * self.exclude_window + 1 if (self.exclude_window and isinstance(query, (int, np.integer))) else 0
        dist, idx = self.search(desc, self.top_n + extra)
        if extra:
            keep = np.abs(idx - int(query)) > self.exclude_window
            dist, idx = dist[keep], idx[keep]
        dist, idx = dist[: self.top_n], idx[: self.top_n]
        return self.db_poses[idx].copy(), distance_scores(dist, self.temperature)


class VerifiedProposer:
    """Only geometrically verified candidates that pass the aliasing tests, at their registered pose.

    The descriptor's top-N database frames for a query frame are registered against the query
    scan (`orchnet.loops.verify.Verifier`, small_gicp); the candidates then go through the loop
    detector's aliasing rejection (`orchnet.loops.aliasing.AliasingFilter`, the same decision code
    as `LoopDetector.add`): the best registration is proposed only when it beats its lane-shifted
    registrations and the other top-N candidates that put the query elsewhere (by the database
    poses) by the margin. The proposal is the database pose composed with the registered relative
    pose. `db_poses` (D, 4, 4) and `db_scans(j)`, `query_scans(i)` ((M, >=3) points) give the
    scans; prepared scans are cached. Scores: the fitness of each proposed candidate.

    `aliasing` defaults to the detector's settings without the sequence test (sequence_length 0):
    the particle filter already weighs proposals over time (and `orchnet.localize.gate` holds far
    ones back), and its proposals come at resampling steps, not every frame. The odometry test
    applies once `set_odometry` gave the query odometry poses (localize setting
    `loop_odometry_check`), and with `odometry_proposals` the map frame the latest trusted proposal and
    the odometry predict is registered too (`loop_odometry_proposals`; counted in `registrations`). False turns
    the aliasing tests off (every accepted registration is proposed). `rejections` counts the
    reasons of the refused candidates.
    """

    def __init__(
        self,
        base: DescriptorProposer,
        db_poses: np.ndarray,
        db_scans: Callable[[int], np.ndarray],
        query_scans: Callable[[int], np.ndarray],
        verifier=None,
        aliasing=None,
    ) -> None:
        from orchnet.loops.aliasing import AliasingFilter, AliasingSettings

        if verifier is None:
            from orchnet.loops.verify import Verifier

            verifier = Verifier()
        self.base, self.verifier = base, verifier
        self.db_poses = np.asarray(db_poses, dtype=np.float64)
        if self.db_poses.shape != (len(base.db), 4, 4):
            raise DataError(f"database poses: expected shape ({len(base.db)}, 4, 4), got {self.db_poses.shape}")
        self.db_scans, self.query_scans = db_scans, query_scans
        # no along-row seeds by default: localisation has not been measured with them (LocalizeConfig.loop_row_shifts_m)
        if aliasing is None:
            aliasing = AliasingSettings(sequence_length=0, row_shifts_m=())
        elif isinstance(aliasing, bool):
            aliasing = AliasingSettings(enabled=aliasing, sequence_length=0, row_shifts_m=())
        elif isinstance(aliasing, dict):
            aliasing = AliasingSettings.from_dict(aliasing)
        self.aliasing: AliasingSettings = aliasing
        self._filter = AliasingFilter(aliasing)
        self._db_cache: dict[int, object] = {}
        self.odometry: np.ndarray | None = None  # (Q, 4, 4) query odometry poses (odometry test, own scan)
        self.scene_threshold = False  # the detector's scene-relative fitness threshold (_scene_threshold)
        self.registrations = 0
        self.lane_registrations = 0
        self.accepted = 0
        self.rejections: dict[str, int] = {}

    def set_odometry(self, poses: np.ndarray | None) -> None:
        """Query odometry poses, (Q, 3) planar x, y, theta or (Q, 4, 4), for the aliasing filter's odometry test."""
        if poses is None:
            self.odometry = None
            return
        from orchnet.localize.metrics import se2_to_matrices

        p = np.asarray(poses, dtype=np.float64)
        if p.ndim == 2 and p.shape[1] == 3:
            p = se2_to_matrices(p)
        if p.ndim != 3 or p.shape[1:] != (4, 4):
            raise DataError(f"query odometry: expected (Q, 3) or (Q, 4, 4) poses, got shape {p.shape}")
        self.odometry = p

    def _scene_threshold(self, query: int, q) -> float | None:
        """The loop detector's scene-relative fitness threshold for this query (None: the verifier's fixed one).

        As `LoopDetector` does: the query scan is registered to its own scan `relative_gap_m` back
        along the odometry (`relative_lag` frames back without odometry), and a candidate needs
        `Verifier.scene_threshold` of that fitness. Only with `scene_threshold` on and a small_gicp
        Verifier whose rule is on.
        """
        from orchnet.loops.aliasing import register_from
        from orchnet.loops.verify import Verifier

        v = self.verifier
        if not self.scene_threshold or not isinstance(v, Verifier) or v.relative_threshold <= 0:
            return None
        own, seed = None, np.eye(4)
        if self.odometry is not None and query < len(self.odometry):
            here = self.odometry[query]
            for k in range(query - 1, max(-1, query - 64), -1):
                if float(np.linalg.norm(self.odometry[k][:3, 3] - here[:3, 3])) >= v.relative_gap_m:
                    own, seed = k, np.linalg.inv(self.odometry[k]) @ here
                    break
        elif query - v.relative_lag >= 0:
            own = query - v.relative_lag
        if own is None:
            return None
        fit, _ = register_from(v, q, v.prepare(self.query_scans(own)), seed, coarse=True)
        return v.scene_threshold(float(fit))

    def _db(self, j: int):
        if j not in self._db_cache:
            self._db_cache[j] = self.verifier.prepare(self.db_scans(j))
        return self._db_cache[j]

    def _alternatives(self, q):
        """Lane-shifted registrations of a candidate (they need the small_gicp Verifier's structures)."""
        from orchnet.loops.aliasing import lane_alternatives, map_lane_alternatives, map_lane_frames
        from orchnet.loops.verify import Verifier

        def alts(c):
            if not isinstance(self.verifier, Verifier):
                return []  # a stand-in verifier (tests) registers only whole candidates
            out = lane_alternatives(self.verifier, q, self._db(c.match), c.relative_pose, self.aliasing)
            self.lane_registrations += len(out)
            return out + map_lanes(c)

        def map_lanes(c):
            # the map's own frames of the other lanes beside where c puts the query (the detector's map-lane test)
            s, p_m = self.aliasing, self.db_poses[c.match]
            if s.map_lanes <= 0 or not np.isfinite(p_m).all():
                return []
            placed = (p_m @ c.relative_pose)[:3, 3]
            frames = map_lane_frames(self.db_poses[:, :3, 3], placed, p_m, s.row_spacing, s.map_lanes, {c.match})
            self.lane_registrations += len(frames)
            return map_lane_alternatives(self.verifier, q, frames, [self._db(m) for _, m in frames])

        return alts

    def _proposer(self, query: int, q, threshold: float | None):
        """The aliasing filter's `propose` (orchnet.loops.aliasing.Proposer): the map frames nearest the pose the
        latest trusted proposal and the odometry predict, registered from that pose (the detector's odometry
        proposals, setting `odometry_proposals`), or one given map frame from a given seed."""
        from orchnet.loops.aliasing import nearest_seeds, register_from, registration_reason
        from orchnet.loops.detector import LoopCandidate

        v, s = self.verifier, self.aliasing
        thr = v.threshold if threshold is None else threshold
        xyz = self.db_poses[:, :3, 3]

        def register(m: int, seed: np.ndarray) -> LoopCandidate:
            fit, rel = register_from(v, q, self._db(m), seed, coarse=True)
            d = self.base.descriptor(query).astype(np.float64) - self.base.db[m].astype(np.float64)
            c = LoopCandidate(query, m, float(np.linalg.norm(d)), float(fit), rel)
            c.reason = registration_reason(float(fit), float(np.linalg.norm(rel[:3, 3])), thr, v.max_translation)
            c.accepted = c.reason is None
            return c

        def propose(predicted, exclude, frame=None, seed=None) -> list[LoopCandidate]:
            if predicted is None:
                ok = frame is not None and 0 <= frame < len(xyz) and frame not in exclude and seed is not None
                return [register(int(frame), np.asarray(seed, dtype=np.float64))] if ok else []
            seeds = nearest_seeds(xyz, self.db_poses, predicted, exclude, s.odometry_proposals, s.proposal_m)
            return [register(m, seed) for m, seed in seeds]

        return propose

    def propose(self, query: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(k, 3) trusted candidate poses x, y, theta and (k,) fitness scores; empty when none is trusted."""
        from orchnet.localize.odometry import poses_to_se2
        from orchnet.loops.detector import LoopCandidate

        if not isinstance(query, (int, np.integer)):
            raise DataError("VerifiedProposer: expected a query frame index")
        idx, dist = self.base.candidates(query)
        q = self.verifier.prepare(self.query_scans(int(query)))
        threshold = self._scene_threshold(int(query), q)
        cands = []
        for j, d in zip(idx, dist):
            v = self.verifier.register(q, self._db(int(j)))
            self.registrations += 1
            why = None if v.accepted else f"fitness: {v.fitness:.3f}, registration refused"
            if threshold is not None:
                from orchnet.loops.aliasing import registration_reason

                t = float(np.linalg.norm(v.relative_pose[:3, 3]))
                why = registration_reason(v.fitness, t, threshold, self.verifier.max_translation)
                v.accepted = why is None
            cands.append(LoopCandidate(int(query), int(j), float(d), v.fitness, v.relative_pose, v.accepted, why))
        if self.aliasing.enabled:
            pose = None
            if self.odometry is not None and self.aliasing.odometry and 0 <= int(query) < len(self.odometry):
                pose = self.odometry[int(query)]
            kept = self._filter.step(
                int(query),
                pose,
                cands,
                self._alternatives(q),
                lambda m: self.db_poses[m],
                self._proposer(int(query), q, threshold)
                if pose is not None and self.aliasing.odometry_proposals
                else None,
                getattr(self.verifier, "max_translation", math.inf),
            )
            self.registrations += len(cands) - len(idx)
        else:
            kept = [c for c in cands if c.accepted]
        for c in cands:
            if not c.accepted:
                key = (c.reason or "").split(":")[0]
                self.rejections[key] = self.rejections.get(key, 0) + 1
        self.accepted += len(kept)
        if not kept:
            return np.zeros((0, 3)), np.zeros(0)
        poses = np.stack([self.db_poses[c.match] @ c.relative_pose for c in kept])
        return poses_to_se2(poses), np.asarray([c.fitness for c in kept], dtype=np.float64)
