"""The `tritool` command: thin verbs that parse options, call the library and report."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Multi-camera driving logs -> Arrow shards -> triplane autoencoder -> tokens.")

# (verb, module, function or sub-command group): modules import lazily so `tritool --help` stays fast.
VERBS = [
    ("sample-data", "tritool.cli.sample_data", "sample_app"),
    ("ingest", "tritool.cli.ingest", "ingest_cmd"),
    ("merge-manifests", "tritool.cli.ingest", "merge_cmd"),
    ("inspect", "tritool.cli.inspect", "inspect_cmd"),
    ("fit", "tritool.cli.fit", "fit_cmd"),
    ("eval-recon", "tritool.cli.evaluate", "eval_cmd"),
    ("tokens-info", "tritool.cli.tokens", "tokens_info_cmd"),
    ("export-tokens", "tritool.cli.tokens", "export_cmd"),
    ("view", "tritool.cli.view", "view_cmd"),
]

for verb, module, func in VERBS:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            continue  # verb not built yet
        raise
    obj = getattr(mod, func)
    if isinstance(obj, typer.Typer):
        app.add_typer(obj, name=verb)
    else:
        app.command(verb)(obj)

try:
    from tritool.cli.bench import bench_app

    app.add_typer(bench_app, name="bench")
except ModuleNotFoundError as e:
    if e.name != "tritool.cli.bench":
        raise


def main():
    import sys

    from tritool.cli.common import refuse_non_utf8_args

    refuse_non_utf8_args(sys.argv[1:])
    app()
