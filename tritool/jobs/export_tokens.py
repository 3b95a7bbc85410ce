"""`tritool export-tokens`: shards + trained run -> token shards (Arrow IPC) + tokens_manifest.json.

One unit per scene (ego trajectories need the whole scene), resumable through part records exactly as
ingest is, written with the same ShardWriter (temp name + rename, manifest last).
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import torch

from tritool import __version__
from tritool.atomic import write_json_atomic
from tritool.data.dataset import frame_loader, resolve_cameras
from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.data.frame_shards import ShardSet, manifest_hash
from tritool.data.sources.base import Unit
from tritool.engine.checkpoint import load_run
from tritool.errors import TritoolError
from tritool.jobs.runner import check_engine, unit_runner
from tritool.jobs.units import select_part
from tritool.model.triplane import PLANES
from tritool.store.folder import clear_stale_tmp, writes_output_folder
from tritool.store.parts import check_other_parts, other_parts, part_path, read_part, write_part
from tritool.store.writer import ShardWriter, sha256_file
from tritool.tokens.encode import encode_frames, token_arrays
from tritool.tokens.patchify import TokenLayout
from tritool.tokens.schema import TOKENS_FORMAT, TOKENS_MANIFEST, TOKENS_VERSION, token_schema
from tritool.tokens.trajectory import (DEFAULT_DT_NS, INTERPOLATION, TOLERANCE_RULE, default_tolerance_ns,
                                       frame_rate_hz, sample_trajectory)


@dataclass
class ExportOptions:
    patch: tuple[int, int, int] = (8, 8, 8)
    halfplane: bool = False
    mode: str = "continuous"  # continuous | discrete
    dtype: str = "float16"  # continuous token values: float16 | float32
    cams: str = "all"
    split: str = "all"
    past_s: float = 1.0
    future_s: float = 5.0
    traj_rate_hz: float = 1e9 / DEFAULT_DT_NS  # waypoints per second (the paper's 10 Hz)
    traj_tolerance_ms: float | None = None  # None: 2.5 x each scene's median frame interval
    workers: int = 1  # processes, one scene each
    loader_workers: int | None = None  # DataLoader processes decoding frames inside each (None: automatic, 0 with workers > 1)
    max_image_pixels: int | None = DEFAULT_MAX_IMAGE_PIXELS  # decoding refuses images whose header claims more
    part: tuple[int, int] = (1, 1)
    device: str = "cpu"
    verify: bool = True  # source shards against their manifest's sha256 (--no-verify: not)
    overwrite: bool = False  # redo scenes whose part record another export (other options) made
    engine: str = "local"  # local: this machine's processes (--workers) | ray: a pool of --workers Ray actors
    ray_address: str | None = None  # --engine ray: None starts a local cluster; "auto"; "ray://host:10001"
    gpus_per_actor: float = 0.0  # --engine ray: GPUs each actor holds (then --device cuda)
    command: str = field(default_factory=lambda: shlex.join(["tritool", *sys.argv[1:]]))

    def __post_init__(self):  # refused before any output, naming the CLI option
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise TritoolError(f"--workers must be 1 or more scene processes, got {self.workers!r}")
        if isinstance(self.gpus_per_actor, bool) or not isinstance(self.gpus_per_actor, (int, float)) \
                or not self.gpus_per_actor >= 0:
            raise TritoolError(f"--gpus-per-actor must be 0 or more, got {self.gpus_per_actor!r}")
        if self.gpus_per_actor > 0 and (self.engine != "ray" or not str(self.device).startswith("cuda")):
            raise TritoolError("--gpus-per-actor is for --engine ray with --device cuda")
        check_engine(self.engine)
        if self.loader_workers is not None and self.loader_workers < 0:
            raise TritoolError(f"--loader-workers {self.loader_workers}: must be 0 or more")
        if self.max_image_pixels is not None and self.max_image_pixels < 1:
            raise TritoolError(f"--max-image-pixels must be positive, got {self.max_image_pixels!r}")


# ExportOptions fields that choose which scenes, where, or how fast, not what a token row holds.
_NOT_IN_FINGERPRINT = ("split", "workers", "part", "device", "verify", "overwrite", "command", "engine", "ray_address",
                       "gpus_per_actor")


def export_fingerprint(opts: ExportOptions, cams: list[str], traj: TrajectorySpec, checkpoint_sha256: str,
                       source_manifest_sha256: str) -> dict:
    """What every token part record carries and a rerun compares (store.parts.read_part): the token format, the
    checkpoint and source manifest hashes, the resolved cameras and trajectory spec, and every other
    ExportOptions field (patch, halfplane, mode, dtype, trajectory options, ...) but _NOT_IN_FINGERPRINT."""
    fp = {k: v for k, v in asdict(opts).items() if k not in _NOT_IN_FINGERPRINT}
    fp.update(format=f"{TOKENS_FORMAT}/{TOKENS_VERSION}", cams=list(cams), trajectory=asdict(traj),
              checkpoint_sha256=checkpoint_sha256, source_manifest_sha256=source_manifest_sha256)
    return fp


@dataclass
class TokenRow:
    scene: str
    values: dict


def _to_row(r: TokenRow) -> dict:
    return r.values


@dataclass(frozen=True)
class TrajectorySpec:
    """How every row's trajectory is sampled: waypoint k at timestamp_ns + (k - past_steps) * dt_ns."""

    dt_ns: int
    past_steps: int
    future_steps: int
    tolerance_ns: int | None  # None: default_tolerance_ns of each scene


def trajectory_spec(opts: ExportOptions) -> TrajectorySpec:
    """Fixed column lengths from --past-s / --future-s and --traj-rate: each a whole number of steps."""
    rate = float(opts.traj_rate_hz)
    if not (np.isfinite(rate) and rate > 0):
        raise TritoolError(f"--traj-rate must be a positive number of waypoints per second, got {opts.traj_rate_hz!r}")
    steps = []
    for flag, secs in (("--past-s", opts.past_s), ("--future-s", opts.future_s)):
        n = float(secs) * rate
        if not (np.isfinite(n) and n >= 0) or abs(n - round(n)) > 1e-6:
            raise TritoolError(f"{flag} {secs:g} is not a whole number of waypoints at --traj-rate {rate:g} "
                               f"(steps of {1 / rate:g} s)")
        steps.append(int(round(n)))
    tol = opts.traj_tolerance_ms
    if tol is not None and not (np.isfinite(tol) and tol >= 0):
        raise TritoolError(f"--traj-tolerance-ms must be >= 0, got {tol!r}")
    return TrajectorySpec(int(round(1e9 / rate)), steps[0], steps[1], None if tol is None else int(round(tol * 1e6)))


def export_scene(model, cfg, data: Path, scene: str, out_dir: Path, opts: ExportOptions,
                 traj: TrajectorySpec, fingerprint: dict | None = None) -> dict:
    """Token shards + part record of one scene; model / cfg as `load_model` returns them (on the CPU: moved
    to opts.device here, a no-op after the first scene of a process)."""
    model = model.to(opts.device)
    ds = ShardSet(data, verify=opts.verify)
    cams = resolve_cameras(ds.camera_names, opts.cams)
    refs = sorted(ds.refs(scenes=[scene]), key=lambda r: r.frame_index)
    cols = [ds.read_columns(r, ["timestamp_ns", "T_world_ego"]) for r in refs]
    stamps = np.array([c["timestamp_ns"] for c in cols], dtype=np.int64)
    poses = np.stack([np.asarray(c["T_world_ego"], dtype=np.float64).reshape(4, 4) for c in cols])
    past, future = traj.past_steps, traj.future_steps
    layout = TokenLayout(model.grid_spec.shape, opts.patch, opts.halfplane, cfg.model.feat_dim)
    schema = token_schema(layout, opts.mode, opts.dtype, past + 1 + future)
    writer = ShardWriter(out_dir, f"tokens-{scene}", schema=schema, to_row=_to_row)
    loader_workers = opts.loader_workers if opts.loader_workers is not None else (0 if opts.workers > 1 else None)
    loader = frame_loader(ds, refs, cams, tuple(cfg.model.image_hw), motion_compensation=cfg.train.motion_compensation,
                          max_pixels=opts.max_image_pixels, workers=loader_workers, device=opts.device)
    try:
        for i, frame in enumerate(loader):  # frame_inputs of each ref, in order
            images = frame["images"][None].to(opts.device)
            K = frame["K"][None].to(opts.device)
            T = frame["T_ego_cam"][None].to(opts.device)
            enc = encode_frames(model, images, K, T)
            try:
                tr = sample_trajectory(stamps, poses, int(stamps[i]), past, future, traj.dt_ns, traj.tolerance_ns)
            except ValueError as e:  # not reached: export_tokens checked the stamps' order
                raise TritoolError(f"scene {scene!r}: {e}", data) from None
            values = {"scene": scene, "frame_index": frame["frame_index"], "timestamp_ns": frame["timestamp_ns"],
                      "T_world_ego": frame["T_world_ego"].reshape(-1).tolist(), "cameras": cams,
                      "traj_xy": tr["xy"].reshape(-1).tolist(), "traj_yaw": tr["yaw"].tolist(),
                      "traj_valid": tr["valid"].tolist()}
            arrays = token_arrays(enc.planes, enc.codes, layout, opts.mode, opts.dtype)
            for p in PLANES:
                if opts.mode == "continuous":
                    values[f"tokens_{p}"] = pa.array(arrays[p][0].reshape(-1))
                else:
                    values[f"codes_{p}"] = arrays[p][0].reshape(-1).tolist()
            writer.write(TokenRow(scene, values))
        shards = writer.close()
    except BaseException:
        writer.abort()
        raise
    record = {"unit": f"tokens-{scene}", "shards": shards,
              "scenes": [{"name": scene, "frames": len(refs), "t_start_ns": int(stamps[0]),
                          "t_end_ns": int(stamps[-1])}],
              "rig": None, "skipped": [], "trajectory": asdict(traj), "fingerprint": fingerprint}
    write_part(out_dir, record)
    return record


def _finished(out_dir: Path, scene: str, traj: TrajectorySpec, fingerprint: dict | None = None,
              overwrite: bool = False) -> dict | None:
    """The part record of a scene exported earlier, if its rows were sampled like this export's; one that was
    sampled otherwise (other --traj-rate, --past-s/--future-s, --traj-tolerance-ms, or frame-counted before
    trajectories were timed) is refused: its columns would disagree with this manifest. So is one whose
    fingerprint (checkpoint, data, patch, dtype, ...: export_fingerprint) differs; with `overwrite` such a
    scene is redone instead."""
    record = read_part(out_dir, f"tokens-{scene}", verify=False)
    if not overwrite and record is not None and record.get("trajectory") != asdict(traj):
        raise TritoolError(f"scene {scene!r} was exported with other trajectory options "
                           f"({record.get('trajectory', 'frame-counted')} against {asdict(traj)}); "
                           "export into a new --out (or pass --overwrite)", out_dir)
    return read_part(out_dir, f"tokens-{scene}", fingerprint=fingerprint, overwrite=overwrite)


def _earlier_scenes(out_dir: Path, scenes: list[str], mine: set[str], fingerprint: dict) -> dict[str, dict]:
    """scene -> part record of the scenes that earlier exports into out_dir finished (another --split or
    --part) and that this manifest lists beside its own: a manifest never forgets finished work. They were
    made the same way (check_other_parts, called first, refused any other fingerprint), are scenes of the
    data, and their shards are still there at their sizes; others are left out."""
    found = {}
    for p, rec in other_parts(out_dir, {f"tokens-{s}" for s in mine}):
        unit = rec.get("unit")
        scene = unit[len("tokens-"):] if isinstance(unit, str) and unit.startswith("tokens-") else None
        if scene not in scenes or scene in mine or p != part_path(out_dir, unit):
            continue
        rec = read_part(out_dir, unit, fingerprint=fingerprint)
        if rec is not None and [s.get("name") for s in rec.get("scenes", []) if isinstance(s, dict)] == [scene]:
            found[scene] = rec
    return found


def _export_worker(model_and_cfg, args):
    return export_scene(*model_and_cfg, *args)


def _actor_model(checkpoint: str, checkpoint_sha256: str, threads: int):
    """An export actor's (model, cfg), loaded once per actor from the checkpoint file (weights_only, as
    load_run always loads), with torch's thread count pinned to the local run's: the token bytes depend on
    it. The file must still be the one the driver fingerprinted."""
    torch.set_num_threads(threads)
    if sha256_file(Path(checkpoint)) != checkpoint_sha256:
        raise TritoolError("checkpoint changed since this export started (its sha256 differs)", checkpoint)
    run = load_run(checkpoint, "cpu")
    return run.model, run.cfg


def _scene_timing(ds: ShardSet, scenes: list[str], traj: TrajectorySpec, data: Path) -> tuple[dict, dict]:
    """(scene -> frame rate, scene -> waypoint tolerance in ns), checked before any output: the trajectory
    needs the frames of a scene in time order."""
    rates, tolerances = {}, {}
    for s in scenes:
        refs = sorted(ds.refs(scenes=[s]), key=lambda r: r.frame_index)
        stamps = np.array([ds.read_columns(r, ["timestamp_ns"])["timestamp_ns"] for r in refs], dtype=np.int64)
        if (np.diff(stamps) <= 0).any():
            k = int(np.flatnonzero(np.diff(stamps) <= 0)[0])
            raise TritoolError(f"scene {s!r}: frame {refs[k + 1].frame_index} at {stamps[k + 1]} ns does not follow "
                               f"frame {refs[k].frame_index} at {stamps[k]} ns (timestamps must increase)", data)
        rates[s] = frame_rate_hz(stamps)
        tolerances[s] = default_tolerance_ns(stamps) if traj.tolerance_ns is None else traj.tolerance_ns
    return rates, tolerances


def _manifest(opts: ExportOptions, run, model, ckpt: Path, ckpt_sha256: str, source_sha256: str, data: Path,
              ds: ShardSet, layout: TokenLayout, cams: list[str], traj: TrajectorySpec, records: dict, rates: dict,
              tolerances: dict) -> dict:
    """tokens_manifest.json: this export's scenes and those earlier exports left here, in data order."""
    listed = [s for s in ds.scenes() if s in records]  # this export's scenes and the earlier ones, in data order
    shards = [s for scene in listed for s in records[scene]["shards"]]
    manifest = {
        "format": TOKENS_FORMAT,
        "format_version": TOKENS_VERSION,
        "tritool_version": __version__,
        "command": opts.command,
        "mode": opts.mode,
        "dtype": opts.dtype if opts.mode == "continuous" else "int32",
        "layout": layout.to_dict(),
        "fsq": model.fsq.describe() if (opts.mode == "discrete" and model.fsq is not None) else None,
        "cameras": cams,
        "checkpoint": str(ckpt),
        "checkpoint_sha256": ckpt_sha256,
        # What the tokenizer saw: a policy scored on tokens of its training scenes is not held out either.
        "autoencoder_train_scenes": run.train_scenes,
        "autoencoder_heldout_scenes": run.heldout_scenes,
        "source": str(data),
        "source_manifest_sha256": source_sha256,
        "source_shards_verified": opts.verify,  # False: --no-verify; the shards may differ from that manifest
        # Which scenes `scenes` holds: this export's and those earlier exports left here (_earlier_scenes).
        "split": next((name for name in ("all", "train", "val") if sorted(listed) == sorted(ds.scenes(name))),
                      "mixed"),
        "part": f"{opts.part[0]}/{opts.part[1]}",  # this command's slice; `scenes` may hold earlier parts' too
        "trajectory": {"frame": "ego frame at the row's timestamp_ns (x forward, y left, yaw counter-clockwise "
                                "positive), metres / radians",
                       "rule": "waypoint k at timestamp_ns + (k - past_steps) * dt_ns",
                       "rate_hz": opts.traj_rate_hz, "dt_ns": traj.dt_ns,
                       "past_steps": traj.past_steps, "future_steps": traj.future_steps,
                       "interpolation": INTERPOLATION, "validity": TOLERANCE_RULE,
                       "tolerance_ns": {s: tolerances[s] for s in listed},
                       "source_rate_hz": {s: rates[s] for s in listed},
                       "index": "k = step offset + past_steps; traj_xy is (steps, 2) row-major; invalid waypoints "
                                "hold 0"},
        "scenes": [records[s]["scenes"][0] for s in listed],
        "shards": shards,
        "totals": {"frames": sum(s["rows"] for s in shards), "shards": len(shards),
                   "tokens_per_frame": sum(layout.counts().values())},
    }
    return manifest


@writes_output_folder("out_dir", TOKENS_MANIFEST, TOKENS_FORMAT)  # checked, locked, stale temp files removed
def export_tokens(run_dir: Path, data: Path, out_dir: Path, opts: ExportOptions,
                  progress: Callable[[str, int, int], None] | None = None) -> dict:
    run = load_run(run_dir, "cpu")
    model, cfg, ckpt = run.model, run.cfg, run.path
    layout = TokenLayout(model.grid_spec.shape, tuple(opts.patch), opts.halfplane, cfg.model.feat_dim)
    layout.counts()  # raises a clear error now for a patch size that does not divide a plane
    if opts.mode not in ("continuous", "discrete"):
        raise TritoolError(f"--mode must be continuous or discrete, got {opts.mode!r}")
    if opts.mode == "discrete" and model.fsq is None:
        raise TritoolError("--mode discrete needs a model trained with FSQ (tritool fit --fsq-levels 8,5,5,5)", run_dir)
    if opts.dtype not in ("float16", "float32"):
        raise TritoolError(f"--dtype must be float16 or float32, got {opts.dtype!r}")
    ds = ShardSet(data, verify=opts.verify)
    for i in range(len(ds.manifest["shards"])):
        if not ds.shard_path(i).exists():
            raise TritoolError("source shard listed in the manifest is missing", ds.shard_path(i))
    cams = resolve_cameras(ds.camera_names, opts.cams)
    scenes = ds.scenes(None if opts.split == "all" else opts.split)
    if not scenes:
        raise TritoolError(f"split {opts.split!r} has no scenes", data)
    traj = trajectory_spec(opts)  # one trajectory length for the whole export (fixed-size columns)
    units = select_part([Unit(id=s, scenes=(s,)) for s in scenes], opts.part, "scenes")
    out_dir = Path(out_dir)  # created (and removed again on failure if nothing finished) by writes_output_folder
    ckpt_sha256, source_sha256 = sha256_file(ckpt), manifest_hash(Path(data))
    fingerprint = export_fingerprint(opts, cams, traj, ckpt_sha256, source_sha256)
    check_other_parts(out_dir, {f"tokens-{u.id}" for u in units}, fingerprint, opts.overwrite)
    earlier = _earlier_scenes(out_dir, ds.scenes(), {u.id for u in units}, fingerprint)
    rates, tolerances = _scene_timing(ds, [u.id for u in units] + sorted(earlier), traj, data)
    finished = lambda u: _finished(out_dir, u.id, traj, fingerprint, opts.overwrite)  # noqa: E731
    unit_opts, on_ray = opts, {}
    if opts.engine == "ray":  # --workers actors, each loading the checkpoint once; one scene at a time
        unit_opts = replace(opts, loader_workers=0 if opts.loader_workers is None else opts.loader_workers)
        on_ray = dict(load=_actor_model, load_args=(str(ckpt), ckpt_sha256, torch.get_num_threads()),
                      num_gpus=opts.gpus_per_actor)
    with unit_runner(opts.engine, opts.ray_address, **on_ray) as runner:
        records = runner(units, finished, _export_worker, lambda u: (data, u.id, out_dir, unit_opts, traj, fingerprint),
                         opts.workers, progress, shared=(model, cfg),
                         start_method="spawn")  # local: model loaded once, sent once per process
    clear_stale_tmp(out_dir)  # a killed Ray actor's temp files (its scene was redone); no one writes here now
    records.update(earlier)
    manifest = _manifest(opts, run, model, ckpt, ckpt_sha256, source_sha256, data, ds, layout, cams, traj, records,
                         rates, tolerances)
    write_json_atomic(out_dir / TOKENS_MANIFEST, manifest)
    return manifest
