"""The numba ray caster: one ray per pixel through a 2-D grid of cells over the ground plane.

World frame: KITTI's (x right, y *down*, z forward at the first frame); the ground is a height
field ``y = h(x, z)`` and "above the ground" means a smaller y. Every jitted function uses
``error_model='numpy'`` and ``cache=True`` and no ``fastmath``, so a render is a deterministic
function of its inputs on one machine.

Rays are ``o + t * d`` with ``d = R_world_from_cam @ ((u - cx) / fx, (v - cy) / fy, 1)``: the ray
has ``z_cam = 1``, so the hit parameter ``t`` *is* the z-depth of the hit in that camera.

Appearance is a function of the hit point and its normal only (textures of the 3-D point,
Lambertian sun + ambient), and the sky a function of the ray direction only, so both eyes of a
stereo pair see the same colour at the same world point. Texture octaves and stripe patterns are
box-filtered over each pixel's footprint on the surface, so distant surfaces average out instead
of flickering.

Layouts of the arrays (columns named by the constants below) are built in :mod:`dslam.sim.world`.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba.core import cgutils, types
from numba.extending import intrinsic

_JIT = dict(cache=True, error_model="numpy", nogil=True)

# Primitive kinds.
BOX = 0
CYLINDER = 1
ELLIPSOID = 2

# Columns of the primitive table ``prims`` (P, N_PRIM_COLS).
P_KIND = 0
P_CX = 1  # centre x
P_CY = 2  # box: ground level y at the base (floors count from it); ellipsoid: centre y
P_CZ = 3  # centre z
P_A = 4  # box: half extent along local x; cylinder: radius; ellipsoid: radius in x
P_B = 5  # ellipsoid: radius in y
P_C = 6  # box: half extent along local z; ellipsoid: radius in z
P_COS = 7  # box yaw: local x axis is (cos, 0, sin) in the world
P_SIN = 8
P_YTOP = 9  # box / cylinder: smallest y (the top, y is down)
P_YBOT = 10  # box / cylinder: largest y (the bottom, below the ground)
P_MAT = 11
P_R = 12  # base colour (linear RGB)
P_G = 13
P_BL = 14
P_SEED = 15  # per-object random number in [0, 1)
P_P0 = 16  # material parameter 0 (facade: window column spacing)
P_P1 = 17  # material parameter 1 (facade: floor height)
N_PRIM_COLS = 18

# Materials.
MAT_BRICK = 1
MAT_PLASTER = 2
MAT_CONCRETE = 3
MAT_CAR_BODY = 4
MAT_CAR_CABIN = 5
MAT_BARK = 6
MAT_LEAVES = 7

# Columns of the road segment table ``segs`` (S, N_SEG_COLS): road centrelines in the xz plane.
S_AX = 0
S_AZ = 1
S_BX = 2
S_BZ = 3
S_S0 = 4  # arc length of the piece at a
S_PIECE = 5  # id of the polyline the segment belongs to
S_DX = 6  # unit direction a -> b
S_DZ = 7
S_LEN = 8
N_SEG_COLS = 9

# Entries of the appearance vector ``look``.
L_SUN = 0  # 3: unit vector towards the sun (world frame, y down: the sun has a negative y)
L_SUN_RGB = 3  # 3
L_AMB_RGB = 6  # 3: ambient light from the sky hemisphere
L_ZENITH_RGB = 9  # 3
L_HORIZON_RGB = 12  # 3
L_EXPOSURE = 15
L_TEX_SEED = 16
L_ASPHALT_RGB = 17  # 3
L_PARKING_RGB = 20  # 3
L_KERB_RGB = 23  # 3
L_WALK_RGB = 26  # 3
L_VERGE_RGB = 29  # 3
L_VERGE2_RGB = 32  # 3
L_PAINT = 35  # grey level of lane paint
L_ROAD_HALF = 36  # asphalt half width (m)
L_PARKING_W = 37  # parking strip width (m)
L_KERB_W = 38
L_WALK_W = 39
L_HAZE_START = 40  # distance (m) where aerial haze starts
L_MAX_DEPTH = 41  # rays end here (m)
L_CLOUDS = 42  # cloud cover in [0, 1]
L_DASH_PERIOD = 43
L_DASH_LEN = 44
N_LOOK = 45

_TINY = 1e-12
_NEAR = 0.05  # near clip (m of z-depth)


# ------------------------------------------------------------------------------------------
# Borrowed arrays


@intrinsic
def _borrowed(typingctx, arr):
    """The same array (data, shape, strides) without a reference count (NULL meminfo).

    numba increments and decrements the count of every array passed to a helper function, an
    atomic operation each; with a NULL meminfo that is a test of NULL. Only for arrays whose
    owner outlives every use of the borrowed one.
    """
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        src = context.make_array(arr)(context, builder, value=args[0])
        dst = context.make_array(arr)(context, builder)
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        dst.parent = cgutils.get_null_value(dst.parent.type)
        dst.nitems = src.nitems
        dst.itemsize = src.itemsize
        dst.data = src.data
        dst.shape = src.shape
        dst.strides = src.strides
        return dst._getvalue()

    return arr(arr), codegen


# ------------------------------------------------------------------------------------------
# Hashing, noise and filtered patterns


_HX = 0x8DA6B343  # odd 32-bit multipliers of the lattice hash
_HY = 0xD8163841
_HZ = 0xCB1AB31F
_HS = 0x165667B1


@nb.njit(**_JIT)
def _mix(h: int) -> float:
    """Uniform [0, 1) from a 32-bit lattice sum: one xorshift-multiply-xorshift round (enough to hide
    the lattice in value noise; cheap, as noise is most of a pixel's cost)."""
    h &= 0xFFFFFFFF
    h = ((h ^ (h >> 15)) * 0x2C1B3C6D) & 0xFFFFFFFF
    h ^= h >> 13
    return h * (1.0 / 4294967296.0)


@nb.njit(**_JIT)
def _hash(ix: int, iy: int, iz: int, seed: int) -> float:
    """Uniform [0, 1) from integer lattice coordinates and a seed (int64 arithmetic, no overflow
    for |coordinates| < 2**28)."""
    return _mix(ix * _HX + iy * _HY + iz * _HZ + seed * _HS)


@nb.njit(**_JIT)
def _smooth(f: float) -> float:
    return f * f * (3.0 - 2.0 * f)


@nb.njit(**_JIT)
def _vnoise2(x: float, y: float, seed: int) -> float:
    """2-D value noise in [0, 1], smooth (C1), not periodic."""
    fx = math.floor(x)
    fy = math.floor(y)
    u = _smooth(x - fx)
    v = _smooth(y - fy)
    hx = int(fx) * _HX
    hy = int(fy) * _HY + seed * _HS
    a = _mix(hx + hy)
    b = _mix(hx + _HX + hy)
    c = _mix(hx + hy + _HY)
    d = _mix(hx + _HX + hy + _HY)
    return a + (b - a) * u + (c - a) * v + (a - b - c + d) * u * v


@nb.njit(**_JIT)
def _vnoise3(x: float, y: float, z: float, seed: int) -> float:
    """3-D value noise in [0, 1]."""
    fx = math.floor(x)
    fy = math.floor(y)
    fz = math.floor(z)
    u = _smooth(x - fx)
    v = _smooth(y - fy)
    w = _smooth(z - fz)
    h = int(fx) * _HX + int(fy) * _HY + int(fz) * _HZ + seed * _HS
    c00 = _mix(h) * (1 - u) + _mix(h + _HX) * u
    c10 = _mix(h + _HY) * (1 - u) + _mix(h + _HX + _HY) * u
    c01 = _mix(h + _HZ) * (1 - u) + _mix(h + _HX + _HZ) * u
    c11 = _mix(h + _HY + _HZ) * (1 - u) + _mix(h + _HX + _HY + _HZ) * u
    return (c00 * (1 - v) + c10 * v) * (1 - w) + (c01 * (1 - v) + c11 * v) * w


@nb.njit(**_JIT)
def _octave_weight(freq: float, footprint: float) -> float:
    """1 for octaves coarser than 4 footprints, 0 finer than 2, linear between (no aliasing)."""
    w = 2.0 - 4.0 * freq * footprint
    return 0.0 if w < 0.0 else (1.0 if w > 1.0 else w)


@nb.njit(**_JIT)
def _fbm2(x: float, y: float, freq: float, octaves: int, footprint: float, seed: int) -> float:
    """Footprint-filtered fractal value noise in [0, 1] (mean 0.5); dropped octaves give their mean."""
    total = 0.0
    norm = 0.0
    amp = 1.0
    f = freq
    for k in range(octaves):
        w = _octave_weight(f, footprint)
        if w > 0.0:
            total += amp * (0.5 + w * (_vnoise2(x * f, y * f, seed + 17 * k) - 0.5))
        else:
            total += amp * 0.5
        norm += amp
        amp *= 0.5
        f *= 2.0
    return total / norm


@nb.njit(**_JIT)
def _fbm3(x: float, y: float, z: float, freq: float, octaves: int, footprint: float, seed: int) -> float:
    total = 0.0
    norm = 0.0
    amp = 1.0
    f = freq
    for k in range(octaves):
        w = _octave_weight(f, footprint)
        if w > 0.0:
            total += amp * (0.5 + w * (_vnoise3(x * f, y * f, z * f, seed + 17 * k) - 0.5))
        else:
            total += amp * 0.5
        norm += amp
        amp *= 0.5
        f *= 2.0
    return total / norm


@nb.njit(**_JIT)
def _pulse_integral(x: float, duty: float) -> float:
    """Integral from 0 to x of the pulse train that is 1 on [k, k + duty) and 0 elsewhere."""
    fl = math.floor(x)
    fr = x - fl
    return fl * duty + (fr if fr < duty else duty)


@nb.njit(**_JIT)
def _pulses(x: float, duty: float, width: float) -> float:
    """Pulse train of period 1 (1 on [k, k + duty)) box-filtered over ``width`` (period units)."""
    if width < 1e-6:
        fr = x - math.floor(x)
        return 1.0 if fr < duty else 0.0
    return (_pulse_integral(x + 0.5 * width, duty) - _pulse_integral(x - 0.5 * width, duty)) / width


@nb.njit(**_JIT)
def _band(x: float, lo: float, hi: float, width: float) -> float:
    """Indicator of ``lo <= x < hi`` box-filtered over ``width``: the covered fraction of the filter."""
    if width < 1e-6:
        return 1.0 if (x >= lo and x < hi) else 0.0
    a = x - 0.5 * width
    b = x + 0.5 * width
    overlap = (b if b < hi else hi) - (a if a > lo else lo)
    return overlap / width if overlap > 0.0 else 0.0


@nb.njit(**_JIT)
def _clamp01(x: float) -> float:
    return 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)


# ------------------------------------------------------------------------------------------
# Intersections


@nb.njit(inline="always", **_JIT)
def _hit_box(prims, j, ox, oy, oz, dx, dy, dz, tmax):
    """Entry parameter of the ray into a yawed box, or -1; the box is [-A, A] x [ytop, ybot] x [-C, C]."""
    c = prims[j, P_COS]
    s = prims[j, P_SIN]
    rx = ox - prims[j, P_CX]
    rz = oz - prims[j, P_CZ]
    lx = rx * c + rz * s
    lz = -rx * s + rz * c
    ldx = dx * c + dz * s
    ldz = -dx * s + dz * c
    t0 = _NEAR
    t1 = tmax
    a = prims[j, P_A]
    if abs(ldx) < _TINY:
        if abs(lx) > a:
            return -1.0
    else:
        inv = 1.0 / ldx
        ta = (-a - lx) * inv
        tb = (a - lx) * inv
        if ta > tb:
            ta, tb = tb, ta
        if ta > t0:
            t0 = ta
        if tb < t1:
            t1 = tb
        if t0 > t1:
            return -1.0
    cz = prims[j, P_C]
    if abs(ldz) < _TINY:
        if abs(lz) > cz:
            return -1.0
    else:
        inv = 1.0 / ldz
        ta = (-cz - lz) * inv
        tb = (cz - lz) * inv
        if ta > tb:
            ta, tb = tb, ta
        if ta > t0:
            t0 = ta
        if tb < t1:
            t1 = tb
        if t0 > t1:
            return -1.0
    if abs(dy) < _TINY:
        if oy < prims[j, P_YTOP] or oy > prims[j, P_YBOT]:
            return -1.0
    else:
        inv = 1.0 / dy
        ta = (prims[j, P_YTOP] - oy) * inv
        tb = (prims[j, P_YBOT] - oy) * inv
        if ta > tb:
            ta, tb = tb, ta
        if ta > t0:
            t0 = ta
        if tb < t1:
            t1 = tb
        if t0 > t1:
            return -1.0
    if t0 <= _NEAR:
        return -1.0  # the ray starts inside: never the case for a camera on the road
    return t0


@nb.njit(inline="always", **_JIT)
def _hit_cylinder(prims, j, ox, oy, oz, dx, dy, dz, tmax):
    """Entry parameter into a vertical cylinder's side (no caps), or -1."""
    rx = ox - prims[j, P_CX]
    rz = oz - prims[j, P_CZ]
    r = prims[j, P_A]
    a = dx * dx + dz * dz
    if a < _TINY:
        return -1.0
    b = rx * dx + rz * dz
    c = rx * rx + rz * rz - r * r
    disc = b * b - a * c
    if disc < 0.0 or c < 0.0:
        return -1.0
    t = (-b - math.sqrt(disc)) / a
    if t <= _NEAR or t >= tmax:
        return -1.0
    y = oy + t * dy
    if y < prims[j, P_YTOP] or y > prims[j, P_YBOT]:
        return -1.0
    return t


@nb.njit(inline="always", **_JIT)
def _hit_ellipsoid(prims, j, ox, oy, oz, dx, dy, dz, tmax):
    """Entry parameter into an axis-aligned ellipsoid, or -1."""
    ia = 1.0 / prims[j, P_A]
    ib = 1.0 / prims[j, P_B]
    ic = 1.0 / prims[j, P_C]
    qx = (ox - prims[j, P_CX]) * ia
    qy = (oy - prims[j, P_CY]) * ib
    qz = (oz - prims[j, P_CZ]) * ic
    ex = dx * ia
    ey = dy * ib
    ez = dz * ic
    a = ex * ex + ey * ey + ez * ez
    b = qx * ex + qy * ey + qz * ez
    c = qx * qx + qy * qy + qz * qz - 1.0
    disc = b * b - a * c
    if disc < 0.0 or c < 0.0:
        return -1.0
    t = (-b - math.sqrt(disc)) / a
    if t <= _NEAR or t >= tmax:
        return -1.0
    return t


@nb.njit(inline="always", **_JIT)
def _hit_ground_cell(h00, h10, h01, h11, u0, v0, du, dv, oy, dy, t_in, t_out):
    """First ``t`` in [t_in, t_out] where the ray reaches the bilinear ground patch, or -1.

    The patch is ``h(u, v) = h00 + (h10-h00) u + (h01-h00) v + (h00-h10-h01+h11) u v`` over the
    cell's unit square; along the ray ``u = u0 + t du``, ``v = v0 + t dv`` so ``y(t) - h(t)`` is a
    quadratic in ``t``, solved exactly. ``y`` is down, so the ray is above the ground while
    ``y < h``.
    """
    bb = h10 - h00
    cc = h01 - h00
    dd = h00 - h10 - h01 + h11
    # h(t) = k0 + k1 t + k2 t^2
    k0 = h00 + bb * u0 + cc * v0 + dd * u0 * v0
    k1 = bb * du + cc * dv + dd * (u0 * dv + v0 * du)
    k2 = dd * du * dv
    # f(t) = y(t) - h(t) = (oy - k0) + (dy - k1) t - k2 t^2 ; hit where f crosses 0 upwards
    f0 = oy - k0
    f1 = dy - k1
    f2 = -k2
    f_in = f0 + t_in * (f1 + t_in * f2)
    if f_in >= 0.0:
        return t_in if t_in > _NEAR else -1.0
    f_out = f0 + t_out * (f1 + t_out * f2)
    if abs(f2) < 1e-14:
        if f_out < 0.0 or abs(f1) < _TINY:
            return -1.0
        return -f0 / f1
    disc = f1 * f1 - 4.0 * f2 * f0
    if disc < 0.0:
        return -1.0
    sq = math.sqrt(disc)
    # numerically stable pair of roots
    q = -0.5 * (f1 + sq) if f1 >= 0.0 else -0.5 * (f1 - sq)
    r1 = q / f2
    r2 = f0 / q if abs(q) > _TINY else r1
    if r1 > r2:
        r1, r2 = r2, r1
    if r1 >= t_in and r1 <= t_out:
        return r1
    if r2 >= t_in and r2 <= t_out:
        return r2
    if f_out >= 0.0:
        return t_out  # rounding at the cell border: the sign changed inside
    return -1.0


# ------------------------------------------------------------------------------------------
# Shading


@nb.njit(inline="always", **_JIT)
def _sky(nx, ny, nz, look, out):
    """Sky colour of a unit direction (world frame, y down) into ``out``: depends on the direction only."""
    up = -ny
    e = up if up > 0.0 else 0.0
    g = math.sqrt(e)
    for k in range(3):
        out[k] = look[L_HORIZON_RGB + k] * (1.0 - g) + look[L_ZENITH_RGB + k] * g
    sx = look[L_SUN]
    sy = look[L_SUN + 1]
    sz = look[L_SUN + 2]
    cosang = nx * sx + ny * sy + nz * sz
    if cosang > 0.0:
        c8 = cosang * cosang
        c8 = c8 * c8
        c8 = c8 * c8
        c256 = c8 * c8
        c256 = c256 * c256
        c256 = c256 * c256
        c256 = c256 * c256
        c256 = c256 * c256  # cos^256: the sun's disc
        glow = 0.35 * c8 + 4.0 * c256
        for k in range(3):
            out[k] += glow * look[L_SUN_RGB + k]
    cover = look[L_CLOUDS]
    if up > 0.02 and cover > 0.0:
        # clouds on a plane 1 km up; footprint grows with 1/up^2
        px = nx / up * 1.0
        pz = nz / up * 1.0
        fp = 0.004 / (up * up)
        n = _fbm2(px, pz, 1.5, 4, fp, int(look[L_TEX_SEED]) + 9001)
        c = _clamp01((n - (1.0 - cover)) * 3.0) * _clamp01(up * 8.0)
        for k in range(3):
            out[k] = out[k] * (1.0 - c) + c * (0.85 * look[L_HORIZON_RGB + k] + 0.25)


@nb.njit(inline="always", **_JIT)
def _light(nx, ny, nz, look, k):
    """Irradiance factor of channel k for a surface with unit normal n: sun (Lambert) + sky ambient."""
    lam = nx * look[L_SUN] + ny * look[L_SUN + 1] + nz * look[L_SUN + 2]
    if lam < 0.0:
        lam = 0.0
    sky_view = 0.55 + 0.45 * (-ny)
    return look[L_SUN_RGB + k] * lam + look[L_AMB_RGB + k] * sky_view


@nb.njit(inline="always", **_JIT)
def _ground_albedo(x, z, fp, segs, seg_idx, s_start, s_end, look, out):
    """Albedo of the ground at (x, z): road, markings, parking strip, kerb, sidewalk or verge."""
    seed = int(look[L_TEX_SEED])
    w = look[L_ROAD_HALF]
    pk = look[L_PARKING_W]
    kb = look[L_KERB_W]
    sw = look[L_WALK_W]
    # nearest centreline, and the nearest one of a crossing piece (for junctions)
    d1 = 1e9
    lat1 = 0.0
    s1 = 0.0
    piece1 = -1.0
    dir1x = 0.0
    dir1z = 0.0
    for k in range(s_start, s_end):
        j = seg_idx[k]
        rx = x - segs[j, S_AX]
        rz = z - segs[j, S_AZ]
        ex = segs[j, S_DX]
        ez = segs[j, S_DZ]
        along = rx * ex + rz * ez
        if along < 0.0:
            along = 0.0
        elif along > segs[j, S_LEN]:
            along = segs[j, S_LEN]
        qx = rx - along * ex
        qz = rz - along * ez
        dist2 = qx * qx + qz * qz
        if dist2 < d1:
            d1 = dist2
            lat1 = rx * ez - rz * ex  # signed lateral offset from the segment line (markings are symmetric in it)
            s1 = segs[j, S_S0] + along
            piece1 = segs[j, S_PIECE]
            dir1x = ex
            dir1z = ez
    d2 = 1e9
    for k in range(s_start, s_end):
        j = seg_idx[k]
        if segs[j, S_PIECE] == piece1:
            continue
        if abs(segs[j, S_DX] * dir1x + segs[j, S_DZ] * dir1z) > 0.7:
            continue
        rx = x - segs[j, S_AX]
        rz = z - segs[j, S_AZ]
        along = rx * segs[j, S_DX] + rz * segs[j, S_DZ]
        if along < 0.0:
            along = 0.0
        elif along > segs[j, S_LEN]:
            along = segs[j, S_LEN]
        qx = rx - along * segs[j, S_DX]
        qz = rz - along * segs[j, S_DZ]
        dist2 = qx * qx + qz * qz
        if dist2 < d2:
            d2 = dist2
    d1 = math.sqrt(d1)  # squared distances until here
    d2 = math.sqrt(d2)
    for c in range(3):
        out[c] = 0.0
    # zone weights (box-filtered over the footprint, so zone borders do not alias)
    wa = _band(d1, -1.0, w, fp)
    wp = _band(d1, w, w + pk, fp)
    wk = _band(d1, w + pk, w + pk + kb, fp)
    ww = _band(d1, w + pk + kb, w + pk + kb + sw, fp)
    wv = 1.0 - wa - wp - wk - ww
    if wa + wp > 0.0:
        # asphalt: fine grain + patches
        n = _fbm2(x, z, 1.5, 4, fp, seed + 1)
        grain = 0.55 + 0.9 * n
        patch = 0.8 + 0.4 * _vnoise2(x * 0.08, z * 0.08, seed + 2)
        paint = 0.0
        if wa > 0.0:
            junction = d2 < w
            if not junction:
                period = look[L_DASH_PERIOD]
                dash = _pulses(s1 / period, look[L_DASH_LEN] / period, fp / period)
                paint += _band(lat1, -0.06, 0.06, fp) * dash
                paint += _band(d1, w - 0.35, w - 0.2, fp)
                if d2 < w + 3.2:
                    # zebra crossing just outside the junction: bars along the traffic direction
                    bars = _pulses((lat1 + 64.0) / 1.0, 0.5, fp)
                    paint += bars * _band(d2, w + 0.4, w + 3.2, fp) * _band(d1, -1.0, w - 0.5, fp)
            if paint > 1.0:
                paint = 1.0
            if paint > 0.0:
                paint *= 0.7 + 0.3 * _vnoise2(x * 2.3, z * 2.3, seed + 3) * _octave_weight(2.3, fp) + 0.15 * (1.0 - _octave_weight(2.3, fp))
        for c in range(3):
            asph = look[L_ASPHALT_RGB + c] * grain * patch
            park = look[L_PARKING_RGB + c] * grain
            out[c] += wa * (asph * (1.0 - paint) + paint * look[L_PAINT]) + wp * park
    if wk > 0.0:
        n = _fbm2(x, z, 2.0, 4, fp, seed + 4)
        for c in range(3):
            out[c] += wk * look[L_KERB_RGB + c] * (0.85 + 0.3 * n)
    if ww > 0.0:
        # paving slabs of 0.6 m with dark joints
        joints = 1.0 - 0.35 * (1.0 - (1.0 - _pulses(x / 0.6, 0.05, fp / 0.6)) * (1.0 - _pulses(z / 0.6, 0.05, fp / 0.6)))
        slab = 0.8 + 0.4 * _fbm2(x, z, 1.5, 3, fp, seed + 5)
        for c in range(3):
            out[c] += ww * look[L_WALK_RGB + c] * joints * slab
    if wv > 1e-6:
        n = _fbm2(x, z, 0.7, 4, fp, seed + 6)
        m = _clamp01((_vnoise2(x * 0.06, z * 0.06, seed + 7) - 0.35) * 3.0)
        for c in range(3):
            col = look[L_VERGE_RGB + c] * (1.0 - m) + look[L_VERGE2_RGB + c] * m
            out[c] += wv * col * (0.65 + 0.7 * n)


@nb.njit(inline="always", **_JIT)
def _facade_albedo(prims, jp, u, v, half_u, fp, out):
    """Facade of a building: wall material with floors of windows. ``u`` along the wall, ``v`` height."""
    mat = int(prims[jp, P_MAT])
    seed = int(prims[jp, P_SEED] * 1e6)
    base_r = prims[jp, P_R]
    base_g = prims[jp, P_G]
    base_b = prims[jp, P_BL]
    dirt = 0.8 + 0.4 * _vnoise2(u * 0.3, v * 0.3, seed + 11)
    if mat == MAT_BRICK:
        row_h = 0.085
        row = math.floor(v / row_h)
        shift = 0.5 * (row - 2.0 * math.floor(row / 2.0))
        mortar_h = _pulses(v / row_h, 0.15, fp / row_h)
        mortar_v = _pulses(u / 0.24 + shift, 0.06, fp / 0.24) * _octave_weight(1.0 / row_h, fp)
        mortar = 1.0 - (1.0 - mortar_h) * (1.0 - mortar_v)
        var = 0.5 + _octave_weight(1.0 / 0.24, fp) * (_hash(int(math.floor(u / 0.24 + shift)), int(row), 3, seed) - 0.5)
        tone = 0.8 + 0.4 * var
        for c in range(3):
            brick = (base_r, base_g, base_b)[c] * tone
            out[c] = (brick * (1.0 - mortar) + 0.55 * mortar) * dirt
    elif mat == MAT_PLASTER:
        n = _fbm2(u, v, 2.0, 3, fp, seed + 12)
        for c in range(3):
            out[c] = (base_r, base_g, base_b)[c] * (0.8 + 0.4 * n) * dirt
    else:
        # concrete panels 3 m wide with joints
        joint = 1.0 - 0.4 * _pulses(u / 3.0, 0.01, fp / 3.0)
        n = _fbm2(u, v, 1.5, 3, fp, seed + 13)
        for c in range(3):
            out[c] = (base_r, base_g, base_b)[c] * (0.75 + 0.5 * n) * joint * dirt
    # windows
    spacing = prims[jp, P_P0]
    floor_h = prims[jp, P_P1]
    if v > 0.0:
        storey = math.floor(v / floor_h)
        ground_floor = storey < 1.0
        if ground_floor:
            win_w = 0.62 * spacing
            sill = 0.6
            top = 2.6
        else:
            win_w = 0.45 * spacing
            sill = 0.9
            top = 2.35
        iu = (u / spacing) + 0.5 * win_w / spacing  # windows centred on u = k * spacing
        col_mask = _pulses(iu, win_w / spacing, fp / spacing)
        vv = v - storey * floor_h
        row_mask = _band(vv, sill, top, fp)
        edge = _band(abs(u), -1.0, half_u - 0.6 * spacing, fp)
        m = col_mask * row_mask * edge
        if m > 0.0:
            wi = int(math.floor(u / spacing + 0.5))
            glass = 0.5 + _octave_weight(1.0 / spacing, fp) * (_hash(wi, int(storey), 5, seed) - 0.5)
            lum = 0.06 + 0.1 * glass + 0.05 * (vv - sill) / (top - sill)
            for c in range(3):
                gl = lum * (0.9, 1.0, 1.15)[c]
                out[c] = out[c] * (1.0 - m) + gl * m
    # contact darkening at the foot of the wall
    foot = 0.7 + 0.3 * _clamp01(v / 1.0)
    for c in range(3):
        out[c] *= foot


@nb.njit(inline="always", **_JIT)
def _shade_prim(prims, jp, hx, hy, hz, dx, dy, dz, fp_base, look, alb, out):
    """Lit colour at the hit point h of primitive ``prims[jp]`` into ``out``; ``alb`` (3,) is scratch space."""
    kind = int(prims[jp, P_KIND])
    mat = int(prims[jp, P_MAT])
    nx = 0.0
    ny = 0.0
    nz = 0.0
    if kind == BOX:
        c = prims[jp, P_COS]
        s = prims[jp, P_SIN]
        rx = hx - prims[jp, P_CX]
        rz = hz - prims[jp, P_CZ]
        lx = rx * c + rz * s
        lz = -rx * s + rz * c
        a = prims[jp, P_A]
        cz = prims[jp, P_C]
        # which face: the coordinate closest to its bound (relative)
        ex = abs(abs(lx) - a)
        ez = abs(abs(lz) - cz)
        ey = abs(hy - prims[jp, P_YTOP])
        if ey <= ex and ey <= ez:
            face = 2
            nx = 0.0
            ny = -1.0
            nz = 0.0
        elif ex <= ez:
            face = 0
            sg = 1.0 if lx > 0 else -1.0
            nx = sg * c
            nz = sg * s
        else:
            face = 1
            sg = 1.0 if lz > 0 else -1.0
            nx = -sg * s
            nz = sg * c
        cosi = abs(nx * dx + ny * dy + nz * dz) / math.sqrt(dx * dx + dy * dy + dz * dz)
        fp = fp_base / math.sqrt(cosi if cosi > 0.05 else 0.05)
        v = prims[jp, P_CY] - hy  # height above the base
        if mat == MAT_BRICK or mat == MAT_PLASTER or mat == MAT_CONCRETE:
            if face == 2:
                n = _fbm2(hx, hz, 0.5, 4, fp, int(prims[jp, P_SEED] * 1e6) + 21)
                for k in range(3):
                    alb[k] = 0.22 * (0.8 + 0.4 * n)
            else:  # one call site: the facade is inlined
                _facade_albedo(prims, jp, lz if face == 0 else lx, v, cz if face == 0 else a, fp, alb)
        elif mat == MAT_CAR_BODY:
            n = _fbm2(hx + hz, hy, 3.0, 3, fp, int(prims[jp, P_SEED] * 1e6) + 22)
            lower = _band(v, -1.0, 0.32, fp)
            for k in range(3):
                body = prims[jp, P_R + k] * (0.9 + 0.2 * n)
                alb[k] = body * (1.0 - lower) + 0.03 * lower
            # head / tail lights on the short faces
            if face == 0:
                lamp = _band(v, 0.6, 0.78, fp) * _band(abs(lz), cz - 0.45, cz - 0.1, fp)
                for k in range(3):
                    alb[k] = alb[k] * (1.0 - lamp) + lamp * (0.6, 0.08, 0.06)[k]
        else:  # car cabin: glass on the sides, body colour on the roof
            if face == 2:
                for k in range(3):
                    alb[k] = prims[jp, P_R + k]
            else:
                pillar = _band(abs(lx if face == 1 else lz), (a if face == 1 else cz) - 0.12, 9.0, fp)
                n = _fbm2(hx + hz, hy, 1.0, 2, fp, int(prims[jp, P_SEED] * 1e6) + 23)
                for k in range(3):
                    glass = (0.05 + 0.06 * n) * (0.9, 1.0, 1.1)[k]
                    alb[k] = glass * (1.0 - pillar) + prims[jp, P_R + k] * pillar
    elif kind == CYLINDER:
        rx = hx - prims[jp, P_CX]
        rz = hz - prims[jp, P_CZ]
        rn = math.sqrt(rx * rx + rz * rz)
        nx = rx / rn
        nz = rz / rn
        fp = fp_base * 1.2
        arc = math.atan2(rz, rx) * prims[jp, P_A]
        n = _fbm2(arc * 3.0, hy * 0.5, 1.0, 4, fp * 3.0, int(prims[jp, P_SEED] * 1e6) + 31)
        for k in range(3):
            alb[k] = prims[jp, P_R + k] * (0.6 + 0.8 * n)
    else:
        qx = (hx - prims[jp, P_CX]) / (prims[jp, P_A] * prims[jp, P_A])
        qy = (hy - prims[jp, P_CY]) / (prims[jp, P_B] * prims[jp, P_B])
        qz = (hz - prims[jp, P_CZ]) / (prims[jp, P_C] * prims[jp, P_C])
        qn = math.sqrt(qx * qx + qy * qy + qz * qz)
        nx = qx / qn
        ny = qy / qn
        nz = qz / qn
        fp = fp_base * 1.3
        seed = int(prims[jp, P_SEED] * 1e6) + 41
        leaf = _fbm3(hx, hy, hz, 2.0, 3, fp, seed)
        clump = _vnoise3(hx * 0.5, hy * 0.5, hz * 0.5, seed + 5)
        shade = 0.3 + 1.2 * leaf * (0.6 + 0.4 * clump)
        for k in range(3):
            alb[k] = prims[jp, P_R + k] * shade
        # leaves scatter light: soften the terminator a little
        ny = ny * 0.8 - 0.2
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        nx /= nn
        ny /= nn
        nz /= nn
    for k in range(3):
        out[k] = alb[k] * _light(nx, ny, nz, look, k)


# ------------------------------------------------------------------------------------------
# Ray casting


#: Cells per side of the coarse blocks used to skip empty space above the city.
BLOCK = 8
BLOCK_SHIFT = 3  # BLOCK == 1 << BLOCK_SHIFT


# inlined into the pixel loop: the call with its 30 arguments cost a third of the time
@nb.njit(inline="always", **_JIT)
def _trace(
    ox, oy, oz, dx, dy, dz, pix,
    grid_x0, grid_z0, cell, nx_cells, nz_cells, heights, cell_top, block_top, global_top,
    cell_prim_start, cell_prims, prims,
    cell_seg_start, cell_segs, segs,
    look, stamp, ray_id, scratch, out_rgb,
):
    """Trace one ray; writes the linear colour into ``out_rgb`` and returns the z-depth (0: sky).

    Cells are visited in ray order (Amanatides & Woo). A cell's contents are tested only when
    the ray dips to the cell's highest point (``cell_top``); a whole block of BLOCK x BLOCK cells
    is jumped when the ray stays above ``block_top`` across it. ``stamp`` (P,) marks primitives
    already tested by ray ``ray_id`` (a primitive spans several cells): testing it again could
    not change the result, since the best ``t`` only decreases.
    """
    t_limit = look[L_MAX_DEPTH]
    dnorm = math.sqrt(dx * dx + dy * dy + dz * dz)
    best_t = t_limit
    best_kind = -1  # -1 nothing, 0 ground, 1 primitive
    best_prim = -1
    best_cell = -1
    has_dx = abs(dx) > _TINY
    has_dz = abs(dz) > _TINY
    inv_dx = 1.0 / dx if has_dx else 1e30
    inv_dz = 1.0 / dz if has_dz else 1e30
    t_delta_x = cell * abs(inv_dx) if has_dx else 1e30
    t_delta_z = cell * abs(inv_dz) if has_dz else 1e30
    step_x = 1 if dx > 0.0 else -1
    step_z = 1 if dz > 0.0 else -1
    next_x = 1 if dx > 0.0 else 0  # which border of a cell / block the ray leaves by
    next_z = 1 if dz > 0.0 else 0
    nbx = (nx_cells + BLOCK - 1) >> BLOCK_SHIFT
    inv_cell = 1.0 / cell
    du = dx * inv_cell  # the ray in cell units
    dv = dz * inv_cell
    t_in = 0.0
    fx = (ox - grid_x0) * inv_cell
    fz = (oz - grid_z0) * inv_cell
    ix = int(math.floor(fx))
    iz = int(math.floor(fz))
    while ix >= 0 and iz >= 0 and ix < nx_cells and iz < nz_cells and t_in < best_t and t_in < t_limit:
        # jump over a block that the ray passes above
        bx = ix >> BLOCK_SHIFT
        bz = iz >> BLOCK_SHIFT
        tb = (grid_x0 + cell * BLOCK * (bx + next_x) - ox) * inv_dx if has_dx else 1e30
        tbz = (grid_z0 + cell * BLOCK * (bz + next_z) - oz) * inv_dz if has_dz else 1e30
        if tbz < tb:
            tb = tbz
        y_a = oy + t_in * dy
        y_b = oy + (tb if tb < best_t else best_t) * dy
        if (y_a if y_a > y_b else y_b) < block_top[bz * nbx + bx]:
            if dy < 0.0 and y_b < global_top:
                break  # climbing above everything in the world
            t_in = tb + 1e-9
            ix = int(math.floor(fx + t_in * du))
            iz = int(math.floor(fz + t_in * dv))
            continue
        # the cells of this block, one by one
        t_max_x = (grid_x0 + cell * (ix + next_x) - ox) * inv_dx if has_dx else 1e30
        t_max_z = (grid_z0 + cell * (iz + next_z) - oz) * inv_dz if has_dz else 1e30
        while True:
            t_out = t_max_x if t_max_x < t_max_z else t_max_z
            c = iz * nx_cells + ix
            t_hi = t_out if t_out < best_t else best_t
            y_in = oy + t_in * dy
            y_hi = oy + t_hi * dy
            y_low = y_in if y_in > y_hi else y_hi  # the ray's lowest point in the cell
            if y_low >= cell_top[c]:
                h00 = heights[iz, ix]
                h10 = heights[iz, ix + 1]
                h01 = heights[iz + 1, ix]
                h11 = heights[iz + 1, ix + 1]
                g_top = min(min(h00, h10), min(h01, h11))
                if y_low >= g_top:  # the ray may reach the ground patch here
                    tg = _hit_ground_cell(h00, h10, h01, h11, fx - ix, fz - iz, du, dv, oy, dy, t_in, t_hi)
                    if tg > 0.0 and tg < best_t:
                        best_t = tg
                        best_kind = 0
                        best_cell = c
                for k in range(cell_prim_start[c], cell_prim_start[c + 1]):
                    j = cell_prims[k]
                    if stamp[j] == ray_id:
                        continue
                    stamp[j] = ray_id
                    kind = int(prims[j, P_KIND])
                    if kind == BOX:
                        t = _hit_box(prims, j, ox, oy, oz, dx, dy, dz, best_t)
                    elif kind == CYLINDER:
                        t = _hit_cylinder(prims, j, ox, oy, oz, dx, dy, dz, best_t)
                    else:
                        t = _hit_ellipsoid(prims, j, ox, oy, oz, dx, dy, dz, best_t)
                    if t > 0.0 and t < best_t:
                        best_t = t
                        best_kind = 1
                        best_prim = j
            t_in = t_out
            if best_t <= t_out or t_out >= t_limit:
                break
            if t_max_x < t_max_z:
                ix += step_x
                t_max_x += t_delta_x
            else:
                iz += step_z
                t_max_z += t_delta_z
            if ix < 0 or iz < 0 or ix >= nx_cells or iz >= nz_cells:
                break
            if (ix >> BLOCK_SHIFT) != bx or (iz >> BLOCK_SHIFT) != bz:
                break  # next block: test it for a jump first
        if best_t <= t_in:
            break
    ux = dx / dnorm
    uy = dy / dnorm
    uz = dz / dnorm
    if best_kind < 0:
        _sky(ux, uy, uz, look, out_rgb)
        return 0.0
    hx = ox + best_t * dx
    hy = oy + best_t * dy
    hz = oz + best_t * dz
    fp_base = best_t * pix
    if best_kind == 0:
        cix = best_cell % nx_cells
        ciz = best_cell // nx_cells
        u = (hx - grid_x0) / cell - cix
        v = (hz - grid_z0) / cell - ciz
        h00 = heights[ciz, cix]
        h10 = heights[ciz, cix + 1]
        h01 = heights[ciz + 1, cix]
        h11 = heights[ciz + 1, cix + 1]
        gx = ((h10 - h00) + (h00 - h10 - h01 + h11) * v) / cell
        gz = ((h01 - h00) + (h00 - h10 - h01 + h11) * u) / cell
        gn = math.sqrt(gx * gx + 1.0 + gz * gz)
        nx = gx / gn
        ny = -1.0 / gn
        nz = gz / gn
        cosi = abs(nx * ux + ny * uy + nz * uz)
        fp = fp_base / math.sqrt(cosi if cosi > 0.02 else 0.02)
        _ground_albedo(hx, hz, fp, segs, cell_segs, cell_seg_start[best_cell], cell_seg_start[best_cell + 1], look, out_rgb)
        for k in range(3):
            out_rgb[k] *= _light(nx, ny, nz, look, k)
    else:
        _shade_prim(prims, best_prim, hx, hy, hz, dx, dy, dz, fp_base, look, scratch, out_rgb)
    # aerial haze towards the horizon colour, complete at the far limit
    dist = best_t
    h0 = look[L_HAZE_START]
    if dist > h0:
        f = (dist - h0) / (t_limit - h0)
        f = f * f if f < 1.0 else 1.0
        for k in range(3):
            out_rgb[k] = out_rgb[k] * (1.0 - f) + look[L_HORIZON_RGB + k] * f
    return best_t


#: Columns of the scratch array ``work`` (V * H, WORK_COLS) of :func:`render_views`: one row per image row.
WORK_COLS = 6

#: Entries of the tone table, indexed by sqrt of the tone-mapped value (fine enough that the
#: nearest entry is the correctly rounded 8-bit value within 0.1 of a level).
TONE_LUT_SIZE = 4096


def tone_lut() -> np.ndarray:
    """(TONE_LUT_SIZE,) uint8: entry k is ``round(255 * (k / (N - 1)) ** (2 / 2.2))`` (gamma 2.2 on s^2)."""
    s = np.arange(TONE_LUT_SIZE) / (TONE_LUT_SIZE - 1)
    return np.round(255.0 * s ** (2.0 / 2.2)).astype(np.uint8)


@nb.njit(inline="always", **_JIT)
def _tone(x: float, exposure: float, lut) -> np.uint8:
    """Linear radiance to 8 bits: exposure, Reinhard shoulder ``y = e x / (1 + e x)``, gamma 2.2 (table)."""
    ex = x * exposure
    if ex <= 0.0:
        return lut[0]
    y = ex / (1.0 + ex)
    return lut[int(math.sqrt(y) * (TONE_LUT_SIZE - 1) + 0.5)]


@nb.njit(parallel=True, **_JIT)
def render_views(
    world_from_cams, fx, fy, cx, cy, row_order,
    grid_x0, grid_z0, cell, heights, cell_top, block_top, global_top,
    cell_prim_start, cell_prims, prims,
    cell_seg_start, cell_segs, segs,
    look, lut, work, out_rgb, out_depth,
):
    """Render V views: ``world_from_cams`` (V, 4, 4) into ``out_rgb`` (V, H, W, 3) uint8, ``out_depth`` (V, H, W).

    ``row_order`` (V * H,) lists ``view * H + row`` in the order the parallel loop hands out work
    (interleaved so that threads get a mix of cheap sky rows and costly ground rows). Pixel
    (u, v) looks along ``R @ ((u - cx) / fx, (v - cy) / fy, 1)``; ``out_depth`` is its z-depth
    in metres, 0 where the ray meets only sky. ``work`` (V * H, WORK_COLS) float64 is scratch
    space, one row per image row (its content on entry does not matter).

    Speed: the shading helpers are inlined into this loop and the world's arrays are borrowed
    (:func:`_borrowed`), so no pixel pays numba's atomic reference counting for its arguments.
    """
    n_views = out_rgb.shape[0]
    height = out_rgb.shape[1]
    width = out_rgb.shape[2]
    nz_cells = heights.shape[0] - 1
    nx_cells = heights.shape[1] - 1
    pix = 1.0 / math.sqrt(fx * fy)
    exposure = look[L_EXPOSURE]
    # the caller owns these for the whole call
    heights = _borrowed(heights)
    cell_top = _borrowed(cell_top)
    block_top = _borrowed(block_top)
    cell_prim_start = _borrowed(cell_prim_start)
    cell_prims = _borrowed(cell_prims)
    prims = _borrowed(prims)
    cell_seg_start = _borrowed(cell_seg_start)
    cell_segs = _borrowed(cell_segs)
    segs = _borrowed(segs)
    look = _borrowed(look)
    lut = _borrowed(lut)
    rows = _borrowed(work)
    for job in nb.prange(n_views * height):
        vr = row_order[job]
        view = vr // height
        row = vr - view * height
        pose = world_from_cams[view]
        ox = pose[0, 3]
        oy = pose[1, 3]
        oz = pose[2, 3]
        rgb = rows[job, 0:3]
        scratch = rows[job, 3:6]
        stamp = np.zeros(prims.shape[0], dtype=np.int64)  # used inline only
        yc = (row - cy) / fy
        for col in range(width):
            xc = (col - cx) / fx
            dx = pose[0, 0] * xc + pose[0, 1] * yc + pose[0, 2]
            dy = pose[1, 0] * xc + pose[1, 1] * yc + pose[1, 2]
            dz = pose[2, 0] * xc + pose[2, 1] * yc + pose[2, 2]
            t = _trace(
                ox, oy, oz, dx, dy, dz, pix,
                grid_x0, grid_z0, cell, nx_cells, nz_cells, heights, cell_top, block_top, global_top,
                cell_prim_start, cell_prims, prims,
                cell_seg_start, cell_segs, segs,
                look, stamp, col + 1, scratch, rgb,
            )
            out_depth[view, row, col] = t
            for k in range(3):
                out_rgb[view, row, col, k] = _tone(rgb[k], exposure, lut)
