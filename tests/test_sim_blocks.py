"""The ray caster's blocks and its skip of settled objects change no byte of what generator v3 casts."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from orchnet.config import load_config
from orchnet.sim import core
from orchnet.sim.core import ScanCaster
from orchnet.sim.orchard import build_layout, compile_scene
from orchnet.sim.trajectory import make_trajectory

#: sha256 of (range, material, intensity) bytes of the sweeps below, cast by generator v3's caster before it
#: worked in blocks and skipped settled objects (commit d9067f8), on the tiny preset, seed 0
V3_DIGESTS = {
    "autumn": "a747f5b8fd3f42c41ca353e916f338f91382bdb1b22aeebf75d24a0ff39a8cf2",
    "summer": "c4170e35b7e70bb87538aeabf445dc20b903b5a098a25ee35592a07b9dd836e1",
}
SWEEPS = np.array([0, 5, 17, 40, 111])


def _caster(season: str) -> tuple[ScanCaster, np.ndarray]:
    cfg = load_config("tiny").sim
    lay = build_layout(cfg, 0)
    traj = make_trajectory(lay, season, 0)
    return ScanCaster(compile_scene(lay, season), cfg, 0, traj), traj.poses[SWEEPS]


def _digest(out) -> str:
    h = hashlib.sha256()
    for a in out:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("season", ["autumn", "summer"])
def test_cast_bytes_are_generator_v3s(season):
    caster, poses = _caster(season)
    out = caster.cast_batch(poses, SWEEPS)
    assert (out[0] > 0).mean() > 0.3  # the sweeps hit something
    assert _digest(out) == V3_DIGESTS[season]


def test_block_size_and_scheduling_do_not_change_the_bytes(monkeypatch):
    caster, poses = _caster("autumn")
    ref = caster.cast_batch(poses, SWEEPS)
    # blocks smaller than a sweep, not dividing it, larger than the batch; and static scheduling (0)
    for chunk in (7, 1000, 10**6, 0):
        monkeypatch.setattr(core, "RAY_CHUNK", chunk)
        got = caster.cast_batch(poses, SWEEPS)
        for a, b in zip(ref, got):
            assert a.tobytes() == b.tobytes(), chunk
