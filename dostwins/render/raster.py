"""EWA splatting of 3D gaussians, and z-buffered surfels, as Warp kernels, on the CPU device and on CUDA.

The pipeline follows the reference 3DGS tile rasterizer (and gsplat's conventions, so images agree):

1. ``project``: every (view, gaussian) pair. The gaussian's body-local centre, rotation and SH
   coefficients are posed with its body (``body_pos``/``body_quat`` of the view's world), moved into
   the camera frame (OpenCV: x right, y down, z forward), and projected with the pinhole Jacobian
   (clamped 30% beyond the field of view) to a 2D covariance blurred by ``eps2d``. Splats outside
   ``near``..``far``, with opacity below 1/255 or off-image are culled. The pixel rectangle where its
   alpha can reach 1/255 gives the tiles it touches. The colour is its SH evaluated along the viewing
   direction expressed in the body frame (the same as rotating the coefficients with the body).
2. prefix sum of the tile counts; ``emit``: one (tile, depth) key per (gaussian, tile) pair.
3. radix sort of the keys: per tile, gaussians front to back.
4. ``tile_ranges``: where each tile's run of keys starts and ends.
5. rasterize: front-to-back alpha compositing with alpha = min(0.999, o exp(-d^T conic d / 2)),
   skipping alpha < 1/255, stopping before the transmittance falls to 1e-4. In ``hybrid`` mode
   compositing also stops at the mesh depth of the pixel and the mesh colour fills the remaining
   transmittance. On CUDA one thread shades one pixel; on the CPU one thread walks a whole tile and
   composites each gaussian into the tile rows its ellipse covers, a row of 16 pixels as one vector
   (the same arithmetic per pixel, in SIMD lanes, with lane masks in place of branches).
6. ``finish``: per pixel, the composited gaussians over what remains behind them (below), or the
   background.

Surfels (``surfels``: the splats made from meshes) are opaque flat disks with a hard edge, drawn as OpenGL
draws triangles: a pixel centre inside a surfel's projected ellipse (d^T conic d <= 1, no blur) and on the kept
side of its clip lines (the edges of its triangle it is cut along) takes it where its plane is nearer than the
pixel's nearest opaque surface so far (the mesh depth in hybrid mode, then earlier surfels): a z-buffer by the
plane's exact depth at the pixel, not the centre's. Surfels sort by their footprint's nearest depth, so a pixel
is done once the next key lies behind its surface; gaussians in front of the surface composite over it as
before. With ``gouraud`` (``lighting.Gouraud``) a surfel's colour is its triangle's Gouraud shading: after
compositing, the lighting vertices of the triangles the pixels show are lit (MuJoCo's model, per view) and
``finish`` interpolates them where the pixel's ray meets the surfel's plane (perspective correct), times the
surfel's own colour (its texture).

Outputs per view: RGB, expected depth (normalised by alpha), median depth (where the transmittance
crosses 0.5) and alpha, as float32 arrays of shape (V, H, W[, 3]).

Warp starts quietly (:func:`init_warp`): its banner, and the CUDA-driver warning of a machine without a GPU,
are shown only with ``DOSTWINS_VERBOSE=1``.
"""

from __future__ import annotations

import os
import sys
import tempfile
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from .lighting import (KIND_DIRECTIONAL, KIND_HEADLIGHT, KIND_POSITIONAL, L_AMB, L_ATT, L_COSCUT, L_DIFF, L_DIR,
                       L_EXP, L_KIND, L_POS, L_SPEC, LIGHT_FIELDS, M_EMIT, M_SHINE, M_SPEC, Gouraud)
from .sh import C0, C1, C2, C3

if TYPE_CHECKING:
    from .splats import Splats

# forward rendering only; -O3 on the CPU too (the kernels are loop-heavy), with 16-float vectors in one
# AVX-512 register where the CPU has them
wp.set_module_options({"enable_backward": False, "optimization_level": 3, "cpu_compiler_flags":
                       "-march=native -mprefer-vector-width=512 -ffast-math -Wno-nan-infinity-disabled"})

# Warp kernels read module-level floats as constants (not tuples)
C2_0, C2_1, C2_2, C2_3, C2_4 = C2
C3_0, C3_1, C3_2, C3_3, C3_4, C3_5, C3_6 = C3

TILE = 16  # a tile row is one vec16
vec21 = wp.types.vector(length=LIGHT_FIELDS, dtype=wp.float32)  # one light (lighting.py's L_* fields)
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4
EDGE = 0.01  # pixels: margin of an ellipse's row range over float rounding
# sort keys: (view, tile) above 24 bits of log depth over [1 mm, 10 km] (steps of 1e-6 relative): fewer
# radix passes than a 32-bit depth, and nearer always sorts first
DEPTH_BITS = 24
LOG_Z0 = -6.907755278982137  # ln(1e-3)
DEPTH_SCALE = 16777215.0 / 16.11809565095832  # (2^24 - 1) / (ln(1e4) - ln(1e-3))

# ---- device functions --------------------------------------------------------------------------


@wp.func
def sh_color(sh: wp.array2d(dtype=wp.vec3), g: int, degree: int, d: wp.vec3) -> wp.vec3:
    c = C0 * sh[g, 0]
    if degree >= 1:
        x = d[0]
        y = d[1]
        z = d[2]
        c = c - C1 * y * sh[g, 1] + C1 * z * sh[g, 2] - C1 * x * sh[g, 3]
        if degree >= 2:
            xx = x * x
            yy = y * y
            zz = z * z
            c = (c + C2_0 * x * y * sh[g, 4] + C2_1 * y * z * sh[g, 5]
                 + C2_2 * (2.0 * zz - xx - yy) * sh[g, 6] + C2_3 * x * z * sh[g, 7]
                 + C2_4 * (xx - yy) * sh[g, 8])
            if degree >= 3:
                c = (c + C3_0 * y * (3.0 * xx - yy) * sh[g, 9] + C3_1 * x * y * z * sh[g, 10]
                     + C3_2 * y * (4.0 * zz - xx - yy) * sh[g, 11]
                     + C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[g, 12]
                     + C3_4 * x * (4.0 * zz - xx - yy) * sh[g, 13] + C3_5 * z * (xx - yy) * sh[g, 14]
                     + C3_6 * x * (xx - 3.0 * yy) * sh[g, 15])
    c = c + wp.vec3(0.5, 0.5, 0.5)
    return wp.vec3(wp.max(c[0], 0.0), wp.max(c[1], 0.0), wp.max(c[2], 0.0))


# ---- 1. projection -----------------------------------------------------------------------------


@wp.func
def surface_shade(col: wp.vec3, normal: wp.vec3, p: wp.vec3, eye: wp.vec3, forward: wp.vec3, material: wp.vec3,
                  lights: wp.array2d(dtype=vec21), lw: int, ambient: float) -> wp.vec3:
    """MuJoCo's (OpenGL's fixed-function) lighting of a surface point ``p`` with unit world ``normal`` and colour
    ``col`` seen from ``eye`` (looking along ``forward``, the headlight's direction): emission and global ambient,
    then per light ambient + diffuse + Blinn-Phong specular, attenuated and cut to its spot cone, clamped to
    [0, 1]; ``lighting.shade`` is the same in NumPy. ``lw``: the row of ``lights`` (one set of lights per world,
    or one for all) that lights this view's world. Splats without a normal (scans) are not lit."""
    view = wp.normalize(eye - p)
    out = col * (material[M_EMIT] + ambient)
    for i in range(lights.shape[1]):
        r = lights[lw, i]
        kind = r[L_KIND]
        att = float(1.0)
        L = wp.vec3(0.0, 0.0, 0.0)
        if kind == KIND_POSITIONAL:
            to = wp.vec3(r[L_POS], r[L_POS + 1], r[L_POS + 2]) - p
            dist = wp.length(to)
            L = to / wp.max(dist, 1e-12)
            att = 1.0 / (r[L_ATT] + r[L_ATT + 1] * dist + r[L_ATT + 2] * dist * dist)
            if r[L_COSCUT] > -1.0:
                c = -(L[0] * r[L_DIR] + L[1] * r[L_DIR + 1] + L[2] * r[L_DIR + 2])
                if c >= r[L_COSCUT]:
                    att = att * wp.pow(wp.max(c, 0.0), r[L_EXP])
                else:
                    att = 0.0
        elif kind == KIND_HEADLIGHT:
            L = -forward
        else:
            L = -wp.vec3(r[L_DIR], r[L_DIR + 1], r[L_DIR + 2])
        if att > 0.0:
            ndl = wp.dot(normal, L)
            lit = wp.vec3(r[L_AMB], r[L_AMB + 1], r[L_AMB + 2])
            spec = float(0.0)
            if ndl > 0.0:
                lit = lit + ndl * wp.vec3(r[L_DIFF], r[L_DIFF + 1], r[L_DIFF + 2])
                ndh = wp.max(wp.dot(normal, wp.normalize(L + view)), 0.0)
                if material[M_SPEC] > 0.0:
                    spec = material[M_SPEC] * wp.pow(ndh, material[M_SHINE])
            out = out + att * (wp.cw_mul(col, lit) + spec * wp.vec3(r[L_SPEC], r[L_SPEC + 1], r[L_SPEC + 2]))
    return wp.vec3(wp.clamp(out[0], 0.0, 1.0), wp.clamp(out[1], 0.0, 1.0), wp.clamp(out[2], 0.0, 1.0))


# One projected gaussian: centre (x, y) in pixels, conic (A, B, C) of the blurred 2D covariance,
# opacity, colour (r, g, b), camera depth z, half-height in pixels of its alpha >= 1/255 ellipse and
# that ellipse's level ln(opacity * 255) (alpha >= 1/255 <=> sigma <= level). A surfel's record has
# SURFEL_LEVEL or SURFEL_BLEND as its level and its footprint's nearest depth as z (its sort key). One record,
# 48 bytes: compositing reads one per (tile, splat) pair.
vec12 = wp.types.vector(length=12, dtype=wp.float32)
P_X, P_Y, P_A, P_B, P_C, P_OP, P_R, P_G, P_BL, P_Z, P_RY, P_LEVEL = range(12)
# A surfel's plane and clip lines, beside its record: the plane's inverse depth 1/z at the centre (W0), its change
# per pixel (WX, WY) and its least value over the footprint (WLO); up to CUTS clip lines (from Q_CUT, 3 values
# each: a pixel centre p is on the kept side of line (nx, ny, c) when n . (p - centre) <= c; (0, 0, 1) keeps all).
CUTS = 3
vecsurf = wp.types.vector(length=4 + 3 * CUTS, dtype=wp.float32)
Q_W0, Q_WX, Q_WY, Q_WLO, Q_CUT = range(5)
vec16 = wp.types.vector(length=16, dtype=wp.float32)  # a tile row: TILE pixels
# Surfels: opaque elliptical disks with a hard edge (the footprint d^T conic d <= 1, no blur), drawn like a
# mesh's triangles: the nearest by its plane's depth at the pixel centre wins (a z-buffer); gaussians in
# front of it are composited over it. One with an opacity below SURFEL_OPAQUE is blended instead.
SURFEL_LEVEL = -1.0
SURFEL_BLEND = -2.0
SURFEL_OPAQUE = 0.99
SURFEL_EPS = 1e-4  # pixels^2 added to a surfel's 2D covariance: a disk seen edge on keeps a conic
CUT_SLACK = 1e-3  # pixels a clip line keeps beyond its edge: the surfels on either side of an edge overlap
MAX_SPLATS = 1 << 24  # splat indices are kept in float32 lanes: exact below 2^24
# one view: world-to-camera rotation (9, row-major, from V_ROT), camera centre (3, from V_POS), intrinsics
# fx fy cx cy, and the index of the world it looks into
vec17 = wp.types.vector(length=17, dtype=wp.float32)
V_ROT, V_POS, V_FX, V_FY, V_CX, V_CY, V_WORLD = 0, 9, 12, 13, 14, 15, 16


@wp.kernel
def light_vertices(
    # Model:
    vbody: wp.array(dtype=int),
    vpoints: wp.array(dtype=wp.vec3),
    vnormals: wp.array(dtype=wp.vec3),
    vrgb: wp.array2d(dtype=wp.vec3),
    vmaterials: wp.array(dtype=wp.vec3),
    # Data in:
    poses: wp.array2d(dtype=wp.transform),
    cams: wp.array(dtype=vec17),
    lights: wp.array2d(dtype=vec21),
    ambient: float,
    needed: wp.array2d(dtype=int),
    # Data out:
    out: wp.array2d(dtype=wp.vec3),
) -> None:
    """Every (view, lighting vertex) pair a pixel needs: the vertex posed with its body and lit as MuJoCo lights
    the vertices of the triangles it draws (Gouraud shading interpolates these colours across each triangle).
    ``vrgb`` and ``lights`` hold one row per world, or one for all."""
    v, k = wp.tid()
    if needed[v, k] == 0:
        return
    cv = cams[v]
    w = int(cv[V_WORLD])
    b = vbody[k]
    p = vpoints[k]
    nrm = vnormals[k]
    if b != 0:
        tf = poses[w, b]
        p = wp.transform_point(tf, p)
        nrm = wp.quat_rotate(wp.transform_get_rotation(tf), nrm)
    cam_world = wp.vec3(cv[V_POS + 0], cv[V_POS + 1], cv[V_POS + 2])
    forward = wp.vec3(cv[V_ROT + 6], cv[V_ROT + 7], cv[V_ROT + 8])  # the camera's z axis in the world
    out[v, k] = surface_shade(vrgb[wp.min(w, vrgb.shape[0] - 1), k], nrm, p, cam_world, forward, vmaterials[k],
                              lights, wp.min(w, lights.shape[0] - 1), ambient)


@wp.func
def cut_line(a: wp.vec3, b: wp.vec3, body: int, pose: wp.transform, R: wp.mat33, cam_world: wp.vec3, fx: float,
             fy: float, cx: float, cy: float, near: float, mx: float, my: float) -> wp.vec3:
    """The clip line of a surfel at the image of the body-frame segment a-b (its triangle's edge): (nx, ny, c)
    with n a unit normal, keeping the pixel centres p with n . (p - (mx, my)) <= c, the side of the surfel's centre
    (mx, my). c = 1e38 (no line) where an end is behind the near plane or the edge is seen end on."""
    none = wp.vec3(0.0, 0.0, 1e38)
    aw = a
    bw = b
    if body != 0:
        aw = wp.transform_point(pose, a)
        bw = wp.transform_point(pose, b)
    pa = R * (aw - cam_world)
    pb = R * (bw - cam_world)
    if pa[2] < near or pb[2] < near:
        return none
    ua = wp.vec2(fx * pa[0] / pa[2] + cx, fy * pa[1] / pa[2] + cy)
    ub = wp.vec2(fx * pb[0] / pb[2] + cx, fy * pb[1] / pb[2] + cy)
    d = ub - ua
    ln = wp.length(d)
    if ln < 1e-6:
        return none
    n = wp.vec2(-d[1], d[0]) / ln
    f = wp.dot(n, wp.vec2(mx, my) - ua)  # the centre's signed distance from the line
    if f > 0.0:
        n = -n
    return wp.vec3(n[0], n[1], wp.abs(f) + CUT_SLACK)


@wp.kernel
def project(
    # Model:
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.quat),
    scales: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    sh: wp.array2d(dtype=wp.vec3),
    body: wp.array(dtype=int),
    degree: int,
    near: float,
    far: float,
    eps2d: float,
    normals: wp.array(dtype=wp.vec3),
    materials: wp.array(dtype=wp.vec3),
    shaded: int,
    cull: int,
    surfel: wp.array(dtype=int),
    corners: wp.array(dtype=wp.vec3i),
    cuts: wp.array(dtype=int),
    vpoints: wp.array(dtype=wp.vec3),
    gouraud: int,
    # Data in:
    poses: wp.array2d(dtype=wp.transform),
    cams: wp.array(dtype=vec17),
    width: int,
    height: int,
    tiles_x: int,
    tiles_y: int,
    lights: wp.array2d(dtype=vec21),
    ambient: float,
    # Data out:
    out: wp.array2d(dtype=vec12),
    out_surf: wp.array2d(dtype=vecsurf),
    out_rect: wp.array2d(dtype=wp.vec4i),
    out_count: wp.array(dtype=int),
) -> None:
    v, g = wp.tid()
    n = means.shape[0]
    out_count[v * n + g] = 0
    cv = cams[v]
    w = int(cv[V_WORLD])
    b = body[g]
    bq = wp.quat_identity()
    p_world = means[g]
    q_world = quats[g]
    if b != 0:  # body 0 is the world: its splats are already in place
        tf = poses[w, b]
        bq = wp.transform_get_rotation(tf)
        p_world = wp.transform_point(tf, p_world)
        q_world = bq * q_world
    R = wp.mat33(cv[V_ROT + 0], cv[V_ROT + 1], cv[V_ROT + 2],  # world -> camera
                 cv[V_ROT + 3], cv[V_ROT + 4], cv[V_ROT + 5],
                 cv[V_ROT + 6], cv[V_ROT + 7], cv[V_ROT + 8])
    cam_world = wp.vec3(cv[V_POS + 0], cv[V_POS + 1], cv[V_POS + 2])  # camera centre in the world
    p = R * (p_world - cam_world)
    z = p[2]
    op = opacities[g]
    if z < near or z > far or op < ALPHA_MIN:
        return
    is_surfel = surfel[g]
    if cull != 0:  # a surface splat seen from behind is culled, as the mesh renderer culls back faces
        facing = is_surfel
        if facing == 0 and shaded != 0:
            if wp.length_sq(normals[g]) > 0.0:
                facing = 1
        if facing != 0:
            if wp.dot(wp.quat_rotate(q_world, wp.vec3(0.0, 0.0, 1.0)), cam_world - p_world) < 0.0:
                return
    fx = cv[V_FX]
    fy = cv[V_FY]
    cx = cv[V_CX]
    cy = cv[V_CY]
    mx = fx * p[0] / z + cx
    my = fy * p[1] / z + cy
    lim_xp = (float(width) - cx) / fx + 0.15 * float(width) / fx
    lim_xn = cx / fx + 0.15 * float(width) / fx
    lim_yp = (float(height) - cy) / fy + 0.15 * float(height) / fy
    lim_yn = cy / fy + 0.15 * float(height) / fy
    # cheap frustum cull first, from a bound on the pixel radius: a row of the projection's Jacobian is at
    # most f/z * sqrt(1 + lim^2) long, so sqrt(cov2d) <= that * the largest scale + sqrt(eps2d)
    s = scales[g]
    lim = wp.max(wp.max(lim_xp, lim_xn), wp.max(lim_yp, lim_yn))
    jmax = wp.max(fx, fy) / z * wp.sqrt(1.0 + lim * lim)
    bound = 3.33 * (jmax * wp.max(s[0], wp.max(s[1], s[2])) + wp.sqrt(eps2d)) + 1.0
    if mx + bound <= 0.0 or mx - bound >= float(width) or my + bound <= 0.0 or my - bound >= float(height):
        return
    # camera covariance (R Rg S)(R Rg S)^T of the posed gaussian
    M = R * wp.quat_to_matrix(q_world) * wp.diag(s)
    cov_c = M * wp.transpose(M)
    tx = z * wp.clamp(p[0] / z, -lim_xn, lim_xp)
    ty = z * wp.clamp(p[1] / z, -lim_yn, lim_yp)
    j0 = wp.vec3(fx / z, 0.0, -fx * tx / (z * z))  # rows of the projection's Jacobian
    j1 = wp.vec3(0.0, fy / z, -fy * ty / (z * z))
    blur = eps2d
    if is_surfel != 0:
        blur = SURFEL_EPS
    a = wp.dot(j0, cov_c * j0) + blur
    bb = wp.dot(j0, cov_c * j1)
    c = wp.dot(j1, cov_c * j1) + blur
    det = a * c - bb * bb
    if det <= 0.0:
        return
    level = wp.log(op / ALPHA_MIN)
    extend = wp.min(3.33, wp.sqrt(2.0 * level))
    if is_surfel != 0:  # the disk's edge: d^T conic d = 1
        extend = 1.0
    rx = wp.ceil(extend * wp.sqrt(a))
    ry = wp.ceil(extend * wp.sqrt(c))
    if mx + rx <= 0.0 or mx - rx >= float(width) or my + ry <= 0.0 or my - ry >= float(height):
        return
    x0 = wp.clamp(int(wp.floor((mx - rx) / float(TILE))), 0, tiles_x)
    x1 = wp.clamp(int(wp.ceil((mx + rx) / float(TILE))), 0, tiles_x)
    y0 = wp.clamp(int(wp.floor((my - ry) / float(TILE))), 0, tiles_y)
    y1 = wp.clamp(int(wp.ceil((my + ry) / float(TILE))), 0, tiles_y)
    count = (x1 - x0) * (y1 - y0)
    if count <= 0:
        return
    # SH along the viewing direction, expressed in the gaussian's body frame
    dirn = wp.normalize(p_world - cam_world)
    if b != 0:
        dirn = wp.quat_rotate_inv(bq, dirn)
    col = sh_color(sh, g, degree, dirn)
    gouraud_lit = 0
    if gouraud != 0 and is_surfel != 0:
        if corners[g][0] >= 0:  # lit per pixel from its triangle's vertices (finish): its own colour is a texture
            gouraud_lit = 1
    if shaded != 0 and gouraud_lit == 0:
        normal = normals[g]
        if wp.length_sq(normal) > 0.0:  # lit surface colours saturate per splat, as a mesh renderer's vertices
            forward = wp.vec3(cv[V_ROT + 6], cv[V_ROT + 7], cv[V_ROT + 8])  # the camera's z axis in the world
            col = surface_shade(col, wp.quat_rotate(bq, normal), p_world, cam_world, forward, materials[g],
                                lights, wp.min(w, lights.shape[0] - 1), ambient)
    rec = vec12()
    rec[P_X] = mx
    rec[P_Y] = my
    rec[P_A] = c / det
    rec[P_B] = -bb / det
    rec[P_C] = a / det
    rec[P_OP] = op
    rec[P_R] = col[0]
    rec[P_G] = col[1]
    rec[P_BL] = col[2]
    rec[P_Z] = z
    rec[P_RY] = wp.sqrt(2.0 * level * c)
    rec[P_LEVEL] = level
    if is_surfel != 0:
        # depth over the disk: z +- its half range; the plane's inverse depth is affine in pixels
        half = wp.sqrt(wp.max(cov_c[2, 2], 0.0))
        znear = wp.max(z - half, near)
        rec[P_Z] = znear
        rec[P_RY] = wp.sqrt(c)
        rec[P_LEVEL] = SURFEL_LEVEL
        if op < SURFEL_OPAQUE:
            rec[P_LEVEL] = SURFEL_BLEND
        nc = R * wp.quat_rotate(q_world, wp.vec3(0.0, 0.0, 1.0))
        denom = wp.dot(nc, p)
        sx = vecsurf()
        sx[Q_W0] = 1.0 / z
        if wp.abs(denom) > 1e-12 * z:
            sx[Q_WX] = nc[0] / (fx * denom)
            sx[Q_WY] = nc[1] / (fy * denom)
        sx[Q_WLO] = 1.0 / (z + half)
        for k in range(CUTS):
            sx[Q_CUT + 3 * k + 2] = 1.0
        if gouraud_lit != 0:
            cr = corners[g]
            cut = cuts[g]
            nl = int(0)
            for e in range(3):
                if (cut & (1 << e)) != 0:
                    line = cut_line(vpoints[cr[e]], vpoints[cr[(e + 1) % 3]], b, poses[w, b], R, cam_world, fx, fy,
                                    cx, cy, near, mx, my)
                    if line[2] < 1e30:
                        sx[Q_CUT + 3 * nl + 0] = line[0]
                        sx[Q_CUT + 3 * nl + 1] = line[1]
                        sx[Q_CUT + 3 * nl + 2] = line[2]
                        nl += 1
        out_surf[v, g] = sx
    out[v, g] = rec
    out_rect[v, g] = wp.vec4i(x0, y0, x1, y1)
    out_count[v * n + g] = count


# ---- 2-4. keys, sorting, tile ranges -----------------------------------------------------------


@wp.kernel
def total_count(
    # Data in:
    counts: wp.array(dtype=int),
    offsets: wp.array(dtype=int),
    # Data out:
    out: wp.array(dtype=int),
) -> None:
    last = counts.shape[0] - 1
    out[0] = offsets[last] + counts[last]


@wp.kernel
def emit(
    # Data in:
    counts: wp.array(dtype=int),
    offsets: wp.array(dtype=int),
    rect: wp.array2d(dtype=wp.vec4i),
    proj: wp.array2d(dtype=vec12),
    tiles_x: int,
    tiles_per_view: int,
    # Data out:
    keys: wp.array(dtype=wp.int64),
    values: wp.array(dtype=int),
) -> None:
    v, g = wp.tid()
    n = proj.shape[1]
    i = v * n + g
    if counts[i] == 0:
        return
    r = rect[v, g]
    q = wp.int64(wp.clamp((wp.log(proj[v, g][P_Z]) - LOG_Z0) * DEPTH_SCALE, 0.0, 16777215.0))
    base = offsets[i]
    for ty in range(r[1], r[3]):
        for tx in range(r[0], r[2]):
            tile = wp.int64(v * tiles_per_view + ty * tiles_x + tx)
            keys[base] = (tile << wp.int64(DEPTH_BITS)) | q
            values[base] = i
            base += 1


@wp.kernel
def tile_ranges(
    # Data in:
    keys: wp.array(dtype=wp.int64),
    count: int,
    # Data out:
    starts: wp.array(dtype=int),
    ends: wp.array(dtype=int),
) -> None:
    i = wp.tid()
    tile = int(keys[i] >> wp.int64(DEPTH_BITS))
    if i == 0:
        starts[tile] = 0
    else:
        prev = int(keys[i - 1] >> wp.int64(DEPTH_BITS))
        if prev != tile:
            ends[prev] = i
            starts[tile] = i
    if i == count - 1:
        ends[tile] = count


@wp.kernel
def gather(
    # Data in:
    values: wp.array(dtype=int),
    proj: wp.array2d(dtype=vec12),
    # Data out:
    out: wp.array(dtype=vec12),
) -> None:
    """The projected records in sorted order, so compositing reads them one after another."""
    i = wp.tid()
    gi = values[i]
    n = proj.shape[1]
    out[i] = proj[gi // n, gi % n]


# ---- 5. compositing ----------------------------------------------------------------------------


@wp.func
def mesh_inverse_depth(mesh_depth: wp.array3d(dtype=float), v: int, py: int, px: int) -> float:
    """1 / the mesh depth of a pixel; 0 where the mesh renderer saw nothing."""
    md = mesh_depth[v, py, px]
    if md < 1e30:
        return 1.0 / md
    return 0.0


# What compositing leaves per pixel for the finish: the gaussians' colour and depth sums, the transmittance left,
# the median depth and the nearest opaque surface's inverse depth (0: none) and surfel (-1: the mesh or none).
vec8 = wp.types.vector(length=8, dtype=wp.float32)
F_R, F_G, F_B, F_T, F_D, F_M, F_W, F_SURF = range(8)


@wp.func
def store_pixel(v: int, py: int, px: int, T: float, rgb: wp.vec3, dsum: float, median: float, surface_w: float,
                surface: int, state: wp.array3d(dtype=vec8)) -> None:
    st = vec8()
    st[F_R] = rgb[0]
    st[F_G] = rgb[1]
    st[F_B] = rgb[2]
    st[F_T] = T
    st[F_D] = dsum
    st[F_M] = median
    st[F_W] = surface_w
    st[F_SURF] = float(surface)
    state[v, py, px] = st


@wp.kernel
def mark_vertices(
    # Model:
    corners: wp.array(dtype=wp.vec3i),
    # Data in:
    state: wp.array3d(dtype=vec8),
    # Data out:
    needed: wp.array2d(dtype=int),
) -> None:
    """The lighting vertices of the triangles of the surfels that pixels show."""
    v, py, px = wp.tid()
    st = state[v, py, px]
    if st[F_W] > 0.0 and st[F_SURF] >= 0.0:
        cr = corners[int(st[F_SURF] + 0.5)]
        if cr[0] >= 0:
            needed[v, cr[0]] = 1
            needed[v, cr[1]] = 1
            needed[v, cr[2]] = 1


@wp.func
def gouraud_color(g: int, px: int, py: int, cv: vec17, pose: wp.transform, body: int, means: wp.array(dtype=wp.vec3),
                  quats: wp.array(dtype=wp.quat), cr: wp.vec3i, bary: wp.array(dtype=wp.vec2),
                  bgrad1: wp.array(dtype=wp.vec3), bgrad2: wp.array(dtype=wp.vec3), lit: wp.array2d(dtype=wp.vec3),
                  v: int) -> wp.vec3:
    """The Gouraud colour of surfel ``g``'s triangle where the pixel's ray meets the surfel's plane (perspective
    correct, as OpenGL interpolates), within the range of its vertices' colours."""
    R = wp.mat33(cv[V_ROT + 0], cv[V_ROT + 1], cv[V_ROT + 2],
                 cv[V_ROT + 3], cv[V_ROT + 4], cv[V_ROT + 5],
                 cv[V_ROT + 6], cv[V_ROT + 7], cv[V_ROT + 8])
    eye = wp.vec3(cv[V_POS + 0], cv[V_POS + 1], cv[V_POS + 2])
    ray = wp.transpose(R) * wp.vec3((float(px) + 0.5 - cv[V_CX]) / cv[V_FX], (float(py) + 0.5 - cv[V_CY]) / cv[V_FY],
                                    1.0)
    if body != 0:  # the ray in the body's frame
        eye = wp.transform_point(wp.transform_inverse(pose), eye)
        ray = wp.quat_rotate_inv(wp.transform_get_rotation(pose), ray)
    m = means[g]
    nrm = wp.quat_rotate(quats[g], wp.vec3(0.0, 0.0, 1.0))
    den = wp.dot(nrm, ray)
    x = m
    if wp.abs(den) > 1e-12:
        x = eye + ray * (wp.dot(nrm, m - eye) / den)
    b = bary[g]
    b1 = b[0] + wp.dot(bgrad1[g], x - m)
    b2 = b[1] + wp.dot(bgrad2[g], x - m)
    c0 = lit[v, cr[0]]
    c1 = lit[v, cr[1]]
    c2 = lit[v, cr[2]]
    c = c0 + b1 * (c1 - c0) + b2 * (c2 - c0)
    return wp.min(wp.max(c, wp.min(c0, wp.min(c1, c2))), wp.max(c0, wp.max(c1, c2)))


@wp.kernel
def finish(
    # Model:
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.quat),
    body: wp.array(dtype=int),
    corners: wp.array(dtype=wp.vec3i),
    bary: wp.array(dtype=wp.vec2),
    bgrad1: wp.array(dtype=wp.vec3),
    bgrad2: wp.array(dtype=wp.vec3),
    gouraud: int,
    # Data in:
    state: wp.array3d(dtype=vec8),
    proj: wp.array2d(dtype=vec12),
    lit: wp.array2d(dtype=wp.vec3),
    poses: wp.array2d(dtype=wp.transform),
    cams: wp.array(dtype=vec17),
    background: wp.vec3,
    mesh_rgb: wp.array3d(dtype=wp.vec3),
    # Data out:
    out_rgb: wp.array3d(dtype=wp.vec3),
    out_depth: wp.array3d(dtype=float),
    out_median: wp.array3d(dtype=float),
    out_alpha: wp.array3d(dtype=float),
) -> None:
    """Write a pixel: the gaussians composited over the nearest opaque surface (a surfel, with its triangle's
    Gouraud colour times its own where it has one; else the mesh) or, where there is none, the background."""
    v, py, px = wp.tid()
    st = state[v, py, px]
    T = st[F_T]
    surface_w = st[F_W]
    d = st[F_D]
    alpha = 1.0 - T
    med = st[F_M]
    behind = background
    if surface_w > 0.0:
        g = int(wp.floor(st[F_SURF] + 0.5))
        if g >= 0:
            rec = proj[v, g]
            behind = wp.vec3(rec[P_R], rec[P_G], rec[P_BL])
            if gouraud != 0:
                cr = corners[g]
                if cr[0] >= 0:
                    cv = cams[v]
                    b = body[g]
                    shade = gouraud_color(g, px, py, cv, poses[int(cv[V_WORLD]), b], b, means, quats, cr, bary,
                                          bgrad1, bgrad2, lit, v)
                    behind = wp.cw_mul(shade, behind)
        else:
            behind = mesh_rgb[v, py, px]
        sd = 1.0 / surface_w
        d = d + T * sd
        if med == 0.0:
            med = sd
        alpha = 1.0
    out_rgb[v, py, px] = wp.vec3(st[F_R], st[F_G], st[F_B]) + T * behind
    if alpha > 1e-6:
        out_depth[v, py, px] = d / alpha
    else:
        out_depth[v, py, px] = 0.0
    out_median[v, py, px] = med
    out_alpha[v, py, px] = alpha


@wp.func
def exp_neg(x: float) -> float:
    """exp(-x) for 0 <= x <= 6 (the range alpha >= 1/255 allows), relative error < 5e-6: a degree-6
    Taylor polynomial at x / 16, squared four times. Much cheaper than expf on the CPU."""
    y = x * 0.0625
    p = 1.0 - y * (1.0 - y * (0.5 - y * (0.16666667 - y * (0.041666668 - y * (0.008333334 - y * 0.0013888889)))))
    p = p * p
    p = p * p
    p = p * p
    return p * p


@wp.func
def splat_sigma(rec: vec12, px: int, py: int) -> float:
    """Half the squared Mahalanobis distance of a pixel centre from a projected splat's centre."""
    dx = rec[P_X] - (float(px) + 0.5)
    dy = rec[P_Y] - (float(py) + 0.5)
    return 0.5 * (rec[P_A] * dx * dx + rec[P_C] * dy * dy) + rec[P_B] * dx * dy


@wp.func
def splat_alpha(rec: vec12, px: int, py: int) -> float:
    """The alpha of a projected gaussian at a pixel centre; 0 where gsplat's rules skip it."""
    sigma = splat_sigma(rec, px, py)
    if sigma < 0.0 or sigma > rec[P_LEVEL]:
        return 0.0
    a = wp.min(ALPHA_MAX, rec[P_OP] * exp_neg(sigma))
    if a < ALPHA_MIN:
        return 0.0
    return a


@wp.func
def in_surfel(rec: vec12, sx: vecsurf, px: int, py: int) -> int:
    """1 where a pixel centre lies on a surfel's disk and on the kept side of its clip lines."""
    if splat_sigma(rec, px, py) > 0.5:
        return 0
    dx = float(px) + 0.5 - rec[P_X]
    dy = float(py) + 0.5 - rec[P_Y]
    for k in range(CUTS):
        if sx[Q_CUT + 3 * k] * dx + sx[Q_CUT + 3 * k + 1] * dy > sx[Q_CUT + 3 * k + 2]:
            return 0
    return 1


@wp.func
def plane_w(rec: vec12, sx: vecsurf, px: int, py: int) -> float:
    """A surfel's plane's inverse depth at a pixel centre, within the disk's depth range."""
    w = sx[Q_W0] + sx[Q_WX] * (float(px) + 0.5 - rec[P_X]) + sx[Q_WY] * (float(py) + 0.5 - rec[P_Y])
    return wp.clamp(w, sx[Q_WLO], 1.0 / rec[P_Z])


@wp.kernel
def rasterize_pixels(
    # Data in:
    starts: wp.array(dtype=int),
    ends: wp.array(dtype=int),
    recs: wp.array(dtype=vec12),
    values: wp.array(dtype=int),
    proj: wp.array2d(dtype=vec12),
    surf: wp.array2d(dtype=vecsurf),
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_view: int,
    hybrid: int,
    with_depth: int,
    mesh_depth: wp.array3d(dtype=float),
    # Data out:
    state: wp.array3d(dtype=vec8),
) -> None:
    """One thread per pixel; the threads of a tile are consecutive, so they read the same gaussians."""
    t = wp.tid()
    local = t % (TILE * TILE)
    tile_global = t // (TILE * TILE)
    v = tile_global // tiles_per_view
    tile = tile_global % tiles_per_view
    px = (tile % tiles_x) * TILE + local % TILE
    py = (tile // tiles_x) * TILE + local // TILE
    if px >= width or py >= height:
        return
    n = proj.shape[1]
    surface_w = float(0.0)  # inverse depth of the nearest opaque surface so far (mesh or surfel), 0: none
    surface = int(-1)
    if hybrid != 0:
        surface_w = mesh_inverse_depth(mesh_depth, v, py, px)
    T = float(1.0)
    color = wp.vec3(0.0, 0.0, 0.0)
    dsum = float(0.0)
    median = float(0.0)
    for i in range(starts[tile_global], ends[tile_global]):
        rec = recs[i]
        z = rec[P_Z]
        if z * surface_w > 1.0:  # the surface is nearer than this splat and every later one
            break
        a = float(0.0)
        if rec[P_LEVEL] < 0.0:  # a surfel
            g = values[i] - v * n
            sx = surf[v, g]
            if in_surfel(rec, sx, px, py) != 0:
                if rec[P_LEVEL] == SURFEL_LEVEL:
                    w = plane_w(rec, sx, px, py)
                    if w > surface_w:
                        surface_w = w
                        surface = g
                    continue
                a = wp.min(ALPHA_MAX, rec[P_OP])
        else:
            a = splat_alpha(rec, px, py)
        if a == 0.0:
            continue
        nT = T * (1.0 - a)
        if nT <= T_MIN:
            break
        w = a * T
        color = color + w * wp.vec3(rec[P_R], rec[P_G], rec[P_BL])
        if with_depth != 0:
            dsum = dsum + w * z
            if median == 0.0 and nT < 0.5:
                median = z
        T = nT
    store_pixel(v, py, px, T, color, dsum, median, surface_w, surface, state)


# rows of a tile in rasterize_rows' state: one vec16 per (channel, tile row): transmittance, colour sums, depth
# sum, median depth, which pixels are still compositing (1/0), the nearest opaque surface's inverse depth (0:
# none) and its surfel (-1: the mesh)
ROW_T, ROW_R, ROW_G, ROW_B, ROW_D, ROW_M, ROW_LIVE, ROW_W, ROW_SURF = 0, 1, 2, 3, 4, 5, 6, 7, 8
ROW_CHANNELS = 9


@wp.func(inline=True)
def exp_neg16(x: vec16) -> vec16:
    """:func:`exp_neg` on 16 lanes at once, the polynomial in Estrin's form (a shorter dependency chain)."""
    y = x * 0.0625
    y2 = wp.cw_mul(y, y)
    lo = (vec16(1.0) - y) + wp.cw_mul(y2, vec16(0.5) - y * 0.16666667)
    hi = (vec16(0.041666668) - y * 0.008333334) + y2 * 0.0013888889
    p = lo + wp.cw_mul(wp.cw_mul(y2, y2), hi)
    p = wp.cw_mul(p, p)
    p = wp.cw_mul(p, p)
    p = wp.cw_mul(p, p)
    return wp.cw_mul(p, p)


@wp.func(inline=True)
def is_negative(x: vec16) -> vec16:
    """1 where x < 0, else 0 (lane masks as numbers: the loops stay branch-free, so they vectorize)."""
    return vec16(0.5) - 0.5 * wp.sign(x)


@wp.func(inline=True)
def row_sigma(dx: vec16, half_a_dx: vec16, b: float, c: float, dy: float) -> vec16:
    """Half the squared Mahalanobis distance of one tile row's pixel centres from a splat's centre."""
    return wp.cw_mul(half_a_dx + vec16(b * dy), dx) + vec16(0.5 * c * dy * dy)


@wp.func(inline=True)
def row_alpha(dx: vec16, half_a_dx: vec16, b: float, c: float, dy: float, op: float) -> vec16:
    """A gaussian's alpha along one tile row (before the 1/255 cut): min(0.999, o exp(-sigma))."""
    sigma = row_sigma(dx, half_a_dx, b, c, dy)
    return wp.min(vec16(ALPHA_MAX), op * exp_neg16(wp.min(sigma, vec16(8.0))))


@wp.func(inline=True)
def surface_done(rows: wp.array2d(dtype=vec16), t: int, ly: int, live: vec16, z: float) -> vec16:
    """``live`` without the pixels whose opaque surface is nearer than depth ``z`` (so than every later splat)."""
    return live - wp.cw_mul(live, is_negative(vec16(1.0) - rows[t, ROW_W * TILE + ly] * z))


@wp.func(inline=True)
def composite_row(rows: wp.array2d(dtype=vec16), row_left: wp.array2d(dtype=int), t: int, ly: int, a: vec16,
                  rec: vec12, surfaces: int, with_depth: int) -> int:
    """Composite one gaussian (alpha ``a`` per lane) into row ``ly`` of tile ``t``; returns how many of the
    row's pixels finished."""
    left = row_left[t, ly]
    if left == 0:
        return 0
    ones = vec16(1.0)
    z = rec[P_Z]
    live = rows[t, ROW_LIVE * TILE + ly]
    if surfaces != 0:  # pixels whose opaque surface is nearer than this gaussian are done
        live = surface_done(rows, t, ly, live, z)
    a = wp.cw_mul(a, wp.cw_mul(live, ones - is_negative(a - vec16(ALPHA_MIN))))
    if wp.dot(a, ones) == 0.0 and surfaces == 0:  # no pixel of the row takes this gaussian
        return 0
    T = rows[t, ROW_T * TILE + ly]
    # a pixel whose transmittance would fall below T_MIN stops before this gaussian (and is done)
    keep = ones - is_negative((T - wp.cw_mul(T, a)) - vec16(T_MIN))
    a = wp.cw_mul(a, keep)
    w = wp.cw_mul(a, T)
    nT = T - w
    rows[t, ROW_T * TILE + ly] = nT
    rows[t, ROW_R * TILE + ly] = rows[t, ROW_R * TILE + ly] + rec[P_R] * w
    rows[t, ROW_G * TILE + ly] = rows[t, ROW_G * TILE + ly] + rec[P_G] * w
    rows[t, ROW_B * TILE + ly] = rows[t, ROW_B * TILE + ly] + rec[P_BL] * w
    if with_depth != 0:
        rows[t, ROW_D * TILE + ly] = rows[t, ROW_D * TILE + ly] + z * w
        med = rows[t, ROW_M * TILE + ly]
        first = wp.cw_mul(ones - is_negative(-med), is_negative(nT - vec16(0.5)))  # unset, and T < 0.5
        rows[t, ROW_M * TILE + ly] = med + z * wp.cw_mul(first, is_negative(-w))
    live = wp.cw_mul(live, keep)
    rows[t, ROW_LIVE * TILE + ly] = live
    now = int(wp.dot(live, ones) + 0.5)
    row_left[t, ly] = now
    return left - now


@wp.func(inline=True)
def surfel_row(rows: wp.array2d(dtype=vec16), row_left: wp.array2d(dtype=int), t: int, ly: int, inside: vec16,
               w: vec16, g: float, z: float) -> int:
    """Draw one opaque surfel into row ``ly`` of tile ``t``: it becomes the surface of the live pixels inside its
    disk where its plane (inverse depth ``w`` per lane) is nearer than theirs; returns how many pixels finished
    (their surface is nearer than the surfel's nearest depth ``z``)."""
    left = row_left[t, ly]
    if left == 0:
        return 0
    live = surface_done(rows, t, ly, rows[t, ROW_LIVE * TILE + ly], z)
    W = rows[t, ROW_W * TILE + ly]
    take = wp.cw_mul(wp.cw_mul(live, inside), is_negative(W - w))
    rows[t, ROW_W * TILE + ly] = W + wp.cw_mul(take, w - W)
    S = rows[t, ROW_SURF * TILE + ly]
    rows[t, ROW_SURF * TILE + ly] = S + wp.cw_mul(take, vec16(g) - S)
    rows[t, ROW_LIVE * TILE + ly] = live
    now = int(wp.dot(live, vec16(1.0)) + 0.5)
    row_left[t, ly] = now
    return left - now


@wp.kernel
def rasterize_rows(
    # Data in:
    starts: wp.array(dtype=int),
    ends: wp.array(dtype=int),
    values: wp.array(dtype=int),
    proj: wp.array2d(dtype=vec12),
    surf: wp.array2d(dtype=vecsurf),
    width: int,
    height: int,
    tiles_x: int,
    tiles_per_view: int,
    hybrid: int,
    with_depth: int,
    mesh_depth: wp.array3d(dtype=float),
    surfaces: int,
    # Scratch (per tile row):
    rows: wp.array2d(dtype=vec16),
    row_left: wp.array2d(dtype=int),
    # Data out:
    state: wp.array3d(dtype=vec8),
) -> None:
    """One thread per tile, for the CPU: each splat updates whole tile rows, 16 pixels as one vector.

    Per tile row, ``rows`` holds the ROW_* channels; ``row_left`` counts the row's live pixels, so rows that are
    done are skipped and the tile stops when none is left. The arithmetic is gsplat's (and the per-pixel
    kernel's), per lane. ``surfaces``: opaque surfaces (a mesh or surfels) may end pixels.
    """
    tile_global = wp.tid()
    v = tile_global // tiles_per_view
    tile = tile_global % tiles_per_view
    x0 = (tile % tiles_x) * TILE
    y0 = (tile // tiles_x) * TILE
    nx = wp.min(x0 + TILE, width) - x0
    ny = wp.min(y0 + TILE, height) - y0
    n = proj.shape[1]
    cols = vec16(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0)
    ones = vec16(1.0)
    live0 = vec16(0.0)
    for k in range(nx):
        live0[k] = 1.0
    for ly in range(TILE):
        for c in range(ROW_CHANNELS):
            rows[tile_global, c * TILE + ly] = vec16(0.0)
        rows[tile_global, ROW_T * TILE + ly] = ones
        rows[tile_global, ROW_SURF * TILE + ly] = vec16(-1.0)
        row_left[tile_global, ly] = 0
        if ly < ny:
            rows[tile_global, ROW_LIVE * TILE + ly] = live0
            row_left[tile_global, ly] = nx
            if hybrid != 0:
                mw = vec16(0.0)
                for k in range(nx):
                    mw[k] = mesh_inverse_depth(mesh_depth, v, y0 + ly, x0 + k)
                rows[tile_global, ROW_W * TILE + ly] = mw
    remaining = nx * ny
    for i in range(starts[tile_global], ends[tile_global]):
        if remaining == 0:
            break
        gi = values[i] - v * n
        rec = proj[v, gi]  # the gaussians' memory order is spatial: no gather needed
        mx = rec[P_X] - 0.5 - float(x0)  # centre relative to the first pixel centre of the tile
        my = rec[P_Y] - 0.5 - float(y0)
        op = rec[P_OP]
        ly0 = wp.max(0, int(wp.ceil(my - rec[P_RY] - EDGE)))
        ly1 = wp.min(ny, int(wp.floor(my + rec[P_RY] + EDGE)) + 1)
        dx = vec16(mx) - cols
        half_a_dx = (0.5 * rec[P_A]) * dx
        if rec[P_LEVEL] < 0.0:  # a surfel: inside its disk or not
            opaque = rec[P_LEVEL] == SURFEL_LEVEL
            sx = surf[v, gi]
            w0 = vec16(sx[Q_W0]) - sx[Q_WX] * dx
            wlo = vec16(sx[Q_WLO])
            whi = vec16(1.0 / rec[P_Z])
            for ly in range(ly0, ly1):
                if row_left[tile_global, ly] > 0:
                    dy = my - float(ly)
                    inside = is_negative(row_sigma(dx, half_a_dx, rec[P_B], rec[P_C], dy) - vec16(0.5))
                    for k in range(CUTS):
                        if sx[Q_CUT + 3 * k] != 0.0 or sx[Q_CUT + 3 * k + 1] != 0.0:
                            # n . (p - centre) with p - centre = (-dx, -dy) per lane
                            side = vec16(-sx[Q_CUT + 3 * k + 1] * dy - sx[Q_CUT + 3 * k + 2])
                            side = side - sx[Q_CUT + 3 * k] * dx
                            inside = wp.cw_mul(inside, is_negative(side))
                    if opaque:
                        w = wp.min(wp.max(w0 - vec16(sx[Q_WY] * dy), wlo), whi)
                        remaining -= surfel_row(rows, row_left, tile_global, ly, inside, w, float(gi), rec[P_Z])
                    else:
                        a = wp.min(ALPHA_MAX, op) * inside
                        remaining -= composite_row(rows, row_left, tile_global, ly, a, rec, surfaces, with_depth)
            continue
        # two rows per step: their exponentials are independent, so the CPU overlaps them
        ly = ly0
        while ly < ly1:
            dy = my - float(ly)
            if ly + 1 < ly1 and row_left[tile_global, ly] + row_left[tile_global, ly + 1] > 0:
                a0 = row_alpha(dx, half_a_dx, rec[P_B], rec[P_C], dy, op)
                a1 = row_alpha(dx, half_a_dx, rec[P_B], rec[P_C], dy - 1.0, op)
                remaining -= composite_row(rows, row_left, tile_global, ly, a0, rec, surfaces, with_depth)
                remaining -= composite_row(rows, row_left, tile_global, ly + 1, a1, rec, surfaces, with_depth)
            elif row_left[tile_global, ly] > 0:
                a0 = row_alpha(dx, half_a_dx, rec[P_B], rec[P_C], dy, op)
                remaining -= composite_row(rows, row_left, tile_global, ly, a0, rec, surfaces, with_depth)
            ly += 2
    for ly in range(ny):
        T = rows[tile_global, ROW_T * TILE + ly]
        r = rows[tile_global, ROW_R * TILE + ly]
        g = rows[tile_global, ROW_G * TILE + ly]
        b = rows[tile_global, ROW_B * TILE + ly]
        d = rows[tile_global, ROW_D * TILE + ly]
        m = rows[tile_global, ROW_M * TILE + ly]
        sw = rows[tile_global, ROW_W * TILE + ly]
        sf = rows[tile_global, ROW_SURF * TILE + ly]
        for lx in range(nx):
            store_pixel(v, y0 + ly, x0 + lx, T[lx], wp.vec3(r[lx], g[lx], b[lx]), d[lx], m[lx], sw[lx],
                        int(wp.floor(sf[lx] + 0.5)), state)


# ---- host side ----------------------------------------------------------------------------------


@dataclass
class Frames:
    """Rendered views: rgb (V, H, W, 3), depth / median_depth / alpha (V, H, W), float32 numpy arrays (or
    Warp arrays on the render device when rendered with ``to_host=False``; no depths for ``depth=False``)."""
    rgb: np.ndarray
    depth: np.ndarray | None
    median_depth: np.ndarray | None
    alpha: np.ndarray
    intersections: int

    def rgb_uint8(self) -> np.ndarray:
        return (np.clip(self.rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


@dataclass
class Views:
    """V camera views: world-to-camera rotations (V,3,3) in the OpenCV frame (x right, y down, z forward),
    camera centres in the world (V,3), pinhole intrinsics (V,4) as fx, fy, cx, cy in pixels, and the world
    each view looks into (V,) (index into the first axis of the body poses)."""
    rot: np.ndarray
    pos: np.ndarray
    intrinsics: np.ndarray
    world: np.ndarray

    @staticmethod
    def from_viewmats(viewmats: np.ndarray, Ks: np.ndarray, world: np.ndarray | None = None) -> "Views":
        """From 4x4 world-to-camera matrices (OpenCV frame) and 3x3 K matrices."""
        viewmats = np.asarray(viewmats, np.float64).reshape(-1, 4, 4)
        Ks = np.asarray(Ks, np.float64).reshape(-1, 3, 3)
        R = viewmats[:, :3, :3]
        pos = -np.einsum("vji,vj->vi", R, viewmats[:, :3, 3])
        intr = np.stack([Ks[:, 0, 0], Ks[:, 1, 1], Ks[:, 0, 2], Ks[:, 1, 2]], axis=1)
        world = np.zeros(len(R), np.int32) if world is None else np.asarray(world, np.int32)
        return Views(R, pos, intr, world)


def spatial_order(points: np.ndarray, group: np.ndarray, bits: int = 10) -> np.ndarray:
    """Indices sorting points by group, then along a Morton (Z-order) curve of their positions."""
    if len(points) == 0:
        return np.zeros(0, np.int64)
    p = np.asarray(points, np.float64)
    lo, hi = p.min(0), p.max(0)
    q = ((p - lo) / np.maximum(hi - lo, 1e-12) * ((1 << bits) - 1)).astype(np.uint64)
    code = np.zeros(len(p), np.uint64)
    for b in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + axis)
    return np.lexsort((code, np.asarray(group)))


VERBOSE_ENV = "DOSTWINS_VERBOSE"  # set (to anything but 0): Warp starts with its banner
NO_DRIVER = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"  # its native library's, on CPUs
_started = False


def init_warp() -> None:
    """``wp.init()``, quietly unless ``DOSTWINS_VERBOSE`` is set: Warp's log level is raised to warnings (no
    start-up banner, no module-load lines) and, on a machine without a CUDA driver, the warning its native
    library prints to the process's stderr while starting is dropped (anything else it writes there is passed
    on). Later calls do nothing."""
    global _started
    if _started:
        return
    _started = True
    if os.environ.get(VERBOSE_ENV, "0") not in ("", "0"):
        wp.init()
        return
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        said = caught.read().decode(errors="replace")
    kept = "".join(line for line in said.splitlines(keepends=True) if not line.startswith(NO_DRIVER))
    if kept:
        sys.stderr.write(kept)
        sys.stderr.flush()


def _xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float32)
    return np.ascontiguousarray(q[..., [1, 2, 3, 0]])


class SplatRasterizer:
    """Renders one splat set (body-local gaussians, each bound to a body index) from many views.

    ``device`` is a Warp device name ("cpu", "cuda:0"); the per-row CPU kernel is used on the CPU and
    the per-pixel kernel on CUDA unless ``per_pixel`` says otherwise. ``normals`` / ``materials``: splats lit
    at their centres by :meth:`set_light_rows`' lights (``cull_back``: not drawn from behind). ``surfels`` (N,)
    bool: these splats are surfels (the module's docstring), always culled from behind with ``cull_back``;
    ``gouraud``: Gouraud shading and clip lines from the triangles they lie on (lit by the same lights).
    """

    def __init__(self, splats: Splats, body: np.ndarray | None = None, device: str | None = None,
                 near: float = 0.01, far: float = 1e10, eps2d: float = 0.3, per_pixel: bool | None = None,
                 normals: np.ndarray | None = None, materials: np.ndarray | None = None, cull_back: bool = False,
                 surfels: np.ndarray | None = None, gouraud: Gouraud | None = None):
        from .splats import Splats

        if not isinstance(splats, Splats):
            raise TypeError("splats must be a dostwins.render.splats.Splats")
        init_warp()
        self.device = wp.get_device(device)
        self.per_pixel = self.device.is_cuda if per_pixel is None else bool(per_pixel)
        self.n = len(splats)
        if self.n >= MAX_SPLATS:
            raise ValueError(f"{self.n} splats: at most {MAX_SPLATS - 1} are rendered at once")
        self.degree = splats.sh_degree
        body = np.zeros(self.n, np.int32) if body is None else np.asarray(body, np.int32)
        if body.shape != (self.n,):
            raise ValueError(f"body must have one entry per gaussian ({self.n}), got {body.shape}")
        self.nbody_min = int(body.max()) + 1 if self.n else 1
        self.near, self.far, self.eps2d = float(near), float(far), float(eps2d)
        # gaussians near each other in space are kept near each other in memory: a tile's gaussians
        # then come from a few cache lines instead of all over the array
        self.order = spatial_order(splats.means, body)
        splats, body = splats.subset(self.order), body[self.order]
        d = self.device
        self.means = wp.array(splats.means, dtype=wp.vec3, device=d)
        self.quats = wp.array(_xyzw(splats.quats), dtype=wp.quat, device=d)
        self.scales = wp.array(splats.scales, dtype=wp.vec3, device=d)
        self.opacities = wp.array(splats.opacities, dtype=float, device=d)
        self.sh = wp.array(splats.sh, dtype=wp.vec3, device=d)
        self.body = wp.array(body, dtype=int, device=d)
        surfel = np.zeros(self.n, np.int32) if surfels is None else np.asarray(surfels, bool).astype(np.int32)
        if surfel.shape != (self.n,):
            raise ValueError(f"surfels must have one entry per gaussian ({self.n}), got {surfel.shape}")
        self.has_surfels = bool(surfel.any())
        self.surfel = wp.array(surfel[self.order] if self.n else np.zeros(1, np.int32), dtype=int, device=d)
        self.shaded = normals is not None
        # splats with a normal, and surfels, seen from behind are not drawn
        self.cull = bool(cull_back) and (self.shaded or self.has_surfels)
        self._set_gouraud(gouraud)
        if self.shaded:
            normals = np.asarray(normals, np.float32)
            if normals.shape != (self.n, 3):
                raise ValueError(f"normals must be ({self.n}, 3), got {normals.shape}")
            normals = normals[self.order]
        self.normals = wp.array(normals if self.shaded else np.zeros((1, 3), np.float32), dtype=wp.vec3, device=d)
        if materials is None:  # no specular, no emission
            materials = np.zeros((self.n, 3), np.float32)
        materials = np.asarray(materials, np.float32)
        if materials.shape != (self.n, 3):
            raise ValueError(f"materials must be ({self.n}, 3), got {materials.shape}")
        materials = np.ascontiguousarray(materials[self.order]) if self.n else np.zeros((1, 3), np.float32)
        self.materials = wp.array(materials, dtype=wp.vec3, device=d)
        self.set_lights(1.0)
        self._buffers: dict[str, wp.array] = {}
        self._key_capacity = -1

    def _set_gouraud(self, gouraud: Gouraud | None) -> None:
        d = self.device
        self.gouraud = gouraud is not None and self.n > 0
        if not self.gouraud:
            k, n = 1, max(self.n, 1)
            corners, bary, grads = np.full((n, 3), -1, np.int32), np.zeros((n, 2)), np.zeros((n, 2, 3))
            cuts = np.zeros(n, np.int32)
            vbody, vpts, vnrm, vmat = np.zeros(1, np.int32), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3))
            vrgb = np.zeros((1, 3))
        else:
            if len(gouraud.corners) != self.n:
                raise ValueError(f"gouraud must have one row of corners per gaussian ({self.n}), got "
                                 f"{len(gouraud.corners)}")
            if len(gouraud.body) and int(gouraud.body.max()) >= self.nbody_min and self.n:
                self.nbody_min = int(gouraud.body.max()) + 1
            k = max(len(gouraud.points), 1)
            o = self.order
            corners, bary, grads, cuts = gouraud.corners[o], gouraud.bary[o], gouraud.grads[o], gouraud.cuts[o]
            vbody, vpts, vnrm, vmat = gouraud.body, gouraud.points, gouraud.normals, gouraud.materials
            vrgb = gouraud.rgb
            if not len(vpts):
                vbody, vpts, vnrm, vmat, vrgb = np.zeros(1, np.int32), *(np.zeros((1, 3)) for _ in range(4))
        f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
        self.corners = wp.array(np.ascontiguousarray(corners, np.int32), dtype=wp.vec3i, device=d)
        self.bary = wp.array(f32(bary), dtype=wp.vec2, device=d)
        self.bgrad1 = wp.array(f32(grads[:, 0]), dtype=wp.vec3, device=d)
        self.bgrad2 = wp.array(f32(grads[:, 1]), dtype=wp.vec3, device=d)
        self.cuts = wp.array(np.ascontiguousarray(cuts, np.int32), dtype=int, device=d)
        self.vbody = wp.array(np.ascontiguousarray(vbody, np.int32), dtype=int, device=d)
        self.vpoints = wp.array(f32(vpts), dtype=wp.vec3, device=d)
        self.vnormals = wp.array(f32(vnrm), dtype=wp.vec3, device=d)
        self.vmaterials = wp.array(f32(vmat), dtype=wp.vec3, device=d)
        self.vrgb = wp.array(f32(vrgb)[None], dtype=wp.vec3, device=d)  # one set for all worlds
        self.nvert = k

    def set_vertex_colors(self, rgb: np.ndarray) -> None:
        """Replace the Gouraud vertices' colour material (K, 3) in [0, 1] (a scene's colour randomization)."""
        rgb = np.asarray(rgb, np.float32)
        k = self.vrgb.shape[1]
        if not self.gouraud or rgb.shape != (k, 3):
            raise ValueError(f"vertex colours must be ({k if self.gouraud else 0}, 3), got {rgb.shape}")
        self.vrgb = wp.array(np.ascontiguousarray(rgb)[None], dtype=wp.vec3, device=self.device)

    def set_world_vertex_colors(self, rgb: wp.array) -> None:
        """Each world's Gouraud vertex colours: a Warp array (worlds, K) of vec3 on the render device (kept, not
        copied: a kernel may refill it between renders)."""
        k = self.vrgb.shape[1]
        if not self.gouraud or rgb.ndim != 2 or rgb.shape[1] != k or rgb.dtype != wp.vec3:
            raise ValueError(f"world vertex colours must be (worlds, {k if self.gouraud else 0}) vec3, got "
                             f"{rgb.shape} {rgb.dtype.__name__}")
        self.vrgb = rgb

    def set_colors(self, sh: np.ndarray) -> None:
        """Replace the SH coefficients (N, K, 3), in the order the splats were given."""
        sh = np.asarray(sh, np.float32)
        if sh.shape != (self.n, (self.degree + 1) ** 2, 3):
            raise ValueError(f"sh must be {(self.n, (self.degree + 1) ** 2, 3)}, got {sh.shape}")
        self.sh.assign(np.ascontiguousarray(sh[self.order]))

    def set_lights(self, ambient: float, directions: np.ndarray | None = None,
                   intensities: np.ndarray | None = None) -> None:
        """Simple lights for splats given ``normals``: an ambient term and directional white lights (unit world
        directions the light travels (L, 3), diffuse intensities (L,)), no specular."""
        d = np.zeros((0, 3), np.float32) if directions is None else np.asarray(directions, np.float32).reshape(-1, 3)
        k = np.zeros(0, np.float32) if intensities is None else np.asarray(intensities, np.float32).reshape(-1)
        if len(k) != len(d):
            raise ValueError(f"{len(d)} light directions but {len(k)} intensities")
        rows = np.zeros((len(d), LIGHT_FIELDS), np.float32)
        rows[:, L_KIND] = KIND_DIRECTIONAL
        rows[:, L_DIR:L_DIR + 3] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        rows[:, L_DIFF:L_DIFF + 3] = k[:, None]
        rows[:, L_ATT] = 1.0
        rows[:, L_COSCUT] = -1.0
        self.set_light_rows(rows, ambient)

    def set_light_rows(self, rows: np.ndarray, ambient: float = 0.0) -> None:
        """The lights that shade splats given ``normals``: ``lighting.light_rows`` rows (L, LIGHT_FIELDS) (the
        headlight, directional and spot lights, with colours, attenuation and cones) and a global ambient."""
        rows = np.asarray(rows, np.float32).reshape(-1, LIGHT_FIELDS) if np.size(rows) else np.zeros((0, LIGHT_FIELDS))
        if not len(rows):  # Warp arrays are not empty: one light that adds nothing
            rows = np.zeros((1, LIGHT_FIELDS), np.float32)
            rows[0, L_KIND], rows[0, L_ATT], rows[0, L_COSCUT] = KIND_DIRECTIONAL, 1.0, -1.0
        self.ambient = float(ambient)
        self.lights = wp.array(np.ascontiguousarray(rows, np.float32)[None], dtype=vec21, device=self.device)

    def set_world_light_rows(self, rows: wp.array, ambient: float = 0.0) -> None:
        """Each world's lights: a Warp array (worlds, L) of ``lighting.light_rows`` rows (vec21) on the render
        device (kept, not copied: a kernel may refill it between renders), and the global ambient."""
        if rows.ndim != 2 or rows.dtype != vec21 or rows.shape[1] < 1:
            raise ValueError(f"world light rows must be (worlds, L >= 1) of {LIGHT_FIELDS} floats, got {rows.shape}")
        self.ambient = float(ambient)
        self.lights = rows

    def _buffer(self, name: str, shape: tuple, dtype: type) -> wp.array:
        a = self._buffers.get(name)
        if a is None or a.shape != shape:
            a = self._buffers[name] = wp.empty(shape, dtype=dtype, device=self.device)
        return a

    def render(self, views: Views, width: int, height: int, body_pos: np.ndarray | None = None,
               body_quat: np.ndarray | None = None, background: tuple[float, float, float] = (0.0, 0.0, 0.0),
               mesh_depth: np.ndarray | None = None, mesh_rgb: np.ndarray | None = None,
               to_host: bool = True, depth: bool = True) -> Frames:
        """Render ``views`` at width x height.

        ``body_pos`` (W, nbody, 3) and ``body_quat`` (W, nbody, 4, w x y z) pose the bodies in each world
        (MuJoCo's ``data.xpos``/``data.xquat``); without them every body sits at the origin (world-frame
        splats). ``mesh_depth`` (V, H, W; z depth in metres, inf where empty) and ``mesh_rgb`` (V, H, W, 3
        in [0, 1]) composite a mesh rendering behind and between the splats. ``to_host=False`` leaves the
        images on the device as Warp arrays (``wp.to_torch`` shares them with PyTorch). ``depth=False``
        skips the depth sums, cheaper when a camera only feeds a policy: colour and alpha are the same,
        depth and median_depth are then None (not meaningful on the device).
        """
        d = self.device
        V = len(views.rot)
        if body_pos is None:
            body_pos = np.zeros((1, self.nbody_min, 3), np.float32)
            body_quat = np.tile(np.array([1.0, 0, 0, 0], np.float32), (1, self.nbody_min, 1))
        body_pos = np.asarray(body_pos, np.float32)
        body_quat = np.asarray(body_quat, np.float32)
        if body_pos.ndim == 2:
            body_pos, body_quat = body_pos[None], body_quat[None]
        norm = np.linalg.norm(body_quat, axis=-1, keepdims=True)
        if body_quat.shape[-1:] != (4,) or not np.all(norm > 0):
            raise ValueError("body_quat must hold non-zero (w, x, y, z) quaternions")
        body_quat = body_quat / norm
        if body_pos.shape[1] < self.nbody_min or body_quat.shape[:2] != body_pos.shape[:2]:
            raise ValueError(f"body poses {body_pos.shape}/{body_quat.shape} do not cover the "
                             f"{self.nbody_min} bodies the splats are bound to")
        if views.world.max(initial=0) >= body_pos.shape[0]:
            raise ValueError(f"a view looks into world {int(views.world.max())} but poses are given for "
                             f"{body_pos.shape[0]} worlds")
        # two uploads per call: body poses (p, q xyzw) and the views
        poses = wp.array(np.concatenate([body_pos, _xyzw(body_quat)], axis=-1), dtype=wp.transform, device=d)
        cams = wp.array(np.concatenate([np.asarray(views.rot, np.float32).reshape(V, 9),
                                        np.asarray(views.pos, np.float32).reshape(V, 3),
                                        np.asarray(views.intrinsics, np.float32).reshape(V, 4),
                                        views.world.reshape(V, 1).astype(np.float32)], axis=1), dtype=vec17, device=d)
        md = mc = None
        if mesh_depth is not None:
            if mesh_rgb is None:
                raise ValueError("mesh_depth needs mesh_rgb")
            md = np.nan_to_num(np.asarray(mesh_depth, np.float32).reshape(V, height, width), nan=3e38, posinf=3e38)
            md = wp.array(np.ascontiguousarray(md), dtype=float, device=d)
            mc = wp.array(np.ascontiguousarray(np.asarray(mesh_rgb, np.float32).reshape(V, height, width, 3)),
                          dtype=wp.vec3, device=d)
        return self.render_arrays(poses, cams, width, height, background, md, mc, to_host, depth)

    def render_arrays(self, poses: wp.array, cams: wp.array, width: int, height: int,
                      background: tuple[float, float, float] = (0.0, 0.0, 0.0), mesh_depth: wp.array | None = None,
                      mesh_rgb: wp.array | None = None, to_host: bool = True, depth: bool = True) -> Frames:
        """:meth:`render` from arrays already on the render device: ``poses`` (W, nbody) ``wp.transform`` (the
        bodies' positions and xyzw rotations per world), ``cams`` (V,) ``vec17`` views (``V_*`` fields: the
        world-to-camera rotation in OpenCV axes, the centre, fx fy cx cy and the world), and for compositing
        ``mesh_depth`` (V, H, W) float z depth (3e38 where empty) with ``mesh_rgb`` (V, H, W) vec3 in [0, 1].
        Nothing is copied from the host; the one copy back is the count of (tile, splat) pairs (a sort's size)."""
        d = self.device
        V = cams.shape[0]
        if poses.ndim != 2 or poses.shape[1] < self.nbody_min:
            raise ValueError(f"body poses {poses.shape} do not cover the {self.nbody_min} bodies the splats are "
                             "bound to")
        tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
        tpv = tiles_x * tiles_y
        n = self.n
        proj = self._buffer("proj", (V, n), vec12)
        surf = self._buffer("surf", (V, n if self.has_surfels else 1), vecsurf)
        rect = self._buffer("rect", (V, n), wp.vec4i)
        counts = self._buffer("counts", (V * n,), int)
        offsets = self._buffer("offsets", (V * n,), int)
        total = self._buffer("total", (1,), int)
        wp.launch(project, dim=(V, n), device=d, inputs=[
            self.means, self.quats, self.scales, self.opacities, self.sh, self.body, self.degree,
            self.near, self.far, self.eps2d, self.normals, self.materials, int(self.shaded), int(self.cull),
            self.surfel, self.corners, self.cuts, self.vpoints, int(self.gouraud),
            poses, cams, width, height, tiles_x, tiles_y, self.lights, self.ambient,
            proj, surf, rect, counts])
        wp.utils.array_scan(counts, offsets, inclusive=False)
        wp.launch(total_count, dim=1, device=d, inputs=[counts, offsets, total])
        count = int(total.numpy()[0])
        if count > self._key_capacity:
            self._key_capacity = int(count * 1.25) + 1024
            self._buffers["keys"] = wp.empty(2 * self._key_capacity, dtype=wp.int64, device=d)
            self._buffers["values"] = wp.empty(2 * self._key_capacity, dtype=int, device=d)
        keys, values = self._buffers["keys"], self._buffers["values"]
        starts = self._buffer("starts", (V * tpv,), int)
        ends = self._buffer("ends", (V * tpv,), int)
        starts.zero_()
        ends.zero_()
        recs = self._buffer("recs0", (1,), vec12)
        if count:
            wp.launch(emit, dim=(V, n), device=d, inputs=[counts, offsets, rect, proj, tiles_x, tpv, keys, values])
            end_bit = DEPTH_BITS + max(1, int(V * tpv - 1).bit_length())
            wp.utils.radix_sort_pairs(keys, values, count, end_bit=end_bit)
            wp.launch(tile_ranges, dim=count, device=d, inputs=[keys, count, starts, ends])
            if self.per_pixel:  # records in sorted order: one sequential read per step of a pixel's loop
                recs = self._buffers.get("recs")
                if recs is None or recs.shape[0] < count:
                    recs = self._buffers["recs"] = wp.empty(self._key_capacity, dtype=vec12, device=d)
                wp.launch(gather, dim=count, device=d, inputs=[values, proj, recs])
        hybrid = mesh_depth is not None
        if hybrid:
            if mesh_rgb is None or mesh_depth.shape != (V, height, width) or mesh_rgb.shape != (V, height, width):
                raise ValueError(f"mesh_depth and mesh_rgb must both be ({V}, {height}, {width}), got "
                                 f"{mesh_depth.shape} and {None if mesh_rgb is None else mesh_rgb.shape}")
            md, mc = mesh_depth, mesh_rgb
        else:
            md = self._buffer("md0", (1, 1, 1), float)
            mc = self._buffer("mc0", (1, 1, 1), wp.vec3)
        o_rgb = wp.empty((V, height, width), dtype=wp.vec3, device=d)
        o_depth = wp.empty((V, height, width), dtype=float, device=d)
        o_med = wp.empty((V, height, width), dtype=float, device=d)
        o_alpha = wp.empty((V, height, width), dtype=float, device=d)
        bg = wp.vec3(*(float(c) for c in background))
        state = self._buffer("state", (V, height, width), vec8)
        common = [width, height, tiles_x, tpv, int(hybrid), int(depth), md]
        if self.per_pixel:
            wp.launch(rasterize_pixels, dim=V * tpv * TILE * TILE, device=d,
                      inputs=[starts, ends, recs, values, proj, surf] + common + [state])
        else:
            rows = self._buffer("rows", (V * tpv, ROW_CHANNELS * TILE), vec16)
            row_left = self._buffer("row_left", (V * tpv, TILE), int)
            wp.launch(rasterize_rows, dim=V * tpv, device=d,
                      inputs=[starts, ends, values, proj, surf] + common
                      + [int(hybrid or self.has_surfels), rows, row_left, state])
        lit = self._buffer("lit", (V, self.nvert), wp.vec3)
        if self.gouraud:  # light the vertices of the triangles the pixels show
            needed = self._buffer("needed", (V, self.nvert), int)
            needed.zero_()
            wp.launch(mark_vertices, dim=(V, height, width), device=d, inputs=[self.corners, state, needed])
            wp.launch(light_vertices, dim=(V, self.nvert), device=d, inputs=[
                self.vbody, self.vpoints, self.vnormals, self.vrgb, self.vmaterials, poses, cams, self.lights,
                self.ambient, needed, lit])
        wp.launch(finish, dim=(V, height, width), device=d, inputs=[
            self.means, self.quats, self.body, self.corners, self.bary, self.bgrad1, self.bgrad2, int(self.gouraud),
            state, proj, lit, poses, cams, bg, mc, o_rgb, o_depth, o_med, o_alpha])
        if not to_host:
            return Frames(o_rgb, o_depth, o_med, o_alpha, count)
        if not depth:
            return Frames(o_rgb.numpy(), None, None, o_alpha.numpy(), count)
        return Frames(o_rgb.numpy(), o_depth.numpy(), o_med.numpy(), o_alpha.numpy(), count)
