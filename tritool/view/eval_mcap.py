"""`eval-recon --mcap FILE.mcap`: the evaluated frames as an MCAP log Foxglove opens (and `tritool ingest` reads).

Per evaluated frame and camera, three Foxglove `CompressedImage` topics (PNG, lossless: the pixels scored):

  /<camera>/image   the ground truth as eval-recon scored it: the data path's image at the render size
                    (undistorted where the camera has distortion, resized, `frame_inputs`)
  /<camera>/recon   the triplane's rendering of it
  /<camera>/error   ERROR_GAIN x |image - recon| (tritool.metrics.report, as in the HTML report)

with `/<camera>/camera_info` (`CameraCalibration`: the pinhole K of that size, no distortion, so one calibration
is true for all three), `/tf_static` (vehicle <- each `<camera>_optical_frame`, its T_ego_cam) and `/tf`
(world <- vehicle at the frame's and each image's stamp), written by the project's MCAP writer
(`tritool.data.sources.mcap.write`: `frame_events`, `McapOut`), so Foxglove's 3D panel places every image in
its camera frustum. The pose at an image's stamp is the one the model rendered from:
T_world_ego(frame) @ T_ref_cam @ inv(T_ego_cam), which is the image's own ego pose under motion compensation
and the frame's without it.

The recon and error channels carry `tritool.derived_from` = their camera's image topic in their channel
metadata, so `tritool ingest` of the file takes exactly the evaluated cameras (mcap/topics.py DERIVED_FROM_KEY).

eval-recon may render a frame several times (camera sets x resolutions); the log holds one rendering per
frame: the largest camera set (first of equals), at its largest resolution (first of equals). The file's
`tritool.eval-recon` metadata record says which, with the checkpoint and split. Frames are written as they
are evaluated (one frame buffered) to a temporary name, renamed when eval-recon finishes.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

import numpy as np

from tritool.atomic import atomic_path
from tritool.data.frame import CameraImage, Frame
from tritool.data.images import encode_png
from tritool.data.frame_shards import ShardSet
from tritool.data.sources.mcap.topics import DERIVED_FROM_KEY
from tritool.data.sources.mcap.write import McapLayout, McapOut, frame_events, image_event, static_tf_event
from tritool.geometry.se3 import invert_T
from tritool.metrics.report import ERROR_GAIN, abs_error_u8, to_u8

LAYOUT = McapLayout()  # /<cam>/image, /<cam>/camera_info, base_link, map, <cam>_optical_frame
DERIVED = ("recon", "error")  # topics /<cam>/<kind> beside /<cam>/image
METADATA_NAME = "tritool.eval-recon"


def derived_topic(cam: str, kind: str) -> str:
    return f"/{cam}/{kind}"


class EvalMcap:
    """Receives eval-recon's renderings (`add`, evaluate's on_render hook) and streams them into `stream`."""

    def __init__(self, stream, data: Path, compression: str = "zstd"):
        self.ds = ShardSet(data)
        self.out = McapOut(stream, "protobuf", compression, 1 << 20)
        self._pending: list[dict] = []
        self._static_done = False
        self.frames = 0
        self.cameras: list[str] = []
        self.chosen: set[tuple[str, str]] = set()  # (camera set, resolution) written
        self.provenance: dict = {}  # added to the metadata record (checkpoint, split, ...)

    def add(self, *, ref, cam_set: str, hw: tuple[int, int], cams: list[str], T_ref_cam, gt, K, pred) -> None:
        """One rendering: ref (RowRef), cams (N names), T_ref_cam (N, 4, 4) camera -> the frame's reference
        ego frame, gt / pred (N, 3, H, W) in [0, 1], K (N, 3, 3) for hw = (H, W)."""
        if self._pending and self._pending[0]["ref"] != ref:
            self._flush()
        self._pending.append({"ref": ref, "cam_set": cam_set, "hw": tuple(hw), "cams": list(cams),
                              "T_ref_cam": np.asarray(T_ref_cam, np.float64), "gt": np.asarray(gt),
                              "K": np.asarray(K, np.float64), "pred": np.asarray(pred)})

    def _flush(self) -> None:
        best = max(self._pending, key=lambda r: (len(r["cams"]), r["hw"][0] * r["hw"][1]))  # first of equals
        self._pending = []
        frame = self.ds.read_frame(best["ref"])
        H, W = best["hw"]
        T_world_ref = np.asarray(frame.T_world_ego, np.float64)
        cams = []
        for k, name in enumerate(best["cams"]):
            c = frame.camera(name)
            cams.append(CameraImage(
                name=name, timestamp_ns=int(c.timestamp_ns), image_bytes=encode_png(to_u8(best["gt"][k])),
                image_format="png", width=W, height=H, K=best["K"][k], T_ego_cam=np.asarray(c.T_ego_cam, np.float64),
                T_world_ego=T_world_ref @ best["T_ref_cam"][k] @ invert_T(np.asarray(c.T_ego_cam, np.float64))))
        shown = Frame(scene=frame.scene, frame_index=frame.frame_index, timestamp_ns=int(frame.timestamp_ns),
                      T_world_ego=T_world_ref, cameras=cams)
        events = [] if self._static_done else static_tf_event(shown, LAYOUT)
        self._static_done = True
        events += frame_events(shown, LAYOUT)
        for k, c in enumerate(cams):
            fid = LAYOUT.camera_frame(c.name)
            pictures = {"recon": to_u8(best["pred"][k]), "error": abs_error_u8(best["gt"][k], best["pred"][k])}
            for order, kind in enumerate(DERIVED, start=4):
                topic = derived_topic(c.name, kind)
                self.out.channel_metadata[topic] = {DERIVED_FROM_KEY: LAYOUT.image_topic.format(cam=c.name),
                                                    "tritool.kind": kind}
                events.append(image_event(c, topic, fid, encode_png(pictures[kind]), "png", order=order))
        events.sort(key=lambda e: (e[0], e[1]))
        for log_time, _, kind, topic, fields in events:
            self.out.emit(kind, topic, fields, log_time)
        self.frames += 1
        self.cameras = self.cameras or [c.name for c in cams]
        self.chosen.add((best["cam_set"], f"{H}x{W}"))

    def finish(self) -> None:
        if self._pending:
            self._flush()
        meta = {"frames": str(self.frames), "cameras": ",".join(self.cameras),
                "rendering": "; ".join(f"cameras {s} at {r}" for s, r in sorted(self.chosen)),
                "topics": f"/<camera>/image: ground truth as scored; /<camera>/recon: triplane rendering; "
                          f"/<camera>/error: {ERROR_GAIN} x |image - recon|"}
        meta.update({k: str(v) for k, v in self.provenance.items()})
        self.out.w.add_metadata(METADATA_NAME, meta)
        self.out.finish()


@contextlib.contextmanager
def eval_mcap(path: Path | None, data: Path) -> Iterator[EvalMcap | None]:
    """An EvalMcap writing to a temporary name beside `path`, finished and renamed onto it when the block
    succeeds, removed when it fails; None when path is None."""
    if path is None:
        yield None
        return
    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as stream:
            rec = EvalMcap(stream, data)
            yield rec
            rec.finish()
