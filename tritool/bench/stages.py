"""Stages of a benchmark in its work folder: reuse, resume or redo a stage's output, one rule for all.

A stage writes into a path whose name carries `stage_hash` of everything its output depends on (WORK/ae-<h>,
WORK/shards-<h>, ...), so a rerun with the same inputs finds its own output and one with other inputs writes
beside it. `cached_stage` then decides: reuse a finished output made from these inputs, delete one made
otherwise (redo), resume one cut short where the stage can, or run it. `autoencoder_stage` is that rule for
the stage every benchmark has, fitting the autoencoder (the capacity ladder's (b), the planning benchmark's
tokenizer).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Callable, TypeVar

T = TypeVar("T")


def stage_hash(obj, length: int = 16) -> str:
    """The first `length` hex digits of sha256 over obj as sorted-key JSON (str() of anything JSON lacks)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:length]


def cached_stage(path: Path, *, reuse: Callable[[], T | None], run: Callable[[bool], T], log: Callable[[str], None],
                 reused: str, resumable: Callable[[], bool] | None = None,
                 stale: Callable[[], bool] | None = None) -> T:
    """A stage's result: `reuse()` when it returns one (finished and made from these inputs; `reused` is
    logged), else `run(resume)`, after deleting `path` when `stale()` says it holds output made from other
    inputs; resume is `resumable()` (output cut short that the stage continues), False without it."""
    result = reuse()
    if result is not None:
        log(reused)
        return result
    path = Path(path)
    if stale is not None and path.exists() and stale():
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    return run(bool(resumable is not None and resumable()))


def same_fit_config(saved: dict, want: dict) -> bool:
    """config.json `saved` was made from the fit config `want` (fit_config_to_dict): preset, model and train
    equal as JSON, except the step count of a time-budgeted run, which its plans change as it trains."""
    want = json.loads(json.dumps(want))
    budgeted = want.get("train", {}).get("time_budget_s") is not None
    for key, value in want.items():
        have = saved.get(key)
        if key == "train" and budgeted and isinstance(have, dict):
            have, value = {**have, "steps": None}, {**value, "steps": None}
        if have != value:
            return False
    return True


def autoencoder_stage(data: Path, run_dir: Path, fit_cfg, log: Callable[[str], None], reused: str,
                      training: Callable[[bool], str], finished: Callable[[], bool] = lambda: True,
                      on_step: Callable[[dict], None] | None = None) -> dict | None:
    """Fit (or resume, or reuse) the autoencoder of `fit_cfg` on `data` in `run_dir`: a finished run (model.pt,
    and whatever `finished` adds) made from this config is reused (None is returned), one cut short
    (checkpoints) is resumed, one made from another config (config.json) is deleted and trained again.
    `training(resume)` is the line logged before training. Returns fit's last metrics when it trained."""
    from tritool.engine.checkpoint import CONFIG, FINAL, checkpoints
    from tritool.engine.config import fit_config_to_dict
    from tritool.engine.train import fit

    run_dir = Path(run_dir)
    want = fit_config_to_dict(fit_cfg)

    def config_matches() -> bool:
        try:
            return same_fit_config(json.loads((run_dir / CONFIG).read_text()), want)
        except (OSError, ValueError):
            return False

    def train(resume: bool) -> dict:
        log(training(resume))
        return fit(data, run_dir, fit_cfg, resume=resume, on_step=on_step)

    result = cached_stage(run_dir, reuse=lambda: _REUSED if (run_dir / FINAL).is_file() and config_matches()
                          and finished() else None, run=train, log=log, reused=reused,
                          resumable=lambda: bool(checkpoints(run_dir)),
                          stale=lambda: (run_dir / CONFIG).is_file() and not config_matches())
    return None if result is _REUSED else result


_REUSED = object()
