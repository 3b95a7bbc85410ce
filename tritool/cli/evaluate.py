"""`tritool eval-recon RUN_DIR --data SHARDS --cams 7 [--resolution HxW,...] [--out DIR] [--report DIR]
[--mcap FILE.mcap]`."""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import List, Optional

import typer

from tritool.cli.common import console, out, progress, shown, user_errors
from tritool.cli.values import max_image_pixels_option, no_verify_option, parse_hw_list, split_list


def eval_cmd(
    run_dir: Path = typer.Argument(..., help="Run directory from tritool fit (or a checkpoint file)."),
    data: Path = typer.Option(..., "--data", help="Shards directory."),
    cams: List[str] = typer.Option(["all"], "--cams", help="Camera set: a count, all, or NAME,NAME; repeatable."),
    resolution: Optional[str] = typer.Option(None, help="HxW[,HxW...] render resolutions (default: training size)."),
    split: str = typer.Option("heldout", help="heldout (alias val): the scenes the run held out | train: scenes it "
                                               "trained on (labelled train everywhere)."),
    scenes: Optional[str] = typer.Option(None, help="Only these scenes (NAME,NAME); trained ones need --split train."),
    limit: Optional[int] = typer.Option(None, help="At most this many frames."),
    lpips: bool = typer.Option(False, "--lpips", help="Also LPIPS-alex (needs the offline AlexNet weights)."),
    masks: Optional[Path] = typer.Option(None, help="Folder of <CAMERA>.png masks; non-zero pixels are excluded."),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="Where metrics.json/per_image.csv go (default RUN_DIR/eval)."),
    report: Optional[Path] = typer.Option(None, "--report", help="Write PNG grids, plane PCA and index.html here."),
    mcap: Optional[Path] = typer.Option(None, "--mcap", help="Also write the evaluated frames for Foxglove: "
                                        "/<camera>/image, /recon, /error (PNG) with calibration and /tf; one "
                                        "rendering per frame: the largest camera set at its largest resolution."),
    device: str = typer.Option("cpu", help="cpu | cuda"),
    no_verify: bool = no_verify_option(),
    workers: Optional[int] = typer.Option(None, "--workers", help="DataLoader processes decoding frames "
                                          "(default: min(4, cores - 1))."),
    max_image_pixels: int = max_image_pixels_option(),
):
    """PSNR/SSIM(/LPIPS) per camera set, resolution and camera on held-out frames, with baselines."""
    from tritool.data.frame_shards import verifying_shards
    from tritool.engine.evaluate import EvalRequest, check_output_dir, eval_output_dir, eval_output_folder, evaluate
    from tritool.metrics.report import per_camera_table, summary_table, write_outputs, write_report
    from tritool.store.folder import check_output_file
    from tritool.view.eval_mcap import eval_mcap

    with user_errors(), verifying_shards(not no_verify):
        resolutions = parse_hw_list(resolution)
        req = EvalRequest(cam_sets=list(cams), resolutions=resolutions, split=split, scenes=split_list(scenes),
                          limit=limit, lpips=lpips, masks_dir=masks, report_dir=report, workers=workers,
                          max_image_pixels=max_image_pixels)
        target = eval_output_dir(run_dir, out_dir)
        check_output_dir(target, "--out")  # before any rendering, not after it
        if report is not None:
            check_output_dir(report, "--report")
        if mcap is not None:
            check_output_file(mcap, "--mcap")
        with contextlib.ExitStack() as folders:
            folders.enter_context(eval_output_folder(target, "--out"))  # locked; removed again if eval fails
            if report is not None and os.path.realpath(report) != os.path.realpath(target):
                folders.enter_context(eval_output_folder(report, "--report"))
            t0 = time.perf_counter()
            with progress(transient=True) as bar, eval_mcap(mcap, data) as rec:
                task = bar.add_task("eval", total=None, info="")
                result, pictures = evaluate(run_dir, data, req, device=device,
                                            on_progress=lambda d, t: bar.update(task, completed=d, total=t),
                                            on_render=rec.add if rec else None)
                if rec:
                    rec.provenance = {k: result[k] for k in ("checkpoint", "checkpoint_sha256", "split", "data",
                                                             "manifest_sha256")}
            mpath, cpath = write_outputs(result, target)
            if report is not None:
                index = write_report(result, pictures, report)
        out.print(summary_table(result["summary"], result["split"]))
        cams_table = per_camera_table(result["summary"])
        cams_table.title = f"{cams_table.title} on split '{result['split']}'"  # both tables name the split
        out.print(cams_table)
        secs = [f for f in result["frame_seconds"]]
        if secs:
            worst = max(secs, key=lambda f: f["cams"])
            console.print(f"render time per frame: {worst['seconds']:.2f} s for {worst['cams']} cameras at {worst['resolution']}")
        console.print(shown(f"split '{result['split']}': scenes {', '.join(result['scenes'])} (the run trained on "
                            f"{', '.join(result['train_scenes'])}); wrote {mpath} and {cpath} "
                            f"({time.perf_counter() - t0:.1f} s)"), soft_wrap=True)
        if report is not None:
            console.print(shown("report: ", index), soft_wrap=True)
        if mcap is not None:
            console.print(shown(f"mcap: {rec.frames} frames, cameras {', '.join(rec.cameras)} "
                                f"({'; '.join(f'set {s} at {r}' for s, r in sorted(rec.chosen))}): ", mcap),
                          soft_wrap=True)
