"""Token counts (SPEC §5, paper §3.4 / §4.2): L = L_xy + L_xz + L_yz, L_ij = S_i S_j / (p_i p_j).

P_xy uses (p_x, p_y), P_xz uses (p_x, p_z), P_yz uses (p_y, p_z). The halfplane reduction (front-facing
cameras only) drops the x < 0 half of P_xy and P_xz.
"""

from __future__ import annotations

from tritool.errors import TritoolError
from tritool.model.triplane import PLANES, plane_axes

PATCH_BASELINE_PER_IMAGE = 160  # the paper's DINOv2-small / VQGAN image-patch tokenizers


def plane_patch_grid(grid: tuple[int, int, int], patch: tuple[int, int, int], plane: str,
                     halfplane: bool = False) -> tuple[int, int, int]:
    """(first patch row kept, patch rows, patch columns) of one plane; raises when a patch does not divide."""
    a, b = plane_axes(plane)
    Si, Sj, pi, pj = grid[a], grid[b], patch[a], patch[b]
    axis = "xyz"
    for S, p, name in ((Si, pi, axis[a]), (Sj, pj, axis[b])):
        if S <= 0:
            raise TritoolError(f"grid size S_{name}={S} must be positive")
        if p <= 0:
            raise TritoolError(f"patch size p_{name}={p} must be positive")
        if S % p:
            raise TritoolError(f"patch size p_{name}={p} does not divide the plane P_{plane}: S_{name}={S}")
    rows, cols = Si // pi, Sj // pj
    if halfplane and plane in ("xy", "xz"):
        if (Si // 2) % pi:
            raise TritoolError(f"halfplane: p_x={pi} does not divide the x>=0 half of P_{plane} ({Si // 2} cells)")
        return rows // 2, rows // 2, cols  # keep patch rows covering x >= 0 (grid rows Si/2 .. Si-1)
    return 0, rows, cols


def token_budget(grid=(96, 96, 48), patch=(8, 8, 8), halfplane: bool = False, cams: int = 4) -> dict:
    if cams < 1:
        raise TritoolError(f"--cams {cams}: need at least one camera per timestep")
    counts = {}
    for plane in PLANES:
        _, rows, cols = plane_patch_grid(tuple(grid), tuple(patch), plane, halfplane)
        counts[plane] = rows * cols
    total = sum(counts.values())
    baseline = PATCH_BASELINE_PER_IMAGE * cams
    return {
        "grid": list(grid), "patch": list(patch), "halfplane": halfplane, "cams": cams,
        "per_plane": counts, "per_timestep": total, "per_image": total / cams,
        "baseline_per_image": PATCH_BASELINE_PER_IMAGE, "baseline_per_timestep": baseline,
        "fewer_than_baseline": 1 - total / baseline,
    }
