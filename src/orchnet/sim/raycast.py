"""Compiled ray casting of one LiDAR sweep against the orchard scene (numba, parallel over rays).

The scene is a height-field ground plus objects (a tree, a post, a shed ...), each an axis-aligned
box around a contiguous run of primitives. A 2-D uniform grid over x/y lists the objects whose
box overlaps each cell; a ray walks the grid cells in order (2-D DDA) and tests an object only in
the cell where it first enters the object's box, so every object is tested once per ray and the
walk stops as soon as the next cell starts beyond the nearest hit.

Primitives: solid capsules (trunks, branches, posts, wires), solid yaw-rotated boxes (shed,
machine), and two participating media, ellipsoids and boxes (canopy, hedge). A medium returns a
hit at a free path drawn from Beer-Lambert: the chance of crossing length s unhit is exp(-mu s),
with mu = G * leaf area density (G = 0.5 for randomly oriented leaves) plus a woody term. Each
medium draws its own free path; the nearest of all candidates is the return, which is exactly the
superposition of independent exponential processes, so overlapping media need no sorting.

Randomness is a counter-based hash of (seed, scan, ray, primitive), so the output does not depend
on thread scheduling and the same seed gives the same bytes.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

PRIM_CAPSULE, PRIM_BOX, PRIM_ELLIPSOID, PRIM_VBOX = 0, 1, 2, 3
N_PARAMS = 9

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0
_INF = 1e30
#: Salts above every per-primitive salt (2 prim + 11, 3 prim + 101): beam footprint, object presence.
_SALT_BEAM = 1 << 40
_SALT_PRESENCE = 1 << 41


@njit(cache=True, fastmath=True)
def _mix(z):
    """splitmix64 finaliser: a well-spread 64-bit hash of a 64-bit counter."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True, fastmath=True)
def _unit(key, salt):
    """Uniform number in (0, 1] from a ray key and a salt."""
    h = _mix(key ^ (np.uint64(salt) * _GOLD + np.uint64(0x632BE59BD9B4E019)))
    return (np.float64(h >> _S11) + 1.0) * _INV53


@njit(cache=True, fastmath=True)
def _terrain(x, y, terr, hmap, hmeta):
    """Ground height and gradient at (x, y).

    Inside the sampled height map (hmeta = x0, y0, resolution) bilinear interpolation of it;
    elsewhere the closed form, a sum of plane waves, rows of terr = (amp, kx, ky, phase).
    """
    fx = (x - hmeta[0]) / hmeta[2]
    fy = (y - hmeta[1]) / hmeta[2]
    if fx >= 0.0 and fy >= 0.0 and fx < hmap.shape[1] - 1 and fy < hmap.shape[0] - 1:
        i = np.int64(fx)
        j = np.int64(fy)
        u = fx - i
        v = fy - j
        h00 = hmap[j, i]
        h10 = hmap[j, i + 1]
        h01 = hmap[j + 1, i]
        h11 = hmap[j + 1, i + 1]
        h = (h00 * (1.0 - u) + h10 * u) * (1.0 - v) + (h01 * (1.0 - u) + h11 * u) * v
        gx = ((h10 - h00) * (1.0 - v) + (h11 - h01) * v) / hmeta[2]
        gy = ((h01 - h00) * (1.0 - u) + (h11 - h10) * u) / hmeta[2]
        return h, gx, gy
    h = 0.0
    gx = 0.0
    gy = 0.0
    for k in range(terr.shape[0]):
        a = terr[k, 0]
        kx = terr[k, 1]
        ky = terr[k, 2]
        arg = kx * x + ky * y + terr[k, 3]
        h += a * np.sin(arg)
        c = a * np.cos(arg)
        gx += c * kx
        gy += c * ky
    return h, gx, gy


@njit(cache=True, fastmath=True)
def _ground_t(ox, oy, oz, dx, dy, dz, terr, hmap, hmeta, slope_max, tmax):
    """Distance along the ray to the height-field ground (or _INF): safeguarded Newton, then regula falsi."""
    dxy = np.sqrt(dx * dx + dy * dy)
    rate = -dz + slope_max * dxy  # fastest rate at which the height above ground can shrink
    if rate <= 1e-9:
        return _INF
    h_max = 0.0
    for k in range(terr.shape[0]):
        h_max += abs(terr[k, 0])
    if oz + dz * tmax > h_max:  # still above the highest possible ground at the range limit
        return _INF
    h, gx, gy = _terrain(ox, oy, terr, hmap, hmeta)
    f = oz - h
    if f <= 0.0:
        return _INF
    t = 0.0
    lo = 0.0
    hi = -1.0
    f_lo = f
    f_hi = 0.0
    for _ in range(40):
        fp = dz - (gx * dx + gy * dy)
        step = f / rate  # can never cross the ground
        if fp < 0.0:
            newton = -f / fp
            if newton > step:
                step = newton
        t_new = t + step
        if t_new > tmax:
            t_new = tmax
        h, gx, gy = _terrain(ox + dx * t_new, oy + dy * t_new, terr, hmap, hmeta)
        f_new = oz + dz * t_new - h
        if f_new <= 0.0:
            if f_new > -1e-4:
                return t_new
            lo = t
            f_lo = f
            hi = t_new
            f_hi = f_new
            break
        if f_new < 1e-4:
            return t_new
        if t_new >= tmax:
            return _INF
        t = t_new
        f = f_new
    if hi < 0.0:
        return t
    # bracketed root: Illinois regula falsi (the height field is smooth on this scale)
    side = 0
    for _ in range(12):
        tm = lo + (hi - lo) * f_lo / (f_lo - f_hi)
        h, gx, gy = _terrain(ox + dx * tm, oy + dy * tm, terr, hmap, hmeta)
        fm = oz + dz * tm - h
        if abs(fm) < 1e-4:
            return tm
        if fm > 0.0:
            lo = tm
            f_lo = fm
            if side == 1:
                f_hi *= 0.5
            side = 1
        else:
            hi = tm
            f_hi = fm
            if side == -1:
                f_lo *= 0.5
            side = -1
    return lo + (hi - lo) * f_lo / (f_lo - f_hi)


@njit(cache=True, fastmath=True)
def _capsule(ox, oy, oz, dx, dy, dz, p):
    """Nearest positive hit of a unit ray with the capsule p[0:3]-p[3:6], radius p[6] (or _INF)."""
    bax = p[3] - p[0]
    bay = p[4] - p[1]
    baz = p[5] - p[2]
    oax = ox - p[0]
    oay = oy - p[1]
    oaz = oz - p[2]
    r = p[6]
    baba = bax * bax + bay * bay + baz * baz
    bard = bax * dx + bay * dy + baz * dz
    baoa = bax * oax + bay * oay + baz * oaz
    rdoa = dx * oax + dy * oay + dz * oaz
    oaoa = oax * oax + oay * oay + oaz * oaz
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    if h < 0.0 or a <= 1e-12:
        return _INF
    t = (-b - np.sqrt(h)) / a
    y = baoa + t * bard
    if y > 0.0 and y < baba:
        return t if t > 0.0 else _INF
    # a rounded end cap
    if y <= 0.0:
        cx, cy, cz = oax, oay, oaz
    else:
        cx, cy, cz = ox - p[3], oy - p[4], oz - p[5]
    bb = dx * cx + dy * cy + dz * cz
    cc = cx * cx + cy * cy + cz * cz - r * r
    h = bb * bb - cc
    if h <= 0.0:
        return _INF
    t = -bb - np.sqrt(h)
    return t if t > 0.0 else _INF


@njit(cache=True, fastmath=True)
def _slab(ox, oy, oz, dx, dy, dz, cx, cy, cz, hx, hy, hz):
    """Entry and exit distance of a ray through an axis-aligned box given by centre and half sizes."""
    t0 = -_INF
    t1 = _INF
    if abs(dx) > 1e-12:
        a = (cx - hx - ox) / dx
        b = (cx + hx - ox) / dx
        if a > b:
            a, b = b, a
        t0 = max(t0, a)
        t1 = min(t1, b)
    elif abs(ox - cx) > hx:
        return _INF, -_INF
    if abs(dy) > 1e-12:
        a = (cy - hy - oy) / dy
        b = (cy + hy - oy) / dy
        if a > b:
            a, b = b, a
        t0 = max(t0, a)
        t1 = min(t1, b)
    elif abs(oy - cy) > hy:
        return _INF, -_INF
    if abs(dz) > 1e-12:
        a = (cz - hz - oz) / dz
        b = (cz + hz - oz) / dz
        if a > b:
            a, b = b, a
        t0 = max(t0, a)
        t1 = min(t1, b)
    elif abs(oz - cz) > hz:
        return _INF, -_INF
    return t0, t1


@njit(cache=True, fastmath=True)
def _medium(t0, t1, mu_leaf, mu_wood, key, prim, leaf_mat, wood_mat):
    """Beer-Lambert free-path hit inside [t0, t1] of a medium with extinction mu_leaf + mu_wood (1/m)."""
    if t1 <= 0.0 or t1 <= t0:
        return _INF, 0
    if t0 < 0.0:
        t0 = 0.0
    mu = mu_leaf + mu_wood
    if mu <= 0.0:
        return _INF, 0
    s = -np.log(_unit(key, 2 * prim + 11)) / mu
    if t0 + s >= t1:
        return _INF, 0
    mat = leaf_mat if _unit(key, 2 * prim + 12) * mu < mu_leaf else wood_mat
    return t0 + s, mat


@njit(cache=True, fastmath=True)
def _prim_hit(ox, oy, oz, dx, dy, dz, kind, p, mat, key, prim, wood_mat, vkey, sway, djit):
    """Nearest hit distance and material of a ray with one primitive (_INF, 0 when missed).

    Media (foliage, hedge) are displaced by up to `sway` metres in x and y and their leaf density
    scaled by 1 +- djit, drawn per visit from the visit key `vkey` (wind, growth, picking).
    """
    if kind == PRIM_CAPSULE:
        t = _capsule(ox, oy, oz, dx, dy, dz, p)
        return t, mat
    if kind == PRIM_BOX:
        # yaw-rotated box: rotate the ray into the box frame (p[7], p[8] = cos, sin of yaw)
        c = p[7]
        s = p[8]
        rx = ox - p[0]
        ry = oy - p[1]
        lx = c * rx + s * ry
        ly = -s * rx + c * ry
        ldx = c * dx + s * dy
        ldy = -s * dx + c * dy
        t0, t1 = _slab(lx, ly, oz, ldx, ldy, dz, 0.0, 0.0, p[2], p[3], p[4], p[5])
        if t1 >= t0 and t1 > 0.0 and t0 > 0.0:
            return t0, mat
        return _INF, 0
    cx = p[0]
    cy = p[1]
    mu_leaf = p[7]
    if sway > 0.0:
        cx += sway * (2.0 * _unit(vkey, 3 * prim + 101) - 1.0)
        cy += sway * (2.0 * _unit(vkey, 3 * prim + 102) - 1.0)
    if djit > 0.0:
        mu_leaf *= 1.0 + djit * (2.0 * _unit(vkey, 3 * prim + 103) - 1.0)
    if kind == PRIM_ELLIPSOID:
        px = (ox - cx) / p[3]
        py = (oy - cy) / p[4]
        pz = (oz - p[2]) / p[5]
        qx = dx / p[3]
        qy = dy / p[4]
        qz = dz / p[5]
        a = qx * qx + qy * qy + qz * qz
        b = px * qx + py * qy + pz * qz
        c = px * px + py * py + pz * pz - 1.0
        h = b * b - a * c
        if h <= 0.0:
            return _INF, 0
        sq = np.sqrt(h)
        return _medium((-b - sq) / a, (-b + sq) / a, mu_leaf, p[8], key, prim, mat, wood_mat)
    # PRIM_VBOX
    t0, t1 = _slab(ox, oy, oz, dx, dy, dz, cx, cy, p[2], p[3], p[4], p[5])
    return _medium(t0, t1, mu_leaf, p[8], key, prim, mat, wood_mat)


@njit(cache=True, fastmath=True)
def footprint_fill(medium, size, mu, r, det):
    """Share of the beam's footprint (diameter det[3] * r) that one return's target fills.

    A solid capsule (medium 0, size = radius) crossing the footprint fills its width's share; in a
    medium of extinction mu (1/m) the return gathers every element within the pulse depth det[4]
    (1 - exp(-mu depth) of the beam) or at least one element of width `size` (near the sensor a leaf
    is wider than the footprint).
    """
    foot = det[3] * r
    if foot <= 0.0:
        return 1.0
    if medium == 0:
        return min(1.0, 2.0 * size / foot)
    one = min(1.0, (size / foot) ** 2)
    vol = 1.0 - np.exp(-mu * det[4])
    return max(one, vol)


@njit(cache=True, fastmath=True)
def detection_probability(rho_fill, r, det):
    """Chance that a return of effective reflectivity rho_fill (reflectivity x footprint fill) at
    range r metres is detected: the lidar range equation's signal rho_fill / r^2 against the signal
    det[1] detected half the time, with steepness det[2]."""
    if rho_fill <= 0.0:
        return 0.0
    power = rho_fill / (r * r)
    return 1.0 / (1.0 + (det[1] / power) ** det[2])


@njit(cache=True, parallel=True, nogil=True, error_model="numpy", fastmath=True)
def cast_rays(
    origins,
    rots,
    dirs,
    seed,
    scan_ids,
    visit_ids,
    vel,
    yaw_rate,
    ray_time,
    obj_box,
    obj_start,
    obj_end,
    prim_kind,
    prim_par,
    prim_mat,
    obj_presence,
    grid_x0,
    grid_y0,
    cell,
    nx,
    ny,
    cell_ptr,
    cell_obj,
    cell_ztop,
    z_top,
    terr,
    hmap,
    hmeta,
    slope_max,
    ground_par,
    refl,
    min_range,
    max_range,
    range_noise,
    dropout,
    sway,
    djit,
    div_h,
    div_v,
    det,
    out_range,
    out_mat,
    out_int,
    block,
):
    """Cast the rays `dirs` (n, 3, sensor frame) of S scans from poses (origins (S, 3), rots (S, 3, 3)).

    Fills out_range (S, n) (-1: no return), out_mat (S, n) material ids and out_int (S, n) intensity.
    Parallel over all S * n rays in blocks of `block` rays, so one call amortises the threads' start-up
    over several scans; the bytes depend on neither the blocks nor the threads.

    The poses are those at the start of each sweep; ray i fires ray_time[i] seconds later, from the
    origin moved by vel (S, 3) m/s and the heading turned by yaw_rate (S,) rad/s (motion distortion:
    the points stay in the sensor frame of their own firing, as a driver reports them). Each ray's
    direction is drawn within the beam's divergence (full angles div_h, div_v in rad). visit_ids (S,)
    pick the state of what changes between visits: movable objects (obj_presence (n_obj, 2): chance,
    object id) and the foliage's sway and density (sway metres, djit relative).

    ground_par: [grass height, grass extinction 1/m, herbicide strip half-width, litter fraction in
    strips, litter fraction elsewhere, row spacing, n rows, row length, curvature amp, curvature
    wavenumber, curvature phase, field y0, bark material, soil, grass, litter].

    det: the detection model, [mode (0: v2's soft falloff, 1: lidar range equation), half-detection
    signal rho/r^2 (1/m^2), steepness, footprint angle (rad), pulse depth (m), leaf width (m), twig
    width (m)]. With the range equation a return of reflectivity rho filling a fraction f of the
    beam's footprint at range r carries a signal rho f / r^2 (an extended diffuse target) and is
    detected with probability 1 / (1 + (s_half / signal)^steepness).
    """
    n = dirs.shape[0]
    n_scans = origins.shape[0]
    grass_h = ground_par[0]
    grass_mu = ground_par[1]
    strip_w = ground_par[2]
    litter_strip = ground_par[3]
    litter_else = ground_par[4]
    spacing = ground_par[5]
    n_rows = ground_par[6]
    row_len = ground_par[7]
    c_amp = ground_par[8]
    c_k = ground_par[9]
    c_ph = ground_par[10]
    y0 = ground_par[11]
    wood_mat = np.int64(ground_par[12])
    m_soil = np.int64(ground_par[13])
    m_grass = np.int64(ground_par[14])
    m_litter = np.int64(ground_par[15])
    n_jobs = n_scans * n
    n_obj = obj_box.shape[0]
    # Blocks of `block` rays, each a thread's unit of work. done[o] == job: object o's outcome for ray
    # `job` is settled (absent on this visit, missed, beyond the nearest hit, or tested), so a later cell
    # that lists it again skips it without a box test (~40 % of the box tests in a sparse canopy).
    for blk in prange((n_jobs + block - 1) // block):
        done = np.full(n_obj, -1, dtype=np.int64)
        for job in range(blk * block, min(n_jobs, (blk + 1) * block)):
            si = job // n
            i = job - si * n
            ox = origins[si, 0]
            oy = origins[si, 1]
            oz = origins[si, 2]
            rot = rots[si]
            base = _mix(np.uint64(seed) * _GOLD ^ _mix(np.uint64(scan_ids[si]) + np.uint64(0x1234567)))
            key = _mix(base + np.uint64(i) * _GOLD)
            vkey = _mix(np.uint64(seed) * _GOLD ^ _mix(np.uint64(visit_ids[si]) + np.uint64(0x9876543)))
            sx = dirs[i, 0]
            sy = dirs[i, 1]
            sz = dirs[i, 2]
            if div_h > 0.0 or div_v > 0.0:
                # a point of the beam's footprint (triangular profile across each axis)
                hxy = np.sqrt(sx * sx + sy * sy)
                a = 0.5 * div_h * (_unit(key, _SALT_BEAM) + _unit(key, _SALT_BEAM + 1) - 1.0)
                b = 0.5 * div_v * (_unit(key, _SALT_BEAM + 2) + _unit(key, _SALT_BEAM + 3) - 1.0)
                ex = -sy / hxy
                ey = sx / hxy
                sx, sy, sz = (sx + a * ex - b * sz * sx / hxy, sy + a * ey - b * sz * sy / hxy, sz + b * hxy)
                nrm = np.sqrt(sx * sx + sy * sy + sz * sz)
                sx /= nrm
                sy /= nrm
                sz /= nrm
            dx = rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz
            dy = rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz
            dz = rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz
            tr = ray_time[i]
            if tr > 0.0:
                ox += vel[si, 0] * tr
                oy += vel[si, 1] * tr
                oz += vel[si, 2] * tr
                ang = yaw_rate[si] * tr
                if ang != 0.0:
                    ca = np.cos(ang)
                    sa = np.sin(ang)
                    dx, dy = ca * dx - sa * dy, sa * dx + ca * dy
            t_best = max_range
            mat_best = 0
            q_best = -1
            # ground, with grass (a thin medium) or leaf litter on top
            tg = _ground_t(ox, oy, oz, dx, dy, dz, terr, hmap, hmeta, slope_max, max_range)
            if tg < t_best:
                px = ox + dx * tg
                py = oy + dy * tg
                yr = (py - y0 - c_amp * np.sin(c_k * px + c_ph)) / spacing
                j = np.floor(yr + 0.5)
                in_strip = (
                    abs(yr - j) * spacing < strip_w and j >= 0 and j < n_rows and px > -0.5 and px < row_len + 0.5
                )
                t_best = tg
                mat_best = m_soil
                if in_strip:
                    if _unit(key, 3) < litter_strip:
                        mat_best = m_litter
                else:
                    g = grass_h * (0.4 + 1.2 * _unit(key, 4))
                    down = -dz
                    if down < 0.01:
                        down = 0.01
                    path = g / down
                    s = -np.log(_unit(key, 5)) / grass_mu
                    if s < path:
                        t_best = tg - path + s
                        mat_best = m_grass
                        if t_best < 0.0:
                            t_best = 0.0
                    elif _unit(key, 6) < litter_else:
                        mat_best = m_litter
            # 2-D DDA over the object grid
            # enter the grid (the sensor may stand outside it)
            g0, g1 = _slab(
                ox,
                oy,
                0.0,
                dx,
                dy,
                0.0,
                grid_x0 + 0.5 * nx * cell,
                grid_y0 + 0.5 * ny * cell,
                0.0,
                0.5 * nx * cell,
                0.5 * ny * cell,
                1.0,
            )
            if g0 < 0.0:
                g0 = 0.0
            ix = np.int64(np.floor((ox + dx * g0 - grid_x0) / cell))
            iy = np.int64(np.floor((oy + dy * g0 - grid_y0) / cell))
            ix = min(max(ix, 0), nx - 1)
            iy = min(max(iy, 0), ny - 1)
            if g1 >= g0 and g0 < t_best:
                if dx > 1e-12:
                    step_x = 1
                    tdx = cell / dx
                    tmx = ((ix + 1) * cell + grid_x0 - ox) / dx
                elif dx < -1e-12:
                    step_x = -1
                    tdx = -cell / dx
                    tmx = (ix * cell + grid_x0 - ox) / dx
                else:
                    step_x = 0
                    tdx = _INF
                    tmx = _INF
                if dy > 1e-12:
                    step_y = 1
                    tdy = cell / dy
                    tmy = ((iy + 1) * cell + grid_y0 - oy) / dy
                elif dy < -1e-12:
                    step_y = -1
                    tdy = -cell / dy
                    tmy = (iy * cell + grid_y0 - oy) / dy
                else:
                    step_y = 0
                    tdy = _INF
                    tmy = _INF
                t_enter = g0
                while t_enter < t_best:
                    if dz > 0.0 and oz + dz * t_enter > z_top:
                        break
                    t_exit = min(tmx, tmy)
                    c = iy * nx + ix
                    # a rising ray above everything in this cell cannot hit anything here
                    k_end = cell_ptr[c + 1]
                    if dz > 0.0 and oz + dz * t_enter > cell_ztop[c]:
                        k_end = cell_ptr[c]
                    for k in range(cell_ptr[c], k_end):
                        o = cell_obj[k]
                        if done[o] == job:
                            continue
                        pres = obj_presence[o, 0]
                        if pres < 1.0 and _unit(vkey, _SALT_PRESENCE + np.int64(obj_presence[o, 1])) >= pres:
                            done[o] = job
                            continue  # a movable object that is elsewhere on this visit
                        b0, b1 = _slab(
                            ox,
                            oy,
                            oz,
                            dx,
                            dy,
                            dz,
                            obj_box[o, 0],
                            obj_box[o, 1],
                            obj_box[o, 2],
                            obj_box[o, 3],
                            obj_box[o, 4],
                            obj_box[o, 5],
                        )
                        if b0 < 0.0:
                            b0 = 0.0
                        if b1 < b0 or b0 >= t_best:
                            done[o] = job  # t_best only shrinks: settled
                            continue
                        # test each object once: in the cell where the ray enters its box
                        if b0 >= t_exit:
                            continue  # it enters in a later cell
                        done[o] = job
                        if b0 < t_enter:
                            continue
                        for q in range(obj_start[o], obj_end[o]):
                            th, mh = _prim_hit(
                                ox,
                                oy,
                                oz,
                                dx,
                                dy,
                                dz,
                                prim_kind[q],
                                prim_par[q],
                                prim_mat[q],
                                key,
                                q,
                                wood_mat,
                                vkey,
                                sway,
                                djit,
                            )
                            if th < t_best:
                                t_best = th
                                mat_best = mh
                                q_best = q
                    if tmx < tmy:
                        t_enter = tmx
                        tmx += tdx
                        ix += step_x
                        if ix < 0 or ix >= nx:
                            break
                    else:
                        t_enter = tmy
                        tmy += tdy
                        iy += step_y
                        if iy < 0 or iy >= ny:
                            break
            if mat_best == 0 or t_best < min_range:
                out_range[si, i] = -1.0
                out_mat[si, i] = 0
                out_int[si, i] = 0.0
                continue
            # sensor effects: weak far returns drop out more often; Gaussian range noise; intensity
            falloff = 1.0 / np.sqrt(1.0 + (t_best / 40.0) ** 2)
            rho = refl[mat_best]
            if mat_best == m_soil or mat_best == m_litter:
                rho *= 0.35 + 0.65 * min(1.0, 4.0 * max(-dz, 0.0))  # grazing incidence on the ground
            signal = rho * falloff
            if det[0] > 0.5:
                fill = 1.0  # the ground and solid boxes fill the footprint
                if q_best >= 0:
                    kq = prim_kind[q_best]
                    if kq == PRIM_CAPSULE:
                        fill = footprint_fill(0, prim_par[q_best, 6], 0.0, t_best, det)
                    elif kq == PRIM_ELLIPSOID or kq == PRIM_VBOX:
                        w_el = det[6] if mat_best == wood_mat else det[5]
                        fill = footprint_fill(1, w_el, prim_par[q_best, 7] + prim_par[q_best, 8], t_best, det)
                p_drop = dropout + (1.0 - dropout) * (1.0 - detection_probability(rho * fill, t_best, det))
            else:
                p_drop = dropout + 0.5 * max(0.0, 1.0 - signal / 0.02)
            if _unit(key, 7) < p_drop:
                out_range[si, i] = -1.0
                out_mat[si, i] = 0
                out_int[si, i] = 0.0
                continue
            u1 = _unit(key, 8)
            u2 = _unit(key, 9)
            gauss = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
            r = t_best + range_noise * gauss
            if r < min_range:
                r = min_range
            out_range[si, i] = r
            out_mat[si, i] = mat_best
            inten = 255.0 * signal * (0.85 + 0.3 * _unit(key, 10))
            out_int[si, i] = min(255.0, inten)
