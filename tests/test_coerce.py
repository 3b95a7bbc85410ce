"""One set of coercion rules for configs (--set, config.json) and source options (tritool.coerce)."""

import pytest

from tritool.coerce import coerce
from tritool.data.sources.mcap.options import McapOptions
from tritool.engine.config import get_fit_preset, override_fit
from tritool.errors import TritoolError
from tritool.model.presets import get_preset


@pytest.mark.parametrize("raw", ["nan", "inf", "-inf"])
def test_non_finite_floats_are_refused_by_configs_and_options_alike(raw):
    with pytest.raises(TritoolError, match="must be finite"):
        get_preset("cpu-small", [f"render.near={raw}"])
    with pytest.raises(TritoolError, match="must be finite"):
        override_fit(get_fit_preset("cpu-small"), [f"train.lr={raw}"])
    with pytest.raises(TritoolError, match="must be finite"):
        McapOptions(lookahead_s=raw)


def test_train_overrides_are_typed_too():
    with pytest.raises(TritoolError, match="train.steps must be an integer"):
        override_fit(get_fit_preset("cpu-small"), ["train.steps=1.5"])
    assert override_fit(get_fit_preset("cpu-small"), ["train.steps=7"]).train.steps == 7


def test_the_rules():
    assert coerce("yes", bool, "x") is True and coerce("off", bool | None, "x") is False
    assert coerce("yes", bool | str, "x") == "yes" and coerce(True, bool | str, "x") is True  # its own type first
    assert coerce(3.0, int, "x") == 3 and coerce(" 4 ", int, "x") == 4
    assert coerce("8,8,4", tuple[int, int, int], "x") == (8, 8, 4)
    assert coerce([], list[int] | None, "x") is None and coerce("", tuple[str, ...] | None, "x") is None
    assert coerce("a=1, b=2", dict[str, str], "x") == {"a": "1", "b": "2"}
    for value, hint in ((True, int), ("1.5", int), (1, str), ("maybe", bool), ([1, 2], tuple[int, int, int])):
        with pytest.raises(TritoolError, match="^x"):
            coerce(value, hint, "x")
