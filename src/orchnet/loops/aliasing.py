"""Aliasing rejection for verified loop candidates: neighbouring orchard lanes look alike.

A registration can lock onto the same-looking canopy walls one lane over with a high fitness, so
a verified candidate is trusted only after three tests, in this order (each can be switched off):

1. **uniqueness**: the best registered candidate must beat every alternative explanation of the
   query by `margin` in fitness. The alternatives are (a) the same match scan registered from
   seeds shifted by +-1 and +-2 row spacings across the lane (the match scan's y axis; the fine
   stage only, so each stays near its lane hypothesis), unless it converges back to within
   `same_pose_m` of the candidate's pose, (b) the same match registered from seeds shifted by
   each of `row_shifts_m` forwards and backwards along the lane (the match scan's x axis): a
   cross-season registration in a uniform canopy wall can slide metres along the row at a high
   fitness, and then it tells nothing about where along the row the query is (the detector registers
   these for queries against a map of another run only, unless `row_shifts_within_run`: within one
   run the scene is the same, and in the leafless autumn runs the along-row seeds fit nearly as well
   as the truth and rejected every loop), (c) for queries against a map of another run whose frames
   have poses, the map frames of the other lanes (`map_lanes`): the query registered against the map
   frame nearest each position k row spacings across the lane from where the candidate puts it
   (k = +-1 ... +-map_lanes, where the map has a frame within half a row spacing). A lane far over
   is outside what the match scan's lane shifts can stand for (its far field is sparse and occluded),
   yet an orchard's two edge lanes are mirror images (the block on one side, the neighbouring rows
   on the other), so the map's own scan of that lane is the alternative; and (d) the other
   candidates of the top-k list that
   place the query somewhere else (more than half a row spacing away when the database frames
   have poses; more than `same_place_frames` frames apart in the database otherwise).
   **Cumulative lead** (`cumulative_margin`): a candidate that leads every alternative, but by less
   than `margin`, is still unique when the best candidates of `sequence_length` - 1 of the previous
   `sequence_length` - 1 + `sequence_gap` queries led theirs too and agree with it (the same offset D,
   below, within the odometry tolerance; without poses, matches within `sequence_frames` frames per
   query), no other leader of those queries disagrees, and the leads add up to `margin`. Across
   seasons every map lane fits a summer scan nearly as well (its trees stand where the true lane's
   do) and with `map_lanes` lanes tried one of them comes within the margin of the truth, yet the
   truth leads query after query: each query is a weak, independent look at the same question, and
   the sum is the evidence (a sequential test in the spirit of Wald's). The loop is reported at the
   query that completes it, its sequence's earlier queries with it (`confirmed_at`) when
   `late_confirmations`; it needs no other sequence.
2. **odometry consistency** (only when add() gets poses): every unique candidate implies an offset
   D = P_match @ T_match_query @ inv(P_query) between the map's frame and the query's odometry.
   Two loops agree when one's offset, applied to the other's query pose, lands within
   `odometry_tolerance_m` + `odometry_drift` x (odometry path length between the two queries) of
   where the other's registration puts it. A candidate is kept when it agrees with at least as
   many of the unique candidates of the last `odometry_window` queries as it disagrees with
   (pairwise consistency in the spirit of PCM, decided online by a vote).
   **Own poses** (`pose_check`, for a filter whose matches belong to the same stream as its queries:
   the detector's within-run modes): the stream's own poses already say where the match frame lies
   relative to the query, within odometry_tolerance_m + odometry_drift x (path between the two
   frames); a candidate whose registration puts the query farther from where those poses do is
   refused (`odometry: ... off the stream's own poses`) before the best candidate is chosen, and is no
   alternative of the others either. With GNSS poses (drift 0) this bounds every loop to the fix's
   error; with an odometry's 2 % it still stops a two-lane (7 m) alias until the path between the
   visits exceeds 300 m. The drift must bound the poses' real error, or true loops are refused.
3. **sequential consistency**: a loop is confirmed only when `sequence_length` - 1 of the
   previous `sequence_length` - 1 + `sequence_gap` queries also hold candidates that passed 1
   and 2 and whose matches lie within `sequence_frames` frames per frame of query distance of
   this one's match (either direction: a lane can be driven the other way). The loop is
   reported at the query that completes the sequence; with `late_confirmations` the pending
   loops of the earlier queries of that sequence are reported then too (`confirmed_at` = the
   confirming query). A sequence stays open `sequence_open` queries after its latest loop: a
   candidate whose match continues it (within `sequence_frames` frames per query) is accepted at
   once, without waiting for a sequence of its own.

The latest accepted loop's offset D (when add() gets poses) predicts where each later query lies
in the map, within odometry_tolerance_m + odometry_drift x (path since that loop). While that
tolerance is below half a row spacing the odometry tells the lanes apart (an alternative a lane
over disagrees with it by a whole row spacing), so:

- `odometry_overrule`: a candidate that agrees with the prediction is preferred over those that
  do not, the alternatives (lane shifts, other top-k candidates) that disagree with the prediction
  cannot make it `lane_alias`/`ambiguous` (its lane shifts are not registered), and it needs
  neither the vote nor a sequence (the loop it agrees with was confirmed);
- `odometry_proposals`: that many database frames nearest the predicted position (within
  `proposal_m`) are registered from the predicted pose and join the candidates (source
  "odometry"), whether or not the descriptor ranked them;
- `support_fitness` (None: off): a candidate whose registration fitness fell below the
  verifier's threshold but reaches this one is still eligible when it agrees with the prediction
  or continues an open sequence.

Every candidate gets a `reason` (see REASONS); `AliasingFilter.step` is the single decision
path the detector, the localisation proposer and the measurement replay in
scripts/verified_recall.py share.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from orchnet.errors import ConfigError

if TYPE_CHECKING:
    from orchnet.loops.detector import LoopCandidate
    from orchnet.loops.verify import PreparedScan, Verifier

#: Row spacing assumed when the dataset does not record one (metres; the v2 simulator's default).
DEFAULT_ROW_SPACING = 3.5

#: The first word of every candidate's reason.
REASONS = (
    "accepted",  # passed every test that is on
    "fitness",  # registration fitness below the threshold
    "translation",  # registered translation beyond the verifier's max_translation
    "not_best",  # a better candidate of the same query was chosen (one loop per query)
    "lane_alias",  # a lane-shifted registration of the same match explains the query nearly as well
    "ambiguous",  # another top-k candidate puts the query elsewhere with a fitness within the margin
    "odometry",  # disagrees with the recent loops and the odometry
    "sequence",  # not (yet) confirmed by the previous queries
)


def row_spacing_of(meta: Mapping[str, Any] | None) -> float | None:
    """The row spacing (metres) a dataset's meta.yaml records under sim.row_spacing_m, else None."""
    if not isinstance(meta, Mapping):
        return None
    sim = meta.get("sim")
    value = sim.get("row_spacing_m") if isinstance(sim, Mapping) else None
    try:
        v = float(value) if value is not None else math.nan
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def pose_drift_of(meta: Mapping[str, Any] | None) -> float | None:
    """`odometry_drift` for a dataset's own poses: 0.0 when they are GNSS fixes, else None (the default).

    A GNSS position's error is bounded (an RTK fix within centimetres, a float episode within tens of
    centimetres) and does not grow with the distance driven, unlike an odometry's. A dataset says so
    with `pose_source: gnss` in its meta.yaml (what `orchnet convert` writes for a bag's NavSatFix
    poses); an orchnet-simulated run writes its poses as RTK fixes with float episodes
    (sim.rtk_noise_m, sim.gnss_float_*), so it is GNSS too.
    """
    if not isinstance(meta, Mapping):
        return None
    if str(meta.get("pose_source", "")).lower() == "gnss":
        return 0.0
    sim = meta.get("sim")
    if meta.get("source") == "orchnet-sim" and isinstance(sim, Mapping) and "rtk_noise_m" in sim:
        return 0.0
    return None


def _whole(v: Any, low: int) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, np.integer)) and v >= low


def _real(v: Any, low: float, strict: bool = False) -> bool:
    ok = not isinstance(v, bool) and isinstance(v, (int, float, np.floating)) and math.isfinite(v)
    return ok and (v > low if strict else v >= low)


@dataclass(frozen=True)
class AliasingSettings:
    """Settings of the aliasing tests (see the module docstring); validated on construction (ConfigError)."""

    enabled: bool = True
    row_spacing: float = DEFAULT_ROW_SPACING
    lane_shifts: tuple[int, ...] = (1, 2)
    row_shifts_m: tuple[float, ...] = (3.0, 6.0)
    row_shifts_within_run: bool = False
    map_lanes: int = 20
    margin: float = 0.05
    same_pose_m: float = 1.0
    same_place_frames: int = 10
    odometry: bool = True
    odometry_tolerance_m: float = 1.0
    odometry_drift: float = 0.02
    odometry_window: int = 300
    pose_check: bool = True
    sequence_length: int = 3
    sequence_gap: int = 1
    sequence_frames: int = 5
    late_confirmations: bool = True
    sequence_open: int = 10
    cumulative_margin: bool = True
    odometry_overrule: bool = True
    odometry_proposals: int = 1
    sequence_proposals: bool = True
    proposal_m: float = 1.0
    support_fitness: float | None = None

    def __post_init__(self) -> None:
        checks = {
            "enabled": (isinstance(self.enabled, bool), "true or false"),
            "row_spacing": (_real(self.row_spacing, 0.0, strict=True), "a row spacing > 0 metres"),
            "lane_shifts": (
                isinstance(self.lane_shifts, (tuple, list)) and all(_whole(s, 1) for s in self.lane_shifts),
                "a list of whole numbers of row spacings >= 1",
            ),
            "row_shifts_m": (
                isinstance(self.row_shifts_m, (tuple, list))
                and all(_real(d, 0.0, strict=True) for d in self.row_shifts_m),
                "a list of along-row shifts in metres, each > 0 (empty: off)",
            ),
            "row_shifts_within_run": (isinstance(self.row_shifts_within_run, bool), "true or false"),
            "map_lanes": (_whole(self.map_lanes, 0), "a whole number of lanes each side >= 0 (0: off)"),
            "margin": (_real(self.margin, 0.0) and self.margin <= 1.0, "a fitness margin in [0, 1]"),
            "same_pose_m": (_real(self.same_pose_m, 0.0, strict=True), "metres > 0"),
            "same_place_frames": (_whole(self.same_place_frames, 0), "a whole number of frames >= 0"),
            "odometry": (isinstance(self.odometry, bool), "true or false"),
            "odometry_tolerance_m": (_real(self.odometry_tolerance_m, 0.0, strict=True), "metres > 0"),
            "odometry_drift": (_real(self.odometry_drift, 0.0), "a share of the path >= 0"),
            "odometry_window": (_whole(self.odometry_window, 1), "a whole number of queries >= 1"),
            "pose_check": (isinstance(self.pose_check, bool), "true or false"),
            "sequence_length": (_whole(self.sequence_length, 0), "a whole number of queries >= 0 (0: off)"),
            "sequence_gap": (_whole(self.sequence_gap, 0), "a whole number of queries >= 0"),
            "sequence_frames": (_whole(self.sequence_frames, 0), "a whole number of frames >= 0"),
            "late_confirmations": (isinstance(self.late_confirmations, bool), "true or false"),
            "sequence_open": (_whole(self.sequence_open, 0), "a whole number of queries >= 0 (0: off)"),
            "cumulative_margin": (isinstance(self.cumulative_margin, bool), "true or false"),
            "odometry_overrule": (isinstance(self.odometry_overrule, bool), "true or false"),
            "odometry_proposals": (_whole(self.odometry_proposals, 0), "a whole number of frames >= 0 (0: off)"),
            "sequence_proposals": (isinstance(self.sequence_proposals, bool), "true or false"),
            "proposal_m": (_real(self.proposal_m, 0.0, strict=True), "metres > 0"),
            "support_fitness": (
                self.support_fitness is None or (_real(self.support_fitness, 0.0) and self.support_fitness <= 1.0),
                "a fitness in [0, 1], or null (the verifier's threshold)",
            ),
        }
        for key, (ok, expected) in checks.items():
            if not ok:
                raise ConfigError(f"aliasing setting {key}={getattr(self, key)!r}: expected {expected}")
        object.__setattr__(self, "lane_shifts", tuple(int(s) for s in self.lane_shifts))
        object.__setattr__(self, "row_shifts_m", tuple(float(d) for d in self.row_shifts_m))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (saved in detector.json under "aliasing")."""
        d = asdict(self)
        d["lane_shifts"] = list(self.lane_shifts)
        d["row_shifts_m"] = list(self.row_shifts_m)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "aliasing settings") -> AliasingSettings:
        """Settings from a mapping; missing keys take the defaults, unknown keys are a ConfigError."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: expected a mapping of aliasing settings, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown aliasing setting '{unknown[0]}' (expected one of {sorted(known)})")
        kw = dict(data)
        for key in ("lane_shifts", "row_shifts_m"):
            if isinstance(kw.get(key), list):
                kw[key] = tuple(kw[key])
        try:
            return cls(**kw)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def replace(self, **changes: Any) -> AliasingSettings:
        """A copy with some settings changed (validated)."""
        return AliasingSettings.from_dict({**self.to_dict(), **changes})


@dataclass
class Alternative:
    """Another explanation of a query: fitness, T_match_query (4x4), what it is (e.g. 'lane+1', 'frame 123').

    `reference` is the candidate's own fitness on the same points (None: the candidate's fitness):
    a lane-shifted pose moves part of the query out of the match scan's range, so the two are
    compared on the query points both poses keep in range.
    """

    fitness: float
    relative_pose: np.ndarray
    label: str
    reference: float | None = None
    match: int | None = None  # the database frame of another top-k candidate (None: a lane shift)


# ---- registration from a given seed ------------------------------------------------------------
def register_from(
    verifier: Verifier, query: PreparedScan, match: PreparedScan, init: np.ndarray, coarse: bool = False
) -> tuple[float, np.ndarray]:
    """(fitness, T_match_query) of a registration started at `init` (4x4); the fine stage only unless coarse.

    Verifier.refine itself (one seed, in this process); Verifier.refine_many runs several seeds of one
    pair, shared with the verifier's registration workers, with the same results.
    """
    return verifier.refine(query, match, init, coarse=coarse)


def lane_shift_seeds(
    t_match_query: np.ndarray, row_spacing: float, shifts: Sequence[int]
) -> list[tuple[str, np.ndarray]]:
    """Seeds moved by +-k row spacings along the match scan's y axis (across the lane): [(label, 4x4)]."""
    out = []
    for k in shifts:
        for sign in (1, -1):
            s = np.eye(4)
            s[1, 3] = sign * k * row_spacing
            out.append((f"lane{'+' if sign > 0 else '-'}{k}", s @ t_match_query))
    return out


def row_shift_seeds(t_match_query: np.ndarray, shifts_m: Sequence[float]) -> list[tuple[str, np.ndarray]]:
    """Seeds moved by +-d metres along the match scan's x axis (along the lane): [(label, 4x4)]."""
    out = []
    for d in shifts_m:
        for sign in (1, -1):
            s = np.eye(4)
            s[0, 3] = sign * float(d)
            out.append((f"row{'+' if sign > 0 else '-'}{float(d):g}m", s @ t_match_query))
    return out


def map_lane_frames(
    positions: np.ndarray,
    placed: np.ndarray,
    match_pose: np.ndarray,
    row_spacing: float,
    lanes: int,
    exclude: set,
    usable: Callable[[int], bool] | None = None,
) -> list[tuple[str, int]]:
    """The map frames of the other lanes beside a candidate: [(label, frame)], nearest lanes first.

    `placed` (3,) is where the candidate puts the query in the map, `match_pose` (4x4) the match frame's
    pose (its y axis runs across the lane). For k = 1 ... `lanes` and both signs, the map frame nearest
    placed + k x row_spacing along that axis that lies within half a row spacing of it (so it belongs to
    that lane) and is neither in `exclude` nor refused by `usable`, if any; each frame once. `positions` (N, 3)
    may hold non-finite rows (never chosen).
    """
    pos = np.asarray(positions, dtype=np.float64)
    if len(pos) == 0 or lanes <= 0:
        return []
    across = np.asarray(match_pose, dtype=np.float64)[:3, 1]
    out: list[tuple[str, int]] = []
    seen = set(exclude)
    for k in range(1, int(lanes) + 1):
        for sign in (1, -1):
            target = np.asarray(placed, dtype=np.float64) + sign * k * row_spacing * across
            gap = np.linalg.norm(pos[:, :2] - target[:2], axis=1)
            near = np.flatnonzero(gap <= row_spacing / 2)  # NaN rows compare False: never chosen
            for m in (int(i) for i in near[np.argsort(gap[near], kind="stable")]):
                if m in seen or (usable is not None and not usable(m)):
                    continue
                seen.add(m)
                out.append((f"lane{'+' if sign > 0 else '-'}{k} map frame {m}", m))
                break
    return out


def map_lane_alternatives(
    verifier: Verifier, query: PreparedScan, frames: Sequence[tuple[str, int]], scans: Sequence[PreparedScan]
) -> list[Alternative]:
    """The query registered from scratch against each map-lane frame (`map_lane_frames`; `scans` their prepared
    scans, in order), as a descriptor candidate is: one Alternative each, its `match` the frame."""
    regs = verifier.register_many(query, list(scans)) if frames else []
    return [
        Alternative(fitness=float(r.fitness), relative_pose=r.relative_pose, label=label, match=m)
        for (label, m), r in zip(frames, regs)
    ]


def nearest_seeds(
    positions: np.ndarray,
    poses: Sequence[np.ndarray] | np.ndarray,
    predicted: np.ndarray,
    exclude: set,
    count: int,
    radius: float,
    usable: Callable[[int], bool] | None = None,
) -> list[tuple[int, np.ndarray]]:
    """The odometry proposals' frames: up to `count` frames nearest `predicted` (4x4, the query's pose in the
    map frame) within `radius` metres, nearest first, none in `exclude` nor refused by `usable`, each with its
    seed T_match_query = inv(pose) @ predicted. `positions` (N, 3) may hold non-finite rows (never chosen)."""
    if len(positions) == 0:
        return []
    gap = np.linalg.norm(np.asarray(positions, dtype=np.float64) - np.asarray(predicted)[:3, 3], axis=1)
    gap[~np.isfinite(gap)] = np.inf
    out: list[tuple[int, np.ndarray]] = []
    for m in np.argsort(gap, kind="stable"):
        if len(out) >= count or not gap[m] <= radius:
            break
        if int(m) in exclude or (usable is not None and not usable(int(m))):
            continue
        out.append((int(m), np.linalg.inv(poses[m]) @ predicted))
    return out


def shared_fitness(
    verifier: Verifier, query: PreparedScan, match: PreparedScan, t_a: np.ndarray, t_b: np.ndarray
) -> tuple[float, float]:
    """Fitness of two poses of the query in the match on the query points both keep within the match's range.

    A pose that moves the query sideways pushes its far side out of the match scan's crop circle
    (those points can never be inliers); counting only the points inside under both poses
    compares the two hypotheses on equal terms.
    """
    pts = query.cloud.astype(np.float64)
    in_a, inlier_a = _placed(verifier, match, pts, t_a)
    in_b, inlier_b = _placed(verifier, match, pts, t_b)
    return _shared(in_a, inlier_a, in_b, inlier_b)


def _placed(verifier: Verifier, match: PreparedScan, pts: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inside, inlier): per query point (N, 3 float64) under pose t, whether it stays within the match's
    range and whether it lies within inlier_radius of a match voxel centre."""
    verifier._gicp_of(match)
    q = pts @ t[:3, :3].T + t[:3, 3]
    inside = np.hypot(q[:, 0], q[:, 1]) < verifier.max_range - verifier.inlier_radius
    _, sq = match._gicp[1].batch_nearest_neighbor_search(q, num_threads=verifier.num_threads)
    return inside, np.asarray(sq, dtype=np.float64).ravel() <= verifier.inlier_radius**2


def _shared(in_a: np.ndarray, inlier_a: np.ndarray, in_b: np.ndarray, inlier_b: np.ndarray) -> tuple[float, float]:
    """The two inlier shares over the points inside under both poses ((0, 0) when none is)."""
    inside = in_a & in_b
    if not inside.any():
        return 0.0, 0.0
    return float(inlier_a[inside].mean()), float(inlier_b[inside].mean())


def lane_alternatives(
    verifier: Verifier,
    query: PreparedScan,
    match: PreparedScan,
    t_match_query: np.ndarray,
    settings: AliasingSettings,
) -> list[Alternative]:
    """The match registered from every lane-shifted and row-shifted seed of the candidate's pose.

    Each alternative's fitness and the candidate's `reference` fitness are counted on the query
    points both poses keep in range (`shared_fitness`). The seeds are registered together
    (Verifier.refine_many: shared with the verifier's registration workers when it has some),
    with the results of registering them one by one (register_from); the candidate's own pose is
    placed in the match once for all of them.
    """
    seeds = lane_shift_seeds(t_match_query, settings.row_spacing, settings.lane_shifts)
    seeds += row_shift_seeds(t_match_query, settings.row_shifts_m)
    if not seeds:
        return []
    regs = verifier.refine_many(query, match, [seed for _, seed in seeds])
    pts = query.cloud.astype(np.float64)
    own = _placed(verifier, match, pts, t_match_query)
    out = []
    for (label, _), (_, t) in zip(seeds, regs):
        ref, fit = _shared(*own, *_placed(verifier, match, pts, t))
        out.append(Alternative(fitness=fit, relative_pose=t, label=label, reference=ref))
    return out


# ---- the online decision -----------------------------------------------------------------------
def _finite_pose(p: np.ndarray | None) -> bool:
    return p is not None and bool(np.isfinite(p).all())


@dataclass
class _Evidence:
    """A candidate that passed uniqueness: where it puts the query."""

    query: int
    match: int
    offset: np.ndarray | None  # D = P_match T inv(P_query), None without poses
    path: float  # odometry path length at the query (metres), nan without poses
    candidate: LoopCandidate | None = None  # the query's best candidate (a pending one may be confirmed late)
    #: by how much it led every alternative in fitness (math.inf: none to lead; setting cumulative_margin)
    lead: float = math.inf


@dataclass
class _Reference:
    """The latest accepted loop's map-to-odometry offset, where it still tells the lanes apart."""

    evidence: _Evidence
    predicted: np.ndarray  # the query's pose in the map frame (4x4) by that offset and the odometry
    tolerance: float  # metres, < half a row spacing


#: a candidate proposed by the odometry gets this `source` (the descriptor's top-k: "descriptor"),
#: one proposed by an open sequence SEQUENCE_SOURCE
ODOMETRY_SOURCE = "odometry"
SEQUENCE_SOURCE = "sequence"

#: propose(predicted, exclude) -> registered candidates of the database frames nearest `predicted`
#: (4x4, the query's pose in the map frame), none of them in `exclude` (the matches so far);
#: propose(None, exclude, frame=m, seed=T) -> database frame m registered from T_match_query = T
#: (empty when m is no database frame)
Proposer = Callable[..., list["LoopCandidate"]]


class AliasingFilter:
    """The online aliasing tests of one stream of queries (see the module docstring).

    `step` takes the verified candidates of one query (registration fitness and pose set, with
    `accepted` False where the registration itself failed) and returns the trusted loops: at most
    one of this query, first, then the pending loops of earlier queries its sequence confirmed
    (`confirmed_at` set). Every candidate's `accepted` and `reason` are set.
    """

    def __init__(self, settings: AliasingSettings, same_stream: bool = False) -> None:
        self.settings = settings
        #: the matches are earlier queries of this stream, numbered alike (the own-pose test applies)
        self.same_stream = bool(same_stream)
        self._path_at: dict[int, float] = {}  # the odometry path length at each query of this stream
        # the evidence (or None) of the last sequence_length - 1 + sequence_gap steps, oldest first
        self._recent: deque[_Evidence | None] = deque(
            maxlen=max(settings.sequence_length - 1 + settings.sequence_gap, 1)
        )
        self._pool: deque[_Evidence] = deque()
        # the leader (or None) of the same steps as _recent, oldest first (setting cumulative_margin)
        self._leaders: deque[_Evidence | None] = deque(maxlen=self._recent.maxlen)
        self._last_pose: np.ndarray | None = None
        self._path = 0.0
        self._open: tuple[int, int] | None = None  # (query, match) of the latest accepted loop
        self._open_pose: np.ndarray | None = None  # its T_match_query
        self._rate: float | None = None  # match frames per query of the sequence it continued
        self._anchor: _Evidence | None = None  # the latest accepted loop with an offset

    def reset(self) -> None:
        """Forget every earlier query (a new stream)."""
        self.__init__(self.settings, self.same_stream)  # type: ignore[misc]

    # the state a frame adds even without candidates: the odometry path length
    def _advance(self, pose: np.ndarray | None) -> float:
        if not _finite_pose(pose):
            return math.nan
        if self._last_pose is not None:
            self._path += float(np.linalg.norm(pose[:3, 3] - self._last_pose[:3, 3]))
        self._last_pose = np.asarray(pose, dtype=np.float64)
        return self._path

    def _path_after(self, pose: np.ndarray) -> float:
        """The odometry path length `_advance(pose)` will make of the next query (no state changes)."""
        path = self._path
        if self._last_pose is not None:
            path += float(np.linalg.norm(np.asarray(pose)[:3, 3] - self._last_pose[:3, 3]))
        return path

    def expected_requests(
        self, query: int, query_pose: np.ndarray | None
    ) -> tuple[np.ndarray | None, int | None, np.ndarray | None]:
        """What `step(query, query_pose, ...)` will ask its proposer for, worked out before it runs (no state
        changes): (the predicted map pose the odometry proposals are drawn around, or None; the frame an open
        sequence proposes, or None; the seed T_match_query that frame is registered from, or None).

        A caller may register these early (the detector batches them with the query's candidates); `step`
        still asks `propose` and decides alone, so a stale guess costs a registration, never a decision.
        """
        s = self.settings
        predicted = None
        if s.odometry_proposals > 0 and _finite_pose(query_pose):
            ref = self._reference(query_pose, self._path_after(query_pose))
            predicted = None if ref is None else ref.predicted
        frame = self._sequence_frame(query)
        seed = None if frame is None or self._open_pose is None else np.array(self._open_pose, dtype=np.float64)
        return predicted, (None if seed is None else frame), seed

    def _reference(self, query_pose: np.ndarray | None, path: float) -> _Reference | None:
        """The latest accepted loop's prediction of this query, when its tolerance is below half a row spacing."""
        s, a = self.settings, self._anchor
        wanted = s.odometry_overrule or s.odometry_proposals > 0
        if not (s.odometry and wanted) or a is None or a.offset is None or not _finite_pose(query_pose):
            return None
        tol = s.odometry_tolerance_m + s.odometry_drift * abs(path - a.path)
        if not tol < s.row_spacing / 2:
            return None
        return _Reference(evidence=a, predicted=a.offset @ query_pose, tolerance=tol)

    def step(
        self,
        query: int,
        query_pose: np.ndarray | None,
        candidates: list[LoopCandidate],
        alternatives: Callable[[LoopCandidate], list[Alternative]],
        match_pose: Callable[[int], np.ndarray | None],
        propose: Proposer | None = None,
        max_translation: float = math.inf,
    ) -> list[LoopCandidate]:
        """Decide one query's candidates (see the class docstring); `alternatives(c)` registers c's lane shifts.

        Steps are consecutive queries (frames for the detector, calls for a localisation proposer);
        `query` numbers them, in increasing order. `propose` (see `Proposer`) registers the database
        frames the odometry predicts (setting odometry_proposals); they are appended to
        `candidates`, with source "odometry". `max_translation` bounds the registered translation
        of a candidate below the registration threshold that `support_fitness` admits.
        """
        s = self.settings
        path = self._advance(query_pose)
        if self.same_stream and math.isfinite(path):
            self._path_at[int(query)] = path
        while self._pool and self._pool[0].query < query - s.odometry_window:
            self._pool.popleft()
        ref = self._reference(query_pose, path)
        if ref is not None and propose is not None and s.odometry_proposals > 0:
            for c in propose(ref.predicted, {c.match for c in candidates}):
                c.source = ODOMETRY_SOURCE
                candidates.append(c)
        frame = self._sequence_frame(query)
        if frame is not None and propose is not None and frame not in {c.match for c in candidates}:
            for c in propose(None, {c.match for c in candidates}, frame=frame, seed=self._open_pose):
                c.source = SEQUENCE_SOURCE
                candidates.append(c)
        evidence: list[_Evidence] = []
        leader: list[_Evidence] = []
        out = self._decide(
            query, query_pose, path, candidates, alternatives, match_pose, evidence, ref, max_translation, leader
        )
        if out:
            self._remember(query, out)
            if evidence and evidence[0].offset is not None:
                self._anchor = evidence[0]
        self._recent.append(evidence[0] if evidence else None)
        self._leaders.append(leader[0] if leader else None)
        return out

    def _sequence_frame(self, query: int) -> int | None:
        """The database frame an open sequence predicts for `query` (setting sequence_proposals), else None."""
        s = self.settings
        if not s.sequence_proposals or self._open is None or self._rate is None or s.sequence_length <= 1:
            return None
        dq = query - self._open[0]
        if not 0 < dq <= s.sequence_open:
            return None
        frame = int(round(self._open[1] + self._rate * dq))
        return frame if frame >= 0 else None

    def _remember(self, query: int, out: list[LoopCandidate]) -> None:
        """The accepted loop opens (or continues) a sequence: its match, pose and frames per query."""
        s, best = self.settings, out[0]
        earlier = [(c.query, c.match) for c in out[1:]]  # the late confirmations
        earlier += [(e.query, e.match) for e in self._recent if e is not None and e.candidate and e.candidate.accepted]
        if self._open is not None and 0 < query - self._open[0] <= s.sequence_open:
            earlier.append(self._open)
        earlier = [(q, m) for q, m in earlier if q < query and abs(best.match - m) <= s.sequence_frames * (query - q)]
        self._rate = None
        if earlier:
            q, m = max(earlier)
            self._rate = (best.match - m) / (query - q)
        self._open, self._open_pose = (query, best.match), best.relative_pose

    @staticmethod
    def _map_position(
        c: LoopCandidate | Alternative, match: int | None, match_pose: Callable[[int], np.ndarray | None]
    ) -> np.ndarray | None:
        """Where c puts the query in the map frame (None without the match's pose)."""
        p = None if match is None else match_pose(match)
        if not _finite_pose(p) or c.relative_pose is None:
            return None
        return (p @ c.relative_pose)[:3, 3]

    def _decide(
        self,
        query: int,
        query_pose: np.ndarray | None,
        path: float,
        candidates: list[LoopCandidate],
        alternatives: Callable[[LoopCandidate], list[Alternative]],
        match_pose: Callable[[int], np.ndarray | None],
        evidence: list[_Evidence],
        ref: _Reference | None,
        max_translation: float,
        leader: list[_Evidence] | None = None,
    ) -> list[LoopCandidate]:
        s = self.settings

        def odometry_error(c: LoopCandidate) -> float:
            """Metres between where c puts the query and where the reference loop's odometry does (inf: unknown)."""
            if ref is None:
                return math.inf
            here = self._map_position(c, c.match, match_pose)
            return math.inf if here is None else float(np.linalg.norm(here - ref.predicted[:3, 3]))

        def continues(c: LoopCandidate) -> bool:
            if self._open is None or s.sequence_length <= 1 or s.sequence_open <= 0:
                return False
            dq = query - self._open[0]
            return 0 < dq <= s.sequence_open and abs(c.match - self._open[1]) <= s.sequence_frames * dq

        def agrees_odometry(c: LoopCandidate) -> bool:
            return s.odometry_overrule and ref is not None and odometry_error(c) <= ref.tolerance

        def supported(c: LoopCandidate) -> bool:
            return agrees_odometry(c) or continues(c)

        passed = [c for c in candidates if c.accepted]
        relaxed = []
        if s.support_fitness is not None:
            for c in candidates:
                if (
                    c.accepted
                    or c.fitness is None
                    or c.relative_pose is None
                    or not (c.reason or "").startswith("fitness")
                ):
                    continue
                if c.fitness >= s.support_fitness and np.linalg.norm(c.relative_pose[:3, 3]) <= max_translation:
                    if supported(c):
                        relaxed.append(c)
        eligible = passed + relaxed
        off_pose = self._own_pose_refusals(query_pose, path, candidates, match_pose)
        eligible = [c for c in eligible if id(c) not in off_pose]
        if not eligible:
            return []
        agrees = {id(c): agrees_odometry(c) for c in eligible}
        cont = {id(c): continues(c) for c in eligible}
        eligible.sort(key=lambda c: (not agrees[id(c)], not cont[id(c)], -(c.fitness or 0.0), c.distance, c.match))
        best = eligible[0]
        why_best = (
            "agrees with the odometry"
            if agrees[id(best)]
            else "continues the confirmed sequence"
            if cont[id(best)]
            else "fits better"
        )
        for c in eligible[1:]:
            if c.accepted:
                c.accepted = False
                c.reason = f"not_best: frame {best.match} {why_best} ({best.fitness:.3f})"
        fit = float(best.fitness or 0.0)
        low_note = "" if best.accepted else f", fitness {fit:.3f} >= support_fitness {s.support_fitness:g}"
        # 1. uniqueness; a candidate that agrees with the reference loop's odometry cannot be a lane
        #    over (its tolerance is below half a row spacing): the alternatives that disagree with
        #    the odometry are overruled and its lane shifts are not registered
        overrule = agrees[id(best)]
        # a frame an open sequence proposed, registered within proposal_m of the sequence's latest
        # pose, stays in that sequence's lane: its lane shifts are not registered either
        in_lane = (
            best.source == SEQUENCE_SOURCE
            and cont[id(best)]
            and self._open_pose is not None
            and best.relative_pose is not None
            and float(np.linalg.norm(best.relative_pose[:3, 3] - self._open_pose[:3, 3])) <= s.proposal_m
        )
        others = self._topk_alternatives(best, [c for c in candidates if id(c) not in off_pose], match_pose)
        alts = [] if overrule or in_lane else alternatives(best)
        here = self._map_position(best, best.match, match_pose)

        def same_place(a: Alternative) -> bool:
            # a registration that came back to the candidate's own pose is no alternative: a shift of the same
            # match by its T_match_query, another map frame (a map lane) by where it puts the query in the map
            if a.match is None:
                return _same_pose(a.relative_pose, best.relative_pose, s.same_pose_m)
            there = self._map_position(a, a.match, match_pose)
            return here is not None and there is not None and float(np.linalg.norm(here - there)) <= s.same_pose_m

        alts = [a for a in alts if not same_place(a)]
        overruled = 0
        if overrule:
            keep = []
            for a in others:
                there = self._map_position(a, a.match, match_pose)
                if there is not None and float(np.linalg.norm(there - ref.predicted[:3, 3])) > ref.tolerance:
                    overruled += 1
                else:
                    keep.append(a)
            others = keep

        def lead(a: Alternative) -> float:
            return (fit if a.reference is None else a.reference) - a.fitness

        best_alt = min(alts + others, key=lead, default=None)
        best.alternative_fitness = None if best_alt is None else float(best_alt.fitness)
        best_lead = math.inf if best_alt is None else lead(best_alt)
        p_m = match_pose(best.match)
        offset = None
        if _finite_pose(query_pose) and _finite_pose(p_m) and best.relative_pose is not None:
            offset = p_m @ best.relative_pose @ np.linalg.inv(query_pose)
        if best_lead > 0 and leader is not None:
            leader.append(_Evidence(query, best.match, offset, path, candidate=best, lead=best_lead))
        cumulative: list[_Evidence] | None = None
        if best_alt is not None and best_lead < s.margin:
            cumulative = self._cumulative(query, best.match, offset, path, best_lead, query_pose)
            if cumulative is None:
                code = "lane_alias" if best_alt.label.startswith("lane") else "ambiguous"
                ref_fit = fit if best_alt.reference is None else best_alt.reference
                best.accepted = False
                best.reason = (
                    f"{code}: {best_alt.label} reaches fitness {best_alt.fitness:.3f} against {ref_fit:.3f} "
                    f"(margin {s.margin:g})"
                )
                return []
        margin_note = "no alternative" if best_alt is None else f"margin {best_lead:.3f}"
        if cumulative is not None:
            total = best_lead + sum(min(e.lead, s.margin) for e in cumulative)
            margin_note += f", cumulative lead {total:.3f} over {len(cumulative) + 1} queries"
        if overrule:
            margin_note += f", lane shifts and {overruled} other candidates overruled by the odometry"
        elif in_lane:
            margin_note += ", proposed by the open sequence and registered in its lane (no lane shifts)"
        # 2. odometry consistency
        ev = _Evidence(query=query, match=best.match, offset=None, path=path, candidate=best)
        odo_note = ""
        if s.odometry and offset is not None:
            ev.offset = offset
            agree, disagree = self._vote(ev, query_pose)
            self._pool.append(ev)
            if agrees[id(best)]:
                odo_note = (
                    f", agrees with the odometry of the loop at query {ref.evidence.query} "
                    f"({odometry_error(best):.2f} m <= {ref.tolerance:.2f} m)"
                )
            elif disagree > agree:
                best.accepted = False
                best.reason = f"odometry: disagrees with {disagree} of {agree + disagree} recent loops"
                return []
            else:
                odo_note = f", odometry agrees with {agree}/{agree + disagree}"
        evidence.append(ev)
        # 3. sequential consistency (a loop the confirmed loop's odometry supports needs none)
        seq_note = ""
        late: list[LoopCandidate] = []
        if cumulative is not None:
            # the cumulative lead is a sequence of its own: its earlier queries' loops are confirmed with it
            seq_note = f", sequence {len(cumulative) + 1}/{s.sequence_length} by cumulative lead"
            if s.late_confirmations:
                late = self._confirm_leaders(query, cumulative)
        elif s.sequence_length > 1 and not agrees[id(best)]:
            need = s.sequence_length - 1
            if cont[id(best)]:
                seq_note = f", continues the sequence accepted at query {self._open[0]}"
            else:
                support = self._support(query, best.match)
                if support < need:
                    best.accepted = False
                    best.reason = f"sequence: {support} of the previous {need} queries agree (pending){low_note}"
                    return []
                seq_note = f", sequence {support + 1}/{s.sequence_length}"
                if s.late_confirmations:
                    late = self._confirm_late(query, best.match)
        best.accepted = True
        best.reason = f"accepted: {margin_note}{odo_note}{seq_note}{low_note}"
        return [best, *late]

    def own_pose_error(
        self,
        query_pose: np.ndarray | None,
        path: float,
        c: LoopCandidate,
        match_pose: Callable[[int], np.ndarray | None],
    ) -> tuple[float, float] | None:
        """(metres between where c's registration and where the stream's own poses put the query, the tolerance),
        or None when the own-pose test does not apply (off, another stream's map, a pose or path unknown)."""
        if c.relative_pose is None:
            return None
        p_m = match_pose(c.match)
        tol = self._own_pose_tolerance(query_pose, path, c.match, p_m)
        if tol is None:
            return None
        here = (p_m @ c.relative_pose)[:3, 3]
        return float(np.linalg.norm(here - np.asarray(query_pose)[:3, 3])), tol

    def _own_pose_tolerance(
        self, query_pose: np.ndarray | None, path: float, match: int, p_m: np.ndarray | None
    ) -> float | None:
        """odometry_tolerance_m + odometry_drift x (path between the match and the query), or None when the
        own-pose test does not apply (off, another stream's map, a pose or path unknown)."""
        s = self.settings
        path_m = self._path_at.get(int(match))
        if not (s.odometry and s.pose_check and self.same_stream) or path_m is None or not math.isfinite(path):
            return None
        if not (_finite_pose(query_pose) and _finite_pose(p_m)):
            return None
        return s.odometry_tolerance_m + s.odometry_drift * abs(path - path_m)

    def _own_pose_refusals(
        self,
        query_pose: np.ndarray | None,
        path: float,
        candidates: list[LoopCandidate],
        match_pose: Callable[[int], np.ndarray | None],
    ) -> set[int]:
        """ids of the registered candidates the own-pose test rules out: none of them is an alternative of
        another, and those the registration had accepted are refused (accepted / reason set)."""
        out = set()
        for c in candidates:
            got = self.own_pose_error(query_pose, path, c, match_pose)
            if got is not None and got[0] > got[1]:
                out.add(id(c))
                if c.accepted or (c.reason or "").startswith("fitness"):
                    c.reason = f"odometry: {got[0]:.2f} m off the stream's own poses (tolerance {got[1]:.2f} m)"
                c.accepted = False
        return out

    def out_of_reach(
        self, query_pose: np.ndarray | None, match: int, match_pose: Callable[[int], np.ndarray | None], reach: float
    ) -> str | None:
        """Why stored frame `match` cannot pass the own-pose test for a query at `query_pose` whose registration
        moves at most `reach` metres (the verifier's max_translation), else None; no state changes.

        The registered query lies within `reach` of the match's pose, so a match farther than reach + the
        tolerance from the query's own pose is refused whatever its registration: the detector need not
        register it (the decision is the same, without the registration's time).
        """
        if not math.isfinite(reach) or not _finite_pose(query_pose):
            return None
        path = self._path_after(query_pose)
        p_m = match_pose(match)
        tol = self._own_pose_tolerance(query_pose, path, match, p_m)
        if tol is None:
            return None
        gap = float(np.linalg.norm(p_m[:3, 3] - np.asarray(query_pose)[:3, 3]))
        if gap <= reach + tol:
            return None
        return f"odometry: frame {match} lies {gap:.1f} m from the query by its own poses (> {reach + tol:.2f} m)"

    def expected_place(
        self,
        query_pose: np.ndarray | None,
        match: int,
        match_pose: Callable[[int], np.ndarray | None],
        margin: float,
    ) -> tuple[np.ndarray, float] | None:
        """(the query's position in stored frame `match`'s frame by the stream's own poses, the own-pose tolerance
        + `margin` metres), or None when the own-pose test does not apply; no state changes.

        A registration that puts the query farther than the tolerance from that position is refused by the
        own-pose test, so one whose coarse stage ends more than tolerance + margin away, farther than the fine
        stage moves a registration (docs/loops.md, "Off-pose candidates"), can skip the fine stage
        (Verifier.register's `expect`).
        """
        if not _finite_pose(query_pose):
            return None
        p_m = match_pose(match)
        tol = self._own_pose_tolerance(query_pose, self._path_after(query_pose), match, p_m)
        if tol is None or p_m is None:
            return None
        here = np.linalg.solve(np.asarray(p_m, dtype=np.float64), np.asarray(query_pose, dtype=np.float64))
        return here[:3, 3].copy(), float(tol + margin)

    def _agree(
        self, a: _Evidence, match: int, offset: np.ndarray | None, path: float, query: int, pose: np.ndarray | None
    ) -> bool:
        """Whether leader `a` puts the query where (offset, match) does: the vote's test with poses, else
        the sequence test's match frames."""
        s = self.settings
        if a.offset is not None and offset is not None and _finite_pose(pose):
            tol = s.odometry_tolerance_m + s.odometry_drift * abs(path - a.path)
            return float(np.linalg.norm((a.offset @ pose)[:3, 3] - (offset @ pose)[:3, 3])) <= tol
        if (a.offset is None) != (offset is None):
            return False
        return abs(a.match - match) <= s.sequence_frames * abs(query - a.query)

    def _cumulative(
        self, query: int, match: int, offset: np.ndarray | None, path: float, lead: float, pose: np.ndarray | None
    ) -> list[_Evidence] | None:
        """The earlier leaders that make a narrow lead (0 < lead < margin) unique (setting cumulative_margin):
        sequence_length - 1 of the recent steps' leaders agree with it, none of them disagrees, and the leads
        (each counted up to the margin) add up to the margin; else None."""
        s = self.settings
        if not s.cumulative_margin or s.sequence_length <= 1 or not lead > 0:
            return None
        recent = [a for a in self._leaders if a is not None]
        agreeing = [a for a in recent if self._agree(a, match, offset, path, query, pose)]
        if len(agreeing) < len(recent) or len(agreeing) < s.sequence_length - 1:
            return None
        if lead + sum(min(a.lead, s.margin) for a in agreeing) < s.margin:
            return None
        return agreeing

    def _confirm_leaders(self, query: int, leaders: list[_Evidence]) -> list[LoopCandidate]:
        """The refused or pending loops of the earlier leaders a cumulative lead confirmed, now accepted."""
        out = []
        for a in leaders:
            c = a.candidate
            if c is None or c.accepted or not (c.reason or "").startswith(("lane_alias", "ambiguous", "sequence")):
                continue
            c.accepted, c.confirmed_at = True, query
            c.reason = f"accepted: late, its cumulative lead was completed at query {query}"
            out.append(c)
        return out

    def _confirm_late(self, query: int, match: int) -> list[LoopCandidate]:
        """The pending loops of the earlier queries of the sequence `query` confirmed, now accepted (oldest first)."""
        out = []
        for ev in self._recent:
            c = ev.candidate if ev is not None else None
            if c is None or c.accepted or not (c.reason or "").startswith("sequence"):
                continue
            if abs(ev.match - match) <= self.settings.sequence_frames * abs(query - ev.query):
                c.accepted, c.confirmed_at = True, query
                c.reason = f"accepted: late, its sequence was confirmed at query {query}"
                out.append(c)
        return out

    def _topk_alternatives(
        self, best: LoopCandidate, candidates: list[LoopCandidate], match_pose: Callable[[int], np.ndarray | None]
    ) -> list[Alternative]:
        s = self.settings
        out = []
        p_best = match_pose(best.match)
        for c in candidates:
            if c is best or c.fitness is None or c.relative_pose is None:
                continue
            p_c = match_pose(c.match)
            if _finite_pose(p_best) and _finite_pose(p_c):
                here = (p_best @ best.relative_pose)[:3, 3]
                there = (p_c @ c.relative_pose)[:3, 3]
                elsewhere = float(np.linalg.norm(here - there)) > s.row_spacing / 2
            else:
                elsewhere = abs(c.match - best.match) > s.same_place_frames
            if elsewhere:
                out.append(
                    Alternative(
                        fitness=float(c.fitness), relative_pose=c.relative_pose, label=f"frame {c.match}", match=c.match
                    )
                )
        return out

    def _vote(self, ev: _Evidence, query_pose: np.ndarray) -> tuple[int, int]:
        s = self.settings
        measured = (ev.offset @ query_pose)[:3, 3]
        agree = disagree = 0
        for other in self._pool:
            if other.offset is None or other.query == ev.query:
                continue
            predicted = (other.offset @ query_pose)[:3, 3]
            tol = s.odometry_tolerance_m + s.odometry_drift * abs(ev.path - other.path)
            if float(np.linalg.norm(predicted - measured)) <= tol:
                agree += 1
            else:
                disagree += 1
        return agree, disagree

    def _support(self, query: int, match: int) -> int:
        """How many of the previous steps (up to length - 1 + gap back) hold agreeing evidence."""
        s = self.settings
        n = 0
        for ev in self._recent:
            if ev is not None and abs(ev.match - match) <= s.sequence_frames * abs(query - ev.query):
                n += 1
        return min(n, s.sequence_length - 1)


def _same_pose(a: np.ndarray, b: np.ndarray | None, tol: float) -> bool:
    return b is not None and float(np.linalg.norm(a[:3, 3] - b[:3, 3])) <= tol


def registration_reason(fitness: float, translation: float, threshold: float, max_translation: float) -> str | None:
    """Why a registration was refused ("fitness: ..." / "translation: ..."), None when it was accepted."""
    if fitness < threshold:
        return f"fitness: {fitness:.3f} < {threshold:g}"
    if translation > max_translation:
        return f"translation: {translation:.1f} m > {max_translation:g} m"
    return None
