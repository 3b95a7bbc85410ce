"""`tritool inspect SHARDS [--validate]`."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from tritool.cli.common import out, progress, shown, user_errors


def inspect_cmd(
    shards: Path = typer.Argument(..., help="Shards directory (has manifest.json)."),
    validate: bool = typer.Option(False, "--validate", help="Decode and check every row; exit 1 on failures."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
):
    """Summarise a shards directory: scenes, frames, cameras, time span; optionally validate every row."""
    from tritool.data import inspect as lib
    from tritool.data.frame_shards import ShardSet

    with user_errors():
        ds = ShardSet(shards)
        s = lib.summary(ds)
        if as_json:
            out.print_json(json.dumps(s), ensure_ascii=True)  # names \u-escaped: no raw control/non-UTF-8 text
        else:
            out.print(shown((str(shards), "bold"), f": {s['frames']} frames, {s['shards']} shards, "
                            f"{s['bytes'] / 1e6:.1f} MB, {len(s['scenes'])} scenes, {s['time_span_s']:.1f} s of data, "
                            f"source {s['source'].get('format')}"))
            t = Table(title="scenes")
            for col in ("scene", "split", "frames", "duration s"):
                t.add_column(col)
            for sc in s["scenes"]:
                t.add_row(shown(sc["name"]), shown(sc["split"]), shown(sc["frames"]),
                          shown(f"{(sc['t_end_ns'] - sc['t_start_ns']) / 1e9:.1f}"))
            out.print(t)
            t = Table(title="cameras (rig order)")
            for col in ("camera", "size WxH", "HFOV°", "VFOV°", "yaw°", "position x,y,z m", "facing"):
                t.add_column(col)
            for c in s["cameras"]:
                t.add_row(*map(shown, (c["name"], f"{c['width']}x{c['height']}", f"{c['hfov_deg']:.1f}",
                                       f"{c['vfov_deg']:.1f}", f"{c['yaw_deg']:.1f}",
                                       ",".join(f"{v:.2f}" for v in c["position_m"]), c["facing"])))
            out.print(t)
            if s["skipped"]:
                out.print(shown((f"{s['skipped']} records were skipped at ingest (see manifest.json 'skipped')", "yellow")))
        if validate:
            with progress(transient=True) as bar:
                task = bar.add_task("validate", total=s["frames"], info="")
                failures = lib.validate(ds, lambda n, total: bar.update(task, completed=n))
            if failures:
                for f in failures:
                    out.print(shown(("FAIL", "red"), f" {f['row']}: {'; '.join(f['problems'])}"), soft_wrap=True)
                out.print(f"[red]{len(failures)} row(s) failed validation[/]")
                raise typer.Exit(1)
            out.print(f"[green]valid[/]: {s['frames']} rows checked (images decoded, poses rigid, K positive, "
                      "timestamps increasing)")
