"""`tritool sample-data <set>`: one sub-command per set; the older `--scenario NAME` spelling still works, with
a one-line note, and writes the same bytes."""

from typer.testing import CliRunner

from tritool.cli.app import app

runner = CliRunner()


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_sub_command_and_deprecated_scenario_write_the_same(tmp_path):
    new = runner.invoke(app, ["sample-data", "physical-ai-av", "--out", str(tmp_path / "a"), "--seed", "3"])
    assert new.exit_code == 0 and "deprecated" not in new.output, new.output
    old = runner.invoke(app, ["sample-data", "--scenario", "physical-ai-av", "--out", str(tmp_path / "b"),
                              "--seed", "3"])
    assert old.exit_code == 0, old.output
    notes = [line for line in old.output.splitlines() if "deprecated" in line]
    assert notes == ["note: --scenario is deprecated; use `tritool sample-data physical-ai-av`"]
    assert _files(tmp_path / "a") == _files(tmp_path / "b")


def test_unknown_scenario_is_one_line():
    r = runner.invoke(app, ["sample-data", "--scenario", "nope"])
    assert r.exit_code == 2 and "error: --scenario must be sample, planning, physical-ai-av or dgp" in r.output
    assert "deprecated" not in r.output


def test_every_set_is_a_sub_command():
    r = runner.invoke(app, ["sample-data", "--help"])
    assert r.exit_code == 0 and all(name in r.output for name in ("street", "planning", "physical-ai-av", "dgp"))
