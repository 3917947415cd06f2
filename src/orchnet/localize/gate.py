"""Belief gate for loop proposals: a converged filter takes a far proposal only on consistent evidence.

A verified, unique proposal can still sit one look-alike lane over. Injected into a filter that
is already localised, such a proposal can win the next resampling and move the estimate across
the lane. The gate applies the idea of `orchnet slam`'s loop gate to the particle filter. While
the filter is converged, a proposal within `near_m` of the current estimate is injected at once;
it confirms the belief. A proposal farther away is held back. It is injected only when it
completes a *track*: `k` consecutive proposal steps whose proposals agree with each other through
the odometry increments. Each one lies within `agree_m` + `agree_drift` x (odometry path since the
previous one) of where the previous one, carried by the odometry, predicts it. A kidnapping is
still recovered, because the true place keeps being proposed and those proposals agree. A single
wrong-lane proposal, or a few that do not agree, no longer take over the estimate.

Steps with no proposal do not break a track. A step whose proposals do not extend a track ends
it (a near proposal, evidence for the current belief, included), and so does `expire_m` metres
of odometry path without a new member. With one proposal a step (the verified proposer's best),
a wrong-lane proposal between two near ones never builds a track. While the filter is not converged
(global start, or a spread-out belief), every proposal is injected, as without the gate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orchnet.localize.odometry import compose_se2, relative_se2


@dataclass
class _Track:
    pose: np.ndarray  # (3,) the latest member's proposed pose, map frame
    odom: np.ndarray  # (3,) the odometry pose at the latest member
    path: float  # odometry path length (metres) at the latest member
    count: int  # members so far


@dataclass
class GateDecision:
    """Which of one step's proposals may be injected, and why the others were held back."""

    keep: np.ndarray  # (k,) bool over the step's proposals
    reasons: list[str] = field(default_factory=list)  # one per proposal: near, unconverged, track, held


class BeliefGate:
    """Decides per resampling step which loop proposals reach a converged filter (see the module docstring).

    `near_m` metres (a proposal this close to the estimate confirms it), `k` agreeing consecutive
    proposals for a far one, `agree_m` + `agree_drift` x path metres of agreement, `expire_m`
    metres of path after which an unextended track is dropped.
    """

    def __init__(
        self, near_m: float, k: int, agree_m: float, agree_drift: float, expire_m: float, max_tracks: int = 8
    ) -> None:
        self.near_m, self.k = float(near_m), int(k)
        self.agree_m, self.agree_drift, self.expire_m = float(agree_m), float(agree_drift), float(expire_m)
        self.max_tracks = int(max_tracks)
        self.tracks: list[_Track] = []
        self.counts = {"near": 0, "unconverged": 0, "track": 0, "held": 0}

    def _agrees(self, t: _Track, pose: np.ndarray, odom: np.ndarray, path: float) -> bool:
        predicted = compose_se2(t.pose, relative_se2(t.odom, odom))
        tol = self.agree_m + self.agree_drift * max(path - t.path, 0.0)
        return float(np.hypot(*(predicted[:2] - pose[:2]))) <= tol

    def decide(
        self, poses: np.ndarray, estimate: np.ndarray, converged: bool, odom: np.ndarray, path: float
    ) -> GateDecision:
        """Proposals (k, 3) map frame against the estimate (3,), odometry pose (3,) and path (metres) now."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        odom = np.asarray(odom, dtype=np.float64)
        self.tracks = [t for t in self.tracks if path - t.path <= self.expire_m]
        if len(poses) == 0:
            return GateDecision(keep=np.zeros(0, dtype=bool))
        dist = np.hypot(poses[:, 0] - estimate[0], poses[:, 1] - estimate[1])
        near = dist <= self.near_m
        extended: list[_Track] = []
        keep = np.zeros(len(poses), dtype=bool)
        reasons = []
        for i, p in enumerate(poses):
            if near[i] and converged:
                keep[i] = True
                reasons.append("near")
                continue
            prev = [t for t in self.tracks if self._agrees(t, p, odom, path)]
            count = 1 + max((t.count for t in prev), default=0)
            extended.append(_Track(pose=p.copy(), odom=odom.copy(), path=float(path), count=count))
            if not converged:
                keep[i] = True
                reasons.append("unconverged")
            elif count >= self.k:
                keep[i] = True
                reasons.append("track")
            else:
                reasons.append("held")
        # consecutive: a track the step's proposals did not extend ends here
        self.tracks = sorted(extended, key=lambda t: -t.count)[: self.max_tracks]
        for r in reasons:
            self.counts[r] += 1
        return GateDecision(keep=keep, reasons=reasons)
