"""How many intra-op (OpenMP) threads a training process uses: the one rule, `resolve_threads`.

At `cpu-small` sizes each op is a short parallel region ending in a barrier at which libgomp's threads
spin-wait; when another process holds a core, the spinning thread and the one it waits for share a time
slice, and a 2-thread step slows by 2-10x while one thread barely does. So a new run takes `--threads`,
else an OMP_NUM_THREADS the user set, else one thread per core the machine probe (`tritool.machine.idle_cores`)
found idle at its start (`choose_threads`), in the default (spinning) wait policy. A `nice` process counts
as busy (the smaller worst case). Without a probe every core is used (torch's own default). The
measurements behind this rule are in docs/decisions.md ("fit's thread count").

The count changes output bytes (reductions split by thread), so it is part of a run: saved as
`thread_choice` (config.json and every checkpoint: the count, how it was chosen, what the probe saw; the
train config keeps what was asked, `train.threads`, None for automatic) and a resume sets the recorded
count whatever the machine, the environment or the options say.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Callable, Mapping

from tritool import machine

FREE_CORE = 0.75  # a thread is worth starting on a core that is at least this idle over the probe
MAX_THREADS = 1024  # a count from a checkpoint or an option beyond this is refused (libgomp would start them)


def choose_threads(cores: int, idle: float | None) -> int:
    """One thread per core that was at least FREE_CORE idle (at least 1, at most `cores`); every core when
    nothing was measured. The idle share is per machine, so on a shared machine each core's share is not
    known: `idle` 1.8 of 2 cores gives 2 threads, 1.7 gives 1."""
    if idle is None:
        return cores
    return max(1, min(cores, math.floor(idle + 1 - FREE_CORE + 1e-9)))


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    chosen_by: str  # "--threads" | "OMP_NUM_THREADS" | "probe" | "the run's record"
    cores: int
    idle_cores: float | None = None  # what the probe measured (chosen_by "probe")

    def as_dict(self) -> dict:
        return {"threads": self.threads, "chosen_by": self.chosen_by, "cores": self.cores,
                "idle_cores": self.idle_cores}

    def describe(self) -> str:
        n = f"{self.threads} intra-op thread{'s' if self.threads != 1 else ''}"
        if self.chosen_by == "probe":
            idle = "not measured" if self.idle_cores is None else f"{self.idle_cores:.2f} idle"
            return f"{n} ({idle} of {self.cores} cores at start)"
        return f"{n} ({self.chosen_by})"


def check_threads(n, what: str = "--threads") -> int:
    from tritool.errors import TritoolError

    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_THREADS:
        raise TritoolError(f"{what} must be a whole number from 1 to {MAX_THREADS}, got {n!r}")
    return n


def resolve_threads(requested: int | None, env: Mapping[str, str] | None = None,
                    probe: Callable[[], float | None] | None = None) -> ThreadChoice:
    """The thread count of a new run: `requested` (--threads / train.threads), else an OMP_NUM_THREADS the
    user set (respected as torch respects it; torchrun sets 1 per rank), else the probe's choice."""
    env = os.environ if env is None else env
    cores = machine.cores_per_process()
    if requested is not None:
        return ThreadChoice(check_threads(requested, "train.threads"), "--threads", cores)
    value = env.get("OMP_NUM_THREADS", "").strip()
    if value:
        try:
            return ThreadChoice(check_threads(int(value), "OMP_NUM_THREADS"), "OMP_NUM_THREADS", cores)
        except ValueError:
            pass  # not a number (e.g. "4,2" nested levels): torch ignores it too; measure instead
    idle = (probe or machine.idle_cores)()
    return ThreadChoice(choose_threads(cores, idle), "probe", cores, None if idle is None else round(idle, 3))
