"""The online loop detector: feed one scan at a time, get loop candidates among the frames older than the window.

Frame j's database is frames 0 ... j - window - 1, exactly as in the evaluation protocol
(`orchnet.evaluation.protocol`), and frame j is down-sampled with the same generator as in
`orchnet.inference.describe`, so the detector's top-1 for every frame equals the batch protocol's.
Frames enter the search index once they leave the window. Approximate indexes (HNSW, IVF) only
propose ids: every returned candidate carries its exact L2 distance.

A database is saved as plain files (no pickle): detector.json (settings, the model's config and a
hash of its weights), descriptors.npy (N, K) float32, poses.npy (N, 4, 4) float64 (the poses given to
add(), or those passed to save(poses=...)) and timestamps.npy (N,) float64 (NaN where not given), and,
when verification was on, the voxelised scans (clouds.npy, cloud_offsets.npy) and Scan Context grids
(grids.npy) the verifier needs.
`save` never replaces an existing database without overwrite=True and never writes into a folder
that holds something other than a database; `load` checks every field and array it reads.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import OrderedDict, deque
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from orchnet.errors import CheckpointError, ConfigError, DataError
from orchnet.loops.index import INDEX_KINDS, make_index

if TYPE_CHECKING:
    import torch

    from orchnet.config import Config
    from orchnet.loops.aliasing import AliasingSettings
    from orchnet.loops.verify import PreparedScan, Verifier

#: add() modes: "insert" (search the frames older than the window, then store the scan) or
#: "query" (search every stored frame, e.g. a map from an earlier run, and store nothing)
ADD_MODES = ("insert", "query")

DATABASE_FORMAT = "orchnet-loop-database"
DATABASE_VERSION = 1
#: How a database refers to the checkpoint shipped inside the package (its path differs per install).
SHIPPED = "orchnet:shipped"
SHIPPED_NAME = "orchnet-quick.pt"
#: LoopDetector.off_pose_margin_m: 1.5 x the farthest a fine GICP stage moved a registration on the recorded
#: candidates of the v3 quick orchard, seed 0 (docs/loops.md, "Off-pose candidates")
OFF_POSE_MARGIN_M = 4.0


def shipped_checkpoint() -> Path:
    """Path of the small PointNet + ORCHNet checkpoint shipped in the package (see docs/loops.md)."""
    return Path(str(resources.files("orchnet.weights").joinpath(SHIPPED_NAME)))


def _resolve_checkpoint(path: str | Path | None) -> Path:
    if path is None or str(path) == SHIPPED:
        return shipped_checkpoint()
    return Path(path)


def model_fingerprint(model: torch.nn.Module, config: Config) -> str:
    """sha256 (hex) of the model config and every weight tensor (names, shapes, dtypes, bytes)."""
    import torch

    h = hashlib.sha256()
    h.update(json.dumps(config.model.model_dump(mode="json"), sort_keys=True).encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


@dataclass
class LoopCandidate:
    """A loop candidate: frame `query` revisits frame `match`.

    `distance` is the L2 distance between their descriptors; `fitness` (share of inlier points, [0, 1])
    and `relative_pose` (4x4 float64, the query scan's pose in the match scan's frame) are set when
    the candidate was geometrically verified, else None.
    """

    query: int
    match: int
    distance: float
    fitness: float | None = None
    relative_pose: np.ndarray | None = None
    #: whether the detector accepted it (None: not verified) and why (first word: one of aliasing.REASONS)
    accepted: bool | None = None
    reason: str | None = None
    #: the fitness of the best alternative explanation (a lane-shifted registration or another candidate)
    alternative_fitness: float | None = None
    #: "descriptor" (the top-k search) or "odometry" (the database frame the odometry predicts)
    source: str = "descriptor"
    #: for a loop accepted late: the query whose sequence confirmed it (None: accepted at its own query)
    confirmed_at: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (relative_pose as 4 rows of 4)."""
        return {
            "query": self.query,
            "match": self.match,
            "distance": self.distance,
            "fitness": self.fitness,
            "relative_pose": None if self.relative_pose is None else self.relative_pose.tolist(),
            "accepted": self.accepted,
            "reason": self.reason,
            "alternative_fitness": self.alternative_fitness,
            "source": self.source,
            "confirmed_at": self.confirmed_at,
        }


def check_points(points: Any, frame: int) -> np.ndarray:
    """The (M, >=3) finite float scan, or DataError saying what was expected."""
    what = f"LoopDetector.add (frame {frame})"
    try:
        pts = np.asarray(points)
    except (TypeError, ValueError):
        raise DataError(f"{what}: expected an (M, >=3) array of points, got {type(points).__name__}") from None
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise DataError(
            f"{what}: expected points of shape (M, >=3) (x, y, z in metres, sensor frame), got shape {pts.shape}"
        )
    if pts.shape[0] == 0:
        raise DataError(f"{what}: the scan has no points")
    if not (np.issubdtype(pts.dtype, np.floating) or np.issubdtype(pts.dtype, np.integer)):
        raise DataError(f"{what}: expected numeric points, got dtype {pts.dtype}")
    bad = ~np.isfinite(pts[:, :3]).all(axis=1)
    if bad.any():
        raise DataError(
            f"{what}: point {int(np.argmax(bad))} has NaN or inf coordinates "
            f"({int(bad.sum())} of {len(pts)} points); drop invalid returns before add()"
        )
    return pts


def _check_pose(pose: Any, frame: int) -> np.ndarray:
    if pose is None:
        return np.full((4, 4), np.nan)
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4) or not np.isfinite(p).all():
        raise DataError(f"LoopDetector.add (frame {frame}): pose: expected a finite 4x4 matrix, got shape {p.shape}")
    return p


def _check_timestamp(timestamp: Any, frame: int) -> float:
    if timestamp is None:
        return math.nan
    try:
        t = float(timestamp)
    except (TypeError, ValueError):
        raise DataError(f"LoopDetector.add (frame {frame}): timestamp: expected seconds, got {timestamp!r}") from None
    if not math.isfinite(t):
        raise DataError(f"LoopDetector.add (frame {frame}): timestamp: expected finite seconds, got {t}")
    return t


def _is_database(folder: Path) -> bool:
    try:
        meta = json.loads((folder / "detector.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == DATABASE_FORMAT


def check_database_folder(folder: str | Path, overwrite: bool = False, flag: str = "--database") -> Path:
    """Whether a loop database may be written to `folder` (DataError saying why not).

    Refused: a file in the way; a non-empty folder that holds no loop database, overwrite or not;
    an existing database without overwrite, or (with it) one whose folder orchnet's marker does not
    vouch for (see orchnet.utils.io). With overwrite only orchnet's own files are replaced.
    """
    from orchnet.utils.io import check_output_folder, is_empty_output

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise DataError(f"{folder}: exists and is not a folder: a loop database is a folder")
    if is_empty_output(folder):
        return folder
    if not _is_database(folder):
        raise DataError(
            f"{folder}: folder holds files and no loop database (no orchnet detector.json); "
            f"choose an empty or new folder for {flag}"
        )
    if not overwrite:
        raise DataError(f"{folder}: a loop database exists here (pass --overwrite / overwrite=True to replace it)")
    return check_output_folder(folder, overwrite=True, flag=flag)


def _whole(value: Any, low: int) -> bool:
    return not isinstance(value, bool) and isinstance(value, int) and value >= low


def _number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


#: detector.json keys: (check, what is expected); keys marked optional may be missing or null.
_SETTINGS: dict[str, tuple[Any, str, bool]] = {
    "n_frames": (lambda v: _whole(v, 0), "a whole number of frames >= 0", False),
    "dim": (lambda v: _whole(v, 1), "a whole number >= 1", True),
    "model_fingerprint": (lambda v: isinstance(v, str), "a hex string", False),
    "checkpoint": (lambda v: isinstance(v, str), "a checkpoint path or 'orchnet:shipped'", True),
    "window": (lambda v: _whole(v, 0), "a whole number of frames >= 0", False),
    "top_k": (lambda v: _whole(v, 1), "a whole number >= 1", True),
    "index": (lambda v: v in INDEX_KINDS, f"one of {', '.join(INDEX_KINDS)}", True),
    "index_params": (lambda v: isinstance(v, dict), "a mapping of index settings", True),
    "max_distance": (lambda v: _number(v) and v >= 0, "a finite L2 distance >= 0", True),
    "verify": (lambda v: isinstance(v, bool), "true or false", True),
    "verifier": (lambda v: isinstance(v, dict), "a mapping of verifier settings", True),
    "has_scans": (lambda v: isinstance(v, bool), "true or false", True),
    "aliasing": (lambda v: isinstance(v, dict), "a mapping of aliasing settings", True),
}


def _aliasing_settings(aliasing: Any, verify: bool) -> AliasingSettings:
    """AliasingSettings from None (on when verifying), a bool, a mapping or settings (ConfigError if bad)."""
    from orchnet.loops.aliasing import AliasingSettings

    if isinstance(aliasing, AliasingSettings):
        return aliasing
    if aliasing is None or isinstance(aliasing, bool):
        return AliasingSettings(enabled=bool(verify if aliasing is None else aliasing))
    if isinstance(aliasing, dict):
        return AliasingSettings.from_dict(aliasing)
    raise ConfigError(f"aliasing={aliasing!r}: expected AliasingSettings, a mapping, true/false or None")


def _check_settings(meta: dict[str, Any], path: Path) -> None:
    """DataError naming detector.json and the first missing or mistyped key."""
    for key, (ok, expected, optional) in _SETTINGS.items():
        if key not in meta:
            if optional:
                continue
            raise DataError(f"{path}: key '{key}' missing: expected {expected}")
        value = meta[key]
        if value is None and optional:
            continue
        if not ok(value):
            raise DataError(f"{path}: key '{key}' = {value!r}: expected {expected}")


class LoopDetector:
    """Online loop-closure detector over a growing descriptor database (see the module docstring)."""

    def __init__(
        self,
        model: torch.nn.Module,
        config: Config,
        *,
        checkpoint: str | None = None,
        index: str = "exact",
        window: int | None = None,
        top_k: int = 5,
        verify: bool = False,
        device: str = "cpu",
        verifier: Verifier | None = None,
        index_params: dict[str, Any] | None = None,
        max_distance: float | None = None,
        aliasing: AliasingSettings | dict[str, Any] | bool | None = None,
    ) -> None:
        from orchnet.inference import ScanDescriber

        if index not in INDEX_KINDS:
            raise ConfigError(f"index={index!r}: expected one of {', '.join(INDEX_KINDS)}")
        window = config.gt.window if window is None else window
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 0:
            raise ConfigError(f"window={window!r}: expected a whole number of frames >= 0")
        if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
            raise ConfigError(f"top_k={top_k!r}: expected a whole number >= 1")
        if max_distance is not None and not (math.isfinite(max_distance) and max_distance >= 0):
            raise ConfigError(f"max_distance={max_distance!r}: expected a finite L2 distance >= 0")
        self.config = config
        self.checkpoint = checkpoint
        self.window, self.top_k, self.max_distance = int(window), int(top_k), max_distance
        self.index_kind, self.index_params = index, dict(index_params or {})
        self.device = device
        self._describer = ScanDescriber(model, device)
        self.dim = int(config.model.out_dim)
        self.fingerprint = model_fingerprint(self._describer.model, config)
        self.verify = bool(verify)
        if self.verify and verifier is None:
            from orchnet.loops.verify import Verifier

            verifier = Verifier()
        self.verifier = verifier
        #: aliasing rejection (orchnet.loops.aliasing); on by default when verifying, used only then
        self.aliasing = _aliasing_settings(aliasing, self.verify)
        self._reset_filters()
        self._queries = 0  # add(mode="query") calls so far: the query's frame number
        #: per add() mode, the latest queries' (pose or None, prepared scan): each query's own scan a little
        #: way back, which sets its scene-relative fitness threshold (Verifier.scene_threshold)
        self._own: dict[str, deque] = {mode: deque(maxlen=64) for mode in ADD_MODES}
        #: the last add() call's fitness against its own earlier scan (NaN: none) and the threshold it set
        self.last_own_fitness = math.nan
        self.last_threshold = math.nan
        #: every candidate of the last add() call's descriptor search, accepted or not, each with its reason
        self.last_candidates: list[LoopCandidate] = []
        #: the database frames the odometry or an open sequence proposed in the last add() call
        #: (aliasing settings odometry_proposals, sequence_proposals), registered, each with its
        #: reason; source "odometry" or "sequence"
        self.last_proposals: list[LoopCandidate] = []
        #: refuse unregistered the candidates the own-pose test rules out whatever their registration
        #: (AliasingFilter.out_of_reach); False registers them too (the same decisions; benchmarks/detector_speed.py)
        self.skip_out_of_reach = True
        #: metres beyond the own-pose tolerance past which a candidate's coarse registration skips the fine
        #: stage (AliasingFilter.expected_place; the own-pose test refuses it wherever the fine stage would end,
        #: docs/loops.md "Off-pose candidates"); None registers every candidate to the end
        self.off_pose_margin_m: float | None = OFF_POSE_MARGIN_M
        self._index = make_index(index, self.dim, **self.index_params)
        self._desc = np.empty((1024, self.dim), dtype=np.float32)
        self._poses: list[np.ndarray] = []
        self._stamps: list[float] = []
        self._scans: list[PreparedScan | None] = []
        self._n = 0
        # frames whose registration structures (covariances, k-d trees) are built, least recently used first
        self._built: OrderedDict[int, None] = OrderedDict()

    # ---- construction -----------------------------------------------------------------------
    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path | None = None,
        *,
        index: str = "exact",
        window: int | None = None,
        top_k: int = 5,
        verify: bool = False,
        device: str = "cpu",
        verifier: Verifier | None = None,
        index_params: dict[str, Any] | None = None,
        max_distance: float | None = None,
        aliasing: AliasingSettings | dict[str, Any] | bool | None = None,
    ) -> LoopDetector:
        """A detector with the model of a checkpoint file or run folder (None: the shipped model).

        window (frames) defaults to the checkpoint's gt.window: pass the dataset's when it is known
        (`orchnet detect` resolves it with orchnet.evaluation.gt_settings); top_k candidates are searched per scan;
        verify=True registers each of them (small_gicp) and keeps the accepted ones, best fitness first;
        `aliasing` (default: on when verifying) sets the aliasing tests (orchnet.loops.aliasing), False turns them off.
        """
        from orchnet.inference import load_model

        resolved = _resolve_checkpoint(path)
        model, cfg = load_model(resolved, device=device)
        name = SHIPPED if path is None or str(path) == SHIPPED else str(Path(path).resolve())
        return cls(
            model,
            cfg,
            checkpoint=name,
            index=index,
            window=window,
            top_k=top_k,
            verify=verify,
            device=device,
            verifier=verifier,
            index_params=index_params,
            max_distance=max_distance,
            aliasing=aliasing,
        )

    # ---- state ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    @property
    def descriptors(self) -> np.ndarray:
        """(N, K) float32 descriptors of the frames added so far (a copy)."""
        return self._desc[: self._n].copy()

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 poses given to add() (NaN where none was given)."""
        return np.array(self._poses).reshape(self._n, 4, 4)

    @property
    def timestamps(self) -> np.ndarray:
        """(N,) float64 timestamps given to add(), seconds (NaN where none was given)."""
        return np.array(self._stamps, dtype=np.float64)

    def _sync_index(self, frame: int) -> None:
        """Insert the frames that left the window of `frame` (0 ... frame - window - 1) into the index."""
        end = max(0, frame - self.window)
        have = len(self._index)
        if end > have:
            self._index.add(self._desc[have:end])

    def _append(self, d: np.ndarray, pose: np.ndarray, stamp: float, scan: PreparedScan | None) -> None:
        if self._n == len(self._desc):
            grown = np.empty((2 * len(self._desc), self.dim), dtype=np.float32)
            grown[: self._n] = self._desc[: self._n]
            self._desc = grown
        self._desc[self._n] = d
        # the stored positions as one array (the odometry proposals' nearest-frame search reads it every add)
        xyz = getattr(self, "_xyz", None)
        if xyz is None or self._n == len(xyz):
            grown = np.empty((max(1024, 2 * self._n), 3), dtype=np.float64)
            grown[: self._n] = np.array([p[:3, 3] for p in self._poses]).reshape(-1, 3) if xyz is None else xyz
            self._xyz = grown
        self._xyz[self._n] = pose[:3, 3]
        self._poses.append(pose)
        self._stamps.append(stamp)
        self._scans.append(scan)
        self._n += 1

    # ---- the online step --------------------------------------------------------------------
    def describe(self, points: np.ndarray, frame: int | None = None) -> np.ndarray:
        """(K,) float32 descriptor of a raw scan as frame `frame` (default: the next frame); stores nothing."""
        frame = self._n if frame is None else int(frame)
        return self._describer(check_points(points, frame), index=frame)

    def search(self, descriptor: np.ndarray, frame: int | None = None, k: int | None = None) -> list[LoopCandidate]:
        """The k nearest frames older than the window of `frame` (default: the next frame), by exact L2."""
        frame = self._n if frame is None else int(frame)
        k = self.top_k if k is None else int(k)
        q = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        if q.shape != (self.dim,) or not np.isfinite(q).all():
            raise DataError(f"search: expected a finite descriptor of shape ({self.dim},), got {q.shape}")
        end = max(0, frame - self.window)
        if end > self._n:
            raise DataError(f"search: frame {frame} needs frames up to {end - 1}, only {self._n} were added")
        self._sync_index(min(frame, self._n))
        if len(self._index) < end:
            raise DataError(f"search: frame {frame} is older than the index (use frames >= {len(self._index)})")
        return self._nearest(q, frame, end, k)

    def _nearest(self, q: np.ndarray, frame: int, end: int, k: int) -> list[LoopCandidate]:
        """The k nearest of frames 0 ... end - 1 (all in the index) by exact L2, as candidates of query `frame`."""
        ids, _ = self._index.search(q, k)
        ids = ids[(ids >= 0) & (ids < end)]
        if len(ids) == 0:
            return []
        diff = self._desc[ids].astype(np.float64) - q.astype(np.float64)
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        order = np.lexsort((ids, dist))
        out = [LoopCandidate(query=frame, match=int(ids[o]), distance=float(dist[o])) for o in order]
        if self.max_distance is not None:
            out = [c for c in out if c.distance <= self.max_distance]
        return out

    def add(
        self,
        points: np.ndarray,
        pose: np.ndarray | None = None,
        timestamp: float | None = None,
        mode: str = "insert",
    ) -> list[LoopCandidate]:
        """Add one raw (M, >=3) scan (sensor frame, metres) and return its loop candidates, best first.

        Without verification: the top_k nearest frames older than the window by descriptor distance
        (within max_distance if set). With verification: those of them whose registration is accepted,
        highest fitness first, each with fitness and relative_pose; with the aliasing tests on (the
        default when verifying) at most one, the loop that passed them all. `pose` (4x4, any fixed
        odometry frame) enables the odometry-consistency test. mode="query" searches every stored
        frame (a map from an earlier run) and stores nothing; its queries are numbered 0, 1, ...
        apart from the stored frames. Every candidate, with its reason, is in `last_candidates`.
        Bad input raises DataError and leaves the detector unchanged.
        """
        if mode not in ADD_MODES:
            raise ConfigError(f"LoopDetector.add: mode={mode!r}: expected one of {', '.join(ADD_MODES)}")
        query = mode == "query"
        frame = self._queries if query else self._n
        pts = check_points(points, frame)
        pose_m = _check_pose(pose, frame)
        stamp = _check_timestamp(timestamp, frame)
        # with registration workers one of them prepares the scan while this process describes it
        pending = self.verifier.prepare_async(pts) if self.verify else None
        try:
            d = self._describer(pts, index=frame)
            if not np.isfinite(d).all():
                raise DataError(f"LoopDetector.add (frame {frame}): the model returned a non-finite descriptor")
            prepared = pending.result() if pending is not None else None
        finally:
            if pending is not None:
                pending.cancel()
        if query:
            self._sync_index(self._n + self.window)
            cands = self._nearest(d, frame, self._n, self.top_k) if self._n else []
            if self.max_distance is not None:
                cands = [c for c in cands if c.distance <= self.max_distance]
        else:
            cands = self.search(d, frame)
        self.last_candidates = list(cands)
        self.last_proposals = []
        if self.verify:
            end = self._n if query else max(0, frame - self.window)
            self.last_own_fitness = self._own_fitness(prepared, None if pose is None else pose_m, mode)
            self.last_threshold = self.verifier.scene_threshold(self.last_own_fitness)
            cands = self._verify(frame, prepared, d, end, None if pose is None else pose_m, mode)
            if self.verifier.relative_threshold > 0:  # the scans a later query's own fitness registers to
                self._own[mode].append((None if pose is None else pose_m, prepared))
        if query:
            self._queries += 1
            return cands
        if prepared is not None:
            # build the scan's registration structures now, once, so later verifications against it only register
            self.verifier._gicp_of(prepared)
        self._append(d, pose_m, stamp, prepared)
        if prepared is not None:
            self._touch(frame)
        return cands

    def set_aliasing(self, aliasing: AliasingSettings | dict[str, Any] | bool | None) -> None:
        """Change the aliasing settings (see __init__); the tests' memory of earlier queries is cleared."""

        self.aliasing = _aliasing_settings(aliasing, self.verify)
        self._reset_filters()

    def _reset_filters(self) -> None:
        """One aliasing filter per add() mode, and the settings its alternatives are registered with.

        The along-row seeds test queries against a map of another run (mode "query"), where a changed
        scene lets a registration slide along the row; within a run only with row_shifts_within_run.
        """
        from orchnet.loops.aliasing import AliasingFilter

        a = self.aliasing
        # within a run the matches are the stream's own earlier frames (the own-pose test); a query's are a map's
        self._filters = {mode: AliasingFilter(a, same_stream=mode != "query") for mode in ADD_MODES}
        within = a if a.row_shifts_within_run or not a.row_shifts_m else a.replace(row_shifts_m=[])
        if within.map_lanes:
            # the map-lane frames are another run's; within a run the own-pose test (or SLAM's gate) places a loop
            within = within.replace(map_lanes=0)
        self._alternative_settings = {mode: a if mode == "query" else within for mode in ADD_MODES}

    #: at most this many stored scans keep their registration structures in memory (rebuilt on demand)
    CACHED_SCANS = 2048

    def _touch(self, frame: int) -> None:
        self._built[frame] = None
        self._built.move_to_end(frame)
        while len(self._built) > self.CACHED_SCANS:
            old, _ = self._built.popitem(last=False)
            if old < len(self._scans) and self._scans[old] is not None:
                self._scans[old]._gicp = None

    def _own_fitness(self, query: PreparedScan, pose: np.ndarray | None, mode: str) -> float:
        """Fitness of `query` registered to its own earlier scan: the latest one at least relative_gap_m away
        (with finite poses) or relative_lag scans back (without); NaN when there is none or the rule is off."""
        from orchnet.loops.aliasing import register_from

        v = self.verifier
        recent = self._own[mode]
        if v.relative_threshold <= 0 or not recent:
            return math.nan
        ref, seed = None, np.eye(4)
        if pose is not None and np.isfinite(pose).all():
            for p, scan in reversed(recent):
                if p is None or not np.isfinite(p).all():
                    break
                if float(np.linalg.norm(p[:3, 3] - pose[:3, 3])) >= v.relative_gap_m:
                    ref, seed = scan, np.linalg.inv(p) @ pose
                    break
        elif len(recent) >= v.relative_lag:
            ref = recent[-v.relative_lag][1]
        if ref is None:
            return math.nan
        fit, _ = register_from(v, query, ref, seed, coarse=True)
        return float(fit)

    def _verify(
        self, frame: int, query: PreparedScan, d: np.ndarray, end: int, pose: np.ndarray | None, mode: str
    ) -> list[LoopCandidate]:
        """Register the candidates of last_candidates (fitness, pose, reason set), apply the aliasing tests.

        The accepted loops are returned (see AliasingFilter.step); the database frames the odometry
        proposes (frames 0 ... end - 1) are registered on the filter's request and join last_candidates.
        """
        from orchnet.loops.aliasing import (
            lane_alternatives,
            map_lane_alternatives,
            map_lane_frames,
            nearest_seeds,
            register_from,
            registration_reason,
        )

        cands = list(self.last_candidates)  # step appends the odometry's proposals: last_proposals
        filt, settings = self._filters[mode], self._alternative_settings[mode]

        for c in cands:
            if self._scans[c.match] is None:
                raise DataError(
                    f"verification: frame {c.match} was added without verification data "
                    "(detector or database created with verify=False)"
                )
        v = self.verifier
        thr = self.last_threshold if math.isfinite(self.last_threshold) else v.threshold

        plans: dict[tuple[bytes, frozenset], list[tuple[int, np.ndarray]]] = {}

        def odometry_plan(predicted: np.ndarray, exclude: set) -> list[tuple[int, np.ndarray]]:
            # the stored frames nearest the position the odometry predicts, each with its seed T_match_query
            # (worked out once per prediction and exclusion in this call)
            key = (np.asarray(predicted, dtype=np.float64).tobytes(), frozenset(exclude))
            if key not in plans:
                plans[key] = nearest_frames(predicted, exclude)
            return plans[key]

        def nearest_frames(predicted: np.ndarray, exclude: set) -> list[tuple[int, np.ndarray]]:
            if end <= 0:
                return []
            a = self.aliasing
            usable = lambda m: self._scans[m] is not None  # noqa: E731
            return nearest_seeds(
                self._xyz[:end], self._poses, predicted, exclude, a.odometry_proposals, a.proposal_m, usable
            )

        def expected_proposals() -> list[tuple[int, np.ndarray]]:
            # the (frame, seed) registrations filt.step is about to ask propose() for
            # (AliasingFilter.expected_requests: odometry proposals, then the open sequence's frame), registered
            # in the candidates' batch so that a worker shares them. Only a request with the same frame and seed
            # bits uses the result: a wrong guess costs its time, no more.
            out: list[tuple[int, np.ndarray]] = []
            exclude = {c.match for c in cands}
            predicted, seq, seed = filt.expected_requests(frame, pose)
            if predicted is not None:
                out += odometry_plan(predicted, exclude)
            exclude |= {m for m, _ in out}
            if seq is not None and seed is not None and seq not in exclude and 0 <= seq < end:
                if self._scans[seq] is not None:
                    out.append((int(seq), seed))
            return out

        # within a run, a stored frame too far from the query's own pose for any registration to pass the
        # own-pose test is refused unregistered (AliasingFilter.out_of_reach: the same decision, less time)
        todo = cands
        if self.aliasing.enabled and pose is not None and self.skip_out_of_reach:
            todo = []
            for c in cands:
                why = filt.out_of_reach(pose, c.match, self._pose_of, v.max_translation)
                if why is None:
                    todo.append(c)
                else:
                    c.accepted, c.reason = False, why
        scans = [self._scans[c.match] for c in todo]
        expects = None
        if self.aliasing.enabled and pose is not None and self.off_pose_margin_m is not None:
            expects = [filt.expected_place(pose, c.match, self._pose_of, self.off_pose_margin_m) for c in todo]
        early: dict[tuple[int, bytes], tuple[float, np.ndarray]] = {}
        planned = expected_proposals() if self.aliasing.enabled and v._fast and v.pool is not None else []
        if planned:
            regs, extra = v.register_many_with(
                query, scans, [(self._scans[m], t, True) for m, t in planned], expects=expects
            )
            for (m, t), r in zip(planned, extra):
                self._touch(m)
                early[(m, np.asarray(t, dtype=np.float64).tobytes())] = r
        else:
            regs = v.register_many(query, scans, expects) if todo else []
        for c, reg in zip(todo, regs):
            self._touch(c.match)
            c.fitness, c.relative_pose = reg.fitness, reg.relative_pose
            c.reason = registration_reason(
                reg.fitness, float(np.linalg.norm(reg.relative_pose[:3, 3])), thr, v.max_translation
            )
            c.accepted = c.reason is None
        if not self.aliasing.enabled:
            kept = sorted((c for c in cands if c.accepted), key=lambda c: (-c.fitness, c.distance, c.match))
            for c in kept:
                c.reason = "accepted: registration (aliasing tests off)"
            return kept

        def alternatives(c: LoopCandidate) -> list[Any]:
            out = lane_alternatives(v, query, self._scans[c.match], c.relative_pose, settings)
            return out + map_lanes(c)

        def map_lanes(c: LoopCandidate) -> list[Any]:
            # the map's own frames of the other lanes beside where c puts the query (settings.map_lanes; the
            # query mode's settings only), each registered from scratch, as a descriptor candidate is
            p_m = self._poses[c.match] if c.match < len(self._poses) else None
            if settings.map_lanes <= 0 or p_m is None or not np.isfinite(p_m).all() or end <= 0:
                return []
            placed = (p_m @ c.relative_pose)[:3, 3]
            usable = lambda m: m < end and self._scans[m] is not None  # noqa: E731
            frames = map_lane_frames(
                self._xyz[:end], placed, p_m, settings.row_spacing, settings.map_lanes, {c.match}, usable
            )
            for _, m in frames:
                self._touch(m)
            return map_lane_alternatives(v, query, frames, [self._scans[m] for _, m in frames])

        def match_pose(m: int) -> np.ndarray | None:
            return self._poses[m]

        def register(m: int, seed: np.ndarray) -> LoopCandidate:
            self._touch(m)
            done = early.pop((m, np.asarray(seed, dtype=np.float64).tobytes()), None)
            fit, rel = done if done is not None else register_from(v, query, self._scans[m], seed, coarse=True)
            dist = float(np.linalg.norm(self._desc[m].astype(np.float64) - d.astype(np.float64)))
            c = LoopCandidate(frame, m, dist, fit, rel)
            c.reason = registration_reason(fit, float(np.linalg.norm(rel[:3, 3])), thr, v.max_translation)
            c.accepted = c.reason is None
            return c

        def propose(
            predicted: np.ndarray | None, exclude: set, frame: int | None = None, seed: np.ndarray | None = None
        ) -> list[LoopCandidate]:
            # a frame an open sequence predicts, registered from its latest pose
            if predicted is None:
                ok = frame is not None and 0 <= frame < end and self._scans[frame] is not None
                return [register(int(frame), seed)] if ok and frame not in exclude else []
            # the stored frames nearest the position the odometry predicts, registered from that pose
            return [register(m, seed) for m, seed in odometry_plan(predicted, exclude)]

        out = filt.step(frame, pose, cands, alternatives, match_pose, propose, v.max_translation)
        self.last_proposals = cands[len(self.last_candidates) :]
        return out

    def _pose_of(self, m: int) -> np.ndarray | None:
        return self._poses[m]

    def verify_pair(self, query_points: np.ndarray, match: int) -> LoopCandidate:
        """Register a raw scan against stored frame `match` (for re-ranking studies): fitness and pose set."""
        if self.verifier is None:
            raise ConfigError("verify_pair: this detector has no verifier (create it with verify=True)")
        if not 0 <= match < self._n or self._scans[match] is None:
            raise DataError(f"verify_pair: frame {match} has no stored verification data")
        q = self.verifier.prepare(check_points(query_points, self._n))
        v = self.verifier.register(q, self._scans[match])
        return LoopCandidate(
            query=self._n, match=match, distance=float("nan"), fitness=v.fitness, relative_pose=v.relative_pose
        )

    # ---- persistence ------------------------------------------------------------------------
    def settings(self) -> dict[str, Any]:
        """What detector.json records (JSON-able)."""
        return {
            "format": DATABASE_FORMAT,
            "version": DATABASE_VERSION,
            "n_frames": self._n,
            "dim": self.dim,
            "model_fingerprint": self.fingerprint,
            "checkpoint": self.checkpoint,
            "model": self.config.model.model_dump(mode="json"),
            "window": self.window,
            "top_k": self.top_k,
            "index": self.index_kind,
            "index_params": self.index_params,
            "max_distance": self.max_distance,
            "verify": self.verify,
            "verifier": None if self.verifier is None else self.verifier.params(),
            "has_scans": self._n > 0 and all(s is not None for s in self._scans),
            "aliasing": self.aliasing.to_dict(),
        }

    def save(
        self, folder: str | Path, overwrite: bool = False, lock: bool = True, poses: np.ndarray | None = None
    ) -> Path:
        """Write the database to `folder` in one atomic swap (see the module docstring); returns the folder.

        An existing database is replaced only with overwrite=True, and then only orchnet's own files
        (other files in the folder are kept); a non-empty folder that is not a loop database is
        refused. The folder's output lock is held while writing (`lock=False` when the caller holds it).
        `poses`, (N, 4, 4) finite, one per stored frame, are saved in poses.npy (float64) instead of
        the poses given to add(), e.g. a dataset's own poses when the detector ran on drifting odometry;
        the detector itself keeps its poses. Bad `poses` are a DataError before anything is written.
        """
        from orchnet.utils.io import output_lock

        folder = Path(folder)
        saved = self.poses if poses is None else self._check_saved_poses(poses, folder)
        check_database_folder(folder, overwrite, flag="the database folder")
        if not lock:
            return self._write(folder, overwrite, saved)
        with output_lock(folder, flag="database folder"):
            return self._write(folder, overwrite, saved)

    def _check_saved_poses(self, poses: Any, folder: Path) -> np.ndarray:
        """`poses` for save() as an (N, 4, 4) float64 array; DataError unless it is one finite pose per frame."""
        want = f"expected ({self._n}, 4, 4) finite float poses, one per stored frame"
        try:
            arr = np.asarray(poses)
        except (TypeError, ValueError) as exc:  # ragged nested lists
            raise DataError(f"{folder}: poses to save: {want}, got {type(poses).__name__} ({exc})") from None
        if arr.dtype.kind not in "fiu":
            raise DataError(f"{folder}: poses to save: {want}, got a {arr.dtype} array")
        if arr.shape != (self._n, 4, 4):
            raise DataError(f"{folder}: poses to save: {want}, got shape {arr.shape}")
        bad = ~np.isfinite(arr).all(axis=(1, 2))
        if bad.any():
            raise DataError(f"{folder}: poses to save: {want}; pose {int(np.argmax(bad))} has NaN or inf values")
        return arr.astype(np.float64)

    def _write(self, folder: Path, overwrite: bool, poses: np.ndarray) -> Path:
        from orchnet.utils.io import atomic_dir

        check_database_folder(folder, overwrite)  # again, now that the folder is locked
        settings = self.settings()
        # atomic_dir keeps the files orchnet did not write (its marker names its own)
        with atomic_dir(folder, overwrite=True) as tmp:
            np.save(tmp / "descriptors.npy", self._desc[: self._n])
            np.save(tmp / "poses.npy", poses)
            np.save(tmp / "timestamps.npy", self.timestamps)
            if settings["has_scans"]:
                sizes = np.array([len(s.cloud) for s in self._scans], dtype=np.int64)
                np.save(tmp / "cloud_offsets.npy", np.r_[0, np.cumsum(sizes)].astype(np.int64))
                np.save(tmp / "clouds.npy", np.concatenate([s.cloud for s in self._scans]).astype(np.float32))
                np.save(tmp / "grids.npy", np.stack([s.grid for s in self._scans]).astype(np.float32))
            (tmp / "detector.json").write_text(json.dumps(settings, indent=2) + "\n")
        return folder

    @classmethod
    def load(
        cls,
        folder: str | Path,
        checkpoint: str | Path | None = None,
        *,
        device: str = "cpu",
        index: str | None = None,
        verify: bool | None = None,
        top_k: int | None = None,
        aliasing: AliasingSettings | dict[str, Any] | bool | None = None,
    ) -> LoopDetector:
        """A detector continuing a saved database; the model is `checkpoint` or the one recorded in the folder.

        Refuses (DataError) a folder whose model fingerprint differs from the model's: its descriptors
        would not be comparable. `index`, `verify`, `top_k` and `aliasing` default to the saved
        settings (a database saved before the aliasing tests existed gets their defaults). Continue
        it with add(), or query it without inserting with add(..., mode="query").
        """
        folder = Path(folder)
        meta_path = folder / "detector.json"
        if not folder.is_dir():
            raise DataError(f"{folder}: no such loop database folder")
        if not meta_path.is_file():
            raise DataError(f"{folder}: not a loop database (no detector.json)")
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"{meta_path}: not valid JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != DATABASE_FORMAT:
            raise DataError(f"{meta_path}: not an orchnet loop database (format marker '{DATABASE_FORMAT}' missing)")
        if meta.get("version") != DATABASE_VERSION:
            raise DataError(
                f"{meta_path}: database version {meta.get('version')!r}, this orchnet reads version {DATABASE_VERSION}"
            )
        _check_settings(meta, meta_path)
        ckpt = checkpoint if checkpoint is not None else meta.get("checkpoint")
        if ckpt is None:
            raise CheckpointError(f"{folder}: the database records no checkpoint; pass checkpoint=")
        vparams = meta.get("verifier")
        verify = bool(meta.get("verify")) if verify is None else bool(verify)
        verifier = None
        if verify:
            from orchnet.loops.verify import Verifier

            if not meta.get("has_scans") and meta["n_frames"] > 0:
                raise DataError(f"{folder}: saved without verification data; load with verify=False")
            try:
                verifier = Verifier(**vparams) if isinstance(vparams, dict) else Verifier()
            except (ConfigError, TypeError, ValueError) as exc:
                raise ConfigError(f"{meta_path}: key 'verifier': {exc}") from None
        if aliasing is None and isinstance(meta.get("aliasing"), dict):
            from orchnet.loops.aliasing import AliasingSettings

            try:
                aliasing = AliasingSettings.from_dict(meta["aliasing"])
            except ConfigError as exc:
                raise ConfigError(f"{meta_path}: key 'aliasing': {exc}") from None
        try:
            det = cls.from_checkpoint(
                ckpt,
                index=index or meta.get("index") or "exact",
                window=meta["window"],
                top_k=top_k or meta.get("top_k") or 5,
                verify=verify,
                device=device,
                verifier=verifier,
                index_params=meta.get("index_params") if index in (None, meta.get("index")) else None,
                max_distance=meta.get("max_distance"),
                aliasing=aliasing,
            )
        except ConfigError as exc:
            raise ConfigError(f"{meta_path}: {exc}") from None
        if det.fingerprint != meta.get("model_fingerprint"):
            raise DataError(
                f"{folder}: written by another model (weights fingerprint "
                f"{str(meta.get('model_fingerprint'))[:12]}..., checkpoint {ckpt} has "
                f"{det.fingerprint[:12]}...); its descriptors are not comparable"
            )
        n = int(meta["n_frames"])
        desc = cls._read_array(folder / "descriptors.npy", (n, det.dim))
        bad = ~np.isfinite(desc).all(axis=1)
        if bad.any():
            raise DataError(f"{folder / 'descriptors.npy'}: row {int(np.argmax(bad))} has NaN or inf values")
        poses = cls._read_array(folder / "poses.npy", (n, 4, 4))
        # a frame added without a pose is all NaN; anything else must be a finite matrix
        finite, missing = np.isfinite(poses).all(axis=(1, 2)), np.isnan(poses).all(axis=(1, 2))
        bad = ~(finite | missing)
        if bad.any():
            raise DataError(
                f"{folder / 'poses.npy'}: pose {int(np.argmax(bad))} has NaN or inf values "
                "(expected a finite 4x4 matrix, or all NaN for a frame added without a pose)"
            )
        stamps = cls._read_array(folder / "timestamps.npy", (n,))
        if np.isinf(stamps).any():
            raise DataError(
                f"{folder / 'timestamps.npy'}: timestamp {int(np.argmax(np.isinf(stamps)))} is infinite "
                "(expected seconds, or NaN where none was given)"
            )
        scans: list[Any] = [None] * n
        if verify and n:
            offsets = cls._read_array(folder / "cloud_offsets.npy", (n + 1,), integer=True)
            if offsets[0] != 0 or np.any(np.diff(offsets) < 0):
                raise DataError(f"{folder / 'cloud_offsets.npy'}: expected increasing offsets from 0")
            clouds = cls._read_array(folder / "clouds.npy", (int(offsets[-1]), 3))
            grids = cls._read_array(folder / "grids.npy", (n, det.verifier.sc.rings, det.verifier.sc.sectors))
            for name, arr in (("clouds.npy", clouds), ("grids.npy", grids)):
                if not np.isfinite(arr).all():
                    raise DataError(f"{folder / name}: NaN or inf values")
            scans = [det.verifier.from_stored(clouds[offsets[i] : offsets[i + 1]], grids[i]) for i in range(n)]
        for i in range(n):
            det._append(desc[i], poses[i].astype(np.float64), float(stamps[i]), scans[i])
        det._sync_index(n)
        return det

    @staticmethod
    def _read_array(path: Path, shape: tuple[int, ...], integer: bool = False) -> np.ndarray:
        if not path.is_file():
            raise DataError(f"{path}: missing from the loop database")
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, EOFError) as exc:
            raise DataError(f"{path}: not a plain .npy array ({exc})") from None
        if not isinstance(arr, np.ndarray):
            raise DataError(f"{path}: expected one .npy array, got an archive")
        if arr.shape != shape:
            raise DataError(f"{path}: expected shape {shape}, got {arr.shape}")
        kind = np.integer if integer else np.floating
        if not np.issubdtype(arr.dtype, kind):
            what = "integers" if integer else "real floating-point numbers"
            raise DataError(f"{path}: expected {what}, got dtype {arr.dtype}")
        return arr
