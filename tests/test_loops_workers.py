"""Registration worker processes (orchnet.loops.workers): the same results as in-process, their cache, shutdown."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

pytest.importorskip("small_gicp")


@pytest.fixture(scope="module")
def scans(tiny_orchard):
    from orchnet.data import load_sequence

    return load_sequence(tiny_orchard["autumn"])


def _near_and_far(scans, q: int, n: int = 6) -> list[int]:
    gap = np.linalg.norm(scans.positions - scans.positions[q], axis=1)
    order = np.argsort(gap)
    return [int(j) for j in np.r_[order[1 : n // 2 + 1], order[-(n - n // 2) :]]]


def _same(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.fitness == y.fitness and x.accepted == y.accepted
        np.testing.assert_array_equal(x.relative_pose, y.relative_pose)


def test_workers_return_the_in_process_results(scans):
    from orchnet.loops.verify import Verifier
    from orchnet.loops.workers import RegistrationPool

    local = Verifier(threshold=0.6)
    with Verifier(threshold=0.6, workers=1) as pooled:
        assert pooled.params() == local.params()  # workers is not a setting of the results
        frames = [40, *_near_and_far(scans, 40)]
        prep = {j: pooled.prepare(scans.scan(j)) for j in frames}  # each pushed to the worker on the way
        q, ms = prep[40], [prep[j] for j in frames[1:]]
        want = local.register_many(q, ms)
        assert any(v.accepted for v in want) and not all(v.accepted for v in want)
        pool = pooled.pool
        assert isinstance(pool, RegistrationPool) and pool.alive
        pool.take_part = False  # every task in the worker: its results, not this process's
        _same(pooled.register_many(q, ms), want)
        assert pool.worker_tasks == len(ms) and pool.caller_tasks == 0
        pool.take_part = True
        _same(pooled.register_many(q, ms), want)
        assert pool.worker_tasks + pool.caller_tasks == 2 * len(ms)
        # refining seeds (the aliasing tests' lane shifts), coarse stage or not
        seeds = [np.eye(4), want[0].relative_pose, np.diag([1.0, 1.0, 1.0, 1.0]) @ want[1].relative_pose]
        seeds[0][1, 3] = 3.5
        pool.take_part = False
        for coarse in (False, True):
            got = pooled.refine_many(q, ms[0], seeds, coarse=coarse)
            ref = [local.refine(q, ms[0], t, coarse=coarse) for t in seeds]
            assert [f for f, _ in got] == [f for f, _ in ref]
            for (_, a), (_, b) in zip(got, ref):
                np.testing.assert_array_equal(a, b)
        assert pool.cpu_seconds() > 0
    assert not pool.alive and pooled.pool is None


def test_refine_is_the_aliasing_tests_registration(scans):
    from orchnet.loops.aliasing import register_from
    from orchnet.loops.verify import Verifier

    v = Verifier()
    q, m = v.prepare(scans.scan(40)), v.prepare(scans.scan(42))
    init = np.eye(4)
    init[1, 3] = -3.5
    for coarse in (False, True):
        f, t = v.refine(q, m, init, coarse=coarse)
        g, u = register_from(v, q, m, init, coarse=coarse)
        assert f == g
        np.testing.assert_array_equal(t, u)


def test_worker_cache_drops_old_scans_and_gets_them_again(scans):
    from orchnet.loops.verify import Verifier

    local = Verifier(threshold=0.6)
    with Verifier(threshold=0.6, workers=1, worker_cache=8) as pooled:
        prep = [pooled.prepare(scans.scan(j)) for j in range(30, 50)]  # 20 pushed, 8 kept
        pool = pooled.pool
        pool.take_part = False
        held = pool._workers[0].held
        assert len(held) == 8 and list(held) == [p.key for p in prep[-8:]]
        ms = prep[:3]  # dropped by the worker: sent again with the job
        _same(pooled.register_many(prep[-1], ms), local.register_many(prep[-1], ms))
        assert len(held) == 8 and all(p.key in held for p in [prep[-1], *ms])


def test_a_dead_worker_is_replaced_by_this_process(scans):
    from orchnet.loops.verify import Verifier

    local = Verifier(threshold=0.6)
    with Verifier(threshold=0.6, workers=1) as pooled:
        prep = [pooled.prepare(scans.scan(j)) for j in (40, 41, 39, 100)]
        pool = pooled.pool
        proc = pool._workers[0].proc
        proc.kill()
        proc.join(5)
        with pytest.warns(UserWarning, match="registration worker"):
            got = pooled.register_many(prep[0], prep[1:])
        _same(got, local.register_many(prep[0], prep[1:]))
        assert not pool.alive and pooled.pool is None
        _same(pooled.register_many(prep[0], prep[1:]), got)  # in-process from now on
    with Verifier(workers=1) as pooled:  # the worker gone before a scan is pushed to it
        pooled.prepare(scans.scan(40))
        pooled.pool._workers[0].proc.kill()
        pooled.pool._workers[0].proc.join(5)
        with pytest.warns(UserWarning, match="registration worker"):
            for j in range(41, 60):  # the pipe's buffer takes a few scans before it reports the broken pipe
                if pooled.pool is None:
                    break
                pooled.prepare(scans.scan(j))
        assert pooled.pool is None


def test_workers_ignore_ctrl_c_and_stop_on_close(scans):
    from orchnet.errors import ConfigError
    from orchnet.loops.verify import Verifier
    from orchnet.loops.workers import RegistrationPool

    pool = RegistrationPool(Verifier().params(), workers=2)
    procs = [w.proc for w in pool._workers]
    assert pool.cpu_seconds() > 0  # both answer
    os.kill(procs[0].pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole process group
    assert pool.cpu_seconds() > 0 and procs[0].is_alive()
    pool.close()
    pool.close()  # idempotent
    assert all(p.exitcode == 0 for p in procs)  # asked to stop, exited by themselves, reaped
    with pytest.raises(ConfigError, match="workers"):
        RegistrationPool({}, workers=0)
    with pytest.raises(ConfigError, match="workers"):
        Verifier(workers=-1)


def test_a_detector_with_a_worker_decides_as_in_process(scans, monkeypatch):
    import orchnet.loops.aliasing as aliasing
    from orchnet.loops import LoopDetector
    from orchnet.loops.verify import Verifier

    lane_calls = []
    real = aliasing.lane_alternatives

    def counted(verifier, *a, **k):
        lane_calls.append(verifier)
        return real(verifier, *a, **k)

    monkeypatch.setattr(aliasing, "lane_alternatives", counted)
    kw = {"window": 4, "top_k": 3, "verify": True, "aliasing": {"sequence_length": 0}}
    local = LoopDetector.from_checkpoint(None, verifier=Verifier(threshold=0.6), **kw)
    with Verifier(threshold=0.6, workers=1) as v:
        pooled = LoopDetector.from_checkpoint(None, verifier=v, **kw)
        seen, pooled_regs = [], 0
        for j in range(30, 44):
            a, b = pooled.add(scans.scan(j)), local.add(scans.scan(j))
            assert [(c.match, c.fitness, c.reason) for c in a] == [(c.match, c.fitness, c.reason) for c in b]
            ca, cb = pooled.last_candidates, local.last_candidates
            assert [(c.match, c.fitness, c.accepted) for c in ca] == [(c.match, c.fitness, c.accepted) for c in cb]
            for x, y in zip(ca, cb):
                assert x.reason == y.reason  # lane_alias reasons quote the lane alternatives' fitness
                np.testing.assert_array_equal(x.relative_pose, y.relative_pose)
            seen += [c.accepted for c in cb]
            ranked = sum(c.source == "descriptor" for c in cb)
            pooled_regs += ranked if ranked >= 2 else 0  # lists of one candidate run in-process without the pool
        lanes = sum(x is v for x in lane_calls)
        assert lanes > 0 and any(seen)
        # the descriptor's candidates and the lane shifts (4 seeds a call) went through the pool
        assert v.pool.worker_tasks + v.pool.caller_tasks == pooled_regs + 4 * lanes


def test_ctrl_c_during_a_job_closes_the_pool(scans, monkeypatch):
    import orchnet.loops.workers as workers
    from orchnet.loops.verify import Verifier

    v = Verifier(workers=1)
    prep = [v.prepare(scans.scan(j)) for j in (40, 41, 39, 100)]
    pool = v.pool
    proc = pool._workers[0].proc

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(workers, "run_task", interrupted)  # this process's share only; the worker is unchanged
    with pytest.raises(KeyboardInterrupt):
        v.register_many(prep[0], prep[1:])
    assert not pool.alive and not proc.is_alive() and proc.exitcode is not None  # reaped, no zombie
