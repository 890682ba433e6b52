"""Trilinear interpolation along an affine index map, compiled with numba, fused with the window and quantisation.

Written by hand because no library of the field does this one job fast: an oblique vertebra (72x128x128 out)
took 18-20 ms in SimpleITK's ``ResampleImageFilter`` (index grids, one thread), 67 ms in
``scipy.ndimage.affine_transform`` and 6x SimpleITK's time in torch ``grid_sample`` on CPU; the per-voxel loop
here takes about 8 ms. Axis-aligned grids take a plane-by-plane loop (about 3-5 ms, against 5-7 ms for numpy's
separable passes). The build's variants write the windowed, quantised uint16 sample straight into its row of
the shard (no float32 image, window, clip, round and stack passes over memory). ``bench/README.md``, case
``oblique``, measures them against SimpleITK in the same run.

Spaces: ``block`` is a C-ordered source array; ``ijk_block = lin @ ijk_out + off`` maps a (continuous) output
index to a block index, both in array axis order. The block must hold every interpolation stencil:
``0 <= ijk_block`` and ``floor(ijk_block) + 1 < block.shape`` at every output voxel centre (the corners of
the output grid decide it, the map being affine); :func:`check_stencils` tests that before any loop runs,
because the loops themselves do not check indices.

Arithmetic: coordinates, fractions and the seven linear blends in float64 (fused multiply-adds where the
CPU has them; float32 blends were 10 % faster but drifted past two float32 steps), the value rounded once to
float32. The results equal a float64 trilinear evaluation to float32 rounding (tests:
``tests/test_trilinear.py``, ``tests/test_oblique.py``). :func:`window_quantize` performs exactly the float32
operations of :func:`alcpp_data.samples.vertebra.window` then :func:`alcpp_data.shards.format.quantize`, so
a fused sample equals ``quantize(window(resample(...)))`` bit for bit (tested).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from alcpp_data.geometry import corner_centres, signed_permutation

__all__ = ["check_stencils", "trilinear", "trilinear_window_quantize", "window_constants", "window_quantize", "warm_up"]


def _compile():
    """The compiled loops (:mod:`alcpp_data.samples._kernels`), imported on first use.

    numba caches them beside the module (``__pycache__``) or in the user's cache folder; where neither can
    be written (a read-only install, no home folder) it refuses to define them, and they are then cached in
    a temporary folder for this process instead (compiled once per process, about 3 s).
    """
    try:
        from alcpp_data.samples import _kernels
    except RuntimeError as exc:
        if "no locator available" not in str(exc):
            raise
        import tempfile

        import numba

        numba.config.CACHE_DIR = tempfile.mkdtemp(prefix="alcpp-numba-")
        from alcpp_data.samples import _kernels
    return _kernels


def _aligned_tables(lin: np.ndarray, off: np.ndarray, shape_out: tuple[int, int, int]):
    """For a map whose output axes each run along one source axis: the view order of the output (its axes
    in source order) and, per source axis, each output index's stencil index and fraction; else None."""
    sp = signed_permutation(lin)
    if sp is None:
        return None
    perm = sp[0]  # perm[k]: the source axis output axis k runs along
    order = tuple(int(np.flatnonzero(perm == s)[0]) for s in range(3))  # the output axis of each source axis
    tables = []
    for s, k in enumerate(order):
        x = off[s] + lin[s, k] * np.arange(shape_out[k], dtype=np.float64)
        idx = x.astype(np.int64)  # x >= 0 (check_stencils): truncation is floor
        tables += [idx, x - idx]
    return order, tables


def window_constants(window_hu: tuple[float, float]) -> tuple[np.float32, np.float32]:
    """Eq. 2's window [lo, hi] HU as the two float32 constants it is computed with: ``(hu - lo) * scale``.

    :func:`alcpp_data.samples.vertebra.window` and the fused loops take them from here, so the two agree
    bit for bit. Raises ValueError unless hi > lo.
    """
    lo, hi = (float(v) for v in window_hu)
    if not hi > lo:
        raise ValueError(f"window needs hi > lo, got [{lo}, {hi}]")
    return np.float32(lo), np.float32(1.0 / (hi - lo))


def check_stencils(block_shape: Sequence[int], lin: np.ndarray, off: np.ndarray, shape_out: Sequence[int]) -> None:
    """Raise ValueError unless every output voxel centre's 2x2x2 stencil lies inside the block.

    Parameters
    ----------
    block_shape : (3,) the source block's shape
    lin : (3, 3) and off : (3,) the map ``ijk_block = lin @ ijk_out + off``
    shape_out : (3,) output shape; every entry >= 1
    """
    shape_out = tuple(int(s) for s in shape_out)
    if len(shape_out) != 3 or min(shape_out) < 1:
        raise ValueError(f"output shape must be three positive sizes, got {shape_out}")
    pts = corner_centres(shape_out) @ np.asarray(lin, dtype=np.float64).T + np.asarray(off, dtype=np.float64)
    if not np.all(np.isfinite(pts)):
        raise ValueError("the index map is not finite")
    if pts.min() < 0 or np.any(np.floor(pts.max(axis=0)) + 1 >= np.asarray(block_shape)):
        raise ValueError(f"the output grid reads outside the source block {tuple(block_shape)}: "
                         f"block indices {pts.min(axis=0)} .. {pts.max(axis=0)}")


def _prepared(block: np.ndarray, lin, off, shape_out):
    if block.ndim != 3:
        raise ValueError(f"block must be 3D, got shape {block.shape}")
    block = np.ascontiguousarray(block, dtype=np.float32)
    lin = np.ascontiguousarray(lin, dtype=np.float64).reshape(3, 3)
    off = np.ascontiguousarray(off, dtype=np.float64).reshape(3)
    check_stencils(block.shape, lin, off, shape_out)
    return block.reshape(-1), block.shape[1] * block.shape[2], block.shape[2], lin, off


def _output(out: np.ndarray | None, shape_out, dtype) -> np.ndarray:
    shape_out = tuple(int(s) for s in shape_out)
    if out is None:
        return np.empty(shape_out, dtype=dtype)
    if out.shape != shape_out or out.dtype != dtype or not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"out must be a writeable C-ordered {np.dtype(dtype).name} array of shape {shape_out}, "
                         f"got {out.dtype.name} {out.shape}")
    return out


def _run(loops: tuple[str, str], block, lin, off, out: np.ndarray, *extra):
    """Run the named (per-voxel, plane-by-plane) pair of loops of :mod:`._kernels` on ``block`` into ``out``:
    the plane loop where every output axis runs along one source axis, else the per-voxel one. ``extra``:
    the loops' trailing arguments (the window constants). Returns what the loop returns."""
    flat, st0, st1, lin, off = _prepared(block, lin, off, out.shape)
    kernels = _compile()
    aligned = _aligned_tables(lin, off, out.shape)
    if aligned is None:
        return getattr(kernels, loops[0])(flat, st0, st1, lin, off, *extra, out)
    order, tables = aligned
    return getattr(kernels, loops[1])(flat, st0, st1, *tables, *extra, out.transpose(order))


def trilinear(block: np.ndarray, lin: np.ndarray, off: np.ndarray, shape_out: Sequence[int], *,
              out: np.ndarray | None = None) -> np.ndarray:
    """Trilinear values of ``block`` at ``lin @ ijk + off`` for every output index ``ijk``.

    Parameters
    ----------
    block : (A, B, C) real array (cast to C-ordered float32)
    lin : (3, 3), off : (3,) the output index -> block index map (see the module docstring)
    shape_out : (I, J, K)
    out : optional (I, J, K) float32 C-ordered array to write into

    Returns
    -------
    (I, J, K) float32. Raises ValueError when a stencil would leave the block.
    """
    out = _output(out, shape_out, np.float32)
    _run(("interp", "plane_interp"), block, lin, off, out)
    return out


def trilinear_window_quantize(block: np.ndarray, lin: np.ndarray, off: np.ndarray, shape_out: Sequence[int],
                              window_hu: tuple[float, float], *, out: np.ndarray | None = None
                              ) -> tuple[np.ndarray, int]:
    """``quantize(window(trilinear(...)))`` in one pass: (uint16 (I, J, K) image, count of non-finite values).

    An interpolated value that is not finite (from NaN or inf in the source) is stored as 0 and counted;
    the caller decides what a sample with any is worth (the build skips it).
    """
    out = _output(out, shape_out, np.uint16)
    return out, int(_run(("interp_wq", "plane_interp_wq"), block, lin, off, out, *window_constants(window_hu)))


def window_quantize(image_hu: np.ndarray, window_hu: tuple[float, float], *, out: np.ndarray | None = None
                    ) -> tuple[np.ndarray, int]:
    """``quantize(window(image_hu))`` of a float32 HU image in one pass: (uint16 image, count of non-finite values)."""
    image_hu = np.ascontiguousarray(image_hu, dtype=np.float32)
    out = _output(out, image_hu.shape, np.uint16)
    nonfinite = _compile().wq(image_hu, *window_constants(window_hu), out)
    return out, int(nonfinite)


def warm_up() -> None:
    """Compile the loops now (or load them from numba's cache): once in a parent process before it forks
    workers, instead of once in every worker (about 2.5 s of compiling on a fresh install, 0.4 s to load)."""
    block = np.zeros((2, 2, 2), np.float32)
    for lin in (np.eye(3) * 0.5, np.array([[0.5, 0.1, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5]])):  # both loops
        trilinear(block, lin, np.zeros(3), (1, 1, 1))
        trilinear_window_quantize(block, lin, np.zeros(3), (1, 1, 1), (0.0, 1.0))
    window_quantize(block, (0.0, 1.0))
