"""Scene-relative acceptance: a candidate needs min(threshold, max(floor, r x the query's own fitness))."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orchnet.errors import ConfigError

N = 10


@pytest.fixture(scope="module")
def autumn(tiny_orchard):
    from orchnet.data import load_sequence

    return load_sequence(tiny_orchard["autumn"])


def test_scene_threshold_formula():
    from orchnet.loops.verify import Verifier

    v = Verifier(threshold=0.8, relative_threshold=0.95, relative_floor=0.7)
    for own in (0.0, 0.5, 0.72, 0.75, 0.8, 0.83, 0.9, 1.0):
        want = 0.8 if 0.95 * own >= 0.8 else (0.7 if 0.95 * own <= 0.7 else 0.95 * own)
        assert v.scene_threshold(own) == pytest.approx(want, abs=1e-12)
    assert v.scene_threshold(math.nan) == 0.8
    off = Verifier(threshold=0.8, relative_threshold=0.0)
    assert off.scene_threshold(0.5) == 0.8
    # the floor never raises the bar above the fixed threshold
    assert Verifier(threshold=0.6, relative_floor=0.7).scene_threshold(0.1) == 0.6


@pytest.mark.parametrize(
    "kw",
    [
        {"relative_threshold": 1.5},
        {"relative_threshold": -0.1},
        {"relative_floor": 2.0},
        {"relative_gap_m": 0.0},
        {"relative_gap_m": math.inf},
        {"relative_lag": 0},
        {"relative_lag": True},
    ],
)
def test_bad_settings_are_config_errors(kw):
    from orchnet.loops.verify import Verifier

    with pytest.raises(ConfigError, match="Verifier: relative_"):
        Verifier(**kw)


def _feed(det, seq, poses: bool):
    owns, thrs = [], []
    for i in range(N):
        det.add(seq.scan(i), pose=seq.poses[i] if poses else None)
        owns.append(det.last_own_fitness)
        thrs.append(det.last_threshold)
    return owns, thrs


def _expected_own(seq, i: int, poses: bool, v) -> float:
    """The own fitness computed independently: the reference scan chosen by hand, registered by the verifier."""
    q = v.prepare(seq.scan(i))
    if poses:
        back = [j for j in range(i - 1, -1, -1) if np.linalg.norm(seq.poses[j][:3, 3] - seq.poses[i][:3, 3]) >= 1.0]
        if not back:
            return math.nan
        j, seed = back[0], np.linalg.inv(seq.poses[back[0]]) @ seq.poses[i]
    else:
        if i < v.relative_lag:
            return math.nan
        j, seed = i - v.relative_lag, np.eye(4)
    return v.refine(q, v.prepare(seq.scan(j)), seed, coarse=True)[0]


@pytest.mark.parametrize("poses", [True, False])
def test_own_fitness_uses_the_scan_a_metre_or_a_lag_back(tiny_checkpoint, autumn, poses):
    from orchnet.loops import LoopDetector
    from orchnet.loops.verify import Verifier

    det = LoopDetector.from_checkpoint(
        tiny_checkpoint, window=3, top_k=2, verify=True, verifier=Verifier(relative_threshold=0.95)
    )
    owns, thrs = _feed(det, autumn, poses)
    v = det.verifier
    for i in range(N):
        want = _expected_own(autumn, i, poses, v)
        if math.isnan(want):
            assert math.isnan(owns[i])
        else:
            assert owns[i] == pytest.approx(want, abs=1e-9)
        assert thrs[i] == pytest.approx(v.scene_threshold(owns[i]), abs=1e-12)
    assert any(np.isfinite(owns))
    # every candidate refused for its fitness names the threshold its query had
    for c in det.last_candidates:
        if c.reason and c.reason.startswith("fitness"):
            assert c.reason.endswith(f"< {thrs[-1]:g}")


def test_rule_off_keeps_the_fixed_threshold_and_saves_its_settings(tiny_checkpoint, autumn, tmp_path):
    from orchnet.loops import LoopDetector
    from orchnet.loops.verify import Verifier

    det = LoopDetector.from_checkpoint(
        tiny_checkpoint, window=3, top_k=2, verify=True, verifier=Verifier(relative_threshold=0.0, relative_floor=0.6)
    )
    owns, thrs = _feed(det, autumn, True)
    assert all(math.isnan(o) for o in owns) and all(t == 0.8 for t in thrs)
    det.save(tmp_path / "db")
    back = LoopDetector.load(tmp_path / "db")
    assert back.verifier.relative_threshold == 0.0 and back.verifier.relative_floor == 0.6


def _orchnet(*args: str):
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("orchnet"))
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=600)


def test_cli_relative_threshold_reaches_the_json_and_bad_values_exit_2(tiny_checkpoint, tiny_orchard, tmp_path):
    import json

    base = ["detect", "--dataset", str(tiny_orchard["autumn"]), "--checkpoint", str(tiny_checkpoint), "--verify"]
    base += ["--max-frames", "12", "--json", "--no-progress"]
    within = _orchnet(*base, "--out", str(tmp_path / "within.csv"), "--database", str(tmp_path / "db"))
    assert within.returncode == 0, within.stderr  # within a run with poses: the measured rule by default
    assert json.loads(within.stdout)["relative_threshold"] == 0.95
    blind = _orchnet(*base, "--out", str(tmp_path / "blind.csv"), "--odometry", "none")  # no poses: fixed
    assert blind.returncode == 0, blind.stderr
    assert json.loads(blind.stdout)["relative_threshold"] == 0.0
    # against a saved map the fixed threshold, though the database was saved with the rule on
    query = ["--dataset", str(tiny_orchard["summer"]), "--map", str(tmp_path / "db")]
    cross = _orchnet(*base[:1], *query, *base[3:], "--out", str(tmp_path / "cross.csv"))
    assert cross.returncode == 0, cross.stderr
    assert json.loads(cross.stdout)["relative_threshold"] == 0.0
    off = _orchnet(*base, "--out", str(tmp_path / "off.csv"), "--relative-threshold", "0")
    assert off.returncode == 0, off.stderr
    assert json.loads(off.stdout)["relative_threshold"] == 0.0
    bad = _orchnet(*base, "--out", str(tmp_path / "bad.csv"), "--relative-threshold", "1.5")
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == ["error: --relative-threshold 1.5: expected a share in [0, 1] (0: off)"]
    assert not (tmp_path / "bad.csv").exists()
