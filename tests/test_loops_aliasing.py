"""Aliasing rejection: the decision rules on hand-made candidates, and registration on synthetic look-alike lanes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from orchnet.errors import ConfigError, OrchnetError

SPACING = 3.5


# ---- settings ------------------------------------------------------------------------------------
def test_settings_round_trip_and_validation():
    from orchnet.loops.aliasing import AliasingSettings

    s = AliasingSettings(margin=0.1, sequence_length=0, lane_shifts=(1,))
    assert AliasingSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    assert AliasingSettings.from_dict({}) == AliasingSettings()
    for bad in ({"margin": -0.1}, {"margin": 2.0}, {"sequence_length": 1.5}, {"row_spacing": 0}, {"lane_shifts": [0]}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            AliasingSettings.from_dict(bad)
    bad_new = ({"sequence_open": -1}, {"proposal_m": 0.0}, {"support_fitness": 1.5}, {"late_confirmations": 1})
    for bad in bad_new + ({"odometry_proposals": 0.5}, {"odometry_overrule": "yes"}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            AliasingSettings.from_dict(bad)
    assert AliasingSettings.from_dict({"support_fitness": None}).support_fitness is None
    assert AliasingSettings().cumulative_margin is True
    with pytest.raises(ConfigError, match="cumulative_margin"):
        AliasingSettings.from_dict({"cumulative_margin": 1})
    assert AliasingSettings(support_fitness=0.7).to_dict()["support_fitness"] == 0.7
    with pytest.raises(ConfigError, match="unknown aliasing setting 'margn'"):
        AliasingSettings.from_dict({"margn": 0.1})


def test_row_spacing_from_meta():
    from orchnet.loops.aliasing import row_spacing_of

    assert row_spacing_of({"sim": {"row_spacing_m": 4.2}}) == 4.2
    assert row_spacing_of({"sim": {}}) is None and row_spacing_of(None) is None
    assert (
        row_spacing_of({"sim": {"row_spacing_m": "x"}}) is None
        and row_spacing_of({"sim": {"row_spacing_m": -1}}) is None
    )


def test_lane_shift_seeds_move_across_the_match_lane():
    from orchnet.loops.aliasing import lane_shift_seeds
    from orchnet.loops.verify import yaw_matrix

    t = yaw_matrix(0.3)
    t[:3, 3] = [1.0, 2.0, 0.0]
    seeds = dict(lane_shift_seeds(t, 3.0, (1, 2)))
    assert sorted(seeds) == ["lane+1", "lane+2", "lane-1", "lane-2"]
    np.testing.assert_allclose(seeds["lane-2"][:3, 3], [1.0, -4.0, 0.0])
    np.testing.assert_allclose(seeds["lane+1"][:3, :3], t[:3, :3])


# ---- the decision rules on hand-made candidates -------------------------------------------------
def _cand(q, m, fit, t=None, dist=1.0):
    from orchnet.loops.detector import LoopCandidate

    return LoopCandidate(q, m, dist, fit, np.eye(4) if t is None else t, accepted=fit >= 0.8, reason=None)


def _shift(x=0.0, y=0.0):
    t = np.eye(4)
    t[0, 3], t[1, 3] = x, y
    return t


def _filter(**kw):
    """A filter with the sequence test off and, unless asked for, none of the rules that rely on earlier loops."""
    from orchnet.loops.aliasing import AliasingFilter, AliasingSettings

    base = {"sequence_length": 0, "late_confirmations": False, "sequence_open": 0, "odometry_proposals": 0}
    return AliasingFilter(AliasingSettings(**{**base, "odometry_overrule": False, **kw}))


def _none(c):
    return []


def _no_pose(m):
    return None


def test_uniqueness_lane_alternative_within_margin_rejects():
    from orchnet.loops.aliasing import Alternative

    f = _filter(margin=0.05)
    c = _cand(10, 100, 0.90)
    alt = [Alternative(0.87, _shift(y=SPACING), "lane+1")]
    assert f.step(10, None, [c], lambda _: alt, _no_pose) == []
    assert c.accepted is False and c.reason.startswith("lane_alias") and c.alternative_fitness == pytest.approx(0.87)
    # the same alternative 0.06 lower passes, and the reason says by how much
    c = _cand(11, 101, 0.93)
    assert f.step(11, None, [c], lambda _: alt, _no_pose) == [c]
    assert c.accepted and c.reason.startswith("accepted: margin 0.060")


def test_alternative_that_converged_back_is_no_alternative():
    from orchnet.loops.aliasing import Alternative

    c = _cand(10, 100, 0.90)
    back = [Alternative(0.95, _shift(y=0.4), "lane+1")]  # 0.4 m from the candidate: the same pose
    assert _filter(same_pose_m=1.0).step(10, None, [c], lambda _: back, _no_pose) == [c]
    c = _cand(10, 100, 0.90)
    assert _filter(same_pose_m=0.3).step(10, None, [c], lambda _: back, _no_pose) == []


def test_other_topk_candidates_elsewhere_make_it_ambiguous():
    best, near, far = _cand(10, 100, 0.90), _cand(10, 103, 0.89), _cand(10, 400, 0.88)
    # without poses, place = frame index: frame 103 is the same place, frame 400 another one
    assert _filter().step(10, None, [best, near, far], _none, _no_pose) == []
    assert best.reason.startswith("ambiguous: frame 400") and near.reason.startswith("not_best")
    # with poses, frame 400 that puts the query at the same spot is no alternative
    poses = {100: _shift(x=5.0), 103: _shift(x=5.0), 400: _shift(x=5.2)}
    best, far = _cand(10, 100, 0.90), _cand(10, 400, 0.88)
    assert _filter().step(10, None, [best, far], _none, poses.get) == [best]
    # ... and one a lane over is
    poses[400] = _shift(x=5.0, y=SPACING)
    best, far = _cand(10, 100, 0.90), _cand(10, 400, 0.88)
    assert _filter().step(10, None, [best, far], _none, poses.get) == []
    assert best.reason.startswith("ambiguous")


def test_failed_registrations_keep_their_reason_and_still_count_as_alternatives():
    best, low = _cand(10, 100, 0.90), _cand(10, 400, 0.78)
    low.reason = "fitness: 0.780 < 0.8"
    assert _filter(margin=0.1).step(10, None, [best, low], _none, _no_pose) == [best]
    assert low.reason.startswith("fitness") and low.accepted is False
    # below the threshold yet within the margin: the query is still ambiguous
    best, low = _cand(10, 100, 0.82), _cand(10, 400, 0.78)
    assert _filter(margin=0.05).step(10, None, [best, low], _none, _no_pose) == []
    assert best.reason.startswith("ambiguous: frame 400")


def test_sequence_confirms_after_consecutive_agreeing_queries():
    f = _filter(sequence_length=3, sequence_gap=0, sequence_frames=2)
    out = [f.step(q, None, [_cand(q, 100 + (q - 10), 0.9)], _none, _no_pose) for q in range(10, 14)]
    assert [len(o) for o in out] == [0, 0, 1, 1]
    # a jump to another place starts over; a query without evidence breaks the run (gap 0)
    assert f.step(14, None, [_cand(14, 300, 0.9)], _none, _no_pose) == []
    c = _cand(15, 105, 0.9)
    assert f.step(15, None, [c], _none, _no_pose) == [] and c.reason.startswith("sequence: 1 of the previous 2")
    # matches moving the other way (a lane driven in the opposite direction) agree too
    g = _filter(sequence_length=3, sequence_gap=0, sequence_frames=2)
    assert [len(g.step(q, None, [_cand(q, 200 - (q - 10), 0.9)], _none, _no_pose)) for q in range(10, 13)] == [0, 0, 1]


def test_sequence_gap_tolerates_a_missing_query():
    f = _filter(sequence_length=3, sequence_gap=1, sequence_frames=2)
    assert f.step(10, None, [_cand(10, 100, 0.9)], _none, _no_pose) == []
    assert f.step(11, None, [], _none, _no_pose) == []
    assert len(f.step(12, None, [_cand(12, 102, 0.9)], _none, _no_pose)) == 0  # 1 of 2 within 3 back
    assert len(f.step(13, None, [_cand(13, 103, 0.9)], _none, _no_pose)) == 1


def test_odometry_vote_rejects_a_loop_a_lane_over():
    f = _filter(odometry_tolerance_m=1.0, odometry_drift=0.0)
    db = {m: _shift(x=0.3 * (m - 100), y=0.0) for m in range(100, 130)}
    for q in range(10, 16):  # true loops: query q is where database frame 100 + q - 10 was
        pose = _shift(x=0.3 * (q - 10))
        c = _cand(q, 100 + q - 10, 0.9)
        assert f.step(q, pose, [c], _none, db.get) == [c], c.reason
    assert "odometry agrees with 5/5" in c.reason
    # a loop registered into the neighbouring lane implies a 3.5 m jump
    q, pose = 16, _shift(x=0.3 * 6)
    wrong = _cand(q, 106, 0.95, t=_shift(y=SPACING))
    assert f.step(q, pose, [wrong], _none, db.get) == []
    assert wrong.reason == "odometry: disagrees with 6 of 6 recent loops"
    # the same loop with odometry off passes
    assert _filter(odometry=False).step(q, pose, [_cand(q, 106, 0.95, t=_shift(y=SPACING))], _none, db.get)


def test_odometry_tolerance_grows_with_the_path():
    db = {100: np.eye(4), 200: np.eye(4)}
    f = _filter(odometry_tolerance_m=0.5, odometry_drift=0.05)
    assert f.step(1, _shift(x=0.0), [_cand(1, 100, 0.9)], _none, db.get)
    for q in range(2, 40):  # 38 frames, 1 m each, no candidates: the path grows to 39 m
        f.step(q, _shift(x=float(q - 1)), [], _none, db.get)
    # 2 m off after 39 m: within 0.5 + 0.05 * 39 = 2.45 m
    c = _cand(40, 200, 0.9, t=_shift(x=39.0 + 2.0))
    assert f.step(40, _shift(x=39.0), [c], _none, db.get) == [c], c.reason


# ---- the rules that build on earlier loops: late confirmations, open sequences, the odometry's say
def test_late_confirmations_report_the_pending_queries_of_a_sequence():
    seq = {"sequence_length": 3, "sequence_gap": 0, "sequence_frames": 2}
    f = _filter(**seq, late_confirmations=True)
    c = [_cand(q, 100 + (q - 10), 0.9) for q in range(10, 13)]
    assert f.step(10, None, [c[0]], _none, _no_pose) == [] and f.step(11, None, [c[1]], _none, _no_pose) == []
    assert c[0].reason.startswith("sequence") and c[0].confirmed_at is None
    out = f.step(12, None, [c[2]], _none, _no_pose)
    assert out == [c[2], c[0], c[1]]  # this query's loop first, then the earlier ones, oldest first
    assert c[2].confirmed_at is None and [x.confirmed_at for x in out[1:]] == [12, 12]
    assert all(x.accepted and x.reason.startswith("accepted: late") for x in out[1:])
    # off: only the completing query's loop, the earlier ones stay pending
    g = _filter(**seq, late_confirmations=False)
    d = [_cand(q, 100 + (q - 10), 0.9) for q in range(10, 13)]
    assert [g.step(q, None, [x], _none, _no_pose) for q, x in zip(range(10, 13), d)][-1] == [d[2]]
    assert d[0].accepted is False and d[0].reason.startswith("sequence")
    # a pending candidate elsewhere is not confirmed by a sequence it is no part of
    h = _filter(sequence_length=2, sequence_gap=1, sequence_frames=2, late_confirmations=True)
    far, a, b = _cand(10, 400, 0.9), _cand(11, 100, 0.9), _cand(12, 101, 0.9)
    h.step(10, None, [far], _none, _no_pose)
    h.step(11, None, [a], _none, _no_pose)
    assert h.step(12, None, [b], _none, _no_pose) == [b, a] and far.accepted is False


def test_an_open_sequence_accepts_the_next_continuing_query_without_waiting():
    seq = {"sequence_length": 3, "sequence_gap": 0, "sequence_frames": 2}

    def run(**kw):
        f = _filter(**seq, **kw)
        for q in range(10, 13):  # confirmed at 12
            f.step(q, None, [_cand(q, 100 + (q - 10), 0.9)], _none, _no_pose)
        f.step(13, None, [], _none, _no_pose)  # a query without a candidate breaks the support (gap 0)
        return f

    c = _cand(14, 104, 0.9)
    assert run(sequence_open=3).step(14, None, [c], _none, _no_pose) == [c]
    assert "continues the sequence accepted at query 12" in c.reason
    c = _cand(14, 104, 0.9)
    assert run(sequence_open=0).step(14, None, [c], _none, _no_pose) == [] and c.reason.startswith("sequence")
    # a candidate that does not continue it (another place) waits for its own sequence
    c = _cand(14, 300, 0.9)
    assert run(sequence_open=3).step(14, None, [c], _none, _no_pose) == [] and c.reason.startswith("sequence")
    # the sequence closes sequence_open queries after its last loop
    f = run(sequence_open=3)
    f.step(14, None, [], _none, _no_pose)
    f.step(15, None, [], _none, _no_pose)
    c = _cand(16, 106, 0.9)
    assert f.step(16, None, [c], _none, _no_pose) == [] and c.reason.startswith("sequence")


def test_an_open_sequence_proposes_the_frame_it_predicts():
    from orchnet.loops.aliasing import Alternative
    from orchnet.loops.detector import LoopCandidate

    asked = []
    alias = [Alternative(0.89, _shift(y=SPACING), "lane+1")]  # look-alike lanes: the lane over fits as well

    def propose(predicted, exclude, frame=None, seed=None):
        asked.append((predicted, frame, None if seed is None else seed.copy()))
        if predicted is not None:
            return []
        return [LoopCandidate(0, frame, 2.0, 0.86, seed @ _shift(x=0.1), accepted=True, reason=None)]

    seq = {
        "sequence_length": 3,
        "sequence_gap": 0,
        "sequence_frames": 3,
        "sequence_open": 5,
        "late_confirmations": True,
    }
    for on in (True, False):
        asked.clear()
        f = _filter(**seq, sequence_proposals=on)
        for q in range(10, 13):  # matches run backwards, 2 frames per query: a lane driven the other way, faster
            f.step(q, None, [_cand(q, 200 - 2 * (q - 10), 0.9, t=_shift(x=0.05 * q))], _none, _no_pose, propose)
        assert asked == []  # nothing open before the sequence is confirmed (at query 12)
        expected = f.expected_requests(13, None)  # what step is about to ask for, with no state change
        assert f.expected_requests(13, None)[1] == expected[1]
        out = f.step(13, None, [], lambda _: alias, _no_pose, propose)
        if on:
            assert expected[0] is None and expected[1] == 194 and np.allclose(expected[2], _shift(x=0.05 * 12))
        else:
            assert expected[1] is None
        if not on:
            assert out == [] and asked == []
            continue
        ((predicted, frame, seed),) = asked
        assert predicted is None and frame == 194 and np.allclose(seed, _shift(x=0.05 * 12))
        (c,) = out
        assert c.source == "sequence" and c.match == 194 and "registered in its lane" in c.reason
        assert "continues the sequence accepted at query 12" in c.reason
        # registered far from the sequence's pose: an ordinary candidate, its lane shifts count again
        f.step(14, None, [], _none, _no_pose, lambda *a, **k: [])
        far = [LoopCandidate(15, 190, 2.0, 0.9, _shift(x=3.0), accepted=True, reason=None)]
        assert f.step(15, None, [], lambda _: alias, _no_pose, lambda *a, far=far, **k: far) == []
        assert far[0].reason.startswith("lane_alias")


def _lane_world():
    """Database frames 100..129 along lane 0 (x = 0.3 m steps) and an odometry frame offset 2 m in x."""
    db = {m: _shift(x=0.3 * (m - 100)) for m in range(100, 130)}
    odo = {q: _shift(x=0.3 * (q - 10) - 2.0) for q in range(10, 40)}  # query q is where frame 100 + q - 10 was
    return db, odo


def test_odometry_of_a_confirmed_loop_overrules_a_lane_alias():
    from orchnet.loops.aliasing import Alternative

    db, odo = _lane_world()
    alias = [Alternative(0.89, _shift(y=SPACING), "lane+1")]  # the lane over explains the query as well

    def run(**kw):
        f = _filter(odometry_tolerance_m=0.5, odometry_drift=0.02, **kw)
        first = _cand(10, 100, 0.9)
        assert f.step(10, odo[10], [first], _none, db.get) == [first]  # no alternative: the first loop
        c = _cand(11, 101, 0.9)
        return f, c, f.step(11, odo[11], [c], lambda _: alias, db.get)

    f, c, out = run(odometry_overrule=True)
    assert out == [c] and "overruled by the odometry" in c.reason and "loop at query 10" in c.reason
    f, c, out = run(odometry_overrule=False)
    assert out == [] and c.reason.startswith("lane_alias")
    # the candidate itself a lane over (3.5 m off the odometry's prediction) is not overruled in
    f, _, _ = run(odometry_overrule=True)
    wrong = _cand(12, 102, 0.9, t=_shift(y=SPACING))
    alias2 = [Alternative(0.89, _shift(y=2 * SPACING), "lane+1")]
    assert f.step(12, odo[12], [wrong], lambda _: alias2, db.get) == [] and wrong.reason.startswith("lane_alias")
    # after a long path the tolerance reaches half a row spacing: the odometry no longer tells the lanes apart
    f, _, _ = run(odometry_overrule=True)
    for q in range(12, 20):
        f.step(q, _shift(x=200.0 * (q - 11)), [], _none, db.get)  # 1.6 km of odometry, no loop
    late = _cand(20, 110, 0.9, t=np.linalg.inv(db[110]) @ _shift(x=1600.0))
    late_pose = _shift(x=1600.0 - 2.0)
    assert f.step(20, late_pose, [late], lambda _: alias, db.get) == [] and late.reason.startswith("lane_alias")


def _narrow_run(leads, settings=None, shifts=None, poses=True):
    """Queries 10, 11, ... each with one candidate at fitness 0.82 (its frame where the query is, or `shifts[i]`
    metres across the lane) and a lane alternative at 0.82 - lead; returns (candidates, outputs, each candidate's
    reason right after its own step)."""
    from orchnet.loops.aliasing import Alternative

    db, odo = _lane_world()
    kw = {"sequence_length": 3, "sequence_gap": 1, "sequence_frames": 2, "late_confirmations": True}
    f = _filter(odometry_tolerance_m=0.5, odometry_drift=0.0, margin=0.05, **{**kw, **(settings or {})})
    cands, outs, why = [], [], []
    for i, lead in enumerate(leads):
        q = 10 + i
        y = 0.0 if shifts is None else shifts[i]
        t = np.linalg.inv(db[100 + i]) @ _shift(y=y) @ db[100 + i]  # the query y metres across, in frame 100 + i
        c = _cand(q, 100 + i, 0.82, t=t)
        alt = [Alternative(0.82 - lead, t @ _shift(y=SPACING), "lane+1")]
        cands.append(c)
        outs.append(f.step(q, odo[q] if poses else None, [c], lambda _, a=alt: a, db.get if poses else _no_pose))
        why.append(c.reason)
    return cands, outs, why


def test_cumulative_lead_makes_narrow_leaders_that_agree_unique():
    c, out, why = _narrow_run([0.02, 0.02, 0.02])
    assert out[0] == [] and out[1] == [] and why[0].startswith("lane_alias") and why[1].startswith("lane_alias")
    # the third narrow leader completes the sequence: 0.06 >= the margin 0.05; the earlier two are confirmed late
    assert out[2] == [c[2], c[0], c[1]], c[2].reason
    assert "cumulative lead 0.060 over 3 queries" in c[2].reason and "by cumulative lead" in c[2].reason
    assert [x.confirmed_at for x in out[2]] == [None, 12, 12] and all(x.accepted for x in c)
    assert c[0].reason.startswith("accepted: late, its cumulative lead")
    # off: every one of them stays a lane alias
    c, out, _ = _narrow_run([0.02, 0.02, 0.02], {"cumulative_margin": False})
    assert out == [[], [], []] and all(x.reason.startswith("lane_alias") for x in c)
    # the sequence test off (length 0 or 1): no cumulative lead either
    c, out, _ = _narrow_run([0.02, 0.02, 0.02], {"sequence_length": 0})
    assert out == [[], [], []]
    # without poses the leaders agree by their matches (consecutive frames)
    c, out, _ = _narrow_run([0.02, 0.02, 0.02], poses=False)
    assert out[2] == [c[2], c[0], c[1]], c[2].reason


def test_cumulative_lead_needs_the_sum_agreement_and_no_dissent():
    # leads that add up to less than the margin: 0.03 < 0.05
    c, out, _ = _narrow_run([0.01, 0.01, 0.01])
    assert out == [[], [], []] and c[2].reason.startswith("lane_alias")
    # a query where the alternative wins (negative lead) is no leader: one agreeing leader of the two needed
    c, out, why = _narrow_run([0.02, -0.01, 0.04, 0.0])
    assert out[2] == [] and why[2].startswith("lane_alias")
    # a leader a lane over in the window disagrees: refused, even though two others agree
    c, out, why = _narrow_run([0.02, 0.02, 0.02, 0.02], shifts=[0.0, SPACING, 0.0, 0.0])
    assert out[2] == [] and out[3] == [], why
    # a wide lead (>= margin) needs no help and counts only up to the margin for the others
    c, out, why = _narrow_run([0.3, 0.001, 0.001])
    assert out[0] == [] and why[0].startswith("sequence")  # unique, pending its sequence
    assert out[2] == [c[2], c[0], c[1]] and "cumulative lead 0.052" in why[2], why


def test_odometry_proposes_the_database_frame_it_predicts():
    from orchnet.loops.detector import LoopCandidate

    db, odo = _lane_world()
    asked = []

    def propose(predicted, exclude):
        asked.append((predicted.copy(), set(exclude)))
        m = 100 + int(round(predicted[0, 3] / 0.3))  # the frame nearest the prediction
        t = np.linalg.inv(db[m]) @ predicted
        return [LoopCandidate(15, m, 2.0, 0.85, t, accepted=True, reason=None)]

    for n in (1, 0):
        asked.clear()
        f = _filter(odometry_proposals=n, odometry_overrule=True, odometry_tolerance_m=1.0)
        first = _cand(10, 100, 0.9)
        assert f.step(10, odo[10], [first], _none, db.get, propose) == [first]
        assert asked == []  # no loop yet: nothing to predict from
        junk = _cand(15, 125, 0.95, t=_shift(y=SPACING))  # the descriptor's top-1: elsewhere
        cands = [junk]
        expected, _, _ = f.expected_requests(15, odo[15])
        out = f.step(15, odo[15], cands, _none, db.get, propose)
        if n == 0:
            assert asked == [] and len(cands) == 1 and expected is None
            continue
        ((predicted, exclude),) = asked
        np.testing.assert_array_equal(expected, predicted)  # the early guess is the very request
        # predicted = offset of the loop at query 10 (D = P_100 @ T @ inv(P_odo10)) applied to the odometry
        offset = db[100] @ np.eye(4) @ np.linalg.inv(odo[10])
        np.testing.assert_allclose(predicted, offset @ odo[15], atol=1e-9)
        assert exclude == {125} and len(cands) == 2 and cands[1].source == "odometry" and cands[1].match == 105
        assert out == [cands[1]] and "agrees with the odometry" in cands[1].reason
        assert junk.accepted is False and junk.reason.startswith("not_best: frame 105 agrees with the odometry")


# ---- registration on synthetic lanes ----------------------------------------------------------
def _tree_template(rng):
    trunk = np.c_[np.zeros(6), np.zeros(6), np.linspace(0.4, 1.4, 6)]
    canopy = rng.normal(0.0, 0.5, (24, 3)) + [0.0, 0.0, 2.4]
    return np.r_[trunk, canopy]


def _orchard(periodic: bool, seed: int = 0) -> np.ndarray:
    """World points of an orchard: rows along x every SPACING m (identical trees when periodic, else varied)."""
    rng = np.random.default_rng(seed)
    tmpl = _tree_template(rng)
    pts = []
    for k in range(-10, 11):
        y = (k + 0.5) * SPACING
        for x in np.arange(-45.0, 46.0, 1.5):
            if periodic:
                pts.append(tmpl + [x, y, 0.0])
            else:
                jitter = rng.normal(0, 0.3, 2)
                size = rng.uniform(0.5, 1.6)
                t = _tree_template(rng) * [size, size, 1.0]
                pts.append(t + [x + jitter[0], y + jitter[1], 0.0])
    return np.concatenate(pts).astype(np.float64)


def _scan(world: np.ndarray, x: float, y: float) -> np.ndarray:
    p = world - [x, y, 0.0]
    return p[np.hypot(p[:, 0], p[:, 1]) < 30.0].astype(np.float32)


@pytest.fixture(scope="module")
def verifier():
    from orchnet.loops.verify import Verifier

    return Verifier()


def test_lane_shifted_registration_wins_in_look_alike_lanes(verifier):
    """Query in lane 0, stored scan from lane 1 of identical rows: the aliased pose (no offset) is not unique."""
    from orchnet.loops.aliasing import AliasingFilter, AliasingSettings, lane_alternatives

    world = _orchard(periodic=True)
    q, m = verifier.prepare(_scan(world, 0.0, 0.0)), verifier.prepare(_scan(world, 0.0, SPACING))
    # the rows repeat along x too (identical trees every 1.5 m): only the lane test is looked at here
    settings = AliasingSettings(sequence_length=0, row_shifts_m=())
    aliased = np.eye(4)  # what a registration that locked onto the look-alike lane returns
    fit_aliased = verifier.fitness(q, m, aliased)
    alts = {a.label: a for a in lane_alternatives(verifier, q, m, aliased, settings)}
    truth = alts["lane-1"]  # the query is one row spacing to the -y side of the stored scan
    np.testing.assert_allclose(truth.relative_pose[:2, 3], [0.0, -SPACING], atol=0.3)
    # on the points both poses keep in range, the true pose explains the query as well as the aliased one
    assert fit_aliased > 0.8 and truth.reference > 0.8 and truth.fitness > truth.reference - settings.margin
    c = _cand(5, 0, fit_aliased, aliased)
    assert AliasingFilter(settings).step(5, None, [c], lambda _: list(alts.values()), _no_pose) == []
    assert c.reason.startswith("lane_alias")


def test_distinct_place_passes_uniqueness(verifier):
    from orchnet.loops.aliasing import lane_alternatives

    world = _orchard(periodic=False, seed=3)
    q, m = verifier.prepare(_scan(world, 0.4, 0.0)), verifier.prepare(_scan(world, 0.0, 0.0))
    v = verifier.register(q, m)
    assert v.accepted and np.linalg.norm(v.relative_pose[:2, 3] - [0.4, 0.0]) < 0.3
    alts = lane_alternatives(verifier, q, m, v.relative_pose, _filter().settings)
    assert max(a.fitness for a in alts) < v.fitness - 0.2


def test_row_shift_seeds_move_along_the_lane():
    from orchnet.loops.aliasing import row_shift_seeds

    t = _shift(0.5, -0.2)
    t[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # the query turned 90 degrees
    seeds = dict(row_shift_seeds(t, (3.0, 6.5)))
    assert list(seeds) == ["row+3m", "row-3m", "row+6.5m", "row-6.5m"]
    for label, d in (("row+3m", 3.0), ("row-3m", -3.0), ("row-6.5m", -6.5)):
        # the shift is along the match scan's x axis, whatever the query's heading
        np.testing.assert_allclose(seeds[label][:3, 3], [0.5 + d, -0.2, 0.0], atol=1e-12)
        np.testing.assert_allclose(seeds[label][:3, :3], t[:3, :3], atol=1e-12)
    assert row_shift_seeds(t, ()) == []


def test_row_shift_settings_validate_and_round_trip():
    from orchnet.loops.aliasing import AliasingSettings

    assert AliasingSettings().row_shifts_m == (3.0, 6.0) and AliasingSettings().row_shifts_within_run is False
    with pytest.raises(ConfigError, match="row_shifts_within_run"):
        AliasingSettings(row_shifts_within_run="no")
    s = AliasingSettings(row_shifts_m=[2, 4.5])
    assert s.row_shifts_m == (2.0, 4.5) and AliasingSettings.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    for bad in ([0.0], [-3.0], ["3"], 3.0):
        with pytest.raises(ConfigError, match="row_shifts_m"):
            AliasingSettings(row_shifts_m=bad)


def test_row_shifted_registration_rejects_a_uniform_row(verifier):
    """Identical trees every 1.5 m: a pose 3 or 6 m along the row explains the query as well, so no loop."""
    from orchnet.loops.aliasing import AliasingFilter, AliasingSettings, lane_alternatives

    world = _orchard(periodic=True)
    q, m = verifier.prepare(_scan(world, 0.0, 0.0)), verifier.prepare(_scan(world, 0.0, 0.0))
    settings = AliasingSettings(sequence_length=0, lane_shifts=())  # the along-row seeds alone
    t = np.eye(4)
    alts = {a.label: a for a in lane_alternatives(verifier, q, m, t, settings)}
    assert sorted(alts) == ["row+3m", "row+6m", "row-3m", "row-6m"]
    # each stays near its own seed (a period of the row away), at the same fitness as the truth
    np.testing.assert_allclose(alts["row+3m"].relative_pose[:2, 3], [3.0, 0.0], atol=0.3)
    assert min(a.fitness for a in alts.values()) > alts["row+3m"].reference - settings.margin
    c = _cand(5, 0, verifier.fitness(q, m, t), t)
    assert AliasingFilter(settings).step(5, None, [c], lambda _: list(alts.values()), _no_pose) == []
    assert c.reason.startswith("ambiguous: row")
    # with the along-row seeds off the same candidate is accepted
    c = _cand(5, 0, verifier.fitness(q, m, t), t)
    off = settings.replace(row_shifts_m=[])
    assert AliasingFilter(off).step(5, None, [c], lambda _: lane_alternatives(verifier, q, m, t, off), _no_pose) == [c]


def test_pose_drift_of_gnss_poses():
    from orchnet.loops.aliasing import pose_drift_of

    assert pose_drift_of({"pose_source": "GNSS"}) == 0.0
    assert pose_drift_of({"source": "orchnet-sim", "sim": {"rtk_noise_m": 0.015}}) == 0.0
    # a simulated run without the GNSS model, a dataset that says nothing, odometry poses: no rule
    assert pose_drift_of({"source": "orchnet-sim", "sim": {}}) is None
    assert pose_drift_of({"source": "kitti"}) is None and pose_drift_of({"pose_source": "tf_poses.txt"}) is None
    assert pose_drift_of(None) is None


def _lanes_one_by_one(verifier, q, m, t, settings):
    """The lane alternatives registered seed by seed in this process (the path before they were batched)."""
    from orchnet.loops.aliasing import lane_shift_seeds

    out = []
    for label, seed in lane_shift_seeds(t, settings.row_spacing, settings.lane_shifts):
        s = np.array(verifier.align(q, m, np.asarray(seed, dtype=np.float64), "fine"), dtype=np.float64)  # fine only
        # shared fitness computed here from the raw nearest-neighbour distances
        tree = verifier._gicp_of(m)[1]
        pts = q.cloud.astype(np.float64)
        inside, inl = np.ones(len(pts), dtype=bool), []
        for pose in (t, s):
            x = pts @ pose[:3, :3].T + pose[:3, 3]
            inside &= np.hypot(x[:, 0], x[:, 1]) < verifier.max_range - verifier.inlier_radius
            _, sq = tree.batch_nearest_neighbor_search(x, num_threads=1)
            inl.append(np.asarray(sq, dtype=np.float64).ravel() <= verifier.inlier_radius**2)
        out.append((label, float(inl[1][inside].mean()), float(inl[0][inside].mean()), s))
    return out


def test_lane_alternatives_batched_equal_one_by_one_with_and_without_workers(verifier):
    """lane_alternatives registers its seeds through refine_many: the same bits in-process and in a worker."""
    from orchnet.loops.aliasing import AliasingSettings, lane_alternatives
    from orchnet.loops.verify import Verifier

    world = _orchard(periodic=True)
    q, m = verifier.prepare(_scan(world, 0.3, 0.0)), verifier.prepare(_scan(world, 0.0, SPACING))
    settings = AliasingSettings(sequence_length=0, row_shifts_m=())  # the lane seeds (row seeds: below)
    t = verifier.register(q, m).relative_pose
    want = _lanes_one_by_one(verifier, q, m, t, settings)
    assert [w[0] for w in want] == ["lane+1", "lane-1", "lane+2", "lane-2"]
    assert len({round(w[1], 6) for w in want}) > 1  # distinct registrations, not one repeated

    def same(alts) -> None:
        assert [(a.label, a.fitness, a.reference) for a in alts] == [(w[0], w[1], w[2]) for w in want]
        for a, w in zip(alts, want):
            np.testing.assert_array_equal(a.relative_pose, w[3])

    same(lane_alternatives(verifier, q, m, t, settings))  # workers=0
    with Verifier(workers=1) as pooled:
        pool = pooled.pool
        pool.take_part = False  # every seed registered in the worker process
        same(lane_alternatives(pooled, q, m, t, settings))
        assert pool.worker_tasks == 4 and pool.caller_tasks == 0
        pool.take_part = True  # shared between the worker and this process
        same(lane_alternatives(pooled, q, m, t, settings))
        assert pool.worker_tasks + pool.caller_tasks == 8
    assert lane_alternatives(verifier, q, m, t, settings.replace(lane_shifts=[])) == []


# ---- the detector ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    import torch

    from orchnet.config import load_config
    from orchnet.models import build_model_from_config
    from orchnet.train.checkpoint import save_checkpoint

    cfg = load_config("tiny", overrides={"model.out_dim": 32})
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("aliasing_model") / "tiny.pt"
    save_checkpoint(path, build_model_from_config(cfg.model), cfg)
    return path


def test_detector_rejects_the_look_alike_lane_and_says_why(tiny_model):
    from orchnet.loops import LoopDetector

    world = _orchard(periodic=True)
    scans = [_scan(world, 0.0, SPACING), _scan(world, 0.0, 0.0)]
    on = LoopDetector.from_checkpoint(tiny_model, window=0, verify=True, aliasing={"sequence_length": 0})
    off = LoopDetector.from_checkpoint(tiny_model, window=0, verify=True, aliasing=False)
    assert on.aliasing.enabled and not off.aliasing.enabled
    for s in scans[:1]:
        assert on.add(s) == [] and off.add(s) == []
    assert on.add(scans[1]) == []
    (c,) = on.last_candidates
    assert c.fitness > 0.8 and c.accepted is False and c.reason.split(":")[0] in ("lane_alias", "ambiguous")
    assert c.to_dict()["reason"] == c.reason and c.to_dict()["accepted"] is False
    (loop,) = off.add(scans[1])  # registration alone accepts it
    assert loop.accepted and loop.reason.startswith("accepted: registration")


def test_detector_registers_row_shifts_only_across_runs(tiny_model, monkeypatch):
    """Same map, same query scan: the along-row seeds are registered in query mode, not within a run."""
    from orchnet.loops import LoopDetector, aliasing

    seen: list = []
    original = aliasing.lane_alternatives

    def recording(verifier, query, match, t, settings):
        out = original(verifier, query, match, t, settings)
        seen.append(sorted(a.label for a in out))
        return out

    monkeypatch.setattr(aliasing, "lane_alternatives", recording)
    world = _orchard(periodic=False, seed=2)
    stored, query = _scan(world, 0.0, 0.0), _scan(world, 0.4, 0.0)
    for within, mode, want in (
        (False, "insert", ["lane+1", "lane+2", "lane-1", "lane-2"]),
        (False, "query", ["lane+1", "lane+2", "lane-1", "lane-2", "row+3m", "row+6m", "row-3m", "row-6m"]),
        (True, "insert", ["lane+1", "lane+2", "lane-1", "lane-2", "row+3m", "row+6m", "row-3m", "row-6m"]),
    ):
        seen.clear()
        det = LoopDetector.from_checkpoint(
            tiny_model, window=0, verify=True, aliasing={"sequence_length": 0, "row_shifts_within_run": within}
        )
        det.add(stored)
        loops = det.add(query, mode=mode)
        assert seen == [want], (within, mode)
        # a distinct place: the true pose beats every shifted one, so the loop stands either way
        assert len(loops) == 1 and loops[0].match == 0 and loops[0].reason.startswith("accepted")


def test_detector_defaults_and_saved_settings(tmp_path, tiny_model):
    from orchnet.loops import LoopDetector

    plain = LoopDetector.from_checkpoint(tiny_model, window=0)
    assert not plain.aliasing.enabled  # nothing to test without verification
    det = LoopDetector.from_checkpoint(tiny_model, window=0, verify=True, aliasing={"margin": 0.12})
    assert det.aliasing.enabled and det.aliasing.margin == 0.12 and det.aliasing.sequence_length == 3
    world = _orchard(periodic=False, seed=1)
    det.add(_scan(world, 0.0, 0.0))
    det.save(tmp_path / "db")
    meta = json.loads((tmp_path / "db" / "detector.json").read_text())
    assert meta["aliasing"]["margin"] == 0.12
    assert LoopDetector.load(tmp_path / "db").aliasing.margin == 0.12
    # a database saved before the aliasing settings existed loads with the defaults
    del meta["aliasing"]
    (tmp_path / "db" / "detector.json").write_text(json.dumps(meta))
    assert LoopDetector.load(tmp_path / "db").aliasing == det.aliasing.replace(margin=0.05)
    for bad, what in (({"margin": "x"}, "margin"), ([1], "aliasing"), ({"margn": 1}, "margn")):
        (tmp_path / "db" / "detector.json").write_text(json.dumps({**meta, "aliasing": bad}))
        with pytest.raises(OrchnetError, match=what):
            LoopDetector.load(tmp_path / "db")


def test_query_mode_searches_the_map_and_inserts_nothing(tmp_path, tiny_model):
    from orchnet.loops import LoopDetector

    world = _orchard(periodic=False, seed=2)
    det = LoopDetector.from_checkpoint(tiny_model, window=5, verify=True, top_k=2, aliasing={"sequence_length": 0})
    for x in (0.0, 10.0, 20.0):
        det.add(_scan(world, x, 0.0), pose=_shift(x=x))
    det.save(tmp_path / "map")
    m = LoopDetector.load(tmp_path / "map")
    loops = m.add(_scan(world, 10.3, 0.0), pose=_shift(x=10.3), mode="query")
    assert len(m) == 3 and len(m.descriptors) == 3  # nothing inserted, the window does not apply
    assert [(c.query, c.match) for c in loops] == [(0, 1)] and loops[0].reason.startswith("accepted")
    np.testing.assert_allclose(loops[0].relative_pose[:2, 3], [0.3, 0.0], atol=0.3)
    assert m.add(_scan(world, 20.0, 0.0), mode="query")[0].query == 1
    with pytest.raises(ConfigError, match="mode='qery'"):
        m.add(_scan(world, 0.0, 0.0), mode="qery")


def test_detector_registers_the_frame_its_odometry_predicts(tiny_model):
    """After one accepted loop, add() verifies the stored frame nearest the predicted pose, unranked or not."""
    from orchnet.loops import LoopDetector

    world = _orchard(periodic=False, seed=3)
    det = LoopDetector.from_checkpoint(tiny_model, window=50, verify=True, top_k=2)
    for x in (10.0, 20.0):
        det.add(_scan(world, x, 0.0), pose=_shift(x=x))  # inside the window: nothing is registered yet
    for proposals in (1, 0):
        det.set_aliasing({"sequence_length": 0, "odometry_proposals": proposals})
        det.max_distance = None
        # the odometry's frame is 5 m off the map's; the first loop comes from the descriptor's list
        (first,) = det.add(_scan(world, 10.3, 0.0), pose=_shift(x=5.3), mode="query")
        assert first.match == 0 and first.source == "descriptor"
        det.max_distance = 0.0  # from now on the descriptor proposes nothing
        loops = det.add(_scan(world, 20.2, 0.0), pose=_shift(x=15.2), mode="query")
        assert det.last_candidates == []
        if proposals == 0:
            assert loops == [] and det.last_proposals == []
            continue
        (c,) = det.last_proposals
        assert loops == [c] and c.match == 1 and c.source == "odometry" and c.fitness > 0.8
        assert "agrees with the odometry of the loop at query 0" in c.reason
        np.testing.assert_allclose(c.relative_pose[:2, 3], [0.2, 0.0], atol=0.3)
        assert c.to_dict()["source"] == "odometry" and np.isfinite(c.distance)


def test_localisation_proposer_uses_the_same_rejection(verifier):
    from orchnet.localize.odometry import poses_to_se2
    from orchnet.localize.proposals import DescriptorProposer, VerifiedProposer

    world = _orchard(periodic=True)
    db_scans = [_scan(world, 0.0, SPACING), _scan(world, 30.0, SPACING)]  # lane 1 only
    db_poses = np.stack([_shift(0.0, SPACING), _shift(30.0, SPACING)])
    q_scans = [_scan(world, 0.0, 0.0)]  # the look-alike lane 0
    desc = np.eye(2, dtype=np.float32)
    base = DescriptorProposer(desc, poses_to_se2(db_poses), desc[:1], top_n=1, use_faiss=False)

    def make(aliasing):
        return VerifiedProposer(base, db_poses, db_scans.__getitem__, q_scans.__getitem__, verifier, aliasing)

    trusted = make(None)
    poses, scores = trusted.propose(0)
    assert len(poses) == 0 and trusted.registrations == 1 and trusted.lane_registrations == 4
    assert set(trusted.rejections) <= {"lane_alias", "ambiguous"} and sum(trusted.rejections.values()) == 1
    poses, scores = make(False).propose(0)  # registration alone proposes the look-alike lane
    assert len(poses) == 1 and scores[0] > 0.8


def test_measurement_replay_makes_the_detectors_decisions(tmp_path, tiny_model, tiny_orchard):
    """scripts/verified_recall.py scores saved registrations with the detector's own decisions."""
    import argparse
    import importlib.util
    from pathlib import Path

    from orchnet.data import load_sequence
    from orchnet.loops import LoopDetector

    path = Path(__file__).resolve().parents[1] / "scripts" / "verified_recall.py"
    spec = importlib.util.spec_from_file_location("verified_recall", path)
    vr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(vr)
    seq = load_sequence(tiny_orchard["autumn"])
    from orchnet.groundtruth import dataset_gt_settings

    window, stop, k = dataset_gt_settings(seq.meta)["window"], 75, 2
    settings = {"margin": 0.05, "sequence_length": 0}
    dump = tmp_path / "d.npz"
    args = argparse.Namespace(
        checkpoint=tiny_model,
        dataset=tiny_orchard["autumn"],
        map=None,
        verifier={"threshold": 0.5},
        top_k=k,
        start=0,
        stop=stop,
        dump=dump,
        descriptors=None,
        map_descriptors=None,
    )
    vr.register(args)
    z = vr.load_dumps([dump])
    replayed = vr.replay(z, 0.5, settings)
    from orchnet.loops.verify import Verifier

    det = LoopDetector.from_checkpoint(
        tiny_model, window=window, top_k=k, verify=True, verifier=Verifier(threshold=0.5), aliasing=settings
    )
    row_spacing = seq.meta["sim"]["row_spacing_m"]
    det.set_aliasing(det.aliasing.replace(row_spacing=row_spacing))
    loops, reasons = [], {}
    for i in range(stop):
        loops += [(c.query, c.match) for c in det.add(seq.scan(i))]
        for c in det.last_candidates:
            reasons[c.reason.split(":")[0]] = reasons.get(c.reason.split(":")[0], 0) + 1
    assert [(q, m) for q, m, _ in replayed["loops"]] == loops
    # "(...)" keys are the replay's own diagnostics (e.g. a candidate whose lane shifts the dump lacks)
    replayed_reasons = {k: v for k, v in replayed["reasons"].items() if not k.startswith("(")}
    assert len(loops) > 0 and replayed_reasons == reasons
    assert sum(reasons.values()) == sum(min(k, i - window) for i in range(window + 1, stop))
    gt = vr.ground_truth(z)
    sc = vr.score(z, gt, replayed["loops"])
    assert sc["accepted"] == len(loops) and sc["anchors"] == int(np.sum(gt.anchors < stop))


def test_replay_looks_up_the_odometry_proposals_in_the_near_dump():
    """verified_recall.replay: the predicted frame's registration comes from the near dump, or is counted missing."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "verified_recall.py"
    spec = importlib.util.spec_from_file_location("verified_recall", path)
    vr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(vr)
    # one run: frames 0-9 drive x = 0, 0.3, ...; frames 10-12 drive it again
    x = np.r_[0.3 * np.arange(10), 0.3 * np.arange(3)]
    poses = np.stack([_shift(x=v) for v in x])
    frames = np.arange(10, 13)
    eye = np.broadcast_to(np.eye(4), (3, 1, 4, 4)).copy()
    z = {
        "frames": frames,
        "idx": np.array([[0], [7], [7]]),
        "dist": np.ones((3, 1)),
        "fit": np.array([[0.9], [0.5], [0.5]]),  # only frame 10's own candidate is a loop
        "poses": eye,
        "alt_fit": np.full((3, 4), -1.0),
        "alt_ref": np.full((3, 4), -1.0),
        "alt_pose": np.zeros((3, 4, 4, 4)),
        "alt_col": np.full(3, -1),
        "q_desc": np.zeros((13, 2), np.float32),
        "db_desc": np.zeros((13, 2), np.float32),
        "q_poses": poses,
        "db_poses": poses,
        "cross": False,
        "info": {"verifier": {"max_translation": 10.0}, "lane_shifts": [1, 2], "row_spacing": SPACING, "window": 2},
    }
    truth = [np.linalg.inv(poses[m]) @ poses[11] for m in (0, 2)]
    near = {11: (np.array([0, 2]), np.array([0.85, 0.9]), np.stack(truth)), "stride": 2}
    settings = {"sequence_length": 0, "margin": 0.05}
    rep = vr.replay(z, 0.8, settings, "truth", near)
    # frame 11 is predicted at x = 0.3, nearest frame 1, which the near dump lacks: frame 0 or 2 (one apart) stands in
    assert [(q, m) for q, m, _ in rep["loops"]] == [(10, 0), (11, 0)]  # frames 0 and 2 tie: the lower index
    (prop,) = [c for c in rep["candidates"][11] if c.source == "odometry"]
    assert prop.fitness == 0.85 and "agrees with the odometry" in prop.reason
    assert rep["reasons"]["(proposal not registered)"] == 1  # frame 12: no near registrations at all
    # ... which the replay lists with the detector's seed (frame 12 predicted where frame 2 was), for near --requests
    ((miss,),) = [rep["missing"]]
    assert (miss["query"], miss["frame"]) == (12, 2)
    np.testing.assert_allclose(miss["seed"], np.eye(4), atol=1e-9)
    # without the near dump (or without poses) nothing is proposed
    assert [(q, m) for q, m, _ in vr.replay(z, 0.8, settings, "truth", None)["loops"]] == [(10, 0)]
    assert [(q, m) for q, m, _ in vr.replay(z, 0.8, settings, "none", near)["loops"]] == [(10, 0)]


def test_own_pose_check_refuses_a_loop_its_stream_s_poses_contradict():
    """Within one stream, a registration that puts the query 7 m (two lanes) from where the stream's own poses
    do is refused, and a true one is kept; the tolerance grows by odometry_drift per metre of path between the
    two frames; a filter of another run's map (same_stream False) and pose_check off do not test it."""
    from orchnet.loops.aliasing import AliasingFilter, AliasingSettings

    base = {"sequence_length": 0, "late_confirmations": False, "sequence_open": 0, "odometry_proposals": 0}
    poses = {k: _shift(x=float(k)) for k in range(200)}  # frame k at x = k metres: path k metres

    def run(q_alias, drift=0.0, same_stream=True, **kw):
        f = AliasingFilter(AliasingSettings(**{**base, "odometry_drift": drift, **kw}), same_stream=same_stream)
        for k in range(q_alias):  # the frames before the query, no candidates: the filter records their path
            f.step(k, poses[k], [], _none, poses.get)
        # query q_alias truly lies 2 m past frame 10... so a loop to frame 10 registered 7 m across is wrong
        truth = np.linalg.inv(poses[10]) @ poses[q_alias]
        alias = truth @ _shift(y=7.0)
        c = _cand(q_alias, 10, 0.92, t=alias)
        t = _cand(q_alias, 11, 0.85, t=np.linalg.inv(poses[11]) @ poses[q_alias])
        out = f.step(q_alias, poses[q_alias], [c, t], _none, poses.get)
        return c, t, out

    c, t, out = run(60)
    assert out == [t] and not c.accepted and c.reason.startswith("odometry: 7.00 m off the stream's own poses")
    assert "(tolerance 1.00 m)" in c.reason and t.accepted
    # an odometry's 2 %: 50 m of path between frame 10 and query 60 -> 1 + 1.0 m, still below 7 m
    c, _, _ = run(60, drift=0.02)
    assert c.reason.startswith("odometry: 7.00 m") and "(tolerance 2.00 m)" in c.reason
    # 180 m of path at 4 %: 1 + 7.2 m tolerance, the poses no longer tell the alias apart (it fits best)
    c, t, out = run(190, drift=0.04)
    assert out == [c] and c.reason.startswith("accepted: margin 0.070") and t.reason.startswith("not_best")
    for kw in ({"same_stream": False}, {"pose_check": False}):  # not tested: the alias fits best and wins
        c, t, out = run(60, **kw)
        assert out == [c] and c.accepted and t.reason.startswith("not_best")


def test_detector_checks_loops_against_the_run_s_own_poses_within_a_run_only(tiny_model, tmp_path):
    """The same scans: within a run, a pose 7 m from where the scans register refuses the loop; a pose that
    agrees keeps it; against a saved map (query mode) the map's poses are another run's, so it is not tested."""
    from orchnet.loops import LoopDetector

    world = _orchard(periodic=False, seed=2)
    stored, query = _scan(world, 0.0, 0.0), _scan(world, 0.4, 0.0)
    for pose, ok in ((_shift(x=0.4), True), (_shift(x=0.4, y=7.0), False)):
        det = LoopDetector.from_checkpoint(tiny_model, window=0, verify=True, aliasing={"sequence_length": 0})
        det.add(stored, pose=_shift())
        loops = det.add(query, pose=pose)
        (c,) = [c for c in det.last_candidates if c.match == 0]
        assert bool(loops) is ok and c.accepted is ok, c.reason
        if not ok:
            # 1 m + 2 % of the 7.01 m the poses moved between the two frames
            assert c.reason == "odometry: 7.00 m off the stream's own poses (tolerance 1.14 m)"
    det = LoopDetector.from_checkpoint(tiny_model, window=0, verify=True, aliasing={"sequence_length": 0})
    det.add(stored, pose=_shift())
    det.save(tmp_path / "map")
    m = LoopDetector.load(tmp_path / "map")
    (c,) = m.add(query, pose=_shift(x=0.4, y=7.0), mode="query")
    assert c.match == 0 and c.reason.startswith("accepted")


def test_out_of_reach_candidates_are_refused_unregistered_with_the_same_decisions(tiny_model, tiny_orchard):
    """Streaming the tiny run with its poses: the stored frames farther from the query's own pose than the
    registration can move plus the tolerance are refused without registering them, and every accepted loop,
    and every registered candidate's decision, is the one of a detector that registers them all."""
    from orchnet.data import load_sequence
    from orchnet.loops import LoopDetector, aliasing

    seq = load_sequence(tiny_orchard["autumn"])
    n = min(len(seq), 90)
    dets = []
    for skip in (True, False):
        det = LoopDetector.from_checkpoint(tiny_model, window=10, verify=True, top_k=5)
        det.verifier.max_translation = 3.0  # the tiny orchard is 12 m long: a reach that leaves frames out of it
        det.skip_out_of_reach = skip
        dets.append(det)
    calls = {"skip": 0, "all": 0}
    loops = {"skip": [], "all": []}
    decisions = {"skip": [], "all": []}
    for k in range(n):
        pts, pose = seq.scan(k), seq.poses[k]
        for key, det in zip(("skip", "all"), dets):
            out = det.add(pts, pose=pose)
            loops[key].append([(c.match, c.fitness) for c in out])
            calls[key] += sum(c.fitness is not None for c in det.last_candidates)
            decisions[key].append({c.match: (c.fitness, c.accepted, c.reason) for c in det.last_candidates})
    assert loops["skip"] == loops["all"]
    skipped = [(k, m) for k, d in enumerate(decisions["skip"]) for m, (f, _, why) in d.items() if f is None]
    assert skipped and calls["skip"] < calls["all"]
    for k, m in skipped:
        assert decisions["skip"][k][m][2].startswith("odometry: frame ") and not decisions["all"][k][m][1]
    for k, d in enumerate(decisions["skip"]):
        for m, (f, ok, why) in d.items():
            if f is not None:
                assert (f, ok) == decisions["all"][k][m][:2], (k, m, why)
    assert (
        aliasing.AliasingFilter(aliasing.AliasingSettings()).out_of_reach(seq.poses[5], 0, lambda m: None, 3.0) is None
    )


def test_off_pose_candidates_skip_the_fine_stage_with_the_same_decisions(tiny_model, tiny_orchard):
    """Streaming the tiny run with its poses: a candidate whose coarse registration ends farther than the own-pose
    tolerance + off_pose_margin_m from where the stream's own poses put the query keeps its coarse result, and
    every accepted loop and every candidate's decision is the one of a detector that runs every fine stage."""
    from orchnet.data import load_sequence
    from orchnet.loops import LoopDetector
    from orchnet.loops.detector import OFF_POSE_MARGIN_M

    seq = load_sequence(tiny_orchard["autumn"])
    n = min(len(seq), 90)
    dets = []
    for margin in (OFF_POSE_MARGIN_M, None):
        det = LoopDetector.from_checkpoint(tiny_model, window=10, verify=True, top_k=5)
        assert det.off_pose_margin_m == OFF_POSE_MARGIN_M
        det.off_pose_margin_m = margin
        det.verifier.threshold = 0.6  # the tiny preset's sparse scans: loops to accept
        dets.append(det)
    loops, decisions = ([], []), ([], [])
    for k in range(n):
        pts, pose = seq.scan(k), seq.poses[k]
        for i, det in enumerate(dets):
            out = det.add(pts, pose=pose)
            loops[i].append([c.match for c in out])
            decisions[i].append(
                [(c.match, c.accepted, c.fitness, (c.reason or "").split(":")[0]) for c in det.last_candidates]
            )
    assert loops[0] == loops[1] and any(loops[0])
    changed = 0
    for a, b in zip(*decisions):
        assert [(m, ok, why) for m, ok, _, why in a] == [(m, ok, why) for m, ok, _, why in b]
        changed += sum(x[2] != y[2] for x, y in zip(a, b))
    assert changed > 0  # some candidates did skip their fine stage


# ---- the map's own frames of the other lanes ---------------------------------------------------
def _lane_positions(lanes=5, per_lane=20):
    """Map frames along `lanes` lanes (centres y = k x SPACING), 1 m apart in x; frame = lane * per_lane + i."""
    return np.array([[float(i), k * SPACING, 0.0] for k in range(lanes) for i in range(per_lane)])


def test_map_lane_frames_are_the_nearest_frames_of_the_other_lanes():
    from orchnet.loops.aliasing import map_lane_frames

    pos = _lane_positions()
    pose = np.eye(4)  # the match frame's y axis runs across the lanes
    placed = np.array([7.2, 4 * SPACING + 0.3, 0.0])  # the candidate puts the query in lane 4 near x = 7
    got = map_lane_frames(pos, placed, pose, SPACING, 20, exclude={4 * 20 + 7})
    # lanes 3, 2, 1, 0 (k = -1 ... -4), the frame at x = 7 of each; nothing beyond the block on the other side
    assert got == [(f"lane-{k} map frame {(4 - k) * 20 + 7}", (4 - k) * 20 + 7) for k in (1, 2, 3, 4)]
    assert map_lane_frames(pos, placed, pose, SPACING, 2, exclude=set()) == got[:2]  # map_lanes bounds k
    assert map_lane_frames(pos, placed, pose, SPACING, 0, exclude=set()) == []
    from orchnet.loops.aliasing import AliasingSettings

    assert AliasingSettings().map_lanes == 20 and AliasingSettings.from_dict({"map_lanes": 0}).map_lanes == 0
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="map_lanes"):
            AliasingSettings(map_lanes=bad)
    # a match frame driven the other way (y axis flipped) finds the same frames, with the signs swapped
    flipped = np.diag([-1.0, -1.0, 1.0, 1.0])
    assert [m for _, m in map_lane_frames(pos, placed, flipped, SPACING, 20, set())] == [m for _, m in got]
    # no frame within half a row spacing of the shifted position: no alternative there
    sparse = pos.copy()
    sparse[20:40, 1] += 0.6 * SPACING  # lane 1's frames moved off their lane
    assert all(not (20 <= m < 40) for _, m in map_lane_frames(sparse, placed, pose, SPACING, 20, set()))
    # non-finite rows and refused frames are never chosen, nor a frame twice
    holes = pos.copy()
    holes[3 * 20 + 7] = np.nan
    got2 = map_lane_frames(holes, placed, pose, SPACING, 20, set(), usable=lambda m: m != 2 * 20 + 7)
    ms = [m for _, m in got2]
    assert 3 * 20 + 7 not in ms and 2 * 20 + 7 not in ms and len(ms) == len(set(ms)) == 4


def test_a_map_lane_alternative_is_compared_by_where_it_puts_the_query():
    from orchnet.loops.aliasing import Alternative

    db = {m: _shift(x=float(m % 20), y=(m // 20) * SPACING) for m in range(100)}
    cand = _cand(5, 87, 0.83)  # lane 4, x = 7
    other = Alternative(0.86, np.eye(4), "lane-4 map frame 7", match=7)  # the map's lane-0 frame fits better
    f = _filter(margin=0.05)
    assert f.step(5, None, [cand], lambda _: [other], db.get) == []
    assert cand.reason.startswith("lane_alias: lane-4 map frame 7 reaches fitness 0.860")
    # the same registration relative to a frame at the candidate's own place is no alternative: it agrees
    cand2 = _cand(6, 87, 0.83)
    back = Alternative(0.86, np.linalg.inv(db[88]) @ db[87], "lane-1 map frame 88", match=88)
    assert _filter(margin=0.05).step(6, None, [cand2], lambda _: [back], db.get) == [cand2]


def _twin_lanes_world(seed=4):
    """Lane 0 (rows at y = -1/2, 1/2, 3/2 SPACING, varied trees) and its exact copy four row spacings over."""
    rng = np.random.default_rng(seed)
    pts = []
    for y in (-SPACING / 2, SPACING / 2, 1.5 * SPACING):
        for x in np.arange(-30.0, 31.0, 1.5):
            size = rng.uniform(0.5, 1.6)
            pts.append(_tree_template(rng) * [size, size, 1.0] + [x + rng.normal(0, 0.3), y, 0.0])
    lane0 = np.concatenate(pts)
    return np.r_[lane0, lane0 + [0.0, 4 * SPACING, 0.0]]


def _near_scan(world, x, y, radius=8.0):
    p = world - [x, y, 0.0]
    return p[np.hypot(p[:, 0], p[:, 1]) < radius].astype(np.float32)


@pytest.mark.parametrize("map_lanes", [20, 0])
def test_detector_rejects_a_loop_the_map_holds_in_another_lane_too(tiny_model, map_lanes):
    """A map of two identical lanes four row spacings apart (beyond the lane shifts): against another run's map
    the query's loop is refused as a lane alias, whichever of the two the descriptor ranks first; without the
    map-lane test it is accepted."""
    from orchnet.loops import LoopDetector

    world = _twin_lanes_world()
    det = LoopDetector.from_checkpoint(
        tiny_model,
        window=0,
        top_k=1,
        verify=True,
        aliasing={"sequence_length": 0, "row_shifts_m": [], "map_lanes": map_lanes, "odometry": False},
    )
    for y in (0.0, 4 * SPACING):
        det.add(_near_scan(world, 0.0, y), pose=_shift(y=y))  # the map, with its poses
    loops = det.add(_near_scan(world, 0.4, 0.0), mode="query")
    (c,) = det.last_candidates
    assert c.fitness > 0.8
    if map_lanes:
        assert loops == [] and c.reason.startswith("lane_alias: lane")
        assert f"map frame {1 - c.match}" in c.reason
    else:
        assert loops == [c] and c.reason.startswith("accepted")
    # within a run the map-lane frames are not registered (the own-pose test or SLAM's gate places a loop there)
    det.add(_near_scan(world, 0.4, 0.0))
    assert all("map frame" not in (c.reason or "") for c in det.last_candidates)


@pytest.mark.parametrize("map_lanes", [20, 0])
def test_localisation_proposer_applies_the_map_lane_test(verifier, map_lanes):
    """The twin lanes as a localisation map: the descriptor's only proposal is the far twin; with the map-lane
    test it is refused (the map's own lane-0 frame fits as well), without it proposed."""
    from orchnet.localize.odometry import poses_to_se2
    from orchnet.localize.proposals import DescriptorProposer, VerifiedProposer
    from orchnet.loops.aliasing import AliasingSettings

    world = _twin_lanes_world()
    db_poses = np.stack([_shift(0.0, 0.0), _shift(0.0, 4 * SPACING)])
    db_scans = [_near_scan(world, 0.0, 0.0), _near_scan(world, 0.0, 4 * SPACING)]
    q_scans = [_near_scan(world, 0.4, 0.0)]
    desc = np.eye(2, dtype=np.float32)
    base = DescriptorProposer(desc, poses_to_se2(db_poses), desc[1:], top_n=1, use_faiss=False)  # ranks the twin
    settings = AliasingSettings(sequence_length=0, row_shifts_m=(), map_lanes=map_lanes, odometry=False)
    p = VerifiedProposer(base, db_poses, db_scans.__getitem__, q_scans.__getitem__, verifier, settings)
    poses, scores = p.propose(0)
    if map_lanes:
        assert len(poses) == 0 and p.rejections == {"lane_alias": 1} and p.lane_registrations == 4 + 1
    else:
        assert len(poses) == 1 and scores[0] > 0.8 and p.lane_registrations == 4
