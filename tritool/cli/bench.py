"""`tritool bench prefill` (the paper's Fig. 4 inference-time study), `tritool bench policy` (its Table 2
planning question) and `tritool bench capacity` (where reconstruction loses: the capacity ladder) on this machine."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from tritool.cli.common import console, out, shown, user_errors
from tritool.cli.values import parse_hw_list, parse_int_list, parse_ints, split_list

bench_app = typer.Typer(help="Benchmarks (numbers from this machine; ratios against a baseline in the same process).",
                        no_args_is_help=True)


@bench_app.command("prefill")
def prefill_cmd(
    cams: str = typer.Option("4,7", help="Camera counts."),
    frames: str = typer.Option("1,2,4,6", help="Context frames."),
    size: str = typer.Option("tiny", help="Decoder width: tiny | small (CPU) | 1b | 3b | 7b (GPU)."),
    preset: str = typer.Option("cpu-small", help="Tokenizer model preset."),
    repeats: int = typer.Option(5),
    device: str = typer.Option("cpu"),
    out_file: Optional[Path] = typer.Option(None, "--out", help="JSON result (a PNG chart goes beside it)."),
):
    """Tokenizer + prefill time: triplane tokens (8,8,8)/(4,6,6) vs 160 patch tokens per image."""
    from tritool.atomic import write_json_atomic
    from tritool.bench.prefill import SIZES, PrefillConfig, bar_chart, run_prefill
    from tritool.errors import TritoolError

    with user_errors():
        if size not in SIZES:
            raise TritoolError(f"--size must be one of {', '.join(SIZES)}")
        cfg = PrefillConfig(cams=list(parse_int_list(cams, "--cams")), frames=list(parse_int_list(frames, "--frames")),
                            size=size, preset=preset, repeats=repeats, device=device)
        res = run_prefill(cfg)
        t = Table(title=f"prefill, decoder {size} ({res['machine'].get('gpu', 'CPU')})")
        for col in ("cams", "frames", "patch", "tokens tri/base", "prefill ms tri/base", "total ms tri/base", "total ratio"):
            t.add_column(col)
        for r in res["results"]:
            t.add_row(str(r["cams"]), str(r["frames"]), "-".join(map(str, r["patch"])) + (" half" if r["halfplane"] else ""),
                      f"{r['tokens']['triplane']}/{r['tokens']['baseline']}",
                      f"{r['prefill_s']['triplane'] * 1e3:.1f}/{r['prefill_s']['baseline'] * 1e3:.1f}",
                      f"{r['total_s']['triplane'] * 1e3:.1f}/{r['total_s']['baseline'] * 1e3:.1f}", f"{r['total_ratio']:.2f}")
        out.print(t)
        if out_file:
            write_json_atomic(out_file, res)
            png = out_file.with_suffix(".png")
            bar_chart(res, png)
            console.print(shown(f"wrote {out_file} and {png}"), soft_wrap=True)


@bench_app.command("policy")
def policy_cmd(
    work: Path = typer.Option(Path("runs/bench-policy"), help="Work folder: planning scenes, shards, autoencoder, "
                                                              "anchor cache (reused only when their inputs match)."),
    out_file: Optional[Path] = typer.Option(None, "--out", help="JSON result (default WORK/policy.json; .md tables "
                                                                 "and .png figure beside it)."),
    quick: bool = typer.Option(False, "--quick", help="CI smoke size (a minute; numbers mean nothing)."),
    scenes: Optional[int] = typer.Option(None, help="Planning scenes (default 1500; the five scenarios in turn)."),
    heldout: Optional[int] = typer.Option(None, help="Held-out scenes, the last of the set (default 150)."),
    val: Optional[int] = typer.Option(None, help="Validation scenes before them (default 50)."),
    anchor_stride: Optional[int] = typer.Option(None, help="Every n-th anchor frame of 10..20 (default 10: 2 per scene)."),
    seeds: Optional[str] = typer.Option(None, help="Policy seeds (default 0)."),
    steps: Optional[int] = typer.Option(None, help="Policy training steps (default 1000)."),
    batch: Optional[int] = typer.Option(None, help="Policy batch (default 16)."),
    ae_steps: Optional[int] = typer.Option(None, help="Autoencoder fit steps (default 600)."),
    variants: Optional[str] = typer.Option(None, help="Comma-separated variants (default: the registry's default set; "
                                                      "see tritool/policy/variants.py)."),
    grid: Optional[str] = typer.Option(None, help="Triplane grid Sx,Sy,Sz (default 48,48,24; 96,96,48 = the paper's)."),
    dim: Optional[int] = typer.Option(None, help="Policy width (default 64)."),
    layers: Optional[int] = typer.Option(None, help="Policy decoder layers (default 2)."),
    mixer_layers: Optional[int] = typer.Option(None, help="Token-mixer layers every sensor variant gets (default 1)."),
    threads: Optional[int] = typer.Option(None, help="torch threads (1 is fastest on a busy 2-core machine)."),
    workers: Optional[int] = typer.Option(None, help="Processes rendering the planning scenes."),
):
    """Train the same small autoregressive policy on past-only / patch / triplane / Flex tokens; score held-out scenes
    against learning-free references, with scene-bootstrap intervals."""
    from rich.markup import escape

    from tritool.bench.policy import PolicyBenchConfig, run_policy_bench, table_header, table_rows, write_outputs
    from tritool.errors import TritoolError

    with user_errors():
        cfg = PolicyBenchConfig.quick(work) if quick else PolicyBenchConfig(work=work)
        for name, value in (("scenes", scenes), ("heldout", heldout), ("val", val), ("anchor_stride", anchor_stride),
                            ("ae_steps", ae_steps), ("threads", threads), ("workers", workers)):
            if value is not None:
                if name not in ("threads", "workers", "val") and value < 1:
                    raise TritoolError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
                setattr(cfg, name, value)
        for name, value in (("steps", steps), ("batch", batch), ("dim", dim), ("layers", layers),
                            ("mixer_layers", mixer_layers)):
            if value is not None:
                if value < (0 if name == "mixer_layers" else 1):
                    raise TritoolError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
                setattr(cfg.policy, name, value)
        if seeds:
            cfg.seeds = parse_int_list(seeds, "--seeds")
        if grid:
            cfg.grid = parse_ints(grid, 3, "--grid", "Sx,Sy,Sz")
        if variants:
            cfg.variants = tuple(split_list(variants))
        res = run_policy_bench(cfg, log=lambda m: console.print(m, highlight=False, markup=False))
        for group in ("vision", "all"):
            t = Table(title=f"held-out scenes ({group}): mean [95% scene-bootstrap interval], seeds {list(cfg.seeds)}")
            for col in table_header(res, compact=True):
                t.add_column(col)
            for row in table_rows(res, group, compact=True):
                t.add_row(*[escape(c) for c in row])
            out.print(t)
        paths = write_outputs(res, out_file or work / "policy.json")  # the full tables are in the .md
        console.print(shown(f"trained on {len(res['scenes']['train'])} scenes, scored {len(res['scenes']['test'])} "
                      f"held-out scenes; wall {res['wall_s']:.0f} s, CPU {res['cpu_s']:.0f} s; wrote "
                      f"{paths['json']}, {paths['table']}, {paths['figure']}"), soft_wrap=True)


@bench_app.command("capacity")
def capacity_cmd(
    data: Path = typer.Option(..., "--data", help="Shards directory (from tritool ingest)."),
    work: Path = typer.Option(Path("runs/bench-capacity"), help="Work folder: capacity.json / .md, picture strips, "
                                                                  "curves, and the autoencoder run (reused)."),
    preset: str = typer.Option("cpu-small", help="Model + training preset of every stage."),
    set_: List[str] = typer.Option([], "--set", help="Override any field, as fit --set (grid, D_f, renderer, train.*)."),
    scenes: Optional[str] = typer.Option(None, help="Only these scenes (NAME,NAME), trained and held out."),
    val_scenes: Optional[str] = typer.Option(None, help="Hold these out besides the manifest's val split."),
    frames: int = typer.Option(4, help="At most this many training frames (a, b) and held-out frames (c)."),
    stages: str = typer.Option("a,b,c", help="a: ceiling (auto-decoding), b: autoencoder on its training frames, "
                                             "c: on held-out frames."),
    ad_steps: int = typer.Option(2000, help="(a) auto-decoding steps (at most, with --ad-minutes)."),
    ad_lr: float = typer.Option(1e-1, help="(a) the planes' peak learning rate."),
    ad_minutes: Optional[float] = typer.Option(None, help="(a) budget of training steps in minutes."),
    ad_eval_every: int = typer.Option(100, help="(a) convergence curve: full images every N steps."),
    ae_steps: Optional[int] = typer.Option(None, help="(b) fit steps (default: the preset's)."),
    ae_minutes: Optional[float] = typer.Option(None, help="(b) fit --time-budget-min."),
    run: Optional[Path] = typer.Option(None, help="(b, c) score this fit run instead of training one."),
    resolution: Optional[str] = typer.Option(None, help="HxW[,HxW] (default: the training size and 160x256)."),
    patch: str = typer.Option("8,8,4", help="Patch size at which tokens per frame are reported."),
    cams: str = typer.Option("all", help="Camera set: a count, all, or NAME,NAME."),
    threads: Optional[int] = typer.Option(None, help="torch threads (default: torch's)."),
):
    """The capacity ladder: ceiling (a), autoencoder on training (b) and held-out frames (c), floors, equal budget."""
    import json

    from tritool.atomic import lock_folder
    from tritool.bench.capacity import CapacityConfig, markdown, run_capacity, write_outputs
    from tritool.engine.autodecode import AutodecodeConfig
    from tritool.errors import TritoolError

    with user_errors():
        if threads is not None:
            if threads < 1:
                raise TritoolError(f"--threads must be >= 1, got {threads}")
            import torch

            torch.set_num_threads(threads)
        for name, v in (("frames", frames), ("ad-steps", ad_steps), ("ad-eval-every", ad_eval_every)):
            if v < 1:
                raise TritoolError(f"--{name} must be >= 1, got {v}")
        for name, v in (("ad-minutes", ad_minutes), ("ae-minutes", ae_minutes), ("ad-lr", ad_lr)):
            if v is not None and not v > 0:
                raise TritoolError(f"--{name} must be positive, got {v}")
        patch_t = parse_ints(patch, 3, "--patch", "p_x,p_y,p_z")
        cfg = CapacityConfig(
            data=data, work=work, preset=preset, overrides=list(set_), scenes=split_list(scenes),
            val_scenes=split_list(val_scenes), frames=frames, stages=tuple(split_list(stages) or ()),
            autodecode=AutodecodeConfig(steps=ad_steps, lr_planes=ad_lr, eval_every=ad_eval_every,
                                        time_budget_s=ad_minutes * 60 if ad_minutes else None),
            ae_steps=ae_steps, ae_minutes=ae_minutes, run=run,
            resolutions=parse_hw_list(resolution, "--resolution"), patch=patch_t, cams=cams)
        work.mkdir(parents=True, exist_ok=True)
        with lock_folder(work, "capacity work folder"):
            result, pictures = run_capacity(cfg, log=lambda m: console.print(shown(m), soft_wrap=True))
            paths = write_outputs(result, pictures, work)
        out.print(markdown(result), markup=False, highlight=False)
        console.print(shown(f"wall {result['wall_s']:.0f} s; wrote {json.dumps(paths)}"), soft_wrap=True)
