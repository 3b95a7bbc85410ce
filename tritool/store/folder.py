"""The output-folder rule of every command that writes one (ingest, export-tokens, eval-recon, view's files):
checked, created, locked, cleaned.

A folder is written only if it is new, empty, or this kind of tritool output (check_output_folder); it is
locked against a second tritool process for the command (atomic.lock_folder) and cleared of tritool's own
temp files only (atomic.remove_stale_tmp), never of anything else. Before any work a command can ask
whether a folder (check_output_dir) or a file (check_output_file) could be written at all (check_can_create).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Callable, Iterator

from tritool.errors import TritoolError
from tritool.store.parts import PARTS, _load_part


def check_output_folder(out_dir: Path, manifest_name: str, format_name: str,
                        markers: dict[str, Callable[[Path], bool]] | None = None, option: str = "--out") -> None:
    """Refuse to write into a folder that holds files tritool did not write, unless it is a tritool output
    folder of this kind (its manifest says `format_name`, or parts/ holds part records of a run that did
    not finish): pointed at ~ or a folder of someone's files, ingest would otherwise mix its shards in
    (and its cleanup would delete there). A missing or empty folder is fine; a file is refused.

    markers (outputs without a manifest, e.g. eval-recon's): file name -> whether that file is one tritool
    wrote; the folder is this kind's when it holds at least one marker and every marker it holds is tritool's
    (a user's metrics.json or index.html is never replaced). `option` names the flag in refusals."""
    from tritool.atomic import LOCK_NAME, is_tmp_name

    out_dir = Path(out_dir)
    if not out_dir.exists():
        if out_dir.is_symlink():
            raise TritoolError("is a dangling symlink", out_dir)
        return
    if not out_dir.is_dir():
        raise TritoolError("exists and is not a folder", out_dir)
    try:
        names = sorted(n for n in os.listdir(out_dir) if n != LOCK_NAME and not is_tmp_name(n))
    except OSError as e:
        raise TritoolError(f"cannot list the folder ({e.strerror or e})", out_dir) from None
    if not names:
        return
    if markers is not None:
        found = [n for n in markers if n in names]
        for n in found:
            if not markers[n](out_dir / n):
                raise TritoolError(f"was not written by {format_name}; not replacing it (choose a new or empty "
                                   f"{option})", out_dir / n)
        if found:
            return
    elif manifest_name in names:
        mpath = out_dir / manifest_name
        try:
            m = json.loads(mpath.read_bytes())
            fmt, merged = m.get("format"), "merged_from" in m.get("source", {})
        except (OSError, ValueError, RecursionError, AttributeError, TypeError):
            fmt, merged = None, False
        if fmt != format_name:
            raise TritoolError(f"{manifest_name} here is not a {format_name} manifest; not writing into this "
                               f"folder (choose a new or empty {option})", mpath)
        if merged:
            raise TritoolError("is the manifest of merge-manifests (its shards live in the part folders); "
                               f"write into a part folder or a new {option}", mpath)
        return
    parts = out_dir / PARTS
    if markers is None and PARTS in names and parts.is_dir() and any(_load_part(p) is not None
                                                                     for p in parts.glob("*.json")):
        return
    shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    raise TritoolError(f"holds files tritool did not write ({shown}) and is not a {format_name} folder; "
                       f"choose a new or empty {option}", out_dir)


def check_can_create(path: Path, option: str) -> None:
    """Fail when nothing can be created at `path` (which does not exist yet): a file above it, or a nearest
    existing folder that is not writable."""
    p = Path(path)
    parent = p.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise TritoolError(f"{option}: {parent} is a file, so no folder can be made below it", p)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise TritoolError(f"{option}: cannot create anything in {parent} (not writable)", p)


def check_output_dir(path: Path, manifest_name: str, format_name: str,
                     markers: dict[str, Callable[[Path], bool]] | None = None, option: str = "--out") -> None:
    """Fail before any work when `path` cannot become this kind's output folder: an existing file, a file
    above it, a folder that is not writable, or one check_output_folder refuses."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise TritoolError(f"{option} is an existing file, not a folder", p)
        if not os.access(p, os.W_OK | os.X_OK):
            raise TritoolError(f"{option}: folder is not writable", p)
        check_output_folder(p, manifest_name, format_name, markers=markers, option=option)
        return
    check_can_create(p, option)


def check_output_file(path: Path, option: str) -> None:
    """Fail before any work when `path` cannot become an output file: an existing folder there, a file that is
    not writable, or a parent that cannot be created or written (an existing file is replaced atomically)."""
    p = Path(path)
    if p.is_dir():
        raise TritoolError(f"{option} is an existing folder, not a file", p)
    if p.exists():
        if not os.access(p, os.W_OK) or not os.access(p.absolute().parent, os.W_OK | os.X_OK):
            raise TritoolError(f"{option}: file is not writable", p)
        return
    check_can_create(p, option)


def clear_stale_tmp(out_dir: Path) -> None:
    """Remove the temp files tritool left in an output folder and its parts/ (a killed run's, or a Ray task's
    killed try): only while no one writes there (the folder locked, and every unit done or none started)."""
    from tritool.atomic import remove_stale_tmp

    remove_stale_tmp(out_dir)
    remove_stale_tmp(Path(out_dir) / PARTS)


@contextlib.contextmanager
def output_folder(out_dir: Path, manifest_name: str, format_name: str,
                  markers: dict[str, Callable[[Path], bool]] | None = None, option: str = "--out") -> Iterator[Path]:
    """The output folder of a resumable command (ingest, export-tokens), held for the block: checked
    (check_output_folder), created, locked against a second tritool process (atomic.lock_folder), cleared
    of the temp files a killed run left. If the block fails, an empty parts/ goes, and so does the folder
    if this call created it and nothing but the lock file is left in it."""
    from tritool.atomic import LOCK_NAME, lock_folder

    out_dir = Path(out_dir)
    check_output_folder(out_dir, manifest_name, format_name, markers, option)
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TritoolError(f"cannot create the output folder ({e.strerror or e})", out_dir) from None
    with lock_folder(out_dir):
        try:
            check_output_folder(out_dir, manifest_name, format_name, markers, option)  # again: no one else writes now
            clear_stale_tmp(out_dir)
            yield out_dir
        except BaseException:
            parts = out_dir / PARTS
            if parts.is_dir() and not any(parts.iterdir()):
                parts.rmdir()
            if created and [p.name for p in out_dir.iterdir()] == [LOCK_NAME]:
                (out_dir / LOCK_NAME).unlink()  # still locked by this process: no one else is using it
                out_dir.rmdir()
            raise


def writes_output_folder(arg: str, manifest_name: str, format_name: str):
    """Decorator: the function's argument `arg` is an output folder held as by output_folder for the call."""
    import functools
    import inspect

    def decorate(fn):
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            with output_folder(sig.bind(*args, **kwargs).arguments[arg], manifest_name, format_name):
                return fn(*args, **kwargs)
        return wrapper
    return decorate
