"""Registration worker processes: a Verifier's registrations of one query, shared with the calling process.

small_gicp holds the GIL while it aligns, so threads cannot run two registrations at once; a worker
process can. `RegistrationPool` starts its workers once (the "spawn" context: no fork of a process
that runs torch or OpenMP threads) and keeps, per worker, the registration structures (covariances,
k-d trees) of the scans it was sent, keyed by `PreparedScan.key`, least recently used dropped first
beyond `cache` scans. The calling process mirrors each worker's cache, so a scan's arrays (voxel
centres and Scan Context grid, ~30 kB) cross the pipe once and are rebuilt there once; `push` sends
a scan as soon as it is prepared, so a worker builds the structures while the caller describes and
searches.

`run(verifier, query, tasks)` hands a query's tasks (register one candidate, or refine one seed) to
the workers and to the caller alike: each side takes the next task from a shared counter until none
is left, so a side that is slow to start (building a scan it had not seen) takes fewer. Every task
runs the same Verifier code on the same float32 arrays, so the results equal the in-process ones
exactly, whoever computed them. Tasks a worker took but could not finish (it died) are run by the
caller; the pool is then closed and later calls run in-process.

`prepare(points)` hands a raw scan to the first worker, which runs Verifier.prepare on it (the same
code on the same points: the same voxel centres and grid), replies with the arrays and builds the
scan's structures at once; `prepared(ticket)` collects the reply (re-raising prepare's DataError),
so the caller can describe the scan meanwhile. The caller names the scan (its key), so it is cached
in that worker from then on; any further worker gets it pushed.

Shutdown: `close()`, a `with` block, or at interpreter exit (atexit); workers are daemonic, ignore
Ctrl-C (the caller gets KeyboardInterrupt, and the pool closes itself when one interrupts `run`) and
exit when the caller's end of their pipe closes, so no worker outlives the caller.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import signal
import time
import warnings
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from orchnet.errors import ConfigError, DataError

if TYPE_CHECKING:
    from orchnet.loops.verify import PreparedScan, Verification, Verifier

#: ("register", match[, expect]) or ("refine", match, init 4x4, coarse): see Verifier.register and Verifier.refine
Task = tuple[Any, ...]


def take_next(counter: Any, n: int) -> int | None:
    """The next task index 0..n-1 of a shared multiprocessing Value (each taken once, by whichever process
    asks first), or None when all n are taken."""
    with counter.get_lock():
        i = counter.value
        if i >= n:
            return None
        counter.value = i + 1
    return i


def run_task(verifier: Verifier, query: PreparedScan, task: Task, scan_of: Any) -> Any:
    """One task in this process: a Verification ("register") or (fitness, T_match_query) ("refine")."""
    match = scan_of(task[1])
    if task[0] == "register":
        return verifier.register(query, match, task[2] if len(task) > 2 else None)
    if task[0] == "refine":
        return verifier.refine(query, match, task[2], coarse=bool(task[3]))
    raise ValueError(f"unknown registration task {task[0]!r}")


def _worker(conn: Any, counter: Any, params: dict[str, Any]) -> None:
    """A worker's loop: cache scans, run its share of each job, report its CPU time; ends on close or EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle; it closes us
    from orchnet.loops.verify import PreparedScan, Verifier

    verifier = Verifier(**params)
    scans: dict[int, PreparedScan] = {}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "close":
            return
        if kind == "cpu":
            conn.send(time.process_time())
            continue
        _, drop, new = msg[:3]
        for key in drop:
            scans.pop(key, None)
        for key, cloud, grid in new:
            scans[key] = PreparedScan(cloud=cloud, grid=grid, key=key)
        if kind == "prepare":
            key, points = msg[3], msg[4]
            try:
                prepared = verifier.prepare(points)
            except DataError as exc:
                conn.send(("data_error", str(exc), None))
                continue
            except Exception as exc:  # reported; the caller prepares the scan itself
                conn.send(("error", f"{type(exc).__name__}: {exc}", None))
                continue
            scans[key] = PreparedScan(cloud=prepared.cloud, grid=prepared.grid, key=key)
            conn.send(("ok", "", (prepared.cloud, prepared.grid)))
            verifier._gicp_of(scans[key])  # built now, while the caller describes the scan
            continue
        if kind == "push":
            for key, _, _ in new:
                verifier._gicp_of(scans[key])  # built now, while the caller is busy elsewhere
            continue
        query_key, tasks = msg[3], msg[4]
        done: dict[int, Any] = {}
        try:
            query = scans[query_key]
            verifier._gicp_of(query)
            while (i := take_next(counter, len(tasks))) is not None:
                done[i] = run_task(verifier, query, tasks[i], scans.__getitem__)
        except Exception as exc:  # reported to the caller, which runs the remaining tasks itself
            conn.send(("error", f"{type(exc).__name__}: {exc}", done))
            continue
        conn.send(("ok", "", done))


class _Worker:
    """The caller's side of one worker: process, pipe and the mirror of the worker's scan cache."""

    def __init__(self, ctx: Any, counter: Any, params: dict[str, Any]) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child, counter, params), daemon=True, name="orchnet-gicp")
        self.proc.start()
        child.close()
        self.held: OrderedDict[int, None] = OrderedDict()
        #: keys of the scans this worker was asked to prepare whose reply is not read yet, oldest first
        self.preparing: list[int] = []


class RegistrationPool:
    """`workers` registration processes for one Verifier's settings (see the module docstring)."""

    def __init__(
        self,
        params: dict[str, Any],
        workers: int = 1,
        cache: int = 2048,
        context: str = "spawn",
        take_part: bool = True,
    ) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ConfigError(f"RegistrationPool: workers={workers!r}: expected a whole number of processes >= 1")
        if isinstance(cache, bool) or not isinstance(cache, int) or cache < 8:
            raise ConfigError(f"RegistrationPool: cache={cache!r}: expected a whole number of scans >= 8")
        self.params, self.n_workers, self.cache = dict(params), workers, cache
        #: whether the caller takes tasks too (False: the workers run every task, e.g. to test them)
        self.take_part = bool(take_part)
        self._ctx = mp.get_context(context)
        self._counter = self._ctx.Value("i", 0)
        self._workers: list[_Worker] = [_Worker(self._ctx, self._counter, self.params) for _ in range(workers)]
        #: tasks run by the workers (the rest by the caller), over every run() so far
        self.worker_tasks = 0
        self.caller_tasks = 0
        #: the replies to prepare() read so far and not yet collected by prepared()/discard(), by key
        self._replies: dict[int, tuple] = {}
        _live.add(self)

    @property
    def alive(self) -> bool:
        """Whether the workers are running (False after close() or a failure)."""
        return bool(self._workers)

    # ---- scans ------------------------------------------------------------------------------
    def _payload(self, w: _Worker, scans: Sequence[PreparedScan]) -> tuple[list[int], list[tuple]]:
        """(keys the worker drops, scans it lacks) so that it holds `scans`, the mirror updated alike."""
        new = []
        for s in scans:
            if s.key in w.held:
                w.held.move_to_end(s.key)
            else:
                w.held[s.key] = None
                new.append((s.key, s.cloud, s.grid))
        return self._drops(w, len(scans)), new

    def _drops(self, w: _Worker, keep: int) -> list[int]:
        """The least recently used keys the worker drops to hold at most max(cache, keep) scans (mirror updated)."""
        drop = []
        while len(w.held) > max(self.cache, keep):
            drop.append(w.held.popitem(last=False)[0])
        return drop

    def prepare(self, points: np.ndarray) -> tuple[_Worker, int] | None:
        """Start Verifier.prepare(points) in the first worker (see the module docstring): a ticket for
        prepared() or discard(), or None when the worker is gone (the caller then prepares the scan itself)."""
        from orchnet.loops.verify import _keys

        if not self.alive:
            return None
        w, key = self._workers[0], next(_keys)
        pts = np.ascontiguousarray(np.asarray(points)[:, :3])
        w.held[key] = None
        drop = self._drops(w, 1)
        try:
            w.conn.send(("prepare", drop, [], key, pts))
        except OSError:
            warnings.warn("registration worker: the worker exited; running in-process from now on", stacklevel=3)
            self.close()
            return None
        w.preparing.append(key)
        return w, key

    def _read_prepared(self, w: _Worker) -> None:
        """Read the worker's outstanding prepare() replies (they precede any other reply on its pipe)."""
        while w.preparing:
            try:
                reply = w.conn.recv()
            except (EOFError, OSError):
                reply = ("error", "the worker exited", None)
            except BaseException:
                self.close()  # interrupted mid-reply: the pipe is out of step; a clean pool is a new one
                raise
            self._replies[w.preparing.pop(0)] = reply

    def prepared(self, ticket: tuple[_Worker, int]) -> PreparedScan | None:
        """The PreparedScan of a prepare() ticket (the caller's key; pushed to any other worker); DataError
        as prepare raises it; None when the worker failed (the pool is closed, the caller prepares it)."""
        from orchnet.loops.verify import PreparedScan

        w, key = ticket
        if not self.alive:
            return None
        if key not in self._replies:
            self._read_prepared(w)
        status, message, arrays = self._replies.pop(key, ("error", "no reply", None))
        if status == "data_error":
            w.held.pop(key, None)
            raise DataError(message)
        if status != "ok":
            warnings.warn(f"registration worker: {message}; running in-process from now on", stacklevel=3)
            self.close()
            return None
        scan = PreparedScan(cloud=arrays[0], grid=arrays[1], key=key)
        for other in self._workers[1:]:
            drop, new = self._payload(other, [scan])
            try:
                other.conn.send(("push", drop, new))
            except OSError:
                warnings.warn("registration worker: the worker exited; running in-process from now on", stacklevel=3)
                self.close()
                break
        return scan

    def discard(self, ticket: tuple[_Worker, int]) -> None:
        """Forget a prepare() ticket (its reply is read, so the pipe stays in step; the worker's copy ages out)."""
        w, key = ticket
        if key not in self._replies and self._workers:
            self._read_prepared(w)
        self._replies.pop(key, None)

    def push(self, scan: PreparedScan) -> None:
        """Send a freshly prepared scan to every worker, which builds its structures at once (no reply)."""
        for w in self._workers:
            drop, new = self._payload(w, [scan])
            try:
                w.conn.send(("push", drop, new))
            except OSError:
                warnings.warn("registration worker: the worker exited; running in-process from now on", stacklevel=3)
                self.close()
                return

    # ---- jobs -------------------------------------------------------------------------------
    def run(self, verifier: Verifier, query: PreparedScan, tasks: Sequence[Task]) -> list[Any]:
        """Every task's result, in order (see run_task), the work shared between the workers and this process."""
        tasks = list(tasks)
        if not self.alive or len(tasks) < 2:
            return [run_task(verifier, query, t, lambda s: s) for t in tasks]
        wire = [(t[0], t[1].key, *t[2:]) for t in tasks]
        with self._counter.get_lock():
            self._counter.value = 0
        sent, problems = [], []
        try:
            for w in self._workers:
                drop, new = self._payload(w, [query, *(t[1] for t in tasks)])
                try:
                    w.conn.send(("job", drop, new, query.key, wire))
                    sent.append(w)
                except OSError:
                    problems.append("the worker exited")
            results: dict[int, Any] = {}
            while self.take_part and (i := take_next(self._counter, len(tasks))) is not None:
                results[i] = run_task(verifier, query, tasks[i], lambda s: s)
            self.caller_tasks += len(results)
            for w in sent:
                self._read_prepared(w)
                try:
                    status, message, done = w.conn.recv()
                except (EOFError, OSError):
                    status, message, done = "error", "the worker exited", {}
                if status != "ok":
                    problems.append(message)
                results.update(done)
                self.worker_tasks += len(done)
            for i in range(len(tasks)):  # what a failed worker took and did not return
                if i not in results:
                    results[i] = run_task(verifier, query, tasks[i], lambda s: s)
            if problems:
                warnings.warn(f"registration worker: {problems[0]}; running in-process from now on", stacklevel=3)
                self.close()
            return [results[i] for i in range(len(tasks))]
        except BaseException:
            # interrupted mid-job: the workers may still be working on it; a clean pool is a new one
            self.close()
            raise

    def cpu_seconds(self) -> float:
        """CPU time (user + system seconds) the workers have used so far (0 after close)."""
        total = 0.0
        for w in self._workers:
            w.conn.send(("cpu",))
            self._read_prepared(w)
            total += float(w.conn.recv())
        return total

    # ---- shutdown ---------------------------------------------------------------------------
    def close(self, timeout: float = 2.0) -> None:
        """Stop the workers (asked first, terminated after `timeout` seconds) and reap them; idempotent."""
        workers, self._workers = self._workers, []
        for w in workers:
            try:
                w.conn.send(("close",))
            except (OSError, ValueError):
                pass
        deadline = time.monotonic() + timeout
        for w in workers:
            w.proc.join(max(deadline - time.monotonic(), 0.0))
            if w.proc.is_alive():
                w.proc.terminate()
                w.proc.join(1.0)
            w.conn.close()
        _live.discard(self)

    def __enter__(self) -> RegistrationPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_workers", None):
            self.close(timeout=0.5)


_live: weakref.WeakSet[RegistrationPool] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    for pool in list(_live):
        pool.close(timeout=0.5)


def same_results(a: Sequence[Verification], b: Sequence[Verification]) -> bool:
    """Whether two lists of Verifications are identical (fitness, pose bits, decision)."""
    return len(a) == len(b) and all(
        x.fitness == y.fitness and x.accepted == y.accepted and np.array_equal(x.relative_pose, y.relative_pose)
        for x, y in zip(a, b)
    )
