"""`tritool view SHARDS --out FILE.rrd [--run RUN] [--tokens TOKENS] [--scenes ...] [--frames ...]
[--spawn | --serve]`."""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Optional

import typer

from tritool.cli.common import console, progress, shown, user_errors
from tritool.cli.values import max_image_pixels_option, no_verify_option, parse_hw, split_list


def view_cmd(
    data: Path = typer.Argument(..., help="Shards directory."),
    out: Path = typer.Option(..., "--out", help="The Rerun recording to write (.rrd)."),
    run: Optional[Path] = typer.Option(None, "--run", help="A run from tritool fit (or a checkpoint): adds "
                                       "reconstructions, errors, rendered depth, PSNR/SSIM and the planes in 3D."),
    tokens: Optional[Path] = typer.Option(None, "--tokens", help="A token export of these shards: adds its ego "
                                          "trajectories (valid waypoints)."),
    scenes: Optional[str] = typer.Option(None, help="Scenes NAME,NAME (default: the run's first held-out scene, "
                                         "else the first scene)."),
    frames: Optional[str] = typer.Option(None, help="Frame indices START:STOP or I,J,K (default: all)."),
    cams: str = typer.Option("all", "--cams", help="Cameras: a count, all, or NAME,NAME."),
    resolution: Optional[str] = typer.Option(None, help="Render size HxW with --run (default: its training size)."),
    spawn: bool = typer.Option(False, "--spawn", help="Then open the native Rerun viewer on it (needs a display)."),
    serve: bool = typer.Option(False, "--serve", help="Then serve the web viewer on 127.0.0.1 and print its "
                               "address (until Ctrl-C)."),
    web_port: Optional[int] = typer.Option(None, "--web-port",
                                           help="--serve: the web viewer's port (default: a free one)."),
    device: str = typer.Option("cpu", help="cpu | cuda (with --run)"),
    no_verify: bool = no_verify_option(),
    max_image_pixels: int = max_image_pixels_option(),
):
    """Write a Rerun recording of the rig, images and depth on the frames' timeline (with --run: reconstructions
    and the triplane in 3D; with --tokens: trajectories), and optionally open it."""
    from tritool.data.frame_shards import verifying_shards
    from tritool.errors import TritoolError
    from tritool.store.folder import check_output_file
    from tritool.view.recording import ViewRequest, write_recording

    with user_errors(), verifying_shards(not no_verify):
        if spawn and serve:
            raise TritoolError("--spawn and --serve: choose one")
        if out.suffix != ".rrd":
            raise TritoolError("--out must name a .rrd file (Rerun opens recordings by their suffix)", out)
        check_output_file(out, "--out")
        if resolution is not None and run is None:
            raise TritoolError("--resolution sets the render size: it needs --run")
        req = ViewRequest(scenes=split_list(scenes), frames=frames, cams=cams, run=run, tokens=tokens,
                          resolution=parse_hw(resolution) if resolution else None, device=device,
                          max_image_pixels=max_image_pixels)
        if spawn:
            from tritool.view.viewer import has_display

            if not has_display():  # before the work, not after it
                raise TritoolError("--spawn needs a display (DISPLAY / WAYLAND_DISPLAY is not set); --serve "
                                   "serves the web viewer instead")
        t0 = time.perf_counter()
        with progress(transient=True) as bar:
            task = bar.add_task("view", total=None, info="")
            s = write_recording(data, out, req, on_progress=lambda d, t: bar.update(task, completed=d, total=t))
        render = ""
        if s.render_hw:
            render = f", rendered at {s.render_hw[0]}x{s.render_hw[1]} ({s.seconds['encode_render']:.1f} s)"
        trajs = f", {s.trajectories} trajectories" if tokens is not None else ""
        console.print(shown(f"wrote {s.bytes / 1e6:.1f} MB: scenes {', '.join(s.scenes)}, {s.frames} frames, "
                            f"{len(s.cameras)} cameras{render}{trajs} ({time.perf_counter() - t0:.1f} s): ", out),
                      soft_wrap=True)
        if spawn:
            from tritool.view.viewer import spawn as spawn_viewer

            spawn_viewer(out)
            console.print(shown("opened the native viewer on ", out), soft_wrap=True)
        if serve:
            from tritool.view.viewer import serve as serve_file

            # SIGTERM (kill, a job scheduler) ends the server too, like Ctrl-C: it runs in its own session. The
            # handler is in place before the server starts, so no signal finds it unhandled.
            previous = signal.signal(signal.SIGTERM, _terminated)
            try:
                served = serve_file(out, web_port=web_port)  # stops what it started if interrupted
                try:
                    console.print(shown(f"serving on loopback only, open {served.url} (Ctrl-C stops)"), soft_wrap=True)
                    print(served.url, flush=True)
                    served.proc.wait()
                finally:
                    served.stop()
            finally:
                signal.signal(signal.SIGTERM, previous)


def _terminated(signum, frame):
    raise SystemExit(128 + signum)
