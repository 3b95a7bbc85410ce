"""Typed source options: one frozen dataclass per format (`Source.Options`), built from what the user gave.

The CLI (and `open_source`) hands over loose values -- CLI text, lists, dicts -- by option name; the
dataclass coerces each to its field's type by the rules every config shares (tritool.coerce:
`tuple[str, ...] | None` takes "a,b" or a list; `bool` takes true/false/1/0/yes/no; a `dict[str, str]` takes
"k=v,k=v" or a JSON object; floats must be finite) and checks it, so a typo or a value of the wrong kind is a
one-line TritoolError naming the CLI flag, before anything is read. An option
the format does not have is refused the same way (no `**_` swallowing it).

The ingest fingerprint of a source is `options.fingerprint()`: every field except the SELECTION ones
(they choose which units to read, not what a unit's shards hold, so `--scenes a` then `--scenes a,b` into
one --out resumes a), JSON-normalised. Part records that an earlier tritool wrote keep resuming: options
added since then are left out while at their default (ADDED: a new option's default must be the old
behaviour), and options since removed are written as older runs wrote them when unset (RETIRED).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

from tritool.coerce import coerce
from tritool.errors import TritoolError


def option(default: Any = None, *, cli: str | None = None, help: str = "") -> Any:
    """A dataclass field for a source option: its default, the CLI flag that sets it (None: only
    `--source-option NAME=VALUE`) and one line of help (README and refusals)."""
    return dataclasses.field(default=default, metadata={"cli": cli, "help": help})


@dataclass(frozen=True)
class SourceOptions:
    """The options every source has; subclasses add theirs (and may extend the class variables)."""

    scenes: tuple[str, ...] | None = option(None, cli="--scenes", help="scene names to read (default all)")

    SELECTION: ClassVar[tuple[str, ...]] = ("scenes",)
    ADDED: ClassVar[tuple[str, ...]] = ()
    RETIRED: ClassVar[dict[str, Any]] = {}

    def __post_init__(self):
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, coerce(getattr(self, f.name), hints[f.name], self.label(f.name)))
        self.check()

    def check(self) -> None:
        """Checks across or within fields beyond their types (subclasses): raise TritoolError."""

    @classmethod
    def label(cls, name: str) -> str:
        """How a refusal names option `name`: its CLI flag, else `--source-option name`."""
        f = {f.name: f for f in dataclasses.fields(cls)}.get(name)
        cli = f.metadata.get("cli") if f is not None else None
        return cli or f"--source-option {name}"

    @classmethod
    def from_values(cls, values: Mapping[str, Any], fmt: str, given_as: Mapping[str, str] | None = None):
        """The options of --format `fmt` from loose values by name; a name the format lacks is refused,
        named as the user gave it (`given_as`: option name -> CLI flag; default the name)."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [k for k in values if k not in names]
        if unknown:
            shown = (given_as or {}).get(unknown[0]) or repr(unknown[0])
            flags = [cls.label(n) for n in names if not cls.label(n).startswith("--source-option")]
            others = [n for n in names if cls.label(n).startswith("--source-option")]
            raise TritoolError(f"--format {fmt} has no option {shown}; its options are {', '.join(flags)}"
                               + (f" and --source-option NAME=VALUE for {', '.join(others)}" if others else ""))
        return cls(**dict(values))

    def fingerprint(self) -> dict:
        """What ingest's part-record fingerprint compares (module docstring), JSON-normalised."""
        out = dict(self.RETIRED)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in self.SELECTION or (f.name in self.ADDED and value == f.default):
                continue
            out[f.name] = value
        return json.loads(json.dumps(out, sort_keys=True, default=str))

    def given(self) -> dict:
        """The options that differ from their defaults (for the manifest's source entry)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) != f.default}
