"""Trusted loop proposals for AMCL: the belief gate, the jump and after-convergence metrics, the
detector's aliasing settings from the localize section, and their validation."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import run_cli
from orchnet.errors import ConfigError
from orchnet.localize.gate import BeliefGate
from orchnet.localize.metrics import estimate_jumps, jump_metrics, summarize
from orchnet.localize.odometry import compose_se2
from orchnet.localize.run import compare, proposal_aliasing, scan_points_2d
from orchnet.settings.localize import LocalizeConfig
from test_localize import _odometry, world  # noqa: F401  (module fixture reused)


def _gate(k: int = 3) -> BeliefGate:
    return BeliefGate(near_m=2.0, k=k, agree_m=0.5, agree_drift=0.0, expire_m=10.0)


def test_gate_injects_near_and_holds_a_single_far_proposal():
    g = _gate()
    est, odom = np.zeros(3), np.zeros(3)
    d = g.decide(np.array([[1.0, 0.5, 0.0], [0.0, 3.5, 0.0]]), est, True, odom, 0.0)
    assert d.keep.tolist() == [True, False] and d.reasons == ["near", "held"]
    # not converged: every proposal goes in, as without the gate
    d = g.decide(np.array([[0.0, 3.5, 0.0]]), est, False, odom, 0.0)
    assert d.keep.tolist() == [True] and d.reasons == ["unconverged"]
    assert g.counts == {"near": 1, "unconverged": 1, "track": 0, "held": 1}


def test_gate_takes_a_far_place_after_k_proposals_that_agree_through_the_odometry():
    g = _gate(k=3)
    est = np.array([0.0, 0.0, 0.0])  # the (kidnapped) belief stays here
    true0 = np.array([20.0, 5.0, np.pi / 2])  # the robot, facing +y in the map
    kept = []
    for step in range(4):
        odom = np.array([3.0 + 0.4 * step, -1.0, 0.0])  # drives 0.4 m a step along its own x axis
        pose = compose_se2(true0, np.array([0.4 * step, 0.0, 0.0]))  # the same motion seen in the map
        kept.append(bool(g.decide(pose[None], est, True, odom, 0.4 * step).keep[0]))
    assert kept == [False, False, True, True]
    assert g.counts["held"] == 2 and g.counts["track"] == 2


def test_gate_track_breaks_on_a_disagreeing_proposal_and_on_expiry():
    g = _gate(k=3)
    est = np.zeros(3)
    far = np.array([20.0, 0.0, 0.0])
    odom = np.zeros(3)  # standing still: agreeing proposals repeat the same pose
    assert not g.decide(far[None], est, True, odom, 0.0).keep[0]
    assert not g.decide(far[None], est, True, odom, 0.0).keep[0]
    # a step whose proposal lies elsewhere (a lane over) ends the track: consecutive evidence only
    assert not g.decide((far + [0.0, 3.5, 0.0])[None], est, True, odom, 0.0).keep[0]
    assert not g.decide(far[None], est, True, odom, 0.0).keep[0]
    assert not g.decide(far[None], est, True, odom, 0.0).keep[0]
    assert g.decide(far[None], est, True, odom, 0.0).keep[0]
    # steps without proposals do not break a track, but expire_m metres of path without one do
    assert g.decide(np.zeros((0, 3)), est, True, odom, 5.0).keep.size == 0
    assert g.decide(far[None], est, True, odom, 5.0).keep[0]
    assert not g.decide(far[None], est, True, odom, 16.0).keep[0]


def test_jumps_beyond_the_odometry_by_hand():
    # the odometry drives 1 m a frame along x; the estimate follows, then jumps 3.5 m sideways at frame 3
    odom = np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)])
    est = odom + np.array([10.0, 0.0, 0.0])
    est[3:, 1] += 3.5
    j = estimate_jumps(est, odom)
    np.testing.assert_allclose(j, [0, 0, 0, 3.5, 0, 0], atol=1e-12)
    # a turned odometry frame: the increments are applied in the estimate's frame
    theta = 0.7
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    odom2 = np.column_stack([odom[:, :2] @ rot.T, np.full(6, theta)])
    np.testing.assert_allclose(estimate_jumps(est, odom2), j, atol=1e-9)
    errors = np.array([5.0, 0.1, 0.1, 3.5, 3.5, 0.1])
    m = jump_metrics(est, odom, errors, converged=1, threshold=2.0)
    assert m["max_jump_m"] == pytest.approx(3.5) and m["max_jump_frame"] == 3
    # the kidnapping frame is the experiment's own jump: never counted
    assert jump_metrics(est, odom, errors, converged=1, threshold=2.0, kidnap_at=3)["max_jump_any_m"] == 0.0
    # a jump from a wrong estimate (a recovery) counts in max_jump_any_m only
    errors2 = np.array([5.0, 0.1, 3.0, 0.1, 0.1, 0.1])
    m2 = jump_metrics(est, odom, errors2, converged=1, threshold=2.0)
    assert m2["max_jump_any_m"] == pytest.approx(3.5) and m2["max_jump_m"] == pytest.approx(0.0)
    assert jump_metrics(est, odom, errors, converged=None, threshold=2.0)["max_jump_m"] is None


def test_localized_share_after_convergence_by_hand(world):  # noqa: F811
    ref = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    est = ref.copy()
    est[:3, 1] += 9.0  # lost for 3 frames, converged from frame 3 (2 frames needed)
    est[7, 1] += 3.0  # off once afterwards
    m = summarize(est, ref, np.arange(10) * 0.1, world["grid"], 2.0, 2, 1.0, odometry=ref)
    assert m["converged_frame"] == 3
    assert m["localized_share"] == pytest.approx(6 / 10)
    assert m["localized_share_after_convergence"] == pytest.approx(6 / 7)
    assert m["max_jump_m"] == pytest.approx(3.0) and m["max_jump_frame"] == 7


class _WrongLaneBurst:
    """The true pose at each call, except a burst of queries that propose only a pose one lane (4 m) over."""

    def __init__(self, reference, burst=(60, 61, 62, 63)):
        self.reference, self.burst, self.calls = reference, set(burst), 0

    def propose(self, query):
        self.calls += 1
        pose = self.reference[int(query)].copy()
        if int(query) in self.burst:
            pose[1] += 4.0
        return pose[None], np.array([1.0])


def test_gate_keeps_a_converged_filter_off_a_wrong_lane_burst(world):  # noqa: F811
    seq, grid, path = world["seq"], world["grid"], world["path"]
    # every resampled particle comes from the proposals: an injected wrong lane is the whole belief
    cfg = world["cfg"].model_copy(update={"init": "known", "loop_ratio": 1.0, "loop_gate": True, "loop_gate_k": 5})
    pts = scan_points_2d(seq, cfg, np.random.default_rng(0))
    odom = _odometry(world)
    runs = compare(grid, pts, odom, path, seq.timestamps, cfg, _WrongLaneBurst(path), "burst")
    m = runs["amcl_burst"].metrics
    assert m["gate"]["held"] >= 1 and m["gate"]["track"] == 0 and m["gate"]["near"] > 100
    assert m["localized_share_after_convergence"] == 1.0 and m["max_jump_m"] < 2.0
    # without the gate the burst is injected and the estimate jumps the 4 m to the other lane
    off = cfg.model_copy(update={"loop_gate": False})
    m_off = compare(grid, pts, odom, path, seq.timestamps, off, _WrongLaneBurst(path), "burst")["amcl_burst"].metrics
    assert "gate" not in m_off and m_off["max_jump_m"] > 3.0


def test_proposal_aliasing_follows_the_localize_settings():
    s = proposal_aliasing(LocalizeConfig(), 4.2)
    assert s.enabled and s.row_spacing == 4.2 and s.lane_shifts == (1, 2) and s.margin == 0.05
    # the detector's odometry rules (vote, proposals, along-row seeds), without its overrule (docs/localize.md)
    assert s.sequence_length == 0 and s.odometry and s.odometry_proposals == 1 and not s.odometry_overrule
    assert s.row_shifts_m == (3.0, 6.0) and s.odometry_drift == 0.02
    s = proposal_aliasing(LocalizeConfig(loop_unique=False, loop_odometry_check=True, loop_lane_shifts=[1]), 3.5)
    assert s.enabled and s.lane_shifts == () and s.margin == 0.0 and s.odometry
    assert not proposal_aliasing(LocalizeConfig(loop_unique=False, loop_odometry_check=False), 3.5).enabled


@pytest.mark.parametrize(
    "key, value, needle",
    [
        ("loop_gate_k", 0, "loop_gate_k"),
        ("loop_gate_mass", 1.5, "loop_gate_mass"),
        ("loop_gate_m", -1.0, "loop_gate_m"),
        ("loop_lane_shifts", [0, 2], "loop_lane_shifts"),
        ("loop_unique_margin", 2.0, "loop_unique_margin"),
    ],
)
def test_bad_trust_settings_are_one_line_config_errors(tmp_path, key, value, needle):
    from orchnet.config import load_config

    path = tmp_path / "bad.yaml"
    path.write_text(f"localize:\n  {key}: {value}\n")
    with pytest.raises(ConfigError, match=needle) as info:
        load_config("quick", path)
    assert "\n" not in str(info.value)


def test_cli_refuses_a_bad_gate_setting(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("localize:\n  loop_gate_k: 0\n")
    code, _, stderr = run_cli(
        ["localize", "--map-run", str(tmp_path), "--query-run", str(tmp_path), "--checkpoint", str(path)]
        + ["--config", str(path), "--out", str(tmp_path / "o")]
    )
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "loop_gate_k" in lines[0]


def test_amcl_draws_the_track_share_once_a_far_track_completes(world):  # noqa: F811
    from orchnet.localize.amcl import Amcl

    class Far:
        def propose(self, query):
            return np.array([[20.0, 6.0, 0.0]]), np.array([1.0])

    cfg = world["cfg"].model_copy(update={"loop_gate": True, "loop_gate_k": 3, "loop_gate_track_ratio": 0.5})
    amcl = Amcl(world["grid"], cfg, np.random.default_rng(0), Far())
    amcl.init_pose(np.array([5.0, 2.0, 0.0]), 0.1, 0.01)
    amcl.step(np.zeros(3), np.zeros((0, 2)))  # first frame: the estimate is computed, the belief is tight
    assert amcl.converged
    got = [len(amcl.loop_particles(10, 0, n_track=40)) for _ in range(4)]
    assert got == [0, 0, 40, 40]
    assert amcl.gate.counts["held"] == 2 and amcl.gate.counts["track"] == 2
    # a filter that is not converged takes the proposal at once, at the ordinary share
    amcl.converged_mass = 0.0
    assert len(amcl.loop_particles(10, 0, n_track=40)) == 10


def test_verified_proposer_odometry_check_refuses_a_proposal_the_recent_ones_contradict():
    from orchnet.localize.odometry import poses_to_se2
    from orchnet.localize.proposals import DescriptorProposer, VerifiedProposer
    from orchnet.loops.verify import Verification

    n = 30
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 1.0

    class LaneAt20:
        """Registers every query onto its own frame, except query 20: one lane (4 m) over."""

        def prepare(self, points):
            return int(points[0, 0])

        def register(self, q, m):
            rel = np.linalg.inv(poses[m]) @ poses[q]
            if q == 20:
                rel = rel.copy()
                rel[1, 3] += 4.0
            return Verification(fitness=0.9, relative_pose=rel, accepted=True)

    def make(odometry_check):
        desc = np.eye(n, dtype=np.float32)
        base = DescriptorProposer(desc, poses_to_se2(poses), desc, top_n=1, use_faiss=False)
        scans = lambda i: np.full((10, 3), float(i))  # noqa: E731
        cfg = LocalizeConfig(loop_unique=False, loop_odometry_check=odometry_check, loop_odometry_proposals=0)
        prop = VerifiedProposer(base, poses, scans, scans, verifier=LaneAt20(), aliasing=proposal_aliasing(cfg, 4.0))
        prop.set_odometry(poses_to_se2(poses) + np.array([100.0, -50.0, 0.0]))  # any odometry frame
        return prop

    prop = make(True)
    got = [len(prop.propose(q)[0]) for q in range(10, 22)]
    assert got == [1] * 10 + [0, 1] and prop.rejections.get("odometry") == 1
    off = make(False)  # the check off: the lane-over registration is proposed
    p20 = [off.propose(q) for q in range(10, 21)][-1][0]
    np.testing.assert_allclose(p20[0, :2], [20.0, 4.0], atol=1e-9)
    with pytest.raises(Exception, match="odometry"):
        prop.set_odometry(np.zeros((5, 2)))


def test_scene_threshold_is_the_detectors_rule_on_the_query_own_scan(world):  # noqa: F811
    from orchnet.localize.odometry import poses_to_se2
    from orchnet.localize.proposals import DescriptorProposer, VerifiedProposer
    from orchnet.loops.aliasing import register_from
    from orchnet.loops.verify import Verifier

    seq = world["seq"]
    poses = np.asarray(seq.poses, dtype=np.float64)
    desc = np.eye(len(poses), dtype=np.float32)
    base = DescriptorProposer(desc, poses_to_se2(poses), desc, top_n=1, use_faiss=False)
    v = Verifier(relative_threshold=0.95)
    prop = VerifiedProposer(base, poses, seq.scan, seq.scan, verifier=v)
    q = v.prepare(seq.scan(40))
    assert prop._scene_threshold(40, q) is None  # off by default
    prop.scene_threshold = True
    prop.set_odometry(poses)
    got = prop._scene_threshold(40, q)
    # independently: the latest earlier frame at least relative_gap_m away, registered from the odometry seed
    k = max(i for i in range(40) if np.linalg.norm(poses[i, :3, 3] - poses[40, :3, 3]) >= v.relative_gap_m)
    fit, _ = register_from(v, q, v.prepare(seq.scan(k)), np.linalg.inv(poses[k]) @ poses[40], coarse=True)
    expected = min(v.threshold, max(v.relative_floor, v.relative_threshold * fit))
    assert got == pytest.approx(expected, abs=1e-9) and v.relative_floor <= got <= v.threshold


def test_loop_scene_threshold_turns_the_measured_rule_on_in_the_proposer(world, tiny_checkpoint):  # noqa: F811
    from orchnet.localize.run import checkpoint_proposer
    from orchnet.loops.verify import MEASURED_RELATIVE_THRESHOLD

    seq = world["seq"].subset(np.arange(12))
    on = world["cfg"].model_copy(update={"loop_verify": True, "loop_scene_threshold": True})
    prop, _ = checkpoint_proposer(tiny_checkpoint, seq, seq, on)
    assert prop.scene_threshold and prop.verifier.relative_threshold == MEASURED_RELATIVE_THRESHOLD
    off = world["cfg"].model_copy(update={"loop_verify": True, "loop_scene_threshold": False})
    prop, _ = checkpoint_proposer(tiny_checkpoint, seq, seq, off)
    assert not prop.scene_threshold and prop.verifier.relative_threshold == 0.0


def test_verified_proposer_odometry_proposals_keep_proposing_where_the_descriptor_fails():
    """After a trusted proposal, the map frame the odometry predicts is registered and proposed at the true pose,
    although the descriptor now retrieves a wrong place; with loop_odometry_proposals 0 nothing is proposed."""
    from orchnet.localize.odometry import poses_to_se2
    from orchnet.localize.proposals import DescriptorProposer, VerifiedProposer
    from orchnet.loops.verify import Verification

    n = 40
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 1.0  # map frame q is where query q is
    retrieved = [q if q < 12 else (q + 15) % n for q in range(n)]  # from query 12 on: a place 15 m away
    refined = []

    class TrueNearby:
        """A registration finds the true relative pose when it starts within 1.5 m of it, else fails."""

        threshold, max_translation = 0.8, 10.0

        def prepare(self, points):
            return int(points[0, 0])

        def _true(self, q, m):
            return np.linalg.inv(poses[m]) @ poses[q]

        def register(self, q, m):
            ok = abs(q - m) <= 1
            rel = self._true(q, m) if ok else np.eye(4)
            return Verification(fitness=0.9 if ok else 0.3, relative_pose=rel, accepted=ok)

        def refine(self, q, m, init, coarse=False):
            refined.append((q, m))
            true = self._true(q, m)
            if np.linalg.norm(np.asarray(init)[:3, 3] - true[:3, 3]) <= 1.5:
                return 0.9, true
            return 0.3, np.asarray(init, dtype=np.float64)

    def make(k):
        db = np.eye(n, dtype=np.float32)
        base = DescriptorProposer(db, poses_to_se2(poses), db[retrieved], top_n=1, use_faiss=False)
        scans = lambda i: np.full((10, 3), float(i))  # noqa: E731
        cfg = LocalizeConfig(loop_unique=False, loop_odometry_check=True, loop_odometry_proposals=k)
        prop = VerifiedProposer(base, poses, scans, scans, verifier=TrueNearby(), aliasing=proposal_aliasing(cfg, 4.0))
        prop.set_odometry(poses_to_se2(poses) + np.array([100.0, -50.0, 0.0]))  # another odometry frame
        return prop

    on = make(1)
    got = [on.propose(q)[0] for q in range(8, 30)]
    assert all(len(p) == 1 for p in got)
    np.testing.assert_allclose(np.stack([p[0, :2] for p in got]), poses[8:30, :2, 3], atol=1e-9)
    assert {(q, q) for q in range(12, 30)} <= set(refined)  # the predicted frame, registered from the prediction
    assert on.registrations == len(range(8, 30)) + len(refined)  # the proposals count as registrations
    off = make(0)
    assert [len(off.propose(q)[0]) for q in range(8, 30)] == [1] * 4 + [0] * 18
    off = LocalizeConfig(loop_odometry_check=False, loop_odometry_proposals=2)
    assert proposal_aliasing(off, 3.5).odometry_proposals == 0  # needs the check
    s = proposal_aliasing(LocalizeConfig(loop_odometry_drift=0.05, loop_odometry_overrule=False), 3.5)
    assert s.odometry_drift == 0.05 and not s.odometry_overrule
