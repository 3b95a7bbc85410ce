"""Units of resumable work and their local runner, for ingest (scenes, log files) and export-tokens (scenes).

A unit is the piece of work that can be redone on its own; `--part K/N` takes every N-th one (select_part),
so N machines share one output (merge-manifests joins ingest's). run_units skips the units whose part
record says they are done (finished_units), runs the others in this process (pipelined) or in a pool of
processes, and reports each; with --engine ray its twins in tritool/jobs/ray_units.py place the same units
on a Ray cluster. Every path runs the same function on a unit, run_unit(worker, shared, args) (in this
process in two steps, so that the next unit is read while one finishes). tritool/jobs/runner.py picks the
runner for a command (--engine local | ray); this module never imports the Ray one.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import Future, ProcessPoolExecutor, as_completed, wait
from typing import Callable

from tritool.data.sources import Unit
from tritool.errors import TritoolError


def select_part(units: list[Unit], part: tuple[int, int], what: str = "units") -> list[Unit]:
    """Every N-th unit from the K-th on; a slice with none (K > number of units) is refused."""
    k, n = part
    mine = [u for i, u in enumerate(units) if i % n == k - 1]
    if not mine:
        raise TritoolError(f"--part {k}/{n} selects nothing: there are only {len(units)} {what} "
                           f"(use N <= {len(units)})")
    return mine


# What run_units' pool initializer hands each worker process once (see run_units).
_WORKER_SHARED = None


def _set_worker_shared(shared) -> None:
    global _WORKER_SHARED
    _WORKER_SHARED = shared


def _call_with_shared(worker: Callable, args):
    return run_unit(worker, _WORKER_SHARED, args)  # a pool process hands back a finished record


def run_unit(worker: Callable, shared, args) -> dict:
    """One unit to its finished part record: what a pool process of run_units, a Ray task and a Ray actor
    (tritool.jobs.ray_units) run on each unit, and, pipelined, what run_units runs in this process."""
    return _resolved(worker(shared, args))


def _resolved(record):
    return record.result() if isinstance(record, Future) else record


# Units that may still be finishing (last writes, fsync, part record) while the next is read: one hides the
# last writes but not the fsync of one-frame units (40 of them: 0.13 s against 0.10 s with two).
UNITS_BEHIND = 2


def finished_units(units: list[Unit], finished: Callable, progress=None) -> tuple[dict[str, dict], list[Unit]]:
    """(records of the units `finished` says are done, the units still to do); reports the skipped count."""
    records: dict[str, dict] = {}
    todo = []
    for u in units:
        rec = finished(u)
        if rec is not None:
            records[u.id] = rec
        else:
            todo.append(u)
    if progress:
        progress("skip", len(records), len(units))
    return records, todo


def run_units(units: list[Unit], finished: Callable, worker: Callable, worker_args: Callable, workers: int,
              progress: Callable[[str, int, int], None] | None = None, shared=None,
              start_method: str | None = None) -> dict[str, dict]:
    """Resumable work over units, shared by ingest and token export: `finished(u)` returns the unit's
    part record when it is already done (skipped), else `worker(shared, worker_args(u))` produces it, in
    this process or in a pool of `workers` processes (worker must be a module-level function). A worker
    may return a Future of the record (ingest_unit_behind): in this process, the next unit starts while
    the previous ones finish, at most UNITS_BEHIND of them. `shared`
    (e.g. the source, with its tables read and maps built) goes to each pool process once, through the
    pool's initializer, and stays warm for all the units that process runs. `start_method` "spawn" is for
    work that runs torch: a process forked after torch's OpenMP threads ran can deadlock in its first
    parallel op (measured: export-tokens --workers 2 hung with fork)."""
    records, todo = finished_units(units, finished, progress)
    done = len(records)
    if workers <= 1 or len(todo) <= 1:
        in_flight: list[tuple[Unit, object]] = []  # the unit just read, and up to UNITS_BEHIND finishing
        try:
            for i, u in enumerate(todo):
                in_flight.append((u, worker(shared, worker_args(u))))
                while len(in_flight) > (0 if i == len(todo) - 1 else 1 + UNITS_BEHIND):
                    v, rec = in_flight.pop(0)
                    records[v.id] = _resolved(rec)
                    done += 1
                    if progress:
                        progress(v.id, done, len(units))
        except BaseException:
            wait([rec for _, rec in in_flight if isinstance(rec, Future)])  # ended: part record complete, or gone
            raise
    else:
        ctx = multiprocessing.get_context(start_method) if start_method else None
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_set_worker_shared,
                                 initargs=(shared,)) as pool:
            futs = {pool.submit(_call_with_shared, worker, worker_args(u)): u for u in todo}
            for fut in as_completed(futs):
                records[futs[fut].id] = fut.result()
                done += 1
                if progress:
                    progress(futs[fut].id, done, len(units))
    return records
