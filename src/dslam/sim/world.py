"""The procedural city: ground height field, roads, buildings, trees, parked cars, sky and light.

:func:`build_world` turns routes and a seed into a :class:`World`: flat arrays that the ray
caster in :mod:`dslam.sim._kernel` reads. Everything is a deterministic function of
``(routes, seed)``: the roads follow every route in full (or the streets a grid route carries),
so a frame range of a long route sees exactly the city that the whole route sees.

Geometry (world frame, y down):

* ground: ``y = h(x, z)``, bilinear over a raster of :data:`CELL_M` cells. Its heights come from
  points known to be on the ground (for a KITTI route: :data:`~dslam.sim.routes.CAMERA_HEIGHT_M`
  below each pose), taken from the nearest such point and smoothed (lightly near the route,
  strongly away from it), so the camera rides 1.65 m above the road on hilly routes too.
* roads: centrelines (polylines in x, z); around each, asphalt of half width ``w``, a parking
  strip, a kerb stone, a sidewalk; grass or earth beyond. Lane markings, and zebra crossings
  at junctions (where the nearest centrelines of two pieces cross at an angle).
* buildings (yawed boxes, floors of windows, brick / plaster / concrete), trees (cylinder trunk,
  ellipsoid crown), parked cars (two boxes), placed beside the roads and never on them: every
  footprint point keeps its distance from every road centreline and from every route position.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from dslam.sim import _kernel as K
from dslam.sim.routes import CAMERA_HEIGHT_M, Route

__all__ = ["CELL_M", "MAX_DEPTH_M", "World", "build_world"]

#: Side of the square cells of the ray caster's grid and of the ground raster.
CELL_M = 4.0
#: Rays end here; beyond it there is only haze (below the 255.996 m of the KITTI depth PNG).
MAX_DEPTH_M = 250.0
#: Objects are placed only within this distance of some route position.
OBJECT_RADIUS_M = 220.0


@dataclass(frozen=True)
class World:
    """Arrays of one procedural world, as the ray caster reads them (see :mod:`dslam.sim._kernel`).

    Attributes:
        grid_x0, grid_z0: world (x, z) of the grid's corner; cell (i, j) covers
            ``[x0 + i * cell, x0 + (i + 1) * cell) x [z0 + j * cell, ...)``.
        cell: cell side (m).
        heights: (nz + 1, nx + 1) ground y at the grid nodes (node (i, j) is ``heights[j, i]``).
        cell_top: (nz * nx,) smallest y (highest point) of anything in each cell.
        block_top: (ceil(nz / BLOCK) * ceil(nx / BLOCK),) the same over blocks of BLOCK x BLOCK cells.
        prims: (P, N_PRIM_COLS) primitives; cell_prim_start (nz * nx + 1,) and cell_prims
            index them per cell (CSR).
        segs: (S, N_SEG_COLS) road centreline segments; cell_seg_start, cell_segs per cell.
        look: (N_LOOK,) light, sky, road widths and ground palette.
        seed: the seed it was built with.
        counts: number of buildings, trees, cars, road pieces.
    """

    grid_x0: float
    grid_z0: float
    cell: float
    heights: np.ndarray
    cell_top: np.ndarray
    block_top: np.ndarray
    prims: np.ndarray
    cell_prim_start: np.ndarray
    cell_prims: np.ndarray
    segs: np.ndarray
    cell_seg_start: np.ndarray
    cell_segs: np.ndarray
    look: np.ndarray
    seed: int
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def road_half_width(self) -> float:
        return float(self.look[K.L_ROAD_HALF])

    def ground_y(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """World y of the ground under (x, z) (arrays of one shape): the same bilinear patches the caster intersects."""
        return _bilinear(self.heights, self.grid_x0, self.grid_z0, self.cell, x, z)

    def kernel_args(self) -> tuple:
        """The world's arguments of :func:`dslam.sim._kernel.render_views`, in order."""
        return (
            self.grid_x0, self.grid_z0, self.cell, self.heights, self.cell_top, self.block_top,
            float(self.cell_top.min()),
            self.cell_prim_start, self.cell_prims, self.prims,
            self.cell_seg_start, self.cell_segs, self.segs,
            self.look,
        )


def _bilinear(heights: np.ndarray, x0: float, z0: float, cell: float, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of node heights (nz + 1, nx + 1) at world (x, z), clamped to the grid."""
    x = np.asarray(x, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    nz, nx = heights.shape[0] - 1, heights.shape[1] - 1
    fx = (x - x0) / cell
    fz = (z - z0) / cell
    ix = np.clip(np.floor(fx).astype(np.int64), 0, nx - 1)
    iz = np.clip(np.floor(fz).astype(np.int64), 0, nz - 1)
    u = fx - ix
    v = fz - iz
    h = heights
    return h[iz, ix] * (1 - u) * (1 - v) + h[iz, ix + 1] * u * (1 - v) + h[iz + 1, ix] * (1 - u) * v + h[iz + 1, ix + 1] * u * v


# ------------------------------------------------------------------------------------------
# Appearance

_CAR_COLOURS = np.array(
    [[0.7, 0.7, 0.7], [0.04, 0.04, 0.045], [0.4, 0.41, 0.43], [0.2, 0.2, 0.21], [0.06, 0.12, 0.3],
     [0.45, 0.05, 0.04], [0.08, 0.16, 0.1], [0.45, 0.38, 0.28], [0.75, 0.74, 0.7], [0.12, 0.2, 0.35]]
)
_BRICK_COLOURS = np.array([[0.38, 0.14, 0.08], [0.45, 0.22, 0.12], [0.3, 0.12, 0.09], [0.5, 0.33, 0.2]])
_PLASTER_COLOURS = np.array(
    [[0.62, 0.58, 0.5], [0.7, 0.64, 0.48], [0.55, 0.55, 0.55], [0.62, 0.5, 0.4], [0.5, 0.55, 0.5],
     [0.72, 0.7, 0.66], [0.6, 0.45, 0.3], [0.45, 0.5, 0.58]]
)
_CONCRETE_COLOURS = np.array([[0.42, 0.42, 0.4], [0.5, 0.49, 0.46], [0.36, 0.37, 0.38]])


def _make_look(rng: np.random.Generator, road_half: float) -> np.ndarray:
    look = np.zeros(K.N_LOOK)
    elevation = np.radians(rng.uniform(22.0, 62.0))
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    look[K.L_SUN : K.L_SUN + 3] = [np.cos(elevation) * np.sin(azimuth), -np.sin(elevation), np.cos(elevation) * np.cos(azimuth)]
    warmth = rng.uniform(0.0, 1.0)
    sun = np.array([1.0, 0.93 - 0.06 * warmth, 0.82 - 0.12 * warmth]) * rng.uniform(2.2, 2.8)
    look[K.L_SUN_RGB : K.L_SUN_RGB + 3] = sun
    look[K.L_AMB_RGB : K.L_AMB_RGB + 3] = np.array([0.62, 0.7, 0.85]) * rng.uniform(0.7, 1.0)
    haze = rng.uniform(0.0, 1.0)
    look[K.L_ZENITH_RGB : K.L_ZENITH_RGB + 3] = np.array([0.18, 0.32, 0.7]) * (1 - 0.5 * haze) + 0.4 * haze
    look[K.L_HORIZON_RGB : K.L_HORIZON_RGB + 3] = np.array([0.7, 0.76, 0.85]) * (0.9 + 0.2 * haze)
    look[K.L_EXPOSURE] = rng.uniform(1.0, 1.5)
    look[K.L_TEX_SEED] = float(rng.integers(1, 2**20))
    grey = rng.uniform(0.08, 0.14)
    look[K.L_ASPHALT_RGB : K.L_ASPHALT_RGB + 3] = grey * np.array([1.0, 1.0, 1.02 + 0.05 * rng.random()])
    look[K.L_PARKING_RGB : K.L_PARKING_RGB + 3] = grey * rng.uniform(0.85, 1.3) * np.array([1.0, 0.98, 0.96])
    look[K.L_KERB_RGB : K.L_KERB_RGB + 3] = rng.uniform(0.35, 0.5)
    walk = rng.uniform(0.22, 0.38)
    look[K.L_WALK_RGB : K.L_WALK_RGB + 3] = walk * np.array([1.0, 0.97, 0.92 + 0.1 * rng.random()])
    look[K.L_VERGE_RGB : K.L_VERGE_RGB + 3] = np.array([0.09, 0.16, 0.05]) * rng.uniform(0.8, 1.3)
    look[K.L_VERGE2_RGB : K.L_VERGE2_RGB + 3] = np.array([0.2, 0.17, 0.12]) * rng.uniform(0.8, 1.3)
    look[K.L_PAINT] = rng.uniform(0.55, 0.8)
    look[K.L_ROAD_HALF] = road_half
    look[K.L_PARKING_W] = rng.uniform(2.2, 2.6)
    look[K.L_KERB_W] = 0.25
    look[K.L_WALK_W] = rng.uniform(2.5, 4.0)
    look[K.L_HAZE_START] = rng.uniform(40.0, 80.0)
    look[K.L_MAX_DEPTH] = MAX_DEPTH_M
    look[K.L_CLOUDS] = rng.uniform(0.0, 0.7)
    look[K.L_DASH_PERIOD] = rng.choice([9.0, 12.0])
    look[K.L_DASH_LEN] = look[K.L_DASH_PERIOD] / 3.0
    return look


# ------------------------------------------------------------------------------------------
# Roads


def _resample(xz: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` metres of arc length along a polyline, and their arc lengths."""
    seg = np.linalg.norm(np.diff(xz, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    xz = xz[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xz, axis=0), axis=1))])
    if s[-1] < step:
        return xz[[0, -1]] if len(xz) > 1 else xz, s[[0, -1]] if len(xz) > 1 else s
    q = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(q, s, xz[:, 0]), np.interp(q, s, xz[:, 1])], axis=1), q


def _simplify(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Douglas-Peucker: the vertices of ``points`` (M, 2) needed to stay within ``tolerance``."""
    keep = np.zeros(len(points), dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, len(points) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = points[i], points[j]
        ab = b - a
        length = np.linalg.norm(ab)
        rel = points[i + 1 : j] - a
        if length < 1e-9:
            dist = np.linalg.norm(rel, axis=1)
        else:
            dist = np.abs(rel[:, 0] * ab[1] - rel[:, 1] * ab[0]) / length
        k = int(np.argmax(dist))
        if dist[k] > tolerance:
            m = i + 1 + k
            keep[m] = True
            stack += [(i, m), (m, j)]
    return points[keep]


def _streets_from_routes(routes: list[Route], lane_offset: float, merge_radius: float) -> list[np.ndarray]:
    """Road centrelines of driven routes: each path shifted ``lane_offset`` to its left (the car keeps
    right), re-driven stretches merged into the first pass (so a revisited street is one street).
    """
    points = []
    route_id = []
    arc = []
    for k, route in enumerate(routes):
        xz = route.positions_xyz[:, [0, 2]]
        if len(xz) < 2:
            continue
        p, s = _resample(xz, 2.0)
        if len(p) < 2:
            continue
        tangent = np.gradient(p, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        right = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
        points.append(p - lane_offset * right)
        route_id.append(np.full(len(p), k))
        arc.append(s)
    if not points:
        return []
    pts = np.concatenate(points)
    rid = np.concatenate(route_id)
    arc_s = np.concatenate(arc)
    tree = cKDTree(pts)
    neighbours = tree.query_ball_point(pts, merge_radius)
    kept = np.zeros(len(pts), dtype=bool)
    for i in range(len(pts)):
        dup = False
        for j in neighbours[i]:
            if j < i and kept[j] and (rid[j] != rid[i] or abs(arc_s[i] - arc_s[j]) > 4.0 * merge_radius):
                dup = True
                break
        kept[i] = not dup
    streets = []
    i = 0
    n = len(pts)
    while i < n:
        if not kept[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and kept[j + 1] and rid[j + 1] == rid[i]:
            j += 1
        # one extra point at each end joins the piece to the road it branches from
        a = i - 1 if i > 0 and rid[i - 1] == rid[i] else i
        b = j + 1 if j + 1 < n and rid[j + 1] == rid[i] else j
        if b > a:
            streets.append(pts[a : b + 1])
        i = j + 1
    return streets


def _segments(streets: list[np.ndarray]) -> np.ndarray:
    """(S, N_SEG_COLS) segment table of the simplified street polylines."""
    rows = []
    for piece, line in enumerate(streets):
        line = _simplify(np.asarray(line, dtype=np.float64), 0.05)
        s0 = 0.0
        for a, b in zip(line[:-1], line[1:]):
            length = float(np.linalg.norm(b - a))
            if length < 1e-6:
                continue
            d = (b - a) / length
            row = np.zeros(K.N_SEG_COLS)
            row[[K.S_AX, K.S_AZ, K.S_BX, K.S_BZ]] = [a[0], a[1], b[0], b[1]]
            row[K.S_S0] = s0
            row[K.S_PIECE] = piece
            row[[K.S_DX, K.S_DZ]] = d
            row[K.S_LEN] = length
            rows.append(row)
            s0 += length
    return np.array(rows).reshape(-1, K.N_SEG_COLS)


# ------------------------------------------------------------------------------------------
# Terrain


def _terrain(
    ground_xyz: np.ndarray, route_xz: np.ndarray, x0: float, z0: float, nx: int, nz: int, cell: float
) -> np.ndarray:
    """(nz + 1, nx + 1) ground y at the nodes.

    Near the ground points: their Gaussian-weighted mean (sigma 2.5 m), which keeps a sloping
    road's height exactly. Away from them: the nearest point's height smoothed over 24 m, so
    separate streets at different heights meet gently. Blended between 6 and 10 m.
    """
    gx, gz = np.meshgrid(x0 + cell * np.arange(nx + 1), z0 + cell * np.arange(nz + 1))
    nodes = np.stack([gx.ravel(), gz.ravel()], axis=1)
    tree = cKDTree(ground_xyz[:, [0, 2]])
    nearest_d, nearest = tree.query(nodes)
    raw = ground_xyz[nearest, 1].reshape(gx.shape)
    far = ndimage.gaussian_filter(raw, 24.0 / cell, mode="nearest").ravel()
    sigma = 2.5
    close = np.flatnonzero(nearest_d < 10.0)
    dist, idx = tree.query(nodes[close], k=48, distance_upper_bound=3.0 * sigma)
    weight = np.where(np.isfinite(dist), np.exp(-0.5 * (np.where(np.isfinite(dist), dist, 0.0) / sigma) ** 2), 0.0)
    heights = ground_xyz[np.minimum(idx, len(ground_xyz) - 1), 1]
    total = weight.sum(axis=1)
    local = np.where(total > 1e-6, (weight * heights).sum(axis=1) / np.maximum(total, 1e-12), far[close])
    out = far.copy()
    blend = np.clip((nearest_d[close] - 6.0) / 4.0, 0.0, 1.0)
    out[close] = local * (1.0 - blend) + far[close] * blend
    return out.reshape(gx.shape)


# ------------------------------------------------------------------------------------------
# Object placement


class _Placer:
    """Places objects beside the roads, keeping clear of roads, routes and one another."""

    def __init__(self, world_ground, streets, route_xz, rng, look, x0, z0, extent_x, extent_z):
        self.ground_y = world_ground
        self.rng = rng
        self.look = look
        dense = [_resample(np.asarray(s, dtype=float), 0.5)[0] for s in streets]
        self.road_tree = cKDTree(np.concatenate(dense))
        self.route_tree = cKDTree(route_xz)
        self.occ_x0 = x0
        self.occ_z0 = z0
        self.occupied = np.zeros((int(extent_z) + 2, int(extent_x) + 2), dtype=bool)
        self.prims: list[np.ndarray] = []
        self.counts = {"buildings": 0, "trees": 0, "cars": 0}

    # -- helpers
    def _occ_index(self, pts):
        ix = np.floor(pts[:, 0] - self.occ_x0).astype(np.int64)
        iz = np.floor(pts[:, 1] - self.occ_z0).astype(np.int64)
        inside = (ix >= 0) & (iz >= 0) & (ix < self.occupied.shape[1]) & (iz < self.occupied.shape[0])
        return ix, iz, inside

    def free(self, pts: np.ndarray, road_clear: float, route_clear: float) -> bool:
        ix, iz, inside = self._occ_index(pts)
        if not inside.all() or self.occupied[iz, ix].any():
            return False
        if self.road_tree.query(pts, distance_upper_bound=road_clear)[0].min() < road_clear:
            return False
        return bool(self.route_tree.query(pts, distance_upper_bound=route_clear)[0].min() >= route_clear)

    def occupy(self, pts: np.ndarray) -> None:
        ix, iz, inside = self._occ_index(pts)
        self.occupied[iz[inside], ix[inside]] = True

    @staticmethod
    def rect_points(centre, along, across, half_a, half_c, step=0.5):
        ua = np.linspace(-half_a, half_a, max(2, int(np.ceil(2 * half_a / step)) + 1))
        uc = np.linspace(-half_c, half_c, max(2, int(np.ceil(2 * half_c / step)) + 1))
        a, c = np.meshgrid(ua, uc)
        return centre + a.reshape(-1, 1) * along + c.reshape(-1, 1) * across

    def _box(self, centre, along, half_a, half_c, y_top, y_bot, base_y, mat, rgb, p0=0.0, p1=0.0):
        row = np.zeros(K.N_PRIM_COLS)
        row[K.P_KIND] = K.BOX
        row[K.P_CX], row[K.P_CZ] = centre
        row[K.P_CY] = base_y
        row[K.P_A] = half_a
        row[K.P_C] = half_c
        row[K.P_COS], row[K.P_SIN] = along
        row[K.P_YTOP] = y_top
        row[K.P_YBOT] = y_bot
        row[K.P_MAT] = mat
        row[K.P_R : K.P_BL + 1] = rgb
        row[K.P_SEED] = self.rng.random()
        row[K.P_P0] = p0
        row[K.P_P1] = p1
        self.prims.append(row)

    # -- objects
    def building(self, centre, along, across, half_a, half_c, walk_outer) -> bool:
        pts = self.rect_points(centre, along, across, half_a, half_c, 1.0)
        if not self.free(pts, walk_outer, 5.0):
            return False
        rng = self.rng
        corners = self.rect_points(centre, along, across, half_a, half_c, 2.0 * max(half_a, half_c))
        ground = self.ground_y(corners[:, 0], corners[:, 1])
        floors = int(rng.integers(2, 8))
        floor_h = rng.uniform(2.9, 3.4)
        height = floors * floor_h + rng.uniform(0.3, 1.2)
        kind = rng.choice([K.MAT_BRICK, K.MAT_PLASTER, K.MAT_CONCRETE], p=[0.3, 0.5, 0.2])
        palette = {K.MAT_BRICK: _BRICK_COLOURS, K.MAT_PLASTER: _PLASTER_COLOURS, K.MAT_CONCRETE: _CONCRETE_COLOURS}[kind]
        rgb = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15, size=3) ** 0.3
        base = float(np.mean(ground))
        self._box(
            centre, along, half_a, half_c, float(ground.min()) - height, float(ground.max()) + 3.0, base,
            kind, rgb, rng.uniform(2.3, 3.6), floor_h,
        )
        self.occupy(self.rect_points(centre, along, across, half_a + 0.3, half_c + 0.3, 0.5))
        self.counts["buildings"] += 1
        return True

    def car(self, centre, along, across, road_half) -> bool:
        rng = self.rng
        half_a = rng.uniform(2.05, 2.4)
        half_c = rng.uniform(0.85, 0.95)
        pts = self.rect_points(centre, along, across, half_a, half_c, 0.5)
        if not self.free(pts, road_half - 0.05, 2.0):
            return False
        ground = self.ground_y(pts[:, 0], pts[:, 1])
        g_hi, g_lo = float(ground.min()), float(ground.max())
        rgb = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] * rng.uniform(0.9, 1.1)
        body_h = rng.uniform(0.95, 1.1)
        cabin_h = rng.uniform(0.45, 0.6)
        self._box(centre, along, half_a, half_c, g_hi - body_h, g_lo + 0.3, g_lo, K.MAT_CAR_BODY, rgb)
        shift = rng.uniform(-0.3, 0.1) * half_a
        self._box(
            centre + shift * along, along, half_a * rng.uniform(0.5, 0.62), half_c * 0.9,
            g_hi - body_h - cabin_h, g_hi - body_h + 0.01, g_lo, K.MAT_CAR_CABIN, rgb,
        )
        self.occupy(pts)
        self.counts["cars"] += 1
        return True

    def tree(self, trunk_xz, road_clear) -> bool:
        rng = self.rng
        trunk_r = rng.uniform(0.14, 0.25)
        if not self.free(trunk_xz[None], road_clear, 3.0):
            return False
        crown_r = rng.uniform(1.6, 2.8)
        ring = np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], axis=1)
        while crown_r >= 1.2:
            pts = trunk_xz + crown_r * ring
            ix, iz, inside = self._occ_index(pts)
            clear = inside.all() and not self.occupied[iz, ix].any()
            if clear and self.route_tree.query(pts)[0].min() >= 1.8:
                break
            crown_r -= 0.3
        else:
            return False
        g = float(self.ground_y(np.array([trunk_xz[0]]), np.array([trunk_xz[1]]))[0])
        crown_ry = rng.uniform(1.8, 3.2)
        crown_y = g - (rng.uniform(2.8, 3.6) + crown_ry)
        leaves = np.array([0.07, 0.13, 0.04]) * rng.uniform(0.7, 1.3, size=3) ** 0.5
        bark = np.array([0.16, 0.12, 0.09]) * rng.uniform(0.8, 1.2)
        row = np.zeros(K.N_PRIM_COLS)
        row[K.P_KIND] = K.CYLINDER
        row[K.P_CX], row[K.P_CZ] = trunk_xz
        row[K.P_CY] = g
        row[K.P_A] = trunk_r
        row[K.P_YTOP] = crown_y
        row[K.P_YBOT] = g + 0.5
        row[K.P_MAT] = K.MAT_BARK
        row[K.P_R : K.P_BL + 1] = bark
        row[K.P_SEED] = rng.random()
        self.prims.append(row)
        row = np.zeros(K.N_PRIM_COLS)
        row[K.P_KIND] = K.ELLIPSOID
        row[K.P_CX], row[K.P_CZ] = trunk_xz
        row[K.P_CY] = crown_y
        row[K.P_A] = crown_r
        row[K.P_B] = crown_ry
        row[K.P_C] = crown_r * rng.uniform(0.85, 1.15)
        row[K.P_MAT] = K.MAT_LEAVES
        row[K.P_R : K.P_BL + 1] = leaves
        row[K.P_SEED] = rng.random()
        self.prims.append(row)
        self.occupy((trunk_xz + 0.6 * ring))
        self.counts["trees"] += 1
        return True


class _Street:
    """A street polyline resampled every metre: points, unit tangents, arc lengths, and which
    points lie near some route (objects go only there)."""

    def __init__(self, line: np.ndarray, route_tree: cKDTree):
        self.pts, self.s = _resample(np.asarray(line, dtype=float), 1.0)
        tangent = np.gradient(self.pts, axis=0) if len(self.pts) > 1 else np.array([[1.0, 0.0]])
        self.tangent = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        dist = route_tree.query(self.pts, distance_upper_bound=OBJECT_RADIUS_M)[0]
        self.near_route = dist < OBJECT_RADIUS_M

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: float, side: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Point, tangent, outward normal on ``side`` (+1 right, -1 left) at arc length s; near a route?"""
        k = min(int(np.searchsorted(self.s, s)), len(self.pts) - 1)
        t = self.tangent[k]
        return self.pts[k], t, side * np.array([t[1], -t[0]]), bool(self.near_route[k])


def _populate(placer: _Placer, streets: list[np.ndarray], look: np.ndarray, rng: np.random.Generator) -> None:
    """Buildings, then trees, then parked cars along both sides of every street near a route."""
    w = look[K.L_ROAD_HALF]
    pk = look[K.L_PARKING_W]
    kb = look[K.L_KERB_W]
    walk_outer = w + pk + kb + look[K.L_WALK_W]
    tree_density = rng.uniform(0.4, 0.9)
    car_density = rng.uniform(0.4, 0.85)

    def building(street: _Street, s: float, side: float) -> float:
        if rng.random() < 0.08:
            return rng.uniform(8.0, 25.0)  # an open lot
        front = rng.uniform(8.0, 24.0)
        depth = rng.uniform(8.0, 16.0)
        p, t, n, _ = street.at(s + front / 2, side)
        centre = p + n * (walk_outer + rng.uniform(0.3, 2.5) + depth / 2)
        ok = placer.building(centre, t, n, front / 2, depth / 2, walk_outer - 0.2)
        return front + rng.uniform(0.0, 3.0) if ok else 3.0

    def tree(street: _Street, s: float, side: float) -> float:
        if rng.random() < tree_density:
            p, _, n, _ = street.at(s, side)
            placer.tree(p + n * (w + pk + kb + 0.7), w + pk + kb + 0.3)
        return rng.uniform(7.0, 14.0)

    def car(street: _Street, s: float, side: float) -> float:
        if rng.random() > car_density:
            return rng.uniform(6.0, 20.0)
        p, t, n, _ = street.at(s, side)
        ok = placer.car(p + n * (w + pk / 2), t, n, w)
        return rng.uniform(5.0, 10.0) if ok else 2.0

    lines = [_Street(line, placer.route_tree) for line in streets]
    for place in (building, tree, car):
        for street in lines:
            if len(street.pts) < 2 or not street.near_route.any():
                continue
            for side in (1.0, -1.0):
                s = rng.uniform(0.0, 8.0)
                while s < street.length:
                    if not street.at(s, side)[3]:
                        s += 5.0
                        continue
                    s += place(street, s, side)


# ------------------------------------------------------------------------------------------
# Cell lists


def _csr(cells: np.ndarray, items: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((items, cells))
    cells = cells[order]
    items = items[order]
    start = np.zeros(n_cells + 1, dtype=np.int64)
    np.add.at(start, cells + 1, 1)
    return np.cumsum(start), items.astype(np.int64)


def _bin_prims(prims, x0, z0, cell, nx, nz):
    cells, items = [], []
    for j, p in enumerate(prims):
        kind = int(p[K.P_KIND])
        if kind == K.BOX:
            ex = abs(p[K.P_COS]) * p[K.P_A] + abs(p[K.P_SIN]) * p[K.P_C]
            ez = abs(p[K.P_SIN]) * p[K.P_A] + abs(p[K.P_COS]) * p[K.P_C]
        elif kind == K.CYLINDER:
            ex = ez = p[K.P_A]
        else:
            ex, ez = p[K.P_A], p[K.P_C]
        i0 = max(0, int(np.floor((p[K.P_CX] - ex - x0) / cell)))
        i1 = min(nx - 1, int(np.floor((p[K.P_CX] + ex - x0) / cell)))
        k0 = max(0, int(np.floor((p[K.P_CZ] - ez - z0) / cell)))
        k1 = min(nz - 1, int(np.floor((p[K.P_CZ] + ez - z0) / cell)))
        if i1 < i0 or k1 < k0:
            continue
        ii, kk = np.meshgrid(np.arange(i0, i1 + 1), np.arange(k0, k1 + 1))
        cells.append((kk * nx + ii).ravel())
        items.append(np.full(ii.size, j))
    if not cells:
        return np.zeros(nx * nz + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return _csr(np.concatenate(cells), np.concatenate(items), nx * nz)


def _bin_segments(segs, reach, x0, z0, cell, nx, nz):
    """Cells within ``reach`` of each segment (tested from the cell centre, with its half diagonal)."""
    cells, items = [], []
    half_diag = cell * np.sqrt(0.5)
    for j, sg in enumerate(segs):
        ax, az, bx, bz = sg[K.S_AX], sg[K.S_AZ], sg[K.S_BX], sg[K.S_BZ]
        i0 = max(0, int(np.floor((min(ax, bx) - reach - x0) / cell)))
        i1 = min(nx - 1, int(np.floor((max(ax, bx) + reach - x0) / cell)))
        k0 = max(0, int(np.floor((min(az, bz) - reach - z0) / cell)))
        k1 = min(nz - 1, int(np.floor((max(az, bz) + reach - z0) / cell)))
        if i1 < i0 or k1 < k0:
            continue
        ii, kk = np.meshgrid(np.arange(i0, i1 + 1), np.arange(k0, k1 + 1))
        cxs = x0 + (ii + 0.5) * cell - ax
        czs = z0 + (kk + 0.5) * cell - az
        along = np.clip(cxs * sg[K.S_DX] + czs * sg[K.S_DZ], 0.0, sg[K.S_LEN])
        dist = np.hypot(cxs - along * sg[K.S_DX], czs - along * sg[K.S_DZ])
        hit = dist <= reach + half_diag
        cells.append((kk * nx + ii)[hit])
        items.append(np.full(int(hit.sum()), j))
    if not cells:
        return np.zeros(nx * nz + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return _csr(np.concatenate(cells), np.concatenate(items), nx * nz)


# ------------------------------------------------------------------------------------------


def build_world(routes: Route | list[Route], seed: int = 0) -> World:
    """The city around ``routes`` for ``seed``: same inputs, same world (geometry and appearance).

    Roads run along every route in full (a KITTI route: the driven path, shifted half a lane to
    the left, revisits merged), or along the streets the routes carry (grid routes). The seed
    chooses the road widths, the buildings, trees and cars, the materials, the sun, the sky and
    the exposure.
    """
    routes = [routes] if isinstance(routes, Route) else list(routes)
    if not routes:
        raise ValueError("build_world needs at least one route")
    rng = np.random.default_rng([int(seed), 0x57524C44])
    widths = {r.road_half_width for r in routes if r.road_half_width is not None}
    if len(widths) > 1:
        raise ValueError(f"routes disagree on the road half width: {sorted(widths)}")
    road_half = widths.pop() if widths else float(rng.uniform(4.0, 5.5))
    look = _make_look(rng, road_half)

    route_xz = np.concatenate([r.positions_xyz[:, [0, 2]] for r in routes])
    carried = [s for r in routes for s in r.streets]
    if carried:
        # grid routes all carry the same streets: keep one copy of each
        unique = {np.asarray(s, dtype=np.float64).tobytes(): np.asarray(s, dtype=np.float64) for s in carried}
        streets = list(unique.values())
    else:
        streets = _streets_from_routes(routes, road_half / 2, merge_radius=road_half)

    margin = MAX_DEPTH_M + 2 * CELL_M
    lo = route_xz.min(axis=0) - margin
    hi = route_xz.max(axis=0) + margin
    x0, z0 = np.floor(lo / CELL_M) * CELL_M
    nx = int(np.ceil((hi[0] - x0) / CELL_M))
    nz = int(np.ceil((hi[1] - z0) / CELL_M))
    planned = [r.ground_y_fn for r in routes if r.ground_y_fn is not None]
    if planned:
        gx, gz = np.meshgrid(x0 + CELL_M * np.arange(nx + 1), z0 + CELL_M * np.arange(nz + 1))
        heights = np.asarray(planned[0](gx, gz), dtype=np.float64)
    else:
        ground_xyz = np.concatenate([r.positions_xyz for r in routes]) + np.array([0.0, CAMERA_HEIGHT_M, 0.0])
        heights = _terrain(ground_xyz, route_xz, float(x0), float(z0), nx, nz, CELL_M)

    def ground_fn(x, z):
        return _bilinear(heights, float(x0), float(z0), CELL_M, x, z)

    placer = _Placer(ground_fn, streets, route_xz, rng, look, float(x0), float(z0), nx * CELL_M, nz * CELL_M)
    _populate(placer, streets, look, rng)
    prims = np.array(placer.prims).reshape(-1, K.N_PRIM_COLS)
    segs = _segments(streets)

    prim_start, prim_items = _bin_prims(prims, float(x0), float(z0), CELL_M, nx, nz)
    reach = look[K.L_ROAD_HALF] + look[K.L_PARKING_W] + look[K.L_KERB_W] + look[K.L_WALK_W] + 0.5
    seg_start, seg_items = _bin_segments(segs, reach, float(x0), float(z0), CELL_M, nx, nz)

    top = np.minimum(np.minimum(heights[:-1, :-1], heights[:-1, 1:]), np.minimum(heights[1:, :-1], heights[1:, 1:]))
    cell_top = top.ravel().copy()
    if len(prims):
        prim_top = np.where(
            prims[:, K.P_KIND] == K.ELLIPSOID, prims[:, K.P_CY] - prims[:, K.P_B], prims[:, K.P_YTOP]
        )
        counts = np.diff(prim_start)
        cell_of_item = np.repeat(np.arange(nx * nz), counts)
        np.minimum.at(cell_top, cell_of_item, prim_top[prim_items])
    nbz, nbx = -(-nz // K.BLOCK), -(-nx // K.BLOCK)
    padded = np.full((nbz * K.BLOCK, nbx * K.BLOCK), np.inf)
    padded[:nz, :nx] = cell_top.reshape(nz, nx)
    block_top = padded.reshape(nbz, K.BLOCK, nbx, K.BLOCK).min(axis=(1, 3)).ravel()
    counts = dict(placer.counts)
    counts["road_pieces"] = len(streets)
    return World(
        grid_x0=float(x0), grid_z0=float(z0), cell=CELL_M, heights=np.ascontiguousarray(heights),
        cell_top=cell_top, block_top=block_top, prims=np.ascontiguousarray(prims), cell_prim_start=prim_start, cell_prims=prim_items,
        segs=np.ascontiguousarray(segs), cell_seg_start=seg_start, cell_segs=seg_items, look=look,
        seed=int(seed), counts=counts,
    )
