"""Pure geometry: affines, axis codes, world <-> index maps, boxes and output grids.

Spaces used throughout the package (the names appear in every variable):

``ras_mm``
    World coordinates in millimetres, axes pointing patient Right, Anterior,
    Superior. This is the frame of nibabel's ``img.affine`` and of 3D Slicer's
    world. It is the only world frame the package computes in.
``lps_mm``
    The same points with x and y negated (DICOM, ITK/SimpleITK, Slicer files).
    It exists only at file edges; convert with :func:`lps_to_ras` / :func:`ras_to_lps`.
``ijk``
    Continuous array indices in *array axis order* (axis 0, 1, 2). Index
    ``(0, 0, 0)`` is the centre of the first voxel; voxel ``n`` covers
    ``[n - 0.5, n + 0.5]`` along its axis.
``affine_ras``
    A 4x4 matrix taking homogeneous ``ijk`` to homogeneous ``ras_mm``.

Axis codes are nibabel's: the code of an array axis names the direction in
which that axis's index *increases* (``"SPL"``: axis 0 towards Superior,
axis 1 towards Posterior, axis 2 towards Left).

Every function is pure and small; shapes are given as ``(..., 3)`` for point
arrays.
"""

from __future__ import annotations

from itertools import permutations, product
from typing import Sequence

import numpy as np

__all__ = [
    "label_slices",
    "box_touches_border",
    "RAS_CODES",
    "apply_affine",
    "index_to_world",
    "world_to_index",
    "ras_to_lps",
    "lps_to_ras",
    "voxel_sizes",
    "axcodes",
    "axcodes_to_matrix",
    "all_axcodes",
    "voxel_extent_ras",
    "box_of_index_points",
    "grid_affine",
    "grid_box",
    "corner_centres",
    "index_map",
    "signed_permutation",
    "reorientation_matrix",
    "grids_match",
    "reorder_onto_grid",
]

#: The positive RAS direction and its opposite for each world axis.
RAS_CODES = (("R", "L"), ("A", "P"), ("S", "I"))
_CODE_TO_AXIS = {c: (w, 1 if i == 0 else -1) for w, pair in enumerate(RAS_CODES) for i, c in enumerate(pair)}


def _as_points(points: np.ndarray | Sequence, name: str = "points") -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.shape[-1:] != (3,):
        raise ValueError(f"{name} must have shape (..., 3), got {arr.shape}")
    return arr


def _as_affine(affine: np.ndarray | Sequence, name: str = "affine") -> np.ndarray:
    arr = np.asarray(affine, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {arr.shape}")
    return arr


def apply_affine(affine: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine to points.

    Parameters
    ----------
    affine : (4, 4) array
    points : (..., 3) array

    Returns
    -------
    (..., 3) float64 array

    >>> apply_affine(np.diag([2.0, 3.0, 4.0, 1.0]), [1.0, 1.0, 1.0]).tolist()
    [2.0, 3.0, 4.0]
    """
    a = _as_affine(affine)
    p = _as_points(points)
    return p @ a[:3, :3].T + a[:3, 3]


def index_to_world(points_ijk: np.ndarray, affine_ras: np.ndarray) -> np.ndarray:
    """Continuous array indices (..., 3) -> RAS millimetres (..., 3)."""
    return apply_affine(affine_ras, points_ijk)


def world_to_index(points_ras_mm: np.ndarray, affine_ras: np.ndarray) -> np.ndarray:
    """RAS millimetres (..., 3) -> continuous array indices (..., 3).

    >>> aff = np.array([[0, 0, -2, 10], [0, -1, 0, 5], [3, 0, 0, 0], [0, 0, 0, 1.0]])
    >>> world_to_index(index_to_world([1.0, 2.0, 3.0], aff), aff).round(12).tolist()
    [1.0, 2.0, 3.0]
    """
    return apply_affine(np.linalg.inv(_as_affine(affine_ras)), points_ras_mm)


def ras_to_lps(points_ras_mm: np.ndarray) -> np.ndarray:
    """Negate x and y: RAS mm (..., 3) -> LPS mm (..., 3). Its own inverse."""
    p = _as_points(points_ras_mm).copy()
    p[..., :2] *= -1.0
    return p


lps_to_ras = ras_to_lps
lps_to_ras.__doc__ = "Negate x and y: LPS mm (..., 3) -> RAS mm (..., 3). Its own inverse."


def voxel_sizes(affine: np.ndarray) -> np.ndarray:
    """Length in mm of one index step along each array axis, shape (3,)."""
    return np.linalg.norm(_as_affine(affine)[:3, :3], axis=0)


def axcodes(affine: np.ndarray) -> str:
    """Nearest axis codes of an affine, e.g. ``"PIR"`` (nibabel's convention)."""
    import nibabel as nib

    return "".join(nib.aff2axcodes(_as_affine(affine)))


def axcodes_to_matrix(codes: str) -> np.ndarray:
    """Signed permutation (3, 3) whose column k is the unit RAS direction of code k.

    >>> axcodes_to_matrix("SPL").astype(int).tolist()
    [[0, 0, -1], [0, -1, 0], [1, 0, 0]]
    """
    codes = codes.upper()
    if len(codes) != 3:
        raise ValueError(f"axis codes must have 3 letters, got {codes!r}")
    mat = np.zeros((3, 3))
    used = set()
    for k, c in enumerate(codes):
        if c not in _CODE_TO_AXIS:
            raise ValueError(f"unknown axis code {c!r} in {codes!r}; use letters from RLAPSI")
        w, sign = _CODE_TO_AXIS[c]
        if w in used:
            raise ValueError(f"axis codes {codes!r} name one world axis twice")
        used.add(w)
        mat[w, k] = sign
    return mat


def all_axcodes() -> list[str]:
    """The 48 axis orderings: 6 permutations x 8 sign choices, e.g. ``"RAS"``, ``"PIR"``."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((0, 1), repeat=3):
            out.append("".join(RAS_CODES[w][s] for w, s in zip(perm, signs)))
    return out


def voxel_extent_ras(affine_ras: np.ndarray) -> np.ndarray:
    """Half the RAS-aligned extent (mm) of one voxel, shape (3,).

    A voxel is the parallelepiped spanned by the affine's columns around its
    centre; its axis-aligned half-extent along world axis w is
    ``0.5 * sum_k |A[w, k]|``.
    """
    return 0.5 * np.abs(_as_affine(affine_ras)[:3, :3]).sum(axis=1)


def box_of_index_points(points_ijk: np.ndarray, affine_ras: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest RAS-aligned box holding the voxels centred at ``points_ijk``.

    Parameters
    ----------
    points_ijk : (N, 3) voxel centres (integer or continuous indices)
    affine_ras : (4, 4)

    Returns
    -------
    lo_ras_mm, hi_ras_mm : (3,) each, the box corners; each voxel's full
    extent (not just its centre) lies inside.
    """
    pts = _as_points(points_ijk).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("cannot box an empty set of voxels")
    world = index_to_world(pts, affine_ras)
    half = voxel_extent_ras(affine_ras)
    return world.min(axis=0) - half, world.max(axis=0) + half


def grid_affine(lo_ras_mm: np.ndarray, hi_ras_mm: np.ndarray, shape: Sequence[int], codes: str = "SPL") -> np.ndarray:
    """Affine of a world-aligned grid of ``shape`` voxels covering a RAS box exactly.

    The grid's cells tile the box: along output axis k (code ``codes[k]``),
    spacing is ``box length / shape[k]`` and voxel centres sit at cell centres,
    so the first centre is half a cell inside the box face the axis starts
    from. Spacing therefore differs per axis and per box.

    Parameters
    ----------
    lo_ras_mm, hi_ras_mm : (3,) box corners in RAS mm, ``lo < hi``
    shape : 3 ints, the output array shape in array axis order
    codes : axis codes of the output array (default ``"SPL"``)

    Returns
    -------
    affine_ras : (4, 4), output index -> RAS mm

    >>> a = grid_affine([0, 0, 0], [128.0, 64.0, 36.0], (72, 128, 128))
    >>> a[:3, :3].round(3).tolist()
    [[0.0, 0.0, -1.0], [0.0, -0.5, 0.0], [0.5, 0.0, 0.0]]
    >>> a[:3, 3].round(3).tolist()  # centre of voxel (0,0,0): R-most, A-most, I-most cell
    [127.5, 63.75, 0.25]
    """
    lo = np.asarray(lo_ras_mm, dtype=np.float64).reshape(3)
    hi = np.asarray(hi_ras_mm, dtype=np.float64).reshape(3)
    if not np.all(hi > lo):
        raise ValueError(f"box must have hi > lo on every axis, got lo={lo.tolist()} hi={hi.tolist()}")
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"shape must be 3 positive ints, got {shape}")
    direction = axcodes_to_matrix(codes)
    aff = np.zeros((4, 4))
    aff[3, 3] = 1.0
    for k in range(3):
        w = int(np.flatnonzero(direction[:, k])[0])
        sign = direction[w, k]
        spacing = (hi[w] - lo[w]) / shape[k]
        aff[w, k] = sign * spacing
        start = lo[w] if sign > 0 else hi[w]
        aff[w, 3] = start + sign * 0.5 * spacing
    return aff


def grid_box(affine_ras: np.ndarray, shape: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """The RAS box a world-aligned grid covers: inverse of :func:`grid_affine`."""
    shape = np.asarray(shape, dtype=np.float64)
    corners = np.array(list(product(*[(-0.5, s - 0.5) for s in shape])))
    world = index_to_world(corners, affine_ras)
    return world.min(axis=0), world.max(axis=0)


def corner_centres(shape: Sequence[int]) -> np.ndarray:
    """The centres of a grid's corner voxels as continuous indices, (2**d, d) float64 for a d-D ``shape``.

    An affine map's extremes over the grid's voxel centres are attained at these points.

    >>> corner_centres((2, 3)).tolist()
    [[0.0, 0.0], [0.0, 2.0], [1.0, 0.0], [1.0, 2.0]]
    """
    return np.array(list(product(*[(0.0, int(s) - 1.0) for s in shape])), dtype=np.float64)


def index_map(affine_src_ras: np.ndarray, affine_out_ras: np.ndarray) -> np.ndarray:
    """4x4 map from output indices to source indices: ``inv(A_src) @ A_out``."""
    return np.linalg.inv(_as_affine(affine_src_ras, "affine_src_ras")) @ _as_affine(affine_out_ras, "affine_out_ras")


def signed_permutation(matrix: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray] | None:
    """If a (3, 3) matrix is a scaled signed permutation, return ``(perm, diag)``.

    ``perm[k]`` is the row (source axis) that output axis k moves along and
    ``diag[k]`` the signed step, so ``matrix[perm[k], k] == diag[k]`` and all
    other entries are zero within ``tol`` relative to the column's norm.
    Returns None for oblique matrices.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"matrix must have shape (3, 3), got {m.shape}")
    perm = np.argmax(np.abs(m), axis=0)
    if len(set(perm.tolist())) != 3:
        return None
    diag = m[perm, np.arange(3)]
    off = m.copy()
    off[perm, np.arange(3)] = 0.0
    scale = np.abs(diag)
    if np.any(scale == 0) or np.any(np.abs(off).max(axis=0) > tol * scale):
        return None
    return perm, diag


def reorientation_matrix(codes_from: str, codes_to: str, shape_from: Sequence[int]) -> np.ndarray:
    """4x4 map from indices of an array in ``codes_to`` order back to ``codes_from`` indices.

    An array of shape ``shape_from`` with axis codes ``codes_from``, reoriented
    by axis permutations and flips so that its axes follow ``codes_to``, has
    index ``q``; this returns M with ``p = M @ q`` the index in the original
    array. Flips are exact: reversed index ``n - 1 - c``.

    >>> M = reorientation_matrix("RAS", "LAS", (10, 5, 5))
    >>> (M @ [0, 0, 0, 1])[:3].tolist()
    [9.0, 0.0, 0.0]
    """
    src = axcodes_to_matrix(codes_from)
    dst = axcodes_to_matrix(codes_to)
    shape_from = np.asarray(shape_from, dtype=np.float64)
    # Direction of each reoriented axis expressed in original axes: src^T @ dst.
    rel = np.rint(src.T @ dst)
    m = np.eye(4)
    m[:3, :3] = rel
    for k in range(3):
        p = int(np.flatnonzero(rel[:, k])[0])
        if rel[p, k] < 0:
            m[p, 3] = shape_from[p] - 1
    return m


def grids_match(
    affine_a: np.ndarray,
    shape_a: Sequence[int],
    affine_b: np.ndarray,
    shape_b: Sequence[int],
    tol_voxel: float = 0.1,
) -> str | None:
    """Check that two images share one voxel grid.

    Returns None when shapes are equal and every corner voxel centre of the
    grid lands within ``tol_voxel`` of the smallest voxel size in both;
    otherwise a short reason fit for a user-facing message.
    """
    sa, sb = tuple(int(s) for s in shape_a[:3]), tuple(int(s) for s in shape_b[:3])
    if sa != sb:
        return f"shapes differ: {sa} vs {sb}"
    corners = corner_centres(sa)
    wa = index_to_world(corners, affine_a)
    wb = index_to_world(corners, affine_b)
    dist = float(np.linalg.norm(wa - wb, axis=1).max())
    limit = tol_voxel * float(min(voxel_sizes(affine_a).min(), voxel_sizes(affine_b).min()))
    if dist > limit:
        return f"affines differ: grid corners up to {dist:.3g} mm apart (tolerance {limit:.3g} mm)"
    return None


def reorder_onto_grid(
    array: np.ndarray,
    affine_ras: np.ndarray,
    target_affine_ras: np.ndarray,
    target_shape: Sequence[int],
    tol_voxel: float = 0.1,
) -> np.ndarray | None:
    """The same voxels in another grid's axis order, or None when the grids are not the same.

    A DICOM-read CT and a mask converted to NIfTI by another tool often hold
    the same voxel centres with axes permuted or flipped (e.g. ``(x, y, z)``
    LPS vs LAS). When every voxel centre of ``array``'s grid is a voxel centre
    of the target grid (within ``tol_voxel`` voxels) and the shapes agree
    once permuted, the array is transposed and flipped onto the target grid:
    exact, no interpolation.

    Parameters
    ----------
    array : (I, J, K) voxels on ``affine_ras``
    affine_ras : (4, 4) index -> RAS mm of ``array``
    target_affine_ras : (4, 4), target_shape : 3 ints, the grid to land on

    Returns
    -------
    (target_shape) view of ``array`` (transposes and flips only), or None.
    """
    target_shape = tuple(int(s) for s in target_shape[:3])
    m = index_map(affine_ras, target_affine_ras)  # target index -> source index
    sp = signed_permutation(m[:3, :3], tol=1e-3)
    if sp is None:
        return None
    perm, diag = sp
    if np.any(np.abs(np.abs(diag) - 1.0) * max(target_shape) > tol_voxel):
        return None
    exact = np.eye(4)
    exact[:3, :3] = 0.0
    for k, (p, d) in enumerate(zip(perm, diag)):
        if array.shape[p] != target_shape[k]:
            return None
        sign = 1.0 if d > 0 else -1.0
        exact[p, k] = sign
        exact[p, 3] = 0.0 if sign > 0 else array.shape[p] - 1
    corners = np.c_[corner_centres(target_shape), np.ones(8)]  # target_shape: 3 ints (above)
    dev = np.abs(corners @ m.T - corners @ exact.T)[:, :3].max()
    if dev > tol_voxel:
        return None
    out = np.transpose(array, [int(p) for p in perm])
    flips = tuple(k for k, d in enumerate(diag) if d < 0)
    return np.flip(out, axis=flips) if flips else out


def box_touches_border(box: Sequence[slice], shape: Sequence[int]) -> bool:
    """Whether the bounding slices ``box`` of a label reach the array's border on any axis (cut by the field of view).

    >>> box_touches_border((slice(0, 4), slice(2, 5), slice(1, 3)), (10, 10, 10))
    True
    >>> box_touches_border((slice(1, 4), slice(2, 5), slice(1, 9)), (10, 10, 10))
    False
    """
    return any(s.start == 0 or s.stop == n for s, n in zip(box, shape))


def label_slices(mask: np.ndarray) -> dict[int, tuple[slice, slice, slice]]:
    """Bounding slices of every non-zero label, in one pass over the volume.

    ``mask`` must be a non-negative integer array. Equivalent to
    ``scipy.ndimage.find_objects`` (which it is tested against) but about 3x
    faster on CT-sized masks, where the spine fills a small part of the
    volume: rows of voxels (along the array's memory-contiguous axis) that
    hold no label are skipped eight bytes at a time, and only the voxels of
    the remaining rows are grouped by label.
    """
    if mask.dtype.kind not in "iu":
        raise TypeError(f"mask must be an integer array, got dtype {mask.dtype}")
    if mask.ndim != 3:
        raise ValueError(f"mask must be 3D, got shape {mask.shape}")
    if mask.size == 0:
        return {}
    transposed = mask.flags.f_contiguous and not mask.flags.c_contiguous  # NIfTI arrays are Fortran-ordered
    c = mask.T if transposed else np.ascontiguousarray(mask)
    a_n, b_n, c_n = c.shape
    rows = c.reshape(a_n * b_n, c_n)
    if (c_n * rows.dtype.itemsize) % 8 == 0:
        row_has = rows.view(np.uint64).any(axis=1)
    else:
        row_has = rows.any(axis=1)
    r = np.flatnonzero(row_has)
    if len(r) == 0:
        return {}
    sub = rows[r].ravel()
    flat = np.flatnonzero(sub)
    labels = sub[flat]
    # Grouped by label, each group keeps the memory order of its voxels, so its
    # first and last voxel give the label's extent along the slowest axis.
    order = np.argsort(labels, kind="stable")
    labels, flat = labels[order], flat[order]
    starts = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
    ends = np.r_[starts[1:], len(labels)] - 1
    row, cc = np.divmod(flat, c_n)
    aa, bb = np.divmod(r[row], b_n)
    lo = (aa[starts], np.minimum.reduceat(bb, starts), np.minimum.reduceat(cc, starts))
    hi = (aa[ends], np.maximum.reduceat(bb, starts), np.maximum.reduceat(cc, starts))
    out = {}
    for n, label in enumerate(labels[starts].tolist()):
        s = tuple(slice(int(lo[k][n]), int(hi[k][n]) + 1) for k in range(3))
        out[int(label)] = s[::-1] if transposed else s
    return dict(sorted(out.items()))
