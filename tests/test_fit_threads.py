"""fit's intra-op thread count (issue 22): chosen from the cores found idle at the start unless --threads or
OMP_NUM_THREADS says, recorded with the run, and set again by --resume."""

import json

import pytest

from tests.data.fixtures import FakeSource
from tests.engine_fixtures import tiny_fit_config
from tritool.jobs.ingest import IngestOptions, ingest
from tritool import machine as machine_mod
from tritool.engine.threads import choose_threads, resolve_threads
from tritool.machine import idle_cores
from tritool.engine.train import fit
from tritool.errors import TritoolError


def test_choose_threads_by_hand():
    assert [choose_threads(2, x) for x in (2.0, 1.8, 1.75, 1.74, 1.0, 0.3, 0.0)] == [2, 2, 2, 1, 1, 1, 1]
    assert choose_threads(4, 2.9) == 3 and choose_threads(4, 2.7) == 2 and choose_threads(2, None) == 2


def test_idle_cores_from_the_kernel_counters(monkeypatch):
    monkeypatch.setattr(machine_mod.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    # ticks: user nice system idle iowait irq softirq steal; cpu2 is outside the affinity mask
    before = "cpu  0 0 0 0 0 0 0 0\ncpu0 100 0 0 100 0 0 0 0\ncpu1 0 0 0 50 0 0 0 0\ncpu2 0 0 0 0 0 0 0 0\nintr 5\n"
    after = ("cpu  0 0 0 0 0 0 0 0\ncpu0 140 50 0 100 0 0 0 10\ncpu1 10 0 0 70 20 0 0 0\n"
             "cpu2 0 0 0 100 0 0 0 0\nintr 9\n")
    reads = iter([before, after])
    slept = []
    read = lambda: machine_mod.parse_cpu_times(next(reads))  # noqa: E731
    # cpu0: 100 busy ticks (user, nice, steal), 0 idle -> 0; cpu1: 10 user, 20 idle + 20 iowait -> 40/50
    assert idle_cores(0.1, read=read, sleep=slept.append) == pytest.approx(0.8) and slept == [0.1]
    assert idle_cores(read=lambda: None) is None and machine_mod.read_cpu_times("/nonexistent/stat") is None


def test_resolve_threads_precedence(monkeypatch):
    monkeypatch.setattr(machine_mod, "cores_per_process", lambda: 2)
    probe = lambda: 0.9  # noqa: E731  one core busy
    assert resolve_threads(3, {"OMP_NUM_THREADS": "1"}, probe).as_dict() == {
        "threads": 3, "chosen_by": "--threads", "cores": 2, "idle_cores": None}
    c = resolve_threads(None, {"OMP_NUM_THREADS": "4"}, probe)
    assert (c.threads, c.chosen_by) == (4, "OMP_NUM_THREADS")
    for env in ({}, {"OMP_NUM_THREADS": ""}, {"OMP_NUM_THREADS": "4,2"}):
        c = resolve_threads(None, env, probe)
        assert (c.threads, c.chosen_by, c.idle_cores) == (1, "probe", 0.9)
    assert resolve_threads(None, {}, lambda: 1.95).threads == 2
    assert resolve_threads(None, {}, lambda: None).describe() == "2 intra-op threads (not measured of 2 cores at start)"
    for bad in (0, -1, 10**6):
        with pytest.raises(TritoolError, match="train.threads must be a whole number from 1 to 1024"):
            resolve_threads(bad, {}, probe)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    ingest(FakeSource(scenes=("a", "b"), n=2), d, IngestOptions(val_scenes=["b"], command="t"))
    return d


def test_fit_records_the_probes_choice(shards, tmp_path, monkeypatch):
    import torch

    monkeypatch.delenv("OMP_NUM_THREADS")
    monkeypatch.setattr(machine_mod, "cores_per_process", lambda: 2)
    monkeypatch.setattr(machine_mod, "idle_cores", lambda: 0.6)  # the machine is busy: one thread
    seen = []
    before = torch.get_num_threads()
    events = []
    fit(shards, tmp_path / "r", tiny_fit_config(2), on_step=lambda m: seen.append(torch.get_num_threads()),
        on_event=lambda k, i: events.append(i) if k == "start" else None)
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    assert seen == [1, 1] and cfg["train"]["threads"] is None  # the config keeps what was asked: automatic
    assert cfg["thread_choice"] == {"threads": 1, "chosen_by": "probe", "cores": 2, "idle_cores": 0.6}
    assert events[0]["threads_chosen"] == "1 intra-op thread (0.60 idle of 2 cores at start)"
    ck = torch.load(tmp_path / "r" / "model.pt", map_location="cpu", weights_only=True)
    assert ck["config"]["thread_choice"]["threads"] == 1 and torch.get_num_threads() == before
