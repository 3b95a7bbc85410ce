"""Vectorised numpy ray casting of a `SceneSpec` into one pinhole camera: RGB uint8 + camera-z depth.

One ray per pixel centre, d = R K^-1 [u, v, 1] (tritool.geometry.camera.pixel_rays: unit camera z, so the
ray parameter t of a hit *is* its depth). Surfaces: the ground plane z = 0 (asphalt, lane markings,
parking strips, curbs, sidewalks, verge), textured boxes (buildings, cars, poles; one texture per face,
slab test in the box frame, rendered only inside each box's projected bounding rectangle) and the sky
(gradient + clouds, a function of the ray direction only; depth 0). Ground farther than
`scene.far_distance` counts as sky. Procedural textures are evaluated analytically at the hit point with a
box filter as wide as the pixel footprint, so stripes and windows fade to their mean instead of aliasing.
Lambertian sun shading and distance haze; no shadows.
"""

from __future__ import annotations

import numpy as np

from tritool.geometry.camera import pixel_grid, pixel_rays, project, world_to_camera

from .scene import Box, SceneSpec

_M1, _M2, _M3 = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F)


# ------------------------------------------------------------------------------------ noise helpers
def _hash01(ix, iy, seed: int) -> np.ndarray:
    """Integer lattice (ix, iy) -> uniform [0, 1) (a fixed integer hash, platform independent)."""
    h = (np.asarray(ix).astype(np.int64).astype(np.uint32) * _M1) ^ (np.asarray(iy).astype(np.int64).astype(np.uint32) * _M2)
    h ^= np.uint32((int(seed) * 0x9E3779B1 * 0xCB1AB31F) & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h.astype(np.float64) / 4294967296.0


# A fixed 256 x 256 lattice of uniform values (generated once from a constant seed); a noise seed picks an
# integer offset into it, so different seeds give different (decorrelated) patterns. Period 256 cells.
_LATTICE = np.pad(np.random.default_rng(0x5EED).random((256, 256)), ((0, 1), (0, 1)), mode="wrap").ravel()


def _seed_offset(seed: int) -> int:
    return int(_hash01(np.array([seed]), np.array([seed * 7 + 3]), 0x51)[0] * 65536)


def _value_noise(x, y, seed: int) -> np.ndarray:
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    h = _seed_offset(seed)
    idx = ((ix.astype(np.int64) + (h & 255)) & 255) * 257 + ((iy.astype(np.int64) + (h >> 8)) & 255)
    a, b = np.take(_LATTICE, idx), np.take(_LATTICE, idx + 257)
    c, d = np.take(_LATTICE, idx + 1), np.take(_LATTICE, idx + 258)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


def _fbm(x, y, seed: int, freq: float, octaves: int, fp) -> np.ndarray:
    """Fractal value noise in [0, 1], mean 0.5; octaves finer than the footprint `fp` (m) fade to the mean."""
    total = np.zeros_like(x, dtype=np.float64)
    amp_sum = 0.0
    amp = 1.0
    for o in range(octaves):
        f = freq * (2.0**o)
        w = np.clip(1.5 - 2.0 * fp * f, 0.0, 1.0)
        if np.any(w > 0):
            total += amp * (0.5 + w * (_value_noise(x * f, y * f, seed + 101 * o) - 0.5))
        else:
            total += amp * 0.5
        amp_sum += amp
        amp *= 0.5
    return total / amp_sum


def _cover(d, half: float, fp) -> np.ndarray:
    """Box-filtered coverage of the interval |d| <= half by a pixel footprint of width fp centred at d."""
    fp = np.maximum(fp, 1e-6)
    return np.clip((np.minimum(d + fp / 2, half) - np.maximum(d - fp / 2, -half)) / fp, 0.0, 1.0)


def _stripes(x, period: float, offset: float, half: float, fp) -> np.ndarray:
    """Coverage of stripes |x - offset - k period| <= half, fading to the mean once fp nears the period."""
    xs = x - offset
    d = xs - period * np.round(xs / period)
    c = _cover(d, half, np.minimum(fp, period))
    w = np.clip((fp - period / 2) / (period / 2), 0.0, 1.0)
    return c * (1 - w) + (2 * half / period) * w


def _mix(a, b, t):
    t = np.asarray(t)[..., None]
    return a * (1 - t) + np.asarray(b) * t


# --------------------------------------------------------------------------------------------- sky
def sky_color(scene: SceneSpec, d_road: np.ndarray) -> np.ndarray:
    """(N, 3) ray directions in the road frame -> (N, 3) RGB in [0, 1]."""
    dn = d_road / np.linalg.norm(d_road, axis=-1, keepdims=True)
    e = dn[:, 2]
    w = np.clip(e, 0.0, 1.0) ** 0.6
    col = _mix(np.asarray(scene.sky_horizon), scene.sky_zenith, w)
    up = np.maximum(e, 0.0) + 0.12
    px, py = dn[:, 0] / up, dn[:, 1] / up
    c = _fbm(px * 1.2, py * 1.2, scene.tex_seed + 7, 1.0, 4, 0.0)
    lo = 0.75 - 0.3 * scene.cloudiness
    cloud = np.clip((c - lo) / 0.18, 0.0, 1.0) * np.clip(e * 10.0, 0.0, 1.0) * 0.85
    return _mix(col, (0.96, 0.96, 0.97), cloud)


# ------------------------------------------------------------------------------------------ ground
def ground_color(scene: SceneSpec, p: np.ndarray, d: np.ndarray, dist: np.ndarray, pix: float) -> np.ndarray:
    """Ground texture at road-frame hit points p (N, 3) seen along directions d (N, 3) at distance dist."""
    road = scene.road
    x, y = p[:, 0], p[:, 1]
    s, l = road.to_road_coords(x, y)
    al = np.abs(l)
    # anisotropic footprint: stretched along the ray's horizontal direction by 1/|sin(grazing)|
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    fp_perp = dist * pix
    fp_along = fp_perp / np.maximum(np.abs(dn[:, 2]), 0.01)
    hx, hy = dn[:, 0], dn[:, 1]
    hn = np.hypot(hx, hy) + 1e-12
    head = road.heading(s)
    c_l = np.abs((-np.sin(head) * hx + np.cos(head) * hy) / hn)  # |cos| between ray and lateral axis
    fp_l = np.hypot(fp_along * c_l, fp_perp * np.sqrt(np.clip(1 - c_l**2, 0, 1)))
    fp_s = np.hypot(fp_along * np.sqrt(np.clip(1 - c_l**2, 0, 1)), fp_perp * c_l)
    fp_iso = np.sqrt(fp_l * fp_s)
    seed = scene.tex_seed
    hl, lw, hw = road.lanes_half_width, road.lane_width, road.half_width
    sw_c = hw + road.curb_width + road.sidewalk_width / 2

    # layer weights across the road (box-filtered, they sum to 1): asphalt | curb | sidewalk | verge
    w_curb = _cover(al - (hw + road.curb_width / 2), road.curb_width / 2, fp_l)
    w_sw = _cover(al - sw_c, road.sidewalk_width / 2, fp_l)
    w_verge = np.clip((al - road.sidewalk_outer) / np.maximum(fp_l, 1e-6) + 0.5, 0.0, 1.0)
    w_road = np.clip(1.0 - w_curb - w_sw - w_verge, 0.0, 1.0)
    col = np.zeros((len(x), 3))

    def layer(weight, fn):
        i = np.flatnonzero(weight > 0)
        if i.size:
            col[i] += weight[i, None] * fn(i)

    def asphalt(i):
        xi, yi, fi, si, ali, li = x[i], y[i], fp_iso[i], s[i], al[i], l[i]
        c = np.asarray(scene.asphalt) * (0.80 + 0.40 * _fbm(xi, yi, seed + 1, 0.7, 5, fi))[:, None]
        c = c * (1.0 - 0.10 * _fbm(xi, yi, seed + 2, 0.08, 2, fi))[:, None]  # tar patches / wear
        fl, fs = fp_l[i], fp_s[i]
        m = _cover(ali - (hl - 0.1), 0.075, fl)  # solid edge lines between the lanes and the parking strips
        for j in range(1, road.n_lanes // 2):  # dashed white dividers (3 m on, 6 m off)
            m = np.maximum(m, _cover(ali - j * lw, 0.075, fl) * _stripes(si, 9.0, 1.5, 1.5, fs))
        c = _mix(c, (0.88, 0.88, 0.86), m * 0.92)
        yel = np.maximum(_cover(li - 0.14, 0.06, fl), _cover(li + 0.14, 0.06, fl))  # double yellow centre
        c = _mix(c, (0.90, 0.72, 0.15), yel * 0.9)
        tick = _cover(ali - (hl + road.parking_width / 2), road.parking_width / 2, fl) * _stripes(si, 6.0, 0.0, 0.06, fs)
        return _mix(c, (0.88, 0.88, 0.86), tick * 0.7)  # parking bay ticks

    def curb(i):
        c = np.array([0.72, 0.72, 0.70]) * (0.9 + 0.2 * _fbm(x[i], y[i], seed + 3, 2.0, 2, fp_iso[i]))[:, None]
        if scene.curb_paint:
            c = _mix(c, (0.70, 0.12, 0.10), _stripes(s[i], 2.0, 0.5, 0.5, fp_s[i]))
        return c

    def sidewalk(i):  # slabs: a 1.5 m grid of dark joints
        c = np.asarray(scene.sidewalk) * (0.88 + 0.24 * _fbm(x[i], y[i], seed + 4, 1.5, 3, fp_iso[i]))[:, None]
        joints = np.maximum(_stripes(s[i], 1.5, 0.0, 0.02, fp_s[i]), _stripes(al[i], 1.5, sw_c, 0.02, fp_l[i]))
        return c * (1.0 - 0.35 * joints)[:, None]

    def verge(i):  # grass / dirt mix
        xi, yi, fi = x[i], y[i], fp_iso[i]
        mix = np.clip((_fbm(xi, yi, seed + 5, 0.15, 3, fi) - 0.35) * 3.0, 0.0, 1.0)
        return _mix(np.asarray(scene.verge), scene.verge2, mix) * (0.8 + 0.4 * _fbm(xi, yi, seed + 6, 3.0, 3, fi))[:, None]

    layer(w_road, asphalt)
    layer(w_curb, curb)
    layer(w_sw, sidewalk)
    layer(w_verge, verge)
    return col


# ------------------------------------------------------------------------------------------- boxes
# face ids: 0 +x, 1 -x, 2 +y, 3 -y, 4 +z, 5 -z (box-local normals)
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)


def _box2(a, b, ca, ha, cb, hb, fp):
    return _cover(a - ca, ha, fp) * _cover(b - cb, hb, fp)


def _building_color(box: Box, face, a, b, La, fp) -> np.ndarray:
    """Walls: noise + windows on a floor grid; roof: flat grey. a along the face from its left edge, b height."""
    t = box.tex
    wall = np.asarray(box.color)
    H = box.size[2]
    seed = box.tex_seed
    n = _fbm(a * 1.0 + 17 * face, b, seed, 0.8, 3, fp)
    col = wall * (0.86 + 0.28 * n)[:, None]
    fh, ws = t["floor_h"], t["win_spacing"]
    ww, wh = ws * t["win_w_frac"], fh * t["win_h_frac"]
    n_cols = np.maximum(np.floor((La - 1.0) / ws), 1.0)
    margin = (La - n_cols * ws) / 2.0
    ac = a - margin
    col_i = np.floor(ac / ws)
    floor_i = np.floor(b / fh)
    top = max(np.floor((H - 0.4) / fh), 1.0) * fh  # windows up to the last full floor
    # upper floors: a periodic grid of windows (sill 0.95 m above each floor)
    cov = _stripes(ac, ws, ws / 2, ww / 2, fp) * _stripes(b, fh, 0.95 + wh / 2, wh / 2, fp)
    cov = cov * _cover(b - (fh + top) / 2, max((top - fh) / 2, 0.0), fp)
    # ground floor: shop windows or ordinary ones
    if t["shop"]:
        g = _stripes(ac, ws, ws / 2, ws * 0.42, fp) * _cover(b - (0.35 + 0.31 * fh), 0.31 * fh, fp)
    else:
        g = _stripes(ac, ws, ws / 2, ww / 2, fp) * _cover(b - (0.95 + wh / 2), wh / 2, fp)
    cov = (cov + g) * _cover(a - La / 2, La / 2 - margin, fp)
    r = _hash01(col_i + 1000 * face, floor_i, seed)
    glass = np.asarray(t["glass"]) * (0.65 + 0.7 * r)[:, None]
    lit = (r < t["lit_prob"])[:, None]
    glass = np.where(lit, np.array([0.95, 0.85, 0.55]) * (0.8 + 0.2 * r)[:, None], glass)
    col = _mix(col, glass, cov)
    # cornice at the top, plinth at the bottom
    col = col * (1 - 0.25 * _cover(b - (H - 0.25), 0.25, fp))[:, None]
    col = col * (1 - 0.3 * _cover(b - 0.2, 0.2, fp))[:, None]
    roof = np.asarray(t["roof"]) * (0.85 + 0.3 * _fbm(a, b, seed + 9, 0.5, 3, fp))[:, None]
    is_top = (face == 4)[:, None]
    return np.where(is_top, roof, col)


def _car_color(box: Box, face, p, fp) -> np.ndarray:
    """Body colour, windows, wheels, lights. p: box-local hit points (x forward, y left, z up from centre)."""
    L, W, H = box.size
    x, y, z = p[:, 0], p[:, 1], p[:, 2] + H / 2  # z from the ground
    body = np.asarray(box.color)
    n = _fbm(x * 3.0, y * 3.0 + z, box.tex_seed, 1.0, 2, fp)
    col = body * (0.92 + 0.12 * n)[:, None] + 0.0
    glass = np.array([0.10, 0.12, 0.15])
    dark = np.array([0.05, 0.05, 0.05])
    side = (face == 2) | (face == 3)
    front, rear, top = face == 0, face == 1, face == 4
    win_z = (0.60 * H + 0.92 * H) / 2, (0.92 * H - 0.60 * H) / 2
    # sides: window band with a B-pillar, wheels, dark sill
    sw = _box2(x, z, -0.1, L / 2 - 1.0, win_z[0], win_z[1], fp) * (1 - _cover(x + 0.1, 0.07, fp))
    wheels = np.zeros_like(x)
    hub = np.zeros_like(x)
    for cxw in (L / 2 - 0.85, -(L / 2 - 0.80)):
        r = np.hypot(x - cxw, z - 0.33)
        wheels = np.maximum(wheels, np.clip((0.33 - r) / np.maximum(fp, 1e-6) + 0.5, 0, 1))
        hub = np.maximum(hub, np.clip((0.14 - r) / np.maximum(fp, 1e-6) + 0.5, 0, 1))
    sill = _cover(z - 0.12, 0.12, fp)
    side_col = _mix(col, glass, sw)
    side_col = _mix(side_col, dark, np.maximum(sill, wheels))
    side_col = _mix(side_col, (0.55, 0.55, 0.57), hub)
    # front: windshield, headlights, grille; rear: rear window, tail lights, plate
    ws = _box2(y, z, 0.0, W / 2 - 0.15, win_z[0], win_z[1], fp)
    lights = np.maximum(_box2(y, z, W / 2 - 0.3, 0.17, 0.47 * H, 0.05 * H, fp),
                        _box2(y, z, -(W / 2 - 0.3), 0.17, 0.47 * H, 0.05 * H, fp))
    front_col = _mix(col, glass, ws)
    front_col = _mix(front_col, (0.95, 0.95, 0.85), lights)
    front_col = _mix(front_col, dark, _box2(y, z, 0.0, 0.4, 0.36 * H, 0.06 * H, fp))
    rear_col = _mix(col, glass, ws)
    rear_col = _mix(rear_col, (0.75, 0.08, 0.08), lights)
    rear_col = _mix(rear_col, (0.92, 0.92, 0.90), _box2(y, z, 0.0, 0.26, 0.33 * H, 0.05 * H, fp))
    top_col = col * 0.88
    out = np.where(side[:, None], side_col, col)
    out = np.where(front[:, None], front_col, out)
    out = np.where(rear[:, None], rear_col, out)
    return np.where(top[:, None], top_col, out)


BRAKE_LIGHT_RGB = np.array([1.0, 0.10, 0.05])


def _brake_lights(box: Box, face, p, fp) -> np.ndarray:
    """Coverage (N,) of a braking car's lights (planning scenarios: box.tex["brake"]) on its rear face: larger
    than the tail lights, plus a high centre light. They glow: render_view puts them on after shading."""
    L, W, H = box.size
    y, z = p[:, 1], p[:, 2] + H / 2
    cov = np.maximum(_box2(y, z, W / 2 - 0.3, 0.24, 0.47 * H, 0.08 * H, fp),
                     _box2(y, z, -(W / 2 - 0.3), 0.24, 0.47 * H, 0.08 * H, fp))
    cov = np.maximum(cov, _box2(y, z, 0.0, 0.3, 0.86 * H, 0.04 * H, fp))
    return cov * (face == 1)


def _box_color(box: Box, face, p_local, fp) -> np.ndarray:
    L, W, H = box.size
    if box.kind == "car":
        return _car_color(box, face, p_local, fp)
    b = p_local[:, 2] + H / 2
    along_x = (face == 2) | (face == 3)
    a = np.where(along_x, p_local[:, 0] + L / 2, p_local[:, 1] + W / 2)
    La = np.where(along_x, L, W)
    if box.kind == "building":
        top = face == 4
        a = np.where(top, p_local[:, 0], a)
        b = np.where(top, p_local[:, 1], b)
        return _building_color(box, face, a, b, La, fp)
    if box.kind == "barrier":  # road works: diagonal white stripes on the box colour (orange), plain top
        white = _stripes(a + b, 0.8, 0.0, 0.2, fp)
        col = _mix(np.broadcast_to(np.asarray(box.color), (len(a), 3)), (0.95, 0.95, 0.93), white)
        return np.where((face == 4)[:, None], np.asarray(box.color) * 0.9, col)
    # pole: brushed grey
    n = _fbm(a * 4.0, b * 0.5, box.tex_seed, 1.0, 2, fp)
    return np.asarray(box.color) * (0.85 + 0.3 * n)[:, None]


def _slab(o_l: np.ndarray, D_l: np.ndarray, half: np.ndarray):
    """Ray/box slab test in the box frame: entry t (inf where missed) and entry face id."""
    tmins, tmaxs, pos = [], [], []
    for k in range(3):
        Dk = D_l[..., k]
        Dk = np.where(np.abs(Dk) < 1e-12, 1e-12, Dk)
        inv = 1.0 / Dk
        t0 = (-half[k] - o_l[k]) * inv
        t1 = (half[k] - o_l[k]) * inv
        tmins.append(np.minimum(t0, t1))
        tmaxs.append(np.maximum(t0, t1))
        pos.append(Dk > 0)
    tnear = np.maximum(np.maximum(tmins[0], tmins[1]), tmins[2])
    tfar = np.minimum(np.minimum(tmaxs[0], tmaxs[1]), tmaxs[2])
    hit = (tnear <= tfar) & (tnear > 1e-6)
    # entry axis = the slab whose near plane is entered last; entering a -side face when the ray runs towards +
    face = np.where(tmins[0] == tnear, 0 + pos[0], np.where(tmins[1] == tnear, 2 + pos[1], 4 + pos[2]))
    return np.where(hit, tnear, np.inf), face.astype(np.int64)


# ------------------------------------------------------------------------------------------ render
def render_view(scene: SceneSpec, K: np.ndarray | None, T_road_cam: np.ndarray, image_hw: tuple[int, int],
                t: float = 0.0, rays_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast one pinhole view. T_road_cam: camera(OpenCV) -> road frame; t: scene time (s) for moving
    objects. Returns (rgb (H, W, 3) uint8, depth (H, W) float32 camera z of the first hit, 0 = sky).

    rays_cam (H, W, 3): each pixel's camera-frame ray with unit z, for a lens that is not a pinhole (the
    f-theta fixture); K is then unused (None), and boxes are tested against the whole image."""
    H, W = int(image_hw[0]), int(image_hw[1])
    T = np.asarray(T_road_cam, dtype=np.float64)
    if rays_cam is None:
        K = np.asarray(K, dtype=np.float64)
        origin, d = pixel_rays(K, T, pixel_grid(H, W))  # d has unit camera z: t == depth
        pix = 1.0 / K[0, 0]  # radians a pixel spans at the centre (texture filtering)
    else:
        d = np.asarray(rays_cam, dtype=np.float64) @ T[:3, :3].T
        origin = np.broadcast_to(T[:3, 3], d.shape)
        pix = float(abs(rays_cam[H // 2, min(W // 2 + 1, W - 1), 0] - rays_cam[H // 2, W // 2, 0])) or 1e-3
    o = T[:3, 3]
    best = np.full((H, W), np.inf)
    box_id = np.full((H, W), -1, dtype=np.int64)
    face_id = np.zeros((H, W), dtype=np.int64)
    boxes = scene.boxes_at(t)

    if boxes:
        corners = np.stack([b.corners() for b in boxes])  # (B, 8, 3)
        if rays_cam is None:
            uv, z, _ = project(K, T, corners)
        else:  # no pinhole to bound a box's pixels with: every box is tested against the whole image
            z = world_to_camera(T, corners)[..., 2]
            uv = np.zeros(z.shape + (2,))
        zmin = z.min(axis=1)
        behind = z.max(axis=1) <= 1e-3
        if scene.box_cull_distance is not None:  # boxes wholly beyond it are not drawn (planning scenes)
            behind = behind | (zmin > scene.box_cull_distance)
        umin = np.floor(uv[..., 0].min(axis=1)).astype(np.int64) - 1
        umax = np.ceil(uv[..., 0].max(axis=1)).astype(np.int64) + 2
        vmin = np.floor(uv[..., 1].min(axis=1)).astype(np.int64) - 1
        vmax = np.ceil(uv[..., 1].max(axis=1)).astype(np.int64) + 2
        for i in np.argsort(zmin, kind="stable"):  # near to far, so hidden boxes are skipped cheaply
            box = boxes[i]
            if behind[i]:
                continue
            if zmin[i] <= 1e-3 or rays_cam is not None:  # straddles the camera plane: test the whole image
                u0, u1, v0, v1 = 0, W, 0, H
            else:
                u0, u1 = max(int(umin[i]), 0), min(int(umax[i]), W)
                v0, v1 = max(int(vmin[i]), 0), min(int(vmax[i]), H)
                if u0 >= u1 or v0 >= v1:
                    continue
            sub_best = best[v0:v1, u0:u1]
            if zmin[i] > 1e-3 and sub_best.max() <= zmin[i]:
                continue  # every pixel of its rectangle already hit something nearer than the box's nearest corner
            R = box.R
            o_l = R.T @ (o - np.asarray(box.center))
            D_l = d[v0:v1, u0:u1] @ R  # row-vector form of R^T d
            tb, fb = _slab(o_l, D_l, np.asarray(box.size) / 2.0)
            closer = tb < sub_best
            sub_best[closer] = tb[closer]
            box_id[v0:v1, u0:u1][closer] = i
            face_id[v0:v1, u0:u1][closer] = fb[closer]

    # ground plane z = 0
    dz = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dz < -1e-12, -o[2] / dz, np.inf)
    dist_g = tg * np.linalg.norm(d, axis=-1)
    tg = np.where(dist_g <= scene.far_distance, tg, np.inf)
    ground = tg < best
    best = np.where(ground, tg, best)
    box_id[ground] = -1
    sky = ~np.isfinite(best)

    rgb = np.zeros((H, W, 3), dtype=np.float64)
    dist = np.where(sky, 0.0, best) * np.linalg.norm(d, axis=-1)
    sun = np.asarray(scene.sun_dir, dtype=np.float64)
    sun = sun / np.linalg.norm(sun)

    if ground.any():
        p = origin[ground] + best[ground][:, None] * d[ground]
        gcol = ground_color(scene, p, d[ground], dist[ground], pix)
        rgb[ground] = gcol * (0.55 + 0.45 * max(sun[2], 0.0))
    flat_id = box_id.ravel()
    hit_idx = np.flatnonzero(flat_id >= 0)
    if hit_idx.size:
        ids = flat_id[hit_idx]
        order = np.argsort(ids, kind="stable")
        hit_idx, ids = hit_idx[order], ids[order]
        groups = np.split(hit_idx, np.flatnonzero(np.diff(ids)) + 1)
        d_f, best_f, dist_f, face_f = d.reshape(-1, 3), best.ravel(), dist.ravel(), face_id.ravel()
        rgb_f = rgb.reshape(-1, 3)
        for g in groups:
            box = boxes[int(flat_id[g[0]])]
            R = box.R
            o_l = R.T @ (o - np.asarray(box.center))
            D_l = d_f[g] @ R
            p_l = o_l + best_f[g][:, None] * D_l
            f = face_f[g]
            n_l = _FACE_NORMALS[f]
            cos = np.abs((n_l * D_l).sum(-1)) / np.linalg.norm(D_l, axis=-1)
            fp = dist_f[g] * pix / np.maximum(cos, 0.2)
            col = _box_color(box, f, p_l, fp)
            shade = 0.55 + 0.5 * np.clip((n_l @ R.T) @ sun, 0.0, 1.0)
            rgb_f[g] = col * shade[:, None]
            if box.kind == "car" and box.tex.get("brake"):
                rgb_f[g] = _mix(rgb_f[g], BRAKE_LIGHT_RGB, _brake_lights(box, f, p_l, fp))
    if sky.any():
        rgb[sky] = sky_color(scene, d[sky])
    # distance haze towards the horizon colour
    fog = (1.0 - np.exp(-dist / scene.fog_distance))[..., None]
    rgb = np.where(sky[..., None], rgb, rgb * (1 - fog) + np.asarray(scene.sky_horizon) * fog)

    img = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    depth = np.where(sky, 0.0, best).astype(np.float32)
    return img, depth


def render_camera(scene: SceneSpec, cam, timestamp_ns: int, image_hw: tuple[int, int]):
    """Render rig camera `cam` (a rig.CameraSpec) at its exposure `timestamp_ns`, from the ego pose at that
    time. Returns (rgb uint8 (H, W, 3), depth float32 (H, W), K, T_world_ego)."""
    t = scene.time_s(timestamp_ns)
    T_road_ego = scene.trajectory.T_road_ego(t)
    K = cam.K(image_hw)
    rgb, depth = render_view(scene, K, T_road_ego @ cam.T_ego_cam, image_hw, t)
    return rgb, depth, K, scene.trajectory.T_world_ego(t)
