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
