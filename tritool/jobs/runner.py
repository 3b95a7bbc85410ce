"""The unit runner of a command, picked by its `--engine local | ray` switch: local processes
(tritool.jobs.units.run_units) or Ray tasks / actors (tritool.jobs.ray_units). The two runners never import
each other; only this switch knows both (and imports Ray's lazily: Ray is an optional extra)."""

from __future__ import annotations

import contextlib
import functools

from tritool.errors import TritoolError
from tritool.jobs.units import run_units


def check_engine(engine: str, cpus: float = 1.0, cpus_option: str = "--cpus-per-unit") -> None:
    """--engine local | ray (Ray installed: tritool.ray.extra.require_ray), refused before any output."""
    if engine not in ("local", "ray"):
        raise TritoolError(f"--engine must be local or ray, got {engine!r}")
    if isinstance(cpus, bool) or not isinstance(cpus, (int, float)) or not cpus > 0:
        raise TritoolError(f"{cpus_option} must be a positive number of CPUs, got {cpus!r}")
    if engine == "ray":
        from tritool.ray.extra import require_ray

        require_ray()


@contextlib.contextmanager
def unit_runner(engine: str, ray_address: str | None = None, **ray_options):
    """The runner of a command's units, called the same way whatever the engine:
    `runner(units, finished, worker, worker_args, workers, progress, shared=..., start_method=...)`.
    engine "local": run_units. "ray": inside a Ray session for the command (--ray-address), its Ray twin in
    tritool.jobs.ray_units running the same unit function: one task per unit (run_units_as_tasks; ray_options
    e.g. num_cpus), or, given `load` in ray_options, a pool of `workers` actors that each load once
    (run_units_on_actors: load, load_args, num_gpus)."""
    if engine == "local":
        yield run_units
        return
    from tritool.jobs.ray_units import ray_session, run_units_as_tasks, run_units_on_actors

    with ray_session(ray_address):
        yield functools.partial(run_units_on_actors if "load" in ray_options else run_units_as_tasks, **ray_options)
