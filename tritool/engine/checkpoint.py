"""Checkpoint and run-directory I/O: a checkpoint never runs code.

A checkpoint is a `torch.save` zip of plain data only: {"step": int, "model": state dict, "optimizer":
state dict or None, "config": run config (plain JSON types), "tritool_version": str, ...}. It is read with
`torch.load(weights_only=True)`, whose unpickler accepts tensors and plain containers and refuses every
other global, so a crafted file (a pickle whose `__reduce__` runs a command) is refused before anything of
it executes.

The "config" inside every checkpoint is the same dict as the run's config.json: the FitConfig
(`preset`, `model`, `train`) plus what the run did with the data: `train_scenes` (exactly the scenes it
trained on), `heldout_scenes` (the scenes it holds out, SPEC §1 Held-out), `cameras`, `data`. So a
checkpoint file alone says which frames are held out for it.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import torch

from tritool import __version__
from tritool.atomic import atomic_path
from tritool.engine.config import FitConfig, fit_config_from_dict, fit_config_to_dict
from tritool.errors import TritoolError

CONFIG = "config.json"
METRICS = "metrics.jsonl"
FINAL = "model.pt"
CKPT_DIR = "checkpoints"
RUN_ARTEFACTS = (FINAL, CONFIG, METRICS, CKPT_DIR)  # any of these in a folder makes it a run directory


def run_config(cfg: FitConfig, run: dict | None = None) -> dict:
    """The config dict saved as config.json and inside every checkpoint: FitConfig + run facts, as plain
    JSON types (a round trip through json refuses anything else)."""
    d = {**fit_config_to_dict(cfg), **(run or {})}
    try:
        return json.loads(json.dumps(d, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise TritoolError(f"run config is not plain JSON ({e})") from None


def save_checkpoint(path: Path, model, optimizer, step: int, cfg: FitConfig, run: dict | None = None,
                    extra: dict | None = None) -> None:
    """Atomic write of a plain-data checkpoint; `run` adds train_scenes / heldout_scenes / cameras / data
    to its config, `extra` plain top-level fields (e.g. train_elapsed_s)."""
    state = {
        "step": int(step),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "config": run_config(cfg, run),
        "tritool_version": __version__,
        **(extra or {}),
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path) -> dict:
    """The checkpoint's dict; one-line TritoolError for a file that is not a plain-data tritool checkpoint."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's weights-only unpickler met a global outside its allow-list: loading it could run code.
        raise TritoolError("refused: the checkpoint holds objects other than tensors and plain data "
                           "(loading it could run code); only load checkpoints written by tritool fit", path) from None
    except Exception as e:  # torch raises many types for a truncated/corrupt zip
        raise TritoolError(f"cannot read checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})",
                           path) from None
    if not isinstance(state, dict) or not isinstance(state.get("model"), dict) or not isinstance(state.get("config"), dict):
        raise TritoolError("not a tritool checkpoint (no model/config)", path)
    if not isinstance(state.get("step", 0), int):
        raise TritoolError("not a tritool checkpoint (step is not an integer)", path)
    return state


def config_of(state: dict, path: Path) -> FitConfig:
    """The FitConfig stored in a checkpoint (one-line error for a stale or foreign config)."""
    try:
        return fit_config_from_dict(state["config"])
    except TritoolError as e:
        raise TritoolError(f"checkpoint config: {e.one_line()}", path) from None
    except (KeyError, TypeError, ValueError) as e:
        raise TritoolError(f"checkpoint config is not a tritool fit config ({type(e).__name__}: {e})", path) from None


def checkpoints(run_dir: Path) -> list[Path]:
    return sorted((Path(run_dir) / CKPT_DIR).glob("step-*.pt"))


def run_artefacts(run_dir: Path) -> list[str]:
    """Names of the run artefacts present in `run_dir` (empty when it does not exist)."""
    run_dir = Path(run_dir)
    return [name for name in RUN_ARTEFACTS if (run_dir / name).exists()]


def resolve_checkpoint(run_or_ckpt: str | Path) -> Path:
    """A run directory's model.pt, else its newest checkpoint; or the checkpoint file itself."""
    p = Path(run_or_ckpt)
    if p.is_dir():
        candidates = [p / FINAL] if (p / FINAL).exists() else checkpoints(p)[-1:]
        if not candidates:
            raise TritoolError("no model.pt or checkpoints/ in run directory", p)
        return candidates[-1]
    if not p.exists():
        raise TritoolError("no such run directory or checkpoint", p)
    return p


def build_model(cfg: FitConfig):
    from tritool.model.autoencoder import TriplaneAutoencoder

    return TriplaneAutoencoder(cfg.model)


@dataclass
class LoadedRun:
    """A trained model with what its checkpoint records about its run."""

    model: torch.nn.Module
    cfg: FitConfig
    path: Path  # the checkpoint file read
    config: dict  # the checkpoint's run config (FitConfig + train_scenes, heldout_scenes, cameras, data)
    step: int

    @property
    def train_scenes(self) -> list[str] | None:
        return self.config.get("train_scenes")

    @property
    def heldout_scenes(self) -> list[str] | None:
        return self.config.get("heldout_scenes")

    @property
    def cameras(self) -> list[str] | None:
        return self.config.get("cameras")


def load_run(run_or_ckpt: str | Path, device: str = "cpu") -> LoadedRun:
    p = resolve_checkpoint(run_or_ckpt)
    state = load_checkpoint(p)
    cfg = config_of(state, p)
    model = build_model(cfg)
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError) as e:
        raise TritoolError(f"weights do not fit the model its config describes ({str(e).splitlines()[0][:160]})", p) from None
    return LoadedRun(model.to(device).eval(), cfg, p, state["config"], int(state.get("step", 0)))


def load_model(run_or_ckpt: str | Path, device: str = "cpu"):
    """A trained model from a run directory (model.pt, else the newest checkpoint) or a checkpoint file:
    (model in eval mode on `device`, FitConfig, checkpoint path)."""
    r = load_run(run_or_ckpt, device)
    return r.model, r.cfg, r.path
