"""Frames the model has never seen: held-out reconstruction against the number of training scenes, per image
encoder, beside the floors (previous frame, equal budget, mean colour), on synthetic moving street scenes.

    python benchmarks/generalisation.py --work runs/gen [--sizes 12,48,192] [--heldout 4] [--seed 10000]
        [--encoders small_cnn,vgg16] [--preset cpu-small] [--steps N | --minutes M | --steps-of small_cnn=N,...]
        [--frames 32] [--threads 1] [--set KEY=VALUE ...]
    python benchmarks/generalisation.py --work runs/gen --report-only     # tables and plot from what ran

What it runs, each step skipped when its output exists (a killed study resumes; the autoencoders are the
capacity ladder's cached `ae-<hash>` runs):
1. `tritool sample-data --scenes max(sizes) + heldout --seed S` (scene i is seed S + i) and one `tritool ingest`
   of it, the last `--heldout` scenes as the val split. Every size trains on the first N scenes (the sizes
   nest) and is scored on the same held-out scenes, which no size trains on.
2. per encoder and size: `tritool bench capacity --stages b,c --scenes <first N + held out> --val-scenes
   <held out>`: (b) the autoencoder on `--frames` frames of its training scenes, (c) on `--frames` held-out
   frames, the floors on the same images, per camera, picture strips (strip_b.png, strip_c.png).
3. study.json, study.md (one row per run, the capacity ladder's columns) and study.png (held-out and training
   PSNR against training scenes, log scale, with the floors).

`--split-seeds 2,5` instead: a moving rig's frame-level hold-out (real-3cam-split's protocol on a rig that moves):
each of those street scenes split into its first `--split-train-frames` frames (trained) and the next frame (held
out, its previous frame the last trained one); one `bench capacity` per encoder; split.json, split.md.

Equal minutes: `--minutes M` trains each autoencoder under `fit --time-budget-min M` (fair only on a quiet
machine); `--steps-of name=N,...` gives each encoder the step count that M minutes reach on a quiet machine
(measure it once with `--minutes`, or from fit's steps/s), so a busy machine changes the wall time and not the
result; `--steps N` gives every encoder N steps (equal steps, not equal minutes).

Encoders (their `--set` on top of the preset): small_cnn (the preset's own), vgg16 (VGG16 to conv3_3, frozen,
ImageNet weights from `make weights`), vgg16_conv4 (to conv4_3), alexnet (to conv2); a `+lq` suffix adds learned
lifting queries, `-lq` removes them.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

ENCODERS = {
    "small_cnn": [],
    "vgg16": ["encoder.backbone=vgg16", "encoder.weights=cache"],
    "vgg16_conv4": ["encoder.backbone=vgg16", "encoder.cut=conv4_3", "encoder.weights=cache"],
    "alexnet": ["encoder.backbone=alexnet", "encoder.weights=cache"],
}
LQ = {"+lq": ["lifting.learned_queries=true"], "-lq": ["lifting.learned_queries=false"]}


def encoder_sets(name: str) -> list[str]:
    """`--set` values of an encoder name (with an optional +lq / -lq suffix)."""
    base, extra = name, []
    for suffix, sets in LQ.items():
        if name.endswith(suffix):
            base, extra = name[: -len(suffix)], sets
    if base not in ENCODERS:
        raise SystemExit(f"error: unknown encoder {name!r}; choose from {sorted(ENCODERS)} (+lq / -lq)")
    return [*ENCODERS[base], *extra]


def tritool(*args: str) -> None:
    cmd = [sys.executable, "-m", "tritool", *args]
    print("$ tritool " + " ".join(args[:12]) + (" ..." if len(args) > 12 else ""), flush=True)
    subprocess.run(cmd, check=True)


def scene_names(seed: int, n: int, first: int = 0) -> list[str]:
    return [f"synth-{seed + i:04d}" for i in range(first, first + n)]


def prepare(work: Path, sizes: list[int], heldout: int, seed: int, frames_per_scene: int,
            image_size: str | None = None) -> Path:
    total = max(sizes) + heldout
    src, shards = work / f"street-{seed}-{total}", work / f"shards-{seed}-{total}"
    if not (src / "nuscenes" / ".tritool-synthetic").exists():
        tritool("sample-data", "--out", str(src), "--scenes", str(total), "--seed", str(seed),
                "--frames", str(frames_per_scene), *(["--image-size", image_size] if image_size else []))
    if not (shards / "manifest.json").exists():
        tritool("ingest", str(src / "nuscenes"), "--out", str(shards),
                "--val-scenes", ",".join(scene_names(seed, heldout, max(sizes))))
    return shards


def prepare_split(work: Path, seeds: list[int], train_frames: int) -> tuple[Path, list[str], list[str]]:
    """A moving rig's frame-level hold-out, as real-3cam-split is for a static one: each street scene of `seeds`
    (frames rendered exactly as the sample set renders them) split into synth-<seed>-f0<k> (its first
    `train_frames` frames, trained) and synth-<seed>-f<k> (the next frame, held out). Returns (shards, trained
    scenes, held-out scenes); the previous frame of a held-out frame is the last trained one (the log-split
    rule of eval-recon)."""
    from tritool.synthetic import generate_scene, write_nuscenes

    src, shards = work / f"split-{'-'.join(map(str, seeds))}", work / f"split-shards-{'-'.join(map(str, seeds))}"
    train = [f"synth-{s:04d}-f0{train_frames - 1}" for s in seeds]
    held = [f"synth-{s:04d}-f{train_frames}" for s in seeds]
    if not (src / ".done").exists():
        frames = {}
        for s, tr, he in zip(seeds, train, held):
            fr = generate_scene(s, f"synth-{s:04d}", n_frames=train_frames + 1)
            frames[tr], frames[he] = fr[:train_frames], fr[train_frames:]
        write_nuscenes(frames, src)
        (src / ".done").write_text("")
    if not (shards / "manifest.json").exists():
        tritool("ingest", str(src), "--format", "nuscenes", "--out", str(shards), "--val-scenes", ",".join(held))
    return shards, train, held


def run_one(work: Path, shards: Path, encoder: str, size: int, a) -> Path:
    out = work / f"{encoder}-{size}"
    if (out / "capacity.json").exists():
        return out
    held = scene_names(a.seed, a.heldout, max(a.sizes))
    return run_capacity(out, shards, encoder, scene_names(a.seed, size) + held, held, a.frames, a)


def run_capacity(out: Path, shards: Path, encoder: str, scenes: list[str], held: list[str], frames: int, a) -> Path:
    if (out / "capacity.json").exists():
        return out
    args = ["bench", "capacity", "--data", str(shards), "--work", str(out), "--preset", a.preset, "--stages", "b,c",
            "--scenes", ",".join(scenes), "--val-scenes", ",".join(held),
            "--frames", str(frames), "--threads", str(a.threads)]
    steps = a.steps_of.get(encoder, a.steps)
    if steps:
        args += ["--ae-steps", str(steps)]
    elif a.minutes:
        args += ["--ae-minutes", f"{a.minutes:g}"]
    for s in [*encoder_sets(encoder), *a.set]:
        args += ["--set", s]
    tritool(*args)
    return out


def row_of(out: Path, encoder: str, size: int, resolution: str) -> dict:
    cap = json.loads((out / "capacity.json").read_text())
    by = {(r["method"], r["frames"], r["resolution"]): r for r in cap["summary"]}

    def get(method, frames):
        r = by.get((method, frames, resolution))
        return None if r is None else {"psnr": _num(r["psnr_mean"]), "ssim": _num(r["ssim_mean"]),
                                       "per_camera": {c: _num(v["psnr_mean"]) for c, v in r["per_camera"].items()}}

    b, c = get("b", "train"), get("c", "heldout")
    stage_b = cap["stages"].get("b", {})
    per_cam_gap = ({cam: b["per_camera"][cam] - c["per_camera"][cam] for cam in c["per_camera"]
                    if cam in b["per_camera"]} if b and c else {})
    return {"encoder": encoder, "train_scenes": size, "resolution": resolution, "folder": out.name,
            "steps": stage_b.get("steps"), "cpu_s_per_step": stage_b.get("cost", {}).get("cpu_s_per_step"),
            "wall_s_per_step": stage_b.get("cost", {}).get("wall_s_per_step"),
            "b": b, "c": c, "generalisation_loss_db": (b["psnr"] - c["psnr"]) if b and c else None,
            "generalisation_loss_per_camera_db": per_cam_gap,
            "previous_frame": get("previous_frame", "heldout"), "equal_budget": get("equal_budget", "heldout"),
            "mean_colour": get("mean_colour", "heldout"), "heldout_frames": len(cap.get("heldout_frames", [])),
            "fit_overrides": cap.get("overrides", []), "load": cap.get("machine", {}).get("loadavg_end")}


def _num(v):
    return float(v)  # capacity.json writes non-finite numbers as "inf" / "nan", which float() reads


def report(work: Path, rows: list[dict], a, name: str = "study", what: str | None = None) -> None:
    (work / f"{name}.json").write_text(json.dumps({"rows": rows, "args": {k: v for k, v in vars(a).items()
                                                                           if k != "work"}}, indent=1, default=str))
    what = what or f"held-out scenes: {a.heldout} (seeds {a.seed + max(a.sizes)}..)"
    lines = ["# Held-out reconstruction against training scenes", "",
             f"preset `{a.preset}`, {what}, "
             f"{rows[0]['heldout_frames'] if rows else 0} held-out frames scored; PSNR / SSIM (dB).", "",
             "| encoder | training scenes | steps | CPU-s/step | res | (b) training frames | (c) held out | b - c | "
             "previous frame | equal budget | mean colour | c - previous frame |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def ps(x):
        return "-" if x is None else f"{x['psnr']:.2f} / {x['ssim']:.3f}"

    for r in rows:
        lead = "-" if not (r["c"] and r["previous_frame"]) else f"{r['c']['psnr'] - r['previous_frame']['psnr']:+.2f}"
        gap = "-" if r["generalisation_loss_db"] is None else f"{r['generalisation_loss_db']:.2f}"
        cpu = "-" if r["cpu_s_per_step"] is None else f"{r['cpu_s_per_step']:.3f}"
        lines.append(f"| {r['encoder']} | {r['train_scenes']} | {r['steps']} | {cpu} | {r['resolution']} | "
                     f"{ps(r['b'])} | {ps(r['c'])} | {gap} | {ps(r['previous_frame'])} | {ps(r['equal_budget'])} | "
                     f"{ps(r['mean_colour'])} | {lead} |")
    lines += ["", "Generalisation loss per camera (b - c, dB, first resolution):", ""]
    first = [r for r in rows if r["resolution"] == rows[0]["resolution"]] if rows else []
    cams = sorted({c for r in first for c in r["generalisation_loss_per_camera_db"]})
    if cams:
        lines += ["| encoder | scenes | " + " | ".join(cams) + " |", "|---|---|" + "---|" * len(cams)]
        for r in first:
            g = r["generalisation_loss_per_camera_db"]
            lines.append(f"| {r['encoder']} | {r['train_scenes']} | " + " | ".join(
                f"{g[c]:.2f}" if c in g else "-" for c in cams) + " |")
    folders = sorted({r["folder"] for r in rows})
    lines += ["", "Picture strips (ground truth | reconstruction | error x4 | depth, rows = cameras): "
              + ", ".join(f"`{f}/strip_b.png` (training frames), `{f}/strip_c.png` (held out)" for f in folders)]
    (work / f"{name}.md").write_text("\n".join(lines) + "\n")
    if name == "study":
        plot(work / "study.png", first)


def plot(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for i, enc in enumerate(sorted({r["encoder"] for r in rows})):
        rs = sorted((r for r in rows if r["encoder"] == enc and r["c"]), key=lambda r: r["train_scenes"])
        xs = [r["train_scenes"] for r in rs]
        ax.plot(xs, [r["c"]["psnr"] for r in rs], "o-", color=f"C{i}", label=f"{enc}: held out (c)")
        ax.plot(xs, [r["b"]["psnr"] for r in rs if r["b"]], "s--", color=f"C{i}", alpha=0.6,
                label=f"{enc}: training frames (b)")
    floors = rows[0]
    for key, style, label in (("previous_frame", "k:", "previous frame"), ("equal_budget", "k-.", "equal budget")):
        if floors[key]:
            ax.axhline(floors[key]["psnr"], color="k", ls=style[1:], lw=1, label=label)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("training scenes (8 frames each)")
    ax.set_ylabel(f"PSNR at {floors['resolution']} (dB)")
    ax.set_title("held-out synthetic street scenes, 7 cameras")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def parse_steps_of(text: str) -> dict[str, int]:
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, _, n = item.partition("=")
        if not n.isdigit() or int(n) < 1:
            raise SystemExit(f"error: --steps-of wants name=N with N >= 1, got {item!r}")
        out[name] = int(n)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--sizes", default="12,48,192", help="training scene counts (nested: the first N scenes)")
    ap.add_argument("--heldout", type=int, default=4, help="held-out scenes (after the largest training set)")
    ap.add_argument("--run-sizes", default=None, help="train only these of --sizes now (e.g. one per machine); "
                                                      "the report lists every size that has finished")
    ap.add_argument("--seed", type=int, default=10000, help="seed of the first scene")
    ap.add_argument("--frames-per-scene", type=int, default=8)
    ap.add_argument("--image-size", default=None, help="rendered size HxW of the scenes (default: the sample's)")
    ap.add_argument("--encoders", default="small_cnn,vgg16")
    ap.add_argument("--preset", default="cpu-small")
    ap.add_argument("--steps", type=int, default=None, help="fit steps of every autoencoder")
    ap.add_argument("--steps-of", type=parse_steps_of, default={}, help="per encoder: name=N,name=N")
    ap.add_argument("--minutes", type=float, default=None, help="fit --time-budget-min of every autoencoder")
    ap.add_argument("--frames", type=int, default=32, help="frames scored in (b) and in (c)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], help="extra fit --set for every run")
    ap.add_argument("--split-seeds", default=None,
                    help="instead of the scaling curve: these street scenes, each split into its first "
                         "--split-train-frames frames (trained) and the next one (held out)")
    ap.add_argument("--split-train-frames", type=int, default=2)
    ap.add_argument("--report-only", action="store_true")
    a = ap.parse_args(argv)
    a.sizes = sorted({int(s) for s in a.sizes.split(",") if s.strip()})
    if not a.sizes or a.sizes[0] < 1 or a.heldout < 1:
        raise SystemExit("error: --sizes must be positive counts and --heldout >= 1")
    if not (a.steps or a.minutes or a.steps_of) and not a.report_only:
        raise SystemExit("error: give --steps, --steps-of or --minutes")
    encoders = [e for e in a.encoders.split(",") if e]
    for e in encoders:
        encoder_sets(e)
    a.work.mkdir(parents=True, exist_ok=True)
    if a.split_seeds:
        return split_study(a, encoders)
    shards = None if a.report_only else prepare(a.work, a.sizes, a.heldout, a.seed, a.frames_per_scene,
                                                 a.image_size)
    rows = []
    run_sizes = set(a.sizes) if not a.run_sizes else {int(x) for x in a.run_sizes.split(",") if x.strip()}
    if not run_sizes <= set(a.sizes):
        raise SystemExit(f"error: --run-sizes {sorted(run_sizes)} must be among --sizes {a.sizes}")
    for enc in encoders:
        for size in a.sizes:
            out = a.work / f"{enc}-{size}"
            if shards is not None and size in run_sizes:
                out = run_one(a.work, shards, enc, size, a)
            if (out / "capacity.json").exists():
                cap = json.loads((out / "capacity.json").read_text())
                rows += [row_of(out, enc, size, res) for res in cap["resolutions"]]
    first_res = rows[0]["resolution"] if rows else None
    rows.sort(key=lambda r: (r["resolution"] != first_res, r["encoder"], r["train_scenes"]))
    report(a.work, rows, a)
    print(f"wrote {a.work / 'study.md'}, {a.work / 'study.json'}, {a.work / 'study.png'}")
    return 0


def split_study(a, encoders: list[str]) -> int:
    seeds = [int(x) for x in a.split_seeds.split(",") if x.strip()]
    rows = []
    shards = train = held = None
    if not a.report_only:
        shards, train, held = prepare_split(a.work, seeds, a.split_train_frames)
    for enc in encoders:
        out = a.work / f"split-{enc}"
        if shards is not None:
            run_capacity(out, shards, enc, train + held, held, a.split_train_frames * len(seeds), a)
        if (out / "capacity.json").exists():
            cap = json.loads((out / "capacity.json").read_text())
            rows += [row_of(out, enc, len(cap["train_frames"]), res) for res in cap["resolutions"]]
    first_res = rows[0]["resolution"] if rows else None
    rows.sort(key=lambda r: (r["resolution"] != first_res, r["encoder"]))
    report(a.work, rows, a, name="split", what=f"moving rig, frame-level hold-out: street scenes {seeds}, the first "
                                                 f"{a.split_train_frames} frames trained, the next held out "
                                                 "(\"training scenes\" column: training frames)")
    print(f"wrote {a.work / 'split.md'}, {a.work / 'split.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
