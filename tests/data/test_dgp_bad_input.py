"""DGP bad input: one line naming the file and what is wrong (no manifest), or with --skip-bad the frame
skipped and listed (issue 24 item 4 for DGP)."""

from __future__ import annotations

import json
import math
import shutil

import pytest
from typer.testing import CliRunner

from tritool.cli.app import app
from tritool.jobs.ingest import IngestOptions, ingest
from tritool.data.sources import open_source
from tritool.errors import TritoolError


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    from tritool.synthetic.write_dgp import write_dgp_sample

    out = tmp_path_factory.mktemp("dgp") / "dgp"
    write_dgp_sample(out, scenes=2, frames=2, image_hw=(32, 48), cameras=["CAM_FRONT_WIDE", "CAM_FRONT_LEFT"])
    return out


@pytest.fixture
def dgp(written, tmp_path):
    copy = tmp_path / "in"
    shutil.copytree(written, copy)
    return copy


def _scene_path(root):
    return next((root / "dgp-0000").glob("scene_*.json"))


def _edit_scene(root, edit):
    p = _scene_path(root)
    scene = json.loads(p.read_text())
    edit(scene)
    p.write_text(json.dumps(scene))  # NaN is written as the NaN token, which json (and DGP's loader) reads


def _datum(scene, name, sample=0):
    keys = scene["samples"][sample]["datum_keys"]
    return next(d for d in scene["data"] if d["key"] in keys and d["id"]["name"] == name)


def _calib_path(root):
    return next((root / "dgp-0000" / "calibration").glob("*.json"))


def _edit_calib(root, edit):
    p = _calib_path(root)
    c = json.loads(p.read_text())
    edit(c)
    p.write_text(json.dumps(c))


def _drop_camera(c):
    i = c["names"].index("CAM_FRONT_LEFT")
    for k in ("names", "intrinsics", "extrinsics"):
        del c[k][i]


def _nan_pose(s):
    _datum(s, "CAM_FRONT_LEFT")["datum"]["image"]["pose"]["translation"]["x"] = math.nan


def _file(root, sub):
    return next((root / "dgp-0000" / sub).rglob("*.*"))


CASES = {  # damage -> (what the line says, file it names, frames lost of the 4)
    "missing calibration": (lambda r: _calib_path(r).unlink(), "cannot read DGP calibration", "calibration", 2),
    "camera not calibrated": (lambda r: _edit_calib(r, _drop_camera), "no calibration for CAM_FRONT_LEFT",
                              "calibration", 2),
    "NaN pose": (lambda r: _edit_scene(r, _nan_pose), "NaN/inf in pose translation", "scene_", 1),
    "zero quaternion": (lambda r: _edit_scene(r, lambda s: _datum(s, "LIDAR")["datum"]["point_cloud"].update(
        pose={"rotation": {}, "translation": {}})), "is a zero quaternion", "scene_", 1),
    "missing image": (lambda r: sorted((r / "dgp-0000" / "rgb" / "CAM_FRONT_LEFT").glob("*.jpg"))[0].unlink(),
                      "cannot read camera image (No such file", ".jpg", 1),
    "corrupt JPEG": (lambda r: (lambda p: p.write_bytes(p.read_bytes()[:200]))(
        sorted((r / "dgp-0000" / "rgb" / "CAM_FRONT_LEFT").glob("*.jpg"))[0]), "JPEG", ".jpg", 1),
    "missing point cloud": (lambda r: sorted((r / "dgp-0000" / "point_cloud" / "LIDAR").glob("*.npz"))[0].unlink(),
                            "cannot read point cloud", ".npz", 1),
    "corrupt point cloud": (lambda r: sorted((r / "dgp-0000" / "point_cloud" / "LIDAR").glob("*.npz"))[0]
                            .write_bytes(b"PK\x03\x04 not a zip"), "not a readable .npz point cloud", ".npz", 1),
    "unknown datum key": (lambda r: _edit_scene(r, lambda s: s["samples"][0]["datum_keys"].append("f" * 40)),
                          "datum key ffff", "scene_", 1),
    "calibration from another rig": (lambda r: _edit_calib(r, lambda c: c["extrinsics"][c["names"].index(
        "CAM_FRONT_WIDE")]["translation"].update(x=2.0)), "do not belong together", "scene_", 2),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_or_skipped(dgp, tmp_path, case):
    damage, says, names, lost = CASES[case]
    damage(dgp)
    with pytest.raises(TritoolError) as e:
        ingest(open_source(dgp, "dgp"), tmp_path / "o", IngestOptions(command="t"))
    line = str(e.value)
    assert says in line and names in line and "\n" not in line, line
    assert not (tmp_path / "o" / "manifest.json").exists()
    m = ingest(open_source(dgp, "dgp"), tmp_path / "s", IngestOptions(command="t", skip_bad=True))
    assert m["totals"]["frames"] == 4 - lost and len(m["skipped"]) == lost
    assert all(says in s["reason"] or says in s["where"] for s in m["skipped"]), m["skipped"]


def test_cli_one_line_and_exit_code(dgp, tmp_path):
    sorted((dgp / "dgp-0000" / "rgb" / "CAM_FRONT_LEFT").glob("*.jpg"))[0].unlink()
    r = CliRunner().invoke(app, ["ingest", str(dgp), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and r.output.strip().splitlines()[-1].startswith("error: ")
    assert "cannot read camera image" in r.output and not (tmp_path / "o" / "manifest.json").exists()
    r = CliRunner().invoke(app, ["ingest", str(dgp), "--out", str(tmp_path / "s"), "--skip-bad"])
    assert r.exit_code == 0 and "skipped 1 bad records" in r.output, r.output


@pytest.mark.parametrize("damage, says", [
    (lambda r: _scene_path(r).unlink(), "cannot read DGP scene JSON"),
    (lambda r: _scene_path(r).write_text("{\"samples\": 3}"), "expected a DGP scene"),
    (lambda r: (r / "scene_dataset_v1.0.json").write_text(json.dumps(
        {"scene_splits": {"0": {"filenames": ["../elsewhere/scene_x.json"]}}})), "has a '..' part"),
    (lambda r: (r / "scene_dataset_v1.0.json").write_text("[" * 100_000), "JSON nested too deeply"),
])
def test_unreadable_scene_lists_are_refused_before_any_output(dgp, tmp_path, damage, says):
    damage(dgp)
    with pytest.raises(TritoolError, match=says):
        ingest(open_source(dgp, "dgp"), tmp_path / "o", IngestOptions(command="t", skip_bad=True))
    assert not (tmp_path / "o").exists()


def test_timestamps_option_and_point_cloud_choice(dgp):
    from tritool.data.sources.dgp import DgpOptions

    with pytest.raises(TritoolError, match=r"timestamps must be one of auto, 100ns, as-written, got 'us'"):
        DgpOptions(timestamps="us")
    src = open_source(dgp, "dgp", {"lidar": "LIDAR_2"})
    bad = next(iter(src.frames(src.units()[0])))
    assert "no point cloud 'LIDAR_2'" in bad.reason
