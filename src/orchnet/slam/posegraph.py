"""The pose graph: odometry edges with their covariance and verified loop edges under a robust kernel (gtsam).

Nodes are the place-recognition frames. Loops are screened online: a verified loop joins the graph
only when its relative pose agrees with the one the current estimate predicts (iSAM2 keeps that
estimate up to date, with Gaussian loop edges so that the first loop after a long drift pulls the
whole path), within a gate that grows with the distance travelled since the two ends were last
tied together. The final trajectory is a batch Levenberg-Marquardt solution of the whole graph,
with a robust (Cauchy) kernel on every loop edge, started from the iSAM2 estimate: a loop that
passed the gate but disagrees with the others loses its weight there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from orchnet.settings.slam import SlamConfig


@dataclass
class LoopEdge:
    """A loop: node `query` seen from node `match`; `relative_pose` (4x4) is query's pose in match's frame."""

    query: int
    match: int
    relative_pose: np.ndarray
    fitness: float
    distance: float
    accepted: bool = False
    reason: str = ""
    #: the detector's registration, before orchnet.slam.refine polished it (None: not refined)
    verified_pose: np.ndarray | None = None
    refined: bool = False


def _gtsam():
    from orchnet.utils.optional import require

    return require("gtsam", "the SLAM pose graph")


def odometry_sigmas(rel: np.ndarray, cfg: SlamConfig, kind: str | None = None) -> np.ndarray:
    """(6,) std of one odometry edge in gtsam's Pose3 tangent order (roll, pitch, yaw, x, y, z).

    `kind` ("kiss", "kiss+wheel" or "sim", default cfg.odometry) picks the horizontal and yaw sigmas of that odometry:
    kiss_sigma_* for kiss-icp, odom_sigma_* for the simulated odometry.
    """
    d = float(np.linalg.norm(rel[:3, 3]))
    if (kind or cfg.odometry) in ("kiss", "kiss+wheel"):
        xy, xy_m, yaw, yaw_m = (
            cfg.kiss_sigma_xy_m,
            cfg.kiss_sigma_xy_per_m,
            cfg.kiss_sigma_yaw_rad,
            cfg.kiss_sigma_yaw_per_m,
        )
    else:
        xy, xy_m, yaw, yaw_m = (
            cfg.odom_sigma_xy_m,
            cfg.odom_sigma_xy_per_m,
            cfg.odom_sigma_yaw_rad,
            cfg.odom_sigma_yaw_per_m,
        )
    sxy, syaw = xy + xy_m * d, yaw + yaw_m * d
    return np.array([cfg.odom_sigma_rp_rad, cfg.odom_sigma_rp_rad, syaw, sxy, sxy, cfg.odom_sigma_z_m])


def _yaw(t: np.ndarray) -> float:
    return float(np.arctan2(t[1, 0], t[0, 0]))


@dataclass
class PoseGraph:
    """Incrementally built pose graph over odometry poses; see the module docstring.

    `odom` (N, 4, 4): the odometry poses of the nodes when known up front (add_node() takes them in
    turn); leave it None to hand each node its pose as it arrives (add_node(pose)).
    """

    cfg: SlamConfig
    odom: np.ndarray | None = None
    loops: list[LoopEdge] = field(default_factory=list)

    def __post_init__(self) -> None:
        gtsam = _gtsam()
        self._g = gtsam
        self.graph = gtsam.NonlinearFactorGraph()
        self.initial = gtsam.Values()
        params = gtsam.ISAM2Params()
        # QR: tight odometry edges beside loose loop edges make Cholesky report near-indeterminate systems
        params.setFactorization("QR")
        self.isam = gtsam.ISAM2(params)
        self._pending = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self.n = 0
        self._odom: list[np.ndarray] = []
        self._arc: list[float] = []
        self._values = None  # iSAM2's estimate after the last update (read lazily, node by node)
        self._fresh: dict[int, np.ndarray] = {}  # poses read from _values, and guesses of nodes added since
        self._last_tie = 0  # node of the last accepted loop's query
        c = self.cfg
        sig = np.array([c.loop_sigma_rot_rad] * 3 + [c.loop_sigma_xy_m, c.loop_sigma_xy_m, c.loop_sigma_z_m])
        base = gtsam.noiseModel.Diagonal.Sigmas(sig)
        est = gtsam.noiseModel.mEstimator
        kernel = est.Cauchy.Create(c.loop_kernel_k) if c.loop_kernel == "cauchy" else est.Huber.Create(c.loop_kernel_k)
        self._loop_noise = gtsam.noiseModel.Robust.Create(kernel, base)
        self._loop_noise_online = base

    @property
    def arc(self) -> np.ndarray:
        """(n,) distance travelled along the odometry up to each node, metres."""
        return np.asarray(self._arc, dtype=np.float64)

    # ---- building -----------------------------------------------------------------------------
    def add_node(self, pose: np.ndarray | None = None) -> int:
        """Add the next node (odometry pose (4, 4), default odom[n]) with its odometry edge; returns its index."""
        g, i = self._g, self.n
        if pose is None:
            if self.odom is None or i >= len(self.odom):
                raise ValueError(f"add_node: no odometry pose for node {i}")
            pose = self.odom[i]
        pose = np.asarray(pose, dtype=np.float64)
        if i == 0:
            prior = g.noiseModel.Diagonal.Sigmas(np.full(6, 1e-6))
            f = g.PriorFactorPose3(i, g.Pose3(pose), prior)
            guess = pose
            self._arc.append(0.0)
        else:
            rel = np.linalg.inv(self._odom[i - 1]) @ pose
            noise = g.noiseModel.Diagonal.Sigmas(odometry_sigmas(rel, self.cfg))
            f = g.BetweenFactorPose3(i - 1, i, g.Pose3(rel), noise)
            guess = self.pose(i - 1) @ rel
            self._arc.append(self._arc[-1] + float(np.linalg.norm(pose[:3, 3] - self._odom[i - 1][:3, 3])))
        self._odom.append(pose)
        self.graph.add(f)
        self.initial.insert(i, g.Pose3(guess))
        self._pending.add(f)
        self._pending_values.insert(i, g.Pose3(guess))
        self._fresh[i] = guess
        self.n += 1
        return i

    def pose(self, i: int) -> np.ndarray:
        """Current estimate (4x4) of node i."""
        p = self._fresh.get(i)
        if p is None:
            p = self._fresh[i] = self._values.atPose3(i).matrix()
        return p

    def _flush(self) -> None:
        if self._pending.size() == 0 and self._pending_values.size() == 0:
            return
        self.isam.update(self._pending, self._pending_values)
        self._values = self.isam.calculateEstimate()
        self._fresh = {}
        self._pending = self._g.NonlinearFactorGraph()
        self._pending_values = self._g.Values()

    def gate(self, match: int, query: int) -> tuple[float, float]:
        """Largest translation (m) and yaw (rad) disagreement accepted for a loop between match and query.

        Both grow with the distance travelled since the two ends were last tied: from the match, or
        from the query of the last accepted loop, whichever is shorter.
        """
        arc = self._arc
        d = max(0.0, min(arc[query] - arc[match], arc[query] - arc[self._last_tie]))
        c = self.cfg
        return c.gate_m + c.gate_per_m * d, c.gate_yaw_rad + c.gate_yaw_per_m * d

    def may_accept(self, match: int, query: int, max_translation: float, margin: float = 1.0) -> bool:
        """False when no registration of at most max_translation metres could pass the gate for this pair.

        The gate compares a loop's translation with the predicted one; a registration is at most
        max_translation metres long, so a pair predicted farther apart than that plus the gate (and
        `margin` metres for the estimate's move at the next update) is refused whatever it registers to.
        """
        pred = np.linalg.inv(self.pose(match)) @ self.pose(query)
        return float(np.linalg.norm(pred[:3, 3])) <= self.gate(match, query)[0] + max_translation + margin

    def offer_loop(self, edge: LoopEdge) -> bool:
        """Screen a verified loop against the current estimate; add it when it agrees. Returns accepted."""
        self.loops.append(edge)
        if edge.fitness < self.cfg.min_fitness:
            edge.reason = "fitness"
            return False
        self._flush()
        pred = np.linalg.inv(self.pose(edge.match)) @ self.pose(edge.query)
        err = np.linalg.inv(pred) @ edge.relative_pose
        dt = float(np.linalg.norm(err[:3, 3]))
        dyaw = abs(_yaw(err))
        gate_t, gate_yaw = self.gate(edge.match, edge.query)
        if dt > gate_t or dyaw > gate_yaw:
            edge.reason = f"gate ({dt:.2f} m, {np.rad2deg(dyaw):.0f} deg)"
            return False
        g = self._g
        rel = g.Pose3(edge.relative_pose)
        self.graph.add(g.BetweenFactorPose3(edge.match, edge.query, rel, self._loop_noise))
        self._pending.add(g.BetweenFactorPose3(edge.match, edge.query, rel, self._loop_noise_online))
        self._flush()
        edge.accepted = True
        self._last_tie = edge.query
        return True

    # ---- solving ------------------------------------------------------------------------------
    def optimise(self) -> np.ndarray:
        """(N, 4, 4) batch Levenberg-Marquardt solution of the whole graph."""
        self._flush()
        g = self._g
        init = g.Values()
        for i in range(self.n):
            init.insert(i, g.Pose3(self.pose(i)))
        params = g.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        result = g.LevenbergMarquardtOptimizer(self.graph, init, params).optimize()
        return np.stack([result.atPose3(i).matrix() for i in range(self.n)]) if self.n else np.zeros((0, 4, 4))
