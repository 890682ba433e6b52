"""One vertebra -> one training sample: box, one trilinear resampling, window, landmark indices.

This is the only place a vertebra becomes an array; ``build`` and ``predict``
both call :func:`plan_sample` then :func:`render_quantized` (``predict`` decodes
the uint16 image as the dataset reader does), so a model sees at inference
exactly, bit for bit, the crops it was trained on.

The steps, each a small function:

1. :func:`vertebra_box` -- the vertebra's mask extent in RAS mm (whole voxels,
   not just their centres) grown by ``margin_mm``; ``partial`` when the mask
   touches the image border.
2. :func:`sample_affine` -- a world-aligned grid of ``shape`` voxels (axes
   ``"SPL"``) tiling that box exactly; spacing differs per axis and sample.
3. :func:`resample` -- one trilinear interpolation of the original CT at the
   output voxel centres, air (-1024 HU) outside the scan, by a compiled loop
   over the cropped source block (:mod:`alcpp_data.samples.trilinear`): plane
   by plane on axis-aligned grids (3-5 ms a 72x128x128 vertebra), voxel by
   voxel on oblique ones (about 8 ms, against 18-20 ms for SimpleITK's
   ``ResampleImageFilter`` and 67 ms for ``scipy.ndimage.affine_transform``;
   bench/README.md).
   ``method="separable"`` (three 1D passes, axis-aligned grids only) and
   ``method="sitk"`` stay as references; every path gives the same trilinear
   values to float32 rounding. The build stores :func:`render_quantized`, the
   same loop with the window and quantisation fused into it, bit for bit
   ``quantize(render_sample(...).image)``.
4. :func:`window` -- clip to [-200, 600] HU and scale to [0, 1] (eq. 2).
   ``window_order="after"`` (the default) windows the resampled HU;
   ``"before"`` windows the source block that step 3 reads
   (:func:`source_bounds`) and resamples that, air outside the scan then being
   ``window(AIR_HU) = 0`` -- the paper's "window the original local CT". The
   two differ only where interpolation straddles a window edge
   (docs/paper_readings.md).
5. :func:`map_points` -- RAS mm -> continuous output indices.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from alcpp_data.geometry import (
    box_touches_border,
    corner_centres,
    grid_affine,
    index_map,
    index_to_world,
    label_slices,
    signed_permutation,
    voxel_extent_ras,
    world_to_index,
)
from alcpp_data.samples.trilinear import trilinear, trilinear_window_quantize, window_constants, window_quantize

__all__ = [
    "SAMPLE_SHAPE",
    "SAMPLE_AXCODES",
    "WINDOW_HU",
    "WINDOW_ORDERS",
    "AIR_HU",
    "VertebraBox",
    "Sample",
    "vertebra_box",
    "sample_affine",
    "source_bounds",
    "resample",
    "sitk_index_transform",
    "render_quantized",
    "window",
    "map_points",
    "points_inside",
    "SamplePlan",
    "plan_sample",
    "render_sample",
    "make_sample",
]

SAMPLE_SHAPE: tuple[int, int, int] = (72, 128, 128)
SAMPLE_AXCODES = "SPL"
WINDOW_HU: tuple[float, float] = (-200.0, 600.0)
AIR_HU = -1024.0
#: When the intensity window is applied: to the resampled sample ("after") or to the source CT ("before").
WINDOW_ORDERS: tuple[str, ...] = ("after", "before")


@dataclass(frozen=True)
class VertebraBox:
    """A vertebra's world box. ``lo_ras_mm``/``hi_ras_mm`` (3,) include the margin."""

    label: int
    lo_ras_mm: np.ndarray
    hi_ras_mm: np.ndarray
    voxels: int  # mask voxels of this label
    partial: bool  # the mask touches the image border
    slices: tuple[slice, slice, slice]  # the label's bounding slices in the source array


@dataclass(frozen=True)
class Sample:
    """A built sample: ``image`` (72, 128, 128) float32 in [0, 1]; ``affine_ras`` output index -> RAS mm."""

    image: np.ndarray
    affine_ras: np.ndarray
    box: VertebraBox


def vertebra_box(
    mask: np.ndarray,
    affine_ras: np.ndarray,
    label: int,
    margin_mm: float,
    slices: tuple[slice, slice, slice] | None = None,
) -> VertebraBox:
    """World box of one label: its voxels' full extent in RAS mm plus ``margin_mm`` on every side.

    Parameters
    ----------
    mask : (I, J, K) integer label array
    affine_ras : (4, 4) mask index -> RAS mm
    label : the vertebra's label value
    margin_mm : added on each side of each world axis (>= 0)
    slices : the label's bounding slices if already known (from :func:`label_slices`)

    Raises
    ------
    ValueError if the label has no voxels.
    """
    if slices is None:
        slices = label_slices(mask).get(int(label))
        if slices is None:
            raise ValueError(f"label {label} has no voxels")
    block = mask[slices] == label
    voxels = int(np.count_nonzero(block))
    if voxels == 0:
        raise ValueError(f"label {label} has no voxels")
    offset = np.array([s.start for s in slices])
    world = index_to_world(_hull_candidates(block) + offset, affine_ras)
    half = voxel_extent_ras(affine_ras)
    lo = world.min(axis=0) - half - margin_mm
    hi = world.max(axis=0) + half + margin_mm
    partial = box_touches_border(slices, mask.shape)
    return VertebraBox(int(label), lo, hi, voxels, bool(partial), tuple(slices))


def _hull_candidates(block: np.ndarray) -> np.ndarray:
    """Voxel indices (N, 3) of a boolean block that include every vertex of its convex hull.

    For each line of voxels along axis 0 only the first and last member can be
    a hull vertex (a point between two others on a line never is), and an
    affine map's extremes over the set are attained at hull vertices; so the
    world box needs these ~2 * J * K points, not all voxels.
    """
    has = block.any(axis=0)
    first = np.argmax(block, axis=0)
    last = block.shape[0] - 1 - np.argmax(block[::-1], axis=0)
    j, k = np.nonzero(has)
    i = np.concatenate([first[j, k], last[j, k]])
    return np.stack([i, np.concatenate([j, j]), np.concatenate([k, k])], axis=1).astype(np.float64)


def sample_affine(box: VertebraBox, shape: Sequence[int] = SAMPLE_SHAPE, codes: str = SAMPLE_AXCODES) -> np.ndarray:
    """Output index -> RAS mm for the grid tiling ``box`` (see :func:`alcpp_data.geometry.grid_affine`)."""
    return grid_affine(box.lo_ras_mm, box.hi_ras_mm, shape, codes)


def _source_block(src: np.ndarray, lo: np.ndarray, hi: np.ndarray, cval: float) -> np.ndarray:
    """``src[lo:hi]`` as float32, filled with ``cval`` where the range leaves the array."""
    shape = hi - lo
    a = np.maximum(lo, 0)
    b = np.minimum(hi, src.shape)
    if np.all(a == lo) and np.all(b == hi):  # wholly inside: no fill (about half the copy's time)
        return src[tuple(slice(x, y) for x, y in zip(lo, hi))].astype(np.float32)
    out = np.full(tuple(shape), cval, dtype=np.float32)
    if np.all(b > a):
        out[tuple(slice(x - l, y - l) for x, y, l in zip(a, b, lo))] = src[tuple(slice(x, y) for x, y in zip(a, b))]
    return out


def source_bounds(affine_src_ras: np.ndarray, affine_out_ras: np.ndarray, shape_out: Sequence[int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The block of source voxels that :func:`resample` reads for an output grid.

    Parameters
    ----------
    affine_src_ras, affine_out_ras : (4, 4) index -> RAS mm of source and output
    shape_out : output shape

    Returns
    -------
    lo, hi : (3,) int64 source array indices, in the source's array axis order; the block is
        ``lo <= ijk < hi`` (it may reach past the array, where air is assumed). One voxel of
        padding on each side keeps every interpolation stencil inside it.
    """
    m = index_map(affine_src_ras, affine_out_ras)
    src_corners = corner_centres(shape_out) @ m[:3, :3].T + m[:3, 3]
    lo = np.floor(src_corners.min(axis=0)).astype(np.int64) - 1
    hi = np.floor(src_corners.max(axis=0)).astype(np.int64) + 3
    return lo, hi


def resample(
    src: np.ndarray,
    affine_src_ras: np.ndarray,
    affine_out_ras: np.ndarray,
    shape_out: Sequence[int],
    cval: float = AIR_HU,
    *,
    method: str = "auto",
) -> np.ndarray:
    """Trilinear interpolation of ``src`` at the voxel centres of an output grid.

    Parameters
    ----------
    src : (I, J, K) source array (any real dtype)
    affine_src_ras, affine_out_ras : (4, 4) index -> RAS mm of source and output
    shape_out : output shape
    cval : value of the space outside the source (air, -1024 HU)
    method : ``"auto"`` or ``"general"`` (the compiled trilinear loop, any grids), ``"separable"``
        (three 1D passes; axis-aligned grids only) or ``"sitk"`` (SimpleITK's ``ResampleImageFilter``);
        the last two are kept as references and benchmark peers

    Returns
    -------
    (shape_out) float32 array. Between the outermost source voxel centre and
    the space beyond, values blend linearly towards ``cval``.
    """
    block, lin, off_block, perm_diag = _source_and_map(src, affine_src_ras, affine_out_ras, shape_out, cval, method)
    shape_out = tuple(int(s) for s in shape_out)
    if perm_diag is not None:
        return _resample_separable(block, perm_diag, off_block, shape_out)
    if method == "sitk":
        return _resample_sitk(block, lin, off_block, shape_out, cval)
    return _resample_general(block, lin, off_block, shape_out)


_METHODS = ("auto", "separable", "general", "sitk")


def _source_and_map(src, affine_src_ras, affine_out_ras, shape_out, cval, method):
    """The source block a resampling reads, its index map ``lin``, ``off_block``, and (for
    ``method="separable"`` only) the separable decomposition, else None."""
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    if src.flags.f_contiguous and not src.flags.c_contiguous:
        # NIfTI arrays are Fortran-ordered: work on the C-ordered transposed view (axes reversed)
        # so that block copies and 1D passes walk memory in order.
        src = src.T
        affine_src_ras = np.asarray(affine_src_ras, dtype=np.float64)[:, [2, 1, 0, 3]]
    m = index_map(affine_src_ras, affine_out_ras)
    lin, off = m[:3, :3], m[:3, 3]
    lo, hi = source_bounds(affine_src_ras, affine_out_ras, shape_out)
    block = _source_block(src, lo, hi, cval)
    perm_diag = signed_permutation(lin) if method == "separable" else None
    if method == "separable" and perm_diag is None:
        raise ValueError("source and output grids are not axis-aligned; use method='general'")
    return block, lin, off - lo, perm_diag


def _resample_general(block: np.ndarray, lin: np.ndarray, off_block: np.ndarray, shape_out: tuple[int, int, int]
                      ) -> np.ndarray:
    """Trilinear values of ``block`` at ``lin @ ijk + off_block`` for every output index (compiled loop).

    The block holds every interpolation stencil (:func:`source_bounds` pads it, with ``cval`` beyond the
    scan), so the values equal trilinear interpolation of the source extended with ``cval``.
    """
    return trilinear(block, lin, off_block, shape_out)


#: Threads SimpleITK uses for one resampling with ``method="sitk"`` (the reference peer; the build's oblique
#: path is the compiled loop). One thread each was fastest in the build's two sample threads (bench/README.md).
SITK_THREADS = 1


def sitk_index_transform(lin: np.ndarray, off: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The index map ``ijk_src = lin @ ijk_out + off`` in SimpleITK's index order.

    ``sitk.GetImageFromArray(a)`` makes numpy axis 0 ITK's z and the last axis ITK's x, so ITK index
    ``(x, y, z)`` is numpy index ``(k, j, i)`` reversed. With both images at origin 0, spacing 1 and
    identity direction (SimpleITK's defaults), physical points are these reversed indices, and the
    ``sitk.AffineTransform`` that maps output points to source points is ``P @ lin @ P``, ``P @ off``
    with ``P`` the axis reversal. Returns (matrix, row-major 9 floats; translation, 3 floats).
    """
    rev = np.eye(3)[::-1]
    lin = np.asarray(lin, dtype=np.float64).reshape(3, 3)
    off = np.asarray(off, dtype=np.float64).reshape(3)
    return tuple((rev @ lin @ rev).ravel().tolist()), tuple((rev @ off).tolist())


def _resample_sitk(block: np.ndarray, lin: np.ndarray, off_block: np.ndarray, shape_out: tuple[int, int, int],
                   cval: float) -> np.ndarray:
    """Trilinear values of ``block`` at ``lin @ ijk + off_block`` for every output index, by SimpleITK.

    The block holds every interpolation stencil (:func:`source_bounds` pads it, with ``cval`` beyond the
    scan), so ITK's border rule never applies and the values equal trilinear interpolation (in float64,
    stored as float32) of the source extended with ``cval``. Both grids are plain index grids: no LPS
    physical space is involved (measured 1.7x faster than giving the output grid as origin/spacing/direction
    with an identity transform, and bit-identical to ``scipy.ndimage.affine_transform``).
    """
    import SimpleITK as sitk

    matrix, translation = sitk_index_transform(lin, off_block)
    transform = sitk.AffineTransform(3)
    transform.SetMatrix(matrix)
    transform.SetTranslation(translation)
    f = sitk.ResampleImageFilter()
    f.SetSize([int(n) for n in shape_out[::-1]])
    f.SetTransform(transform)
    f.SetInterpolator(sitk.sitkLinear)
    f.SetDefaultPixelValue(float(cval))
    f.SetOutputPixelType(sitk.sitkFloat32)
    f.SetNumberOfThreads(SITK_THREADS)
    out = f.Execute(sitk.GetImageFromArray(np.ascontiguousarray(block, dtype=np.float32)))
    return sitk.GetArrayFromImage(out).reshape(shape_out)


def _resample_separable(block: np.ndarray, perm_diag, off_block: np.ndarray, shape_out: tuple[int, int, int]) -> np.ndarray:
    perm, diag = perm_diag
    x = np.transpose(block, perm)  # axis k of x now runs along source axis perm[k]
    # Interpolate the most-shrinking axis first: the intermediate arrays stay small.
    order = sorted(range(3), key=lambda k: shape_out[k] / x.shape[k])
    for k in order:
        c = diag[k] * np.arange(shape_out[k], dtype=np.float64) + off_block[perm[k]]
        f = np.clip(np.floor(c).astype(np.int64), 0, x.shape[k] - 2)
        shp = [1, 1, 1]
        shp[k] = -1
        w = (c - f).astype(np.float32).reshape(shp)
        a = np.take(x, f, axis=k)
        b = np.take(x, f + 1, axis=k)
        b -= a  # a + (b - a) * w, in place
        b *= w
        b += a
        x = b
    return np.ascontiguousarray(x, dtype=np.float32)


def window(hu: np.ndarray, lo: float = WINDOW_HU[0], hi: float = WINDOW_HU[1], *, in_place: bool = False
           ) -> np.ndarray:
    """Eq. 2: clip HU to [lo, hi] and scale linearly to [0, 1]; float32.

    ``in_place``: overwrite ``hu`` (a float32 array the caller owns) instead of making a new array; the
    same float32 operations either way (a fresh 72x128x128 array costs about as much as the window itself).
    """
    lo32, scale = window_constants((lo, hi))  # the constants the fused loops use, so both agree bit for bit
    if in_place:
        if hu.dtype != np.float32:
            raise ValueError(f"window in place needs float32, got {hu.dtype}")
        out = np.subtract(hu, lo32, out=hu)
    else:
        out = np.subtract(hu, lo32, dtype=np.float32)  # one new array, then in place
    out *= scale
    return np.clip(out, 0.0, 1.0, out=out)


def map_points(points_ras_mm: np.ndarray, affine_ras: np.ndarray) -> np.ndarray:
    """RAS mm (..., 3) -> continuous output indices (..., 3) of a sample grid."""
    return world_to_index(points_ras_mm, affine_ras)


def points_inside(points_ijk: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Boolean (...,) : each point lies within the grid's cells, ``-0.5 <= ijk <= n - 0.5``."""
    p = np.asarray(points_ijk, dtype=np.float64)
    n = np.asarray(shape, dtype=np.float64)
    return np.all((p >= -0.5) & (p <= n - 0.5), axis=-1)


@dataclass(frozen=True)
class SamplePlan:
    """Where one vertebra's sample lies: its box and the output grid tiling it (no voxels read yet)."""

    box: VertebraBox
    affine_ras: np.ndarray
    shape: tuple[int, int, int]


def plan_sample(
    mask: np.ndarray,
    affine_ras: np.ndarray,
    label: int,
    *,
    margin_mm: float,
    shape: Sequence[int] = SAMPLE_SHAPE,
    slices: tuple[slice, slice, slice] | None = None,
) -> SamplePlan:
    """The box and output grid of one vertebra (steps 1-2 of :func:`make_sample`), from its mask alone."""
    box = vertebra_box(mask, affine_ras, label, margin_mm, slices)
    shape = tuple(int(s) for s in shape)
    return SamplePlan(box=box, affine_ras=sample_affine(box, shape), shape=shape)  # type: ignore[arg-type]


def render_sample(ct: np.ndarray, affine_ras: np.ndarray, plan: SamplePlan, *,
                  window_hu: tuple[float, float] = WINDOW_HU, window_order: str = "after") -> Sample:
    """Resample and window the CT onto a plan's grid (steps 3-4 of :func:`make_sample`).

    Reads only the CT voxels in :func:`source_bounds` of the plan's grid. ``window_order``
    ``"after"`` windows the resampled HU; ``"before"`` windows that source block (air beyond
    the scan) and resamples it with ``window(AIR_HU)`` = 0 outside.
    """
    if window_order == "after":
        hu = resample(ct, affine_ras, plan.affine_ras, plan.shape)  # a new float32 array: windowed in place
        return Sample(image=window(hu, *window_hu, in_place=True), affine_ras=plan.affine_ras, box=plan.box)
    if window_order != "before":
        raise ValueError(f"window_order must be one of {WINDOW_ORDERS}, got {window_order!r}")
    lo, hi = source_bounds(affine_ras, plan.affine_ras, plan.shape)
    block = window(_source_block(ct, lo, hi, AIR_HU), *window_hu)
    affine_block = np.array(affine_ras, dtype=np.float64)
    affine_block[:3, 3] += affine_block[:3, :3] @ lo.astype(np.float64)  # block index 0 is source index lo
    fill = float(window(np.full(1, AIR_HU, dtype=np.float32), *window_hu)[0])
    image = resample(block, affine_block, plan.affine_ras, plan.shape, cval=fill)
    return Sample(image=image, affine_ras=plan.affine_ras, box=plan.box)


def render_quantized(ct: np.ndarray, affine_ras: np.ndarray, plan: SamplePlan, *,
                     window_hu: tuple[float, float] = WINDOW_HU, window_order: str = "after",
                     out: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """The stored form of :func:`render_sample`: ``quantize(render_sample(...).image)``, bit for bit.

    Returns (the (plan.shape) uint16 image, the number of its voxels that are not finite there, stored
    as 0). ``out``: a C-ordered uint16 array of the plan's shape to write into (a row of a shard). With
    ``window_order="after"`` the window and quantisation are fused into the resampling loop
    (:mod:`alcpp_data.samples.trilinear`): no float32 image is made.
    """
    if window_order == "after":
        block, lin, off_block, _ = _source_and_map(ct, affine_ras, plan.affine_ras, plan.shape, AIR_HU, "general")
        return trilinear_window_quantize(block, lin, off_block, plan.shape, window_hu, out=out)
    image = render_sample(ct, affine_ras, plan, window_hu=window_hu, window_order=window_order).image
    return window_quantize(image, (0.0, 1.0), out=out)  # the identity window: quantize(image) exactly


def make_sample(
    ct: np.ndarray,
    affine_ras: np.ndarray,
    mask: np.ndarray,
    label: int,
    *,
    margin_mm: float,
    shape: Sequence[int] = SAMPLE_SHAPE,
    window_hu: tuple[float, float] = WINDOW_HU,
    slices: tuple[slice, slice, slice] | None = None,
    window_order: str = "after",
) -> Sample:
    """Crop, resample and window one vertebra (:func:`plan_sample` then :func:`render_sample`).

    Parameters
    ----------
    ct : (I, J, K) HU array; ``mask`` must share its grid (same shape and affine)
    affine_ras : (4, 4) index -> RAS mm of both
    mask : (I, J, K) integer label array (VerSe numbering)
    label : vertebra label
    margin_mm : box margin
    shape : output shape (default 72 x 128 x 128, axes S, P, L)
    window_hu : the intensity window (default [-200, 600])
    slices : the label's bounding slices, if known
    window_order : ``"after"`` (window the resampled HU, default) or ``"before"`` (window the
        source block, then resample); see :func:`render_sample`

    Returns
    -------
    Sample with ``image`` float32 in [0, 1] and its ``affine_ras``.
    """
    if ct.shape != mask.shape:
        raise ValueError(f"CT shape {ct.shape} differs from mask shape {mask.shape}")
    plan = plan_sample(mask, affine_ras, label, margin_mm=margin_mm, shape=shape, slices=slices)
    return render_sample(ct, affine_ras, plan, window_hu=window_hu, window_order=window_order)
