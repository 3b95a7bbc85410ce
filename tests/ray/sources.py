"""Sources for the Ray tests; a module of its own so that Ray's worker processes can import them."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from tests.data.fixtures import FakeSource


class KillOnceSource(FakeSource):
    """FakeSource whose unit `kill_unit` kills its own worker process (SIGKILL: no cleanup runs) after
    `kill_after` frames, the first time only (`marker` records the try); each try appends its pid to
    `marker`."""


    def __init__(self, scenes=("a", "b", "c"), n=3, kill_unit="b", kill_after=2, marker="."):
        super().__init__(scenes=scenes, n=n)
        self.kill_unit, self.kill_after, self.marker = kill_unit, kill_after, marker

    def frames(self, unit):
        for i, frame in enumerate(super().frames(unit)):
            if unit.id == self.kill_unit and i == self.kill_after:
                marker = Path(self.marker)
                first = not marker.exists()
                with open(marker, "a") as f:
                    f.write(f"{os.getpid()}\n")
                if first:
                    os.kill(os.getpid(), signal.SIGKILL)
            yield frame


def load_counting(log: str) -> str:
    """An actor's load(): appends this process's pid to `log` (one line per actor start)."""
    with open(log, "a") as f:
        f.write(f"{os.getpid()}\n")
    return log


def unit_killing_once(log: str, args) -> dict:
    """A unit worker that SIGKILLs its actor the first time it sees unit `kill` (marker file `args[2]`)."""
    unit, kill, marker = args
    if unit == kill and not Path(marker).exists():
        Path(marker).write_text("killed")
        os.kill(os.getpid(), signal.SIGKILL)
    return {"unit": unit, "pid": os.getpid(), "loads": len(Path(log).read_text().split())}
