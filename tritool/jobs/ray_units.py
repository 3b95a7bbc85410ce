"""Units of resumable work (ingest's scenes and files, export-tokens' scenes) on a Ray cluster.

Not a second code path: the driver does what a local run does (checks, fingerprints, the folder lock,
`finished` skips done units, the manifest last) and each Ray task or actor call runs the local runner's own
unit function, tritool.jobs.units.run_unit(worker, shared, args), which writes the unit's shards (temp
name + rename) and then its part record into the shared output folder.

Ray runs a task at least once: a task whose worker dies (killed, out of memory, node lost) is run again
(`max_retries`), and its killed try leaves at most temp files (removed by the driver once every unit is
done) and complete shards under their deterministic names, which the retry replaces with the same bytes;
the part record, written last, vouches for the unit. Application errors are not retried: the first one
ends the run as one TritoolError naming the unit, after the units still running are cancelled (and have
ended), so nothing writes into the folder once the driver lets go of its lock.
"""

from __future__ import annotations

import contextlib
import logging
import os
from typing import Callable, Iterator

from tritool.errors import TritoolError
from tritool.jobs.units import finished_units, run_unit
from tritool.ray.extra import require_ray

DEFAULT_MAX_RETRIES = 3  # Ray's own default for tasks; also the actors' restarts and task retries


@contextlib.contextmanager
def ray_session(address: str | None = None) -> Iterator[object]:
    """Ray for one command: a session this process already has (a test's fixture, a notebook) is used as it
    is; else `address` None starts a local cluster on this machine for the command, "auto" joins the cluster
    this node belongs to (`ray start`), "ray://host:10001" connects through Ray Client. Shut down after the
    command when this call started it."""
    ray = require_ray()
    if ray.is_initialized():
        yield ray
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report from a data tool's run
    kwargs = {"address": address, "logging_level": logging.WARNING, "log_to_driver": False}
    if address is None:
        kwargs["include_dashboard"] = False
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise TritoolError(f"cannot {'start' if address is None else 'connect to'} Ray"
                           f"{'' if address is None else f' at --ray-address {address}'} ({first[:200]})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def require_absolute(address: str | None, **paths) -> None:
    """On a cluster (--ray-address given) the workers do not run in this folder: a relative path would name
    another folder there (or none). A local cluster's workers share the driver's working folder."""
    if address is None:
        return
    relative = [f"{name} {p}" for name, p in paths.items() if p is not None and not os.path.isabs(str(p))]
    if relative:
        raise TritoolError(f"--ray-address {address}: give absolute paths (the cluster's workers do not run in this "
                           f"folder): {', '.join(relative)}")


# Per Ray worker process: the shared object (the source, with its tables read) of the latest run, deserialized
# once per process instead of once per task, as run_units' pool initializer does for its processes.
_SHARED: dict[str, object] = {}


def _shared(ref_box: list):
    import ray

    ref = ref_box[0]  # in a list, so Ray hands the task the reference rather than the value
    key = ref.hex()
    if key not in _SHARED:
        _SHARED.clear()
        _SHARED[key] = ray.get(ref)
    return _SHARED[key]


def _unit_task(worker: Callable, ref_box: list, args):
    return run_unit(worker, _shared(ref_box), args)


class UnitActor:
    """One process of an actor pool: `load(*load_args)` once (export: the checkpoint, threads pinned), then
    run_unit(worker, loaded, args) for each unit it is given."""

    def __init__(self, load: Callable, load_args: tuple):
        self.loaded = load(*load_args)

    def run(self, worker: Callable, args):
            return run_unit(worker, self.loaded, args)


def unit_error(unit_id: str, e: Exception) -> TritoolError:
    """A unit's failure on Ray as one line naming it: the TritoolError it raised (its own where kept), or
    the exception's type and message, or what Ray says happened to its worker."""
    import ray

    cause = getattr(e, "cause", None) if isinstance(e, ray.exceptions.RayTaskError) else None
    if isinstance(cause, TritoolError):
        return TritoolError(f"unit {unit_id!r} (Ray): {cause.message}", cause.where)
    if cause is not None:
        return TritoolError(f"unit {unit_id!r} failed on Ray: {type(cause).__name__}: {str(cause)[:300]}")
    lines = [ln for ln in str(e).splitlines() if ln.strip()]
    return TritoolError(f"unit {unit_id!r}: Ray could not run it ({type(e).__name__}: "
                        f"{(lines[0] if lines else '')[:300]})")


def _collect_one(ray, pending: dict, records: dict, total: int, progress, idle: list | None = None) -> None:
    """Wait for one or more of the pending units (ObjectRef -> (unit, its actor or None)); their records go
    into `records`, their actors back to `idle`; progress per unit."""
    refs = list(pending)
    ready, rest = ray.wait(refs, num_returns=1)
    if rest:  # and every other one already done: one pass over the refs per wake-up, not per unit
        ready += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
    for ref in ready:
        unit, actor = pending.pop(ref)
        try:
            records[unit.id] = ray.get(ref)
        except ray.exceptions.RayError as e:
            raise unit_error(unit.id, e) from None
        if progress:
            progress(unit.id, len(records), total)
        if idle is not None:
            idle.append(actor)


def _stop(ray, refs: list, actors: list = ()) -> None:
    """Cancel what is still running and wait until it has ended (a killed worker's files: temp names only)."""
    for a in actors:
        ray.kill(a, no_restart=True)
    for ref in refs:
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)
    if refs:
        with contextlib.suppress(Exception):
            ray.wait(refs, num_returns=len(refs), timeout=60)


def run_units_as_tasks(units: list, finished: Callable, worker: Callable, worker_args: Callable, workers: int = 0,
                       progress: Callable[[str, int, int], None] | None = None, shared=None,
                       start_method: str | None = None, *, num_cpus: float = 1,
                       max_retries: int = DEFAULT_MAX_RETRIES) -> dict[str, dict]:
    """run_units (tritool.jobs.units) with each unfinished unit a Ray task of `num_cpus` CPUs (Ray places
    them; `workers` and `start_method` are the local pool's and unused). `shared` is put in Ray's object
    store once and deserialized once per worker process."""
    ray = require_ray()
    records, todo = finished_units(units, finished, progress)
    if not todo:
        return records
    box = [ray.put(shared)]
    task = ray.remote(_unit_task).options(num_cpus=num_cpus, max_retries=max_retries, retry_exceptions=False,
                                          name="tritool-unit")
    pending = {task.remote(worker, box, worker_args(u)): (u, None) for u in todo}
    try:
        while pending:
            _collect_one(ray, pending, records, len(units), progress)
    except BaseException:
        _stop(ray, list(pending))
        raise
    return records


def run_units_on_actors(units: list, finished: Callable, worker: Callable, worker_args: Callable, actors: int,
                        progress: Callable[[str, int, int], None] | None = None, shared=None,
                        start_method: str | None = None, *, load: Callable,
                        load_args: tuple = (), num_cpus: float = 1, num_gpus: float = 0,
                        max_restarts: int = DEFAULT_MAX_RETRIES) -> dict[str, dict]:
    """run_units with a pool of `actors` Ray actors, each running `load(*load_args)` once (export: the
    checkpoint) and then one unit at a time (what `load` returns is their `shared`: the local pool's
    `shared` and `start_method` are unused). A killed actor is restarted (its constructor runs again) and
    its unit retried, up to `max_restarts` times. The actors are ended when the run is (idle actors keep
    their CPUs, which starves any Ray Data pipeline after them: ray-project/ray#44687)."""
    ray = require_ray()
    if num_gpus > 0:
        have = ray.cluster_resources().get("GPU", 0)
        if have < num_gpus:  # Ray would wait for them forever, silently
            raise TritoolError(f"--gpus-per-actor {num_gpus:g}: the Ray cluster has {have:g} GPU(s)")
    records, todo = finished_units(units, finished, progress)
    if not todo:
        return records
    cls = ray.remote(UnitActor).options(num_cpus=num_cpus, num_gpus=num_gpus, max_restarts=max_restarts,
                                        max_task_retries=max_restarts)
    pool = [cls.remote(load, load_args) for _ in range(max(1, min(actors, len(todo))))]
    idle, queue, pending = list(pool), list(todo), {}
    try:
        while queue or pending:
            while idle and queue:
                actor, unit = idle.pop(0), queue.pop(0)
                pending[actor.run.remote(worker, worker_args(unit))] = (unit, actor)
            _collect_one(ray, pending, records, len(units), progress, idle)
    except BaseException:
        _stop(ray, list(pending), pool)
        raise
    for a in pool:
        ray.kill(a, no_restart=True)
    return records

