"""Eval outputs: metrics.json, per_image.csv, a rich table, and a browsable report (PNG + index.html)."""

from __future__ import annotations

import csv
import html
import io
import json
import math
import urllib.parse
from pathlib import Path

import numpy as np
from rich.table import Table
from rich.text import Text

from tritool.atomic import atomic_path, write_bytes_atomic, write_json_atomic
from tritool.data.images import encode_png
from tritool.errors import printable
from tritool.metrics.tables import number
from tritool.store.writer import safe_name

REPORT_TITLE = "<title>tritool eval-recon</title>"  # also what says a --report folder is eval-recon's

CSV_FIELDS = ["scene", "frame_index", "cam_set", "resolution", "camera", "method", "psnr", "ssim", "lpips"]


def _cell(value) -> Text:
    """A table cell or title shown literally: camera and set names come from manifests and options, and rich
    would read "[/x]" in a str cell as markup (see tritool.cli.common.shown)."""
    return Text(printable(value))


def summary_table(summary: list[dict], split: str) -> Table:
    with_lpips = any("lpips_mean" in e for e in summary)
    t = Table(title=_cell(f"reconstruction on split '{split}' (PSNR dB / SSIM{' / LPIPS' if with_lpips else ''}, "
                          "mean ± std)"))
    for col in ["cameras", "resolution", "method", "PSNR", "SSIM"] + (["LPIPS"] if with_lpips else []) + ["frames"]:
        t.add_column(col)
    for e in summary:
        row = [e["cam_set"], e["resolution"], method_label(e),
               f"{number(e['psnr_mean'], 2)} ± {number(e['psnr_std'], 2)}",
               f"{number(e['ssim_mean'], 4)} ± {number(e['ssim_std'], 4)}"]
        if with_lpips:
            row.append(f"{number(e['lpips_mean'], 4)} ± {number(e['lpips_std'], 4)}")
        row.append(str(e["frames"]))
        t.add_row(*map(_cell, row), style="bold" if e["method"] == "triplane" else None)
    return t


def method_label(e: dict) -> str:
    """A summary entry's method; the previous-frame baseline says on how many images it was scored (a log's
    first frame has none) and what the triplane scored on exactly those."""
    same = e.get("triplane_same_images")
    if e["method"] != "previous_frame" or same is None:
        return e["method"]
    return (f"previous_frame ({e['images']} images; triplane on them {number(same['psnr_mean'], 2)} / "
            f"{number(same['ssim_mean'], 4)})")


def per_camera_table(summary: list[dict]) -> Table:
    t = Table(title="per camera (triplane, PSNR dB / SSIM)")
    for col in ("cameras", "resolution", "camera", "PSNR", "SSIM"):
        t.add_column(col)
    for e in summary:
        if e["method"] != "triplane":
            continue
        for cam, m in e["per_camera"].items():
            t.add_row(*map(_cell, (e["cam_set"], e["resolution"], cam, number(m["psnr_mean"], 2),
                                   number(m["ssim_mean"], 4))))
    return t


def strict_json(obj):
    """obj with every non-finite float as the string "inf", "-inf" or "nan" (float() reads them back): strict JSON
    parsers reject json's bare Infinity / NaN, and an exact reconstruction (a flat image, an unmoved rig's
    previous frame, an equal budget that keeps every pixel) has an infinite PSNR. One rule for eval-recon's
    metrics.json and the capacity ladder's capacity.json."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    return obj


def write_outputs(result: dict, out_dir: Path) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    write_json_atomic(out_dir / "metrics.json", strict_json(result))  # an exact reconstruction's PSNR is inf
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in result["per_image"]:
        w.writerow({k: (repr(float(v)) if isinstance(v, float) else v) for k, v in r.items()})
    write_bytes_atomic(out_dir / "per_image.csv", buf.getvalue().encode())
    return out_dir / "metrics.json", out_dir / "per_image.csv"


# ---------------------------------------------------------------------------------------- pictures


def to_u8(img_chw_or_hwc: np.ndarray) -> np.ndarray:
    """(3, H, W) or (H, W, 3) floats in [0, 1] -> (H, W, 3) uint8, rounded (k / 255 comes back as k)."""
    a = np.asarray(img_chw_or_hwc)
    if a.ndim == 3 and a.shape[0] == 3:
        a = a.transpose(1, 2, 0)
    return (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)


def colorize_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8, near = bright (inverse depth, turbo colormap)."""
    import cv2

    inv = 1.0 / np.maximum(depth, 1e-3)
    lo = 1.0 / (max_depth or max(float(np.percentile(depth, 95)), 1.0))
    norm = np.clip((inv - lo) / max(inv.max() - lo, 1e-6), 0, 1)
    return cv2.cvtColor(cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)


ERROR_GAIN = 4  # |error| pictures show 4 x the absolute error (an error of 1/4 is white), here and in `tritool view`


def abs_error_u8(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(3, H, W) or (H, W, 3) images in [0, 1] -> (H, W, 3) uint8 picture of ERROR_GAIN x |gt - pred|."""
    return to_u8(np.clip(np.abs(np.asarray(gt) - np.asarray(pred)) * ERROR_GAIN, 0, 1))


def frame_grid(gt: np.ndarray, pred: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Rows = cameras; columns = ground truth | reconstruction | |error| x ERROR_GAIN | rendered depth."""
    rows = []
    for k in range(gt.shape[0]):
        g, p = to_u8(gt[k]), to_u8(pred[k])
        rows.append(np.concatenate([g, p, abs_error_u8(gt[k], pred[k]), colorize_depth(depth[k])], axis=1))
    return np.concatenate(rows, axis=0)


def pca_basis(planes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 3-colour PCA of triplane features (paper Fig. 6), fitted on every cell of `planes` (each
    (D, A, B); one triplane's three planes, or several frames' together): (mean (D,), components (3, D),
    lo (3,), hi (3,)), lo/hi the 1st/99th percentiles of the projections, which map to colour 0 and 1."""
    flat = np.concatenate([p.reshape(p.shape[0], -1).T for p in planes], 0)  # (cells, D)
    mu = flat.mean(0)
    _, _, vt = np.linalg.svd(flat - mu, full_matrices=False)
    comps = vt[:3]
    proj_all = (flat - mu) @ comps.T
    return mu, comps, np.percentile(proj_all, 1, axis=0), np.percentile(proj_all, 99, axis=0)


def pca_colours(plane: np.ndarray, basis) -> np.ndarray:
    """One plane (D, A, B) -> (A, B, 3) float RGB in [0, 1] by a `pca_basis`; [a, b] is cell (a, b) of the
    plane's two axes (xy: x, y; xz: x, z; yz: y, z), unflipped."""
    mu, comps, lo, hi = basis
    D, A, B = plane.shape
    proj = ((plane.reshape(D, -1).T - mu) @ comps.T).reshape(A, B, 3)
    return np.clip((proj - lo) / np.maximum(hi - lo, 1e-6), 0, 1)


def plane_pca(planes: list[np.ndarray], scale: int = 4) -> np.ndarray:
    """3-colour PCA of the triplane features (paper Fig. 6): one projection fitted on all three planes,
    images side by side: P_xy (x up = forward), P_xz, P_yz."""
    basis = pca_basis(planes)
    imgs = []
    for p in planes:
        img = pca_colours(p, basis)[::-1]  # first axis (x or y) increases upwards in the picture
        imgs.append(np.kron(img, np.ones((scale, scale, 1))))
    h = max(i.shape[0] for i in imgs)
    pad = [np.pad(i, ((0, h - i.shape[0]), (0, 4), (0, 0)), constant_values=1.0) for i in imgs]
    return to_u8(np.concatenate(pad, axis=1))


def _h(value) -> str:
    """Any value shown on the page, as HTML text or a quoted attribute value: escaped (&, <, >, both quotes),
    with control characters and non-UTF-8 bytes of names written as \\xNN (see tritool.errors.printable)."""
    return html.escape(printable(value), quote=True)


def _src(file_name: str) -> str:
    """An image file beside index.html as an attribute value: URL-quoted, then HTML-escaped."""
    return html.escape(urllib.parse.quote(file_name), quote=True)


def picture_stem(pic: dict) -> str:
    """File stem of a picture's PNGs: scene, frame, camera set and resolution through the ingest safe-name
    rule (`tritool.store.writer.safe_name`), so a scene named "../../x" or "/abs/path" stays one file name
    inside the report folder, and distinct names stay distinct."""
    return safe_name(f"{pic['scene']}_{int(pic['frame_index']):04d}_cams{pic['cam_set']}_{pic['resolution']}")


def write_report(result: dict, pictures: list[dict], report_dir: Path) -> Path:
    """PNG grids and plane PCA per picture plus index.html in report_dir. Scene, camera and checkpoint
    names come from shards, manifests and runs other people made: file names go through the safe-name
    rule and everything shown on the page is escaped."""
    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    items = []
    for pic in pictures:
        stem = picture_stem(pic)
        grid = report_dir / f"{stem}_grid.png"
        pca = report_dir / f"{stem}_planes_pca.png"
        write_bytes_atomic(grid, encode_png(frame_grid(pic["gt"], pic["pred"], pic["depth"])))
        write_bytes_atomic(pca, encode_png(plane_pca(pic["planes"])))
        items.append((pic, grid.name, pca.name))
    rows = "".join(
        f"<tr><td>{_h(e['cam_set'])}</td><td>{_h(e['resolution'])}</td><td>{_h(method_label(e))}</td>"
        f"<td>{_h(number(e['psnr_mean'], 2))} ± {_h(number(e['psnr_std'], 2))}</td>"
        f"<td>{_h(number(e['ssim_mean'], 4))} ± {_h(number(e['ssim_std'], 4))}</td>"
        f"<td>{_h(number(e.get('lpips_mean', float('nan')), 4))}</td><td>{_h(e['frames'])}</td></tr>"
        for e in result["summary"]
    )
    figs = "".join(
        f"<h3>{_h(p['scene'])} frame {_h(p['frame_index'])} · cameras {_h(p['cam_set'])} · {_h(p['resolution'])}</h3>"
        f"<p>rows: {_h(', '.join(p['cams']))}; columns: ground truth | reconstruction | "
        f'|error| ×{ERROR_GAIN} | rendered depth</p><img src="{_src(g)}" alt="{_h(g)}"><p>triplane PCA (P_xy | P_xz | P_yz)</p>'
        f'<img src="{_src(c)}" alt="{_h(c)}">'
        for p, g, c in items
    )
    page = f"""<!doctype html><html><head><meta charset="utf-8">{REPORT_TITLE}
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px}}
img{{max-width:100%;image-rendering:pixelated}}</style></head><body>
<h1>Reconstruction on split '{_h(result['split'])}'</h1>
<p>scenes {_h(', '.join(result['scenes']))} ({_h(result['frames'])} frames); checkpoint {_h(Path(result['checkpoint']).name)}
(sha256 {_h(result['checkpoint_sha256'][:12])}); tritool {_h(result['tritool_version'])}</p>
<table><tr><th>cameras</th><th>resolution</th><th>method</th><th>PSNR dB</th><th>SSIM</th><th>LPIPS</th><th>frames</th></tr>{rows}</table>
<p>PSNR: {_h(result['metric_settings']['psnr'])}<br>SSIM: {_h(result['metric_settings']['ssim'])}</p>
{figs}</body></html>"""
    index = report_dir / "index.html"
    write_bytes_atomic(index, page.encode())
    return index
