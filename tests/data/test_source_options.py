"""One typed, frozen options dataclass per source (issue 24 item 5): values coerced and checked, unknown
options refused in one line naming the flag, and the ingest fingerprint built from it -- still without the
selection options, and equal to what tritool wrote before typed options, so earlier part records resume."""

from __future__ import annotations

import dataclasses

import pytest
from typer.testing import CliRunner

from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources import FORMATS, open_source
from tritool.data.sources.mcap import McapOptions, McapSource
from tritool.data.sources.nuscenes import NuScenesOptions
from tritool.data.sources.waymo import WaymoV1Options, WaymoV2Options
from tritool.errors import TritoolError

# The options part of the ingest fingerprint as main wrote it before typed options (Source.output_options at
# 889a132, CLI defaults: `tritool ingest X --format F`), printed by that code. Part records carrying these
# must keep resuming (checked by hand, too: records main wrote for sample_data nuscenes/mcap/waymo_v2
# resumed, README "Formats").
MAIN_FINGERPRINTS = {
    NuScenesOptions: {"anchor_camera": "CAM_FRONT", "cameras": None, "sweep_tolerance_ms": 50.0, "sweeps": False,
                      "version": None},
    McapOptions: {"calibration_topics": None, "camera_axes": "opencv", "camera_map": None, "cameras": None,
                  "lookahead_s": 1.0, "max_chunk_mb": 256, "max_pending_mb": 256.0, "scene": None,
                  "static_tf_topics": None, "sync_tolerance_ms": 50.0, "tf_tolerance_ms": 50.0, "tf_wait_s": 2.0,
                  "tolerance_ms": None, "vehicle_frame": None, "world_frame": None},
    WaymoV1Options: {"cameras": None, "verify_crc": True},
    WaymoV2Options: {"batch_rows": 16, "cameras": None},
}


@pytest.mark.parametrize("cls", list(MAIN_FINGERPRINTS), ids=lambda c: c.__name__)
def test_default_fingerprint_is_what_earlier_tritool_recorded(cls):
    assert cls().fingerprint() == MAIN_FINGERPRINTS[cls]


def test_fingerprint_with_given_options_matches_earlier_tritool():
    # main, `--cameras CAM_FRONT --sweeps --version v1.0-synthetic --scenes x`
    o = NuScenesOptions(cameras=["CAM_FRONT"], sweeps=True, version="v1.0-synthetic", scenes=["x"])
    assert o.fingerprint() == {"anchor_camera": "CAM_FRONT", "cameras": ["CAM_FRONT"], "sweep_tolerance_ms": 50.0,
                               "sweeps": True, "version": "v1.0-synthetic"}
    # main, `--camera-map a=b --cameras X --max-chunk-mb 64 --vehicle-frame base_link` (CLI parsed the map)
    o = McapOptions(camera_map="a=b", cameras="X", max_chunk_mb="64", vehicle_frame="base_link")
    assert o.fingerprint() == {**MAIN_FINGERPRINTS[McapOptions], "camera_map": {"a": "b"}, "cameras": ["X"],
                               "max_chunk_mb": 64.0, "vehicle_frame": "base_link"}


def test_selection_options_stay_out_of_the_fingerprint():
    assert NuScenesOptions(scenes="a").fingerprint() == NuScenesOptions(scenes=["a", "b"]).fingerprint()
    assert NuScenesOptions(cameras="A").fingerprint() != NuScenesOptions(cameras="A,B").fingerprint()


def test_every_registered_format_has_its_own_frozen_options(tmp_path):
    import importlib

    seen = set()
    for name, (module, cls_name) in FORMATS.items():
        cls = getattr(importlib.import_module(module), cls_name)
        assert dataclasses.is_dataclass(cls.Options) and cls.Options.__dataclass_params__.frozen, name
        assert cls.Options not in seen, name
        seen.add(cls.Options)
        with pytest.raises(dataclasses.FrozenInstanceError):
            cls.Options().scenes = ("x",)


def test_values_are_coerced_to_their_types():
    o = McapOptions(cameras="A, B,", sync_tolerance_ms="12.5", camera_map='{"/t": "T"}', static_tf_topics=["/s"],
                    vehicle_frame="")
    assert o.cameras == ("A", "B") and o.sync_tolerance_ms == 12.5 and o.camera_map == {"/t": "T"}
    assert o.static_tf_topics == ("/s",) and o.vehicle_frame is None
    assert McapOptions(cameras="").cameras is None and McapOptions(cameras=[]).cameras is None
    assert WaymoV1Options(verify_crc="no").verify_crc is False and WaymoV1Options(verify_crc="1").verify_crc is True
    assert WaymoV2Options(batch_rows="4").batch_rows == 4


@pytest.mark.parametrize("build, match", [
    (lambda: McapOptions(sync_tolerance_ms="abc"), r"^--tolerance-ms must be a number, got 'abc'$"),
    (lambda: McapOptions(lookahead_s=float("nan")), r"^--source-option lookahead_s must be finite"),
    (lambda: McapOptions(lookahead_s=True), r"must be a number, got True"),
    (lambda: McapOptions(max_chunk_mb=-1), r"^--max-chunk-mb must be >= 0"),
    (lambda: McapOptions(camera_axes="enu"), r"camera_axes must be 'opencv' or 'flu'"),
    (lambda: McapOptions(camera_map="a=b,c"), r"^--camera-map: expected key=value pairs"),
    (lambda: McapOptions(camera_map="[1]"), r"must be key=value pairs|not a JSON object|expected key=value"),
    (lambda: WaymoV1Options(verify_crc="maybe"), r"verify_crc must be true or false, got 'maybe'"),
    (lambda: WaymoV2Options(batch_rows="1.5"), r"batch_rows must be an integer"),
    (lambda: WaymoV2Options(batch_rows=0), r"batch_rows must be 1 or more"),
    (lambda: WaymoV2Options(cameras="FRONT,NOPE"), r"unknown Waymo camera\(s\) \['NOPE'\]"),
    (lambda: NuScenesOptions(cameras=[1]), r"^--cameras must be names separated by commas"),
])
def test_bad_values_are_one_line_errors(build, match):
    with pytest.raises(TritoolError, match=match) as e:
        build()
    assert "\n" not in str(e.value)


def test_unknown_option_is_refused_naming_it(repo_root):
    with pytest.raises(TritoolError, match=r"^--format nuscenes has no option 'lookahead_s'; its options are "
                                           r"--scenes, --version, --sweeps, --cameras"):
        open_source(repo_root / "sample_data" / "nuscenes", "nuscenes", {"lookahead_s": 1})
    with pytest.raises(TypeError, match="McapSource takes McapOptions, not NuScenesOptions"):
        McapSource(repo_root / "sample_data" / "mcap", NuScenesOptions())


@pytest.mark.parametrize("args, match", [
    (["--format", "mcap", "--sweeps"], "error: --format mcap has no option --sweeps; its options are --scenes"),
    (["--format", "nuscenes", "--tolerance-ms", "3"], "error: --format nuscenes has no option --tolerance-ms"),
    (["--format", "mcap", "-O", "lookahed_s=1"], "error: --format mcap has no option --source-option lookahed_s"),
    (["--format", "mcap", "-O", "lookahead_s"], "error: --source-option must look like NAME=VALUE"),
    (["--format", "mcap", "-O", "lookahead_s=soon"], "error: --source-option lookahead_s must be a number"),
])
def test_cli_refuses_a_flag_the_format_lacks_before_any_output(tmp_path, repo_root, args, match):
    fmt = args[1]
    src = repo_root / "sample_data" / ("nuscenes" if fmt == "nuscenes" else "mcap")
    r = CliRunner().invoke(app, ["ingest", str(src), "--out", str(tmp_path / "out"), *args])
    assert r.exit_code == 2 and r.output.strip().startswith(match), r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_source_option_reaches_the_options_and_the_fingerprint(tmp_path, repo_root):
    src = repo_root / "sample_data" / "nuscenes"
    ingest(open_source(src, "nuscenes", {"scenes": "synth-0000"}), tmp_path, IngestOptions(command="t"))
    r = CliRunner().invoke(app, ["ingest", str(src), "--out", str(tmp_path), "--scenes", "synth-0000",
                                 "-O", "sweep_tolerance_ms=20"])
    assert r.exit_code != 0 and "made with --source-option sweep_tolerance_ms 50.0, this run has 20.0" in " ".join(r.output.split())


def test_ingest_help_lists_every_registered_format():
    r = CliRunner().invoke(app, ["ingest", "--help"], terminal_width=200)
    text = " ".join(r.output.replace("│", " ").split())
    assert r.exit_code == 0 and all(name in text for name in FORMATS), text
