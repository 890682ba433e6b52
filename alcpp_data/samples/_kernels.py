"""The numba loops behind :mod:`alcpp_data.samples.trilinear` (imported on first use: importing numba costs
about 0.3 s; the compiled code is cached on disk by numba, so a new process loads rather than compiles it).

Module-level functions, not closures: numba caches only those. See :mod:`alcpp_data.samples.trilinear` for
the spaces, the stencil precondition (no index is checked here) and the arithmetic.
"""

import numba
import numpy as np

_OPTS = dict(nogil=True, cache=True, error_model="numpy", boundscheck=False)
# 'contract' only: lets LLVM fuse a*b+c into one FMA in the blends (about 20 % faster); no reassociation,
# no assumption that values are finite, so NaN still propagates and is counted.
_BLEND = dict(_OPTS, fastmath={"contract"})


@numba.njit(inline="always", **_BLEND)
def _row_stencils(lin, off, i, j, st0, st1, P, FX, FY, FZ):
    """For output row (i, j, :): each voxel's stencil corner as a flat block index (P) and its fractions.

    A loop of its own, apart from the loads: this one vectorises (SIMD), the loads that follow do not.
    """
    x0 = off[0] + lin[0, 0] * i + lin[0, 1] * j
    y0 = off[1] + lin[1, 0] * i + lin[1, 1] * j
    z0 = off[2] + lin[2, 0] * i + lin[2, 1] * j
    for k in range(P.size):
        x = x0 + lin[0, 2] * k
        y = y0 + lin[1, 2] * k
        z = z0 + lin[2, 2] * k
        a = np.int64(x)  # x, y, z >= 0 (check_stencils): truncation is floor
        b = np.int64(y)
        c = np.int64(z)
        FX[k] = x - a
        FY[k] = y - b
        FZ[k] = z - c
        P[k] = a * st0 + b * st1 + c


@numba.njit(inline="always", **_BLEND)
def _value(flat, st0, st1, p, fx, fy, fz):
    """Trilinear value at the stencil whose first corner is flat index p, in float64, rounded to float32."""
    v000 = np.float64(flat[p])
    v001 = np.float64(flat[p + 1])
    v010 = np.float64(flat[p + st1])
    v011 = np.float64(flat[p + st1 + 1])
    v100 = np.float64(flat[p + st0])
    v101 = np.float64(flat[p + st0 + 1])
    v110 = np.float64(flat[p + st0 + st1])
    v111 = np.float64(flat[p + st0 + st1 + 1])
    c00 = v000 + (v001 - v000) * fz
    c01 = v010 + (v011 - v010) * fz
    c10 = v100 + (v101 - v100) * fz
    c11 = v110 + (v111 - v110) * fz
    c0 = c00 + (c01 - c00) * fy
    c1 = c10 + (c11 - c10) * fy
    return np.float32(c0 + (c1 - c0) * fx)  # the float32 HU value, as stored


@numba.njit(inline="always", **_OPTS)
def _quantize_row(H, lo, scale, row):
    """window then quantize a row of float32 HU into uint16 (a loop that vectorises); returns how many of its
    values are not finite (stored as 0).

    window: ``(hu - lo) * (1 / (hi - lo))`` clipped to [0, 1]; quantize: ``rint(x * 65535)``: the float32
    operations of vertebra.window and shards.format.quantize, in their order.
    """
    nan = 0
    for k in range(H.size):
        h = H[k]
        finite = abs(h) <= np.float32(3.4028234663852886e38)
        nan += not finite
        w = min(max((h - lo) * scale, np.float32(0.0)), np.float32(1.0))
        row[k] = np.uint16(np.rint(w * np.float32(65535.0))) if finite else np.uint16(0)
    return nan


@numba.njit(**_BLEND)
def interp(flat, st0, st1, lin, off, out):
    ni, nj, nk = out.shape
    P = np.empty(nk, np.int64)
    FX = np.empty(nk)
    FY = np.empty(nk)
    FZ = np.empty(nk)
    for i in range(ni):
        for j in range(nj):
            _row_stencils(lin, off, i, j, st0, st1, P, FX, FY, FZ)
            row = out[i, j]
            for k in range(nk):
                row[k] = _value(flat, st0, st1, P[k], FX[k], FY[k], FZ[k])


@numba.njit(**_BLEND)
def interp_wq(flat, st0, st1, lin, off, lo, scale, out):
    ni, nj, nk = out.shape
    P = np.empty(nk, np.int64)
    FX = np.empty(nk)
    FY = np.empty(nk)
    FZ = np.empty(nk)
    H = np.empty(nk, np.float32)
    nan = 0
    for i in range(ni):
        for j in range(nj):
            _row_stencils(lin, off, i, j, st0, st1, P, FX, FY, FZ)
            for k in range(nk):
                H[k] = _value(flat, st0, st1, P[k], FX[k], FY[k], FZ[k])
            nan += _quantize_row(H, lo, scale, out[i, j])
    return nan


@numba.njit(**_OPTS)
def wq(image, lo, scale, out):
    return _quantize_row(image.reshape(-1), lo, scale, out.reshape(-1))


# ----------------------------------------------------------------------------- axis-aligned grids, plane by plane
#
# When each output axis runs along one source axis, the trilinear value factors: blend along source axes 2
# then 1 within a source plane (axis 0 fixed), then along axis 0 between two such planes. The operations and
# their order are those of _value, but each plane is computed once and shared by every output plane that
# lies between it and the next: about 2.4x fewer operations for a vertebra whose slices are thicker than
# the sample's. ``out_v`` is the output viewed with its axes in source order (a transposed view).


@numba.njit(inline="always", **_BLEND)
def _plane(flat, st0, st1, a, ib, fb, ic, fc, q):
    """q[v, w]: the blend along source axes 2 then 1 of source plane ``a`` at the output's (v, w) stencils."""
    base = a * st0
    for v in range(q.shape[0]):
        row = base + ib[v] * st1
        wb = fb[v]
        for w in range(q.shape[1]):
            p = row + ic[w]
            wc = fc[w]
            v0 = np.float64(flat[p])
            v1 = np.float64(flat[p + 1])
            v2 = np.float64(flat[p + st1])
            v3 = np.float64(flat[p + st1 + 1])
            c0 = v0 + (v1 - v0) * wc
            c1 = v2 + (v3 - v2) * wc
            q[v, w] = c0 + (c1 - c0) * wb


@numba.njit(inline="always", **_BLEND)
def _planes_for(flat, st0, st1, a, ib, fb, ic, fc, q0, q1, tags):
    """Make sure source planes a and a + 1 are held (tags[n]: the plane buffer n holds); return (lower, upper)."""
    for want, other in ((a, a + 1), (a + 1, a)):
        if tags[0] != want and tags[1] != want:
            n = 1 if tags[0] == other else 0
            _plane(flat, st0, st1, want, ib, fb, ic, fc, q0 if n == 0 else q1)
            tags[n] = want
    return (q0, q1) if tags[0] == a else (q1, q0)


@numba.njit(**_BLEND)
def plane_interp(flat, st0, st1, ia, fa, ib, fb, ic, fc, out_v):
    n0, n1, n2 = out_v.shape
    q0 = np.empty((n1, n2))
    q1 = np.empty((n1, n2))
    tags = np.full(2, -1, np.int64)
    for u in range(n0):
        lower, upper = _planes_for(flat, st0, st1, ia[u], ib, fb, ic, fc, q0, q1, tags)
        wa = fa[u]
        for v in range(n1):
            for w in range(n2):
                out_v[u, v, w] = np.float32(lower[v, w] + (upper[v, w] - lower[v, w]) * wa)


@numba.njit(**_BLEND)
def plane_interp_wq(flat, st0, st1, ia, fa, ib, fb, ic, fc, lo, scale, out_v):
    n0, n1, n2 = out_v.shape
    q0 = np.empty((n1, n2))
    q1 = np.empty((n1, n2))
    tags = np.full(2, -1, np.int64)
    h = np.empty(n2, np.float32)
    r = np.empty(n2, np.uint16)
    nan = 0
    for u in range(n0):
        lower, upper = _planes_for(flat, st0, st1, ia[u], ib, fb, ic, fc, q0, q1, tags)
        wa = fa[u]
        for v in range(n1):
            for w in range(n2):
                h[w] = np.float32(lower[v, w] + (upper[v, w] - lower[v, w]) * wa)
            nan += _quantize_row(h, lo, scale, r)
            for w in range(n2):
                out_v[u, v, w] = r[w]
    return nan
