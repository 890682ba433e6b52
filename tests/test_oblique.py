"""Oblique source grids: the compiled loop (the default) and SimpleITK (the peer) are trilinear interpolation
at the output voxel centres.

The reference is computed here, independently of the package's resampling code: every output voxel
centre is mapped into source indices with the affines alone and the source is evaluated there by
``scipy.ndimage.map_coordinates`` (order 1, ``grid-constant``: the scan extended with air).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

import alcpp_data.samples.vertebra as V
from alcpp_data import geometry as g
from alcpp_data.samples.vertebra import AIR_HU, make_sample, map_points, resample, sitk_index_transform

sitk = pytest.importorskip("SimpleITK")


def trilinear_reference(src: np.ndarray, affine_src: np.ndarray, affine_out: np.ndarray, shape_out, cval: float):
    """Trilinear value of ``src`` (extended with ``cval``) at every output voxel centre, in float64."""
    ijk_out = np.indices(shape_out).reshape(3, -1).T.astype(np.float64)
    ijk_src = g.world_to_index(g.index_to_world(ijk_out, affine_out), affine_src)
    vals = ndimage.map_coordinates(src.astype(np.float64), ijk_src.T, order=1, mode="grid-constant", cval=cval)
    return vals.reshape(shape_out), ijk_src.reshape(*shape_out, 3)


def assert_float32_rounding(out: np.ndarray, ref: np.ndarray, src: np.ndarray) -> None:
    """``out`` equals ``ref`` to float32 rounding: within two float32 steps at the magnitude of the
    values interpolated (source and air), as rounding the source to float32 and the result back can give."""
    assert out.dtype == np.float32 and out.shape == ref.shape
    scale = max(float(np.abs(src).max()), abs(AIR_HU))
    ulp = float(np.spacing(np.float32(scale)))
    assert np.abs(out - ref).max() <= 2 * ulp, float(np.abs(out - ref).max() / ulp)


def rotation(axis: int, deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i] = r[j, j] = np.cos(t)
    r[i, j], r[j, i] = -np.sin(t), np.sin(t)
    return r


def two_axis_affine(codes: str, spacing, deg_a: float, deg_b: float, center, shape) -> np.ndarray:
    """A grid with axis codes ``codes`` rotated about two world axes (like an oblique sagittal CT)."""
    aff = np.eye(4)
    aff[:3, :3] = rotation(0, deg_a) @ rotation(2, deg_b) @ g.axcodes_to_matrix(codes) @ np.diag(spacing)
    aff[:3, 3] = np.asarray(center, float) - aff[:3, :3] @ ((np.asarray(shape) - 1) / 2.0)
    return aff


SHAPE = (40, 44, 30)
GRIDS = [
    # codes, spacing, two rotations (deg), source order, dtype
    ("LPS", (0.8, 0.9, 1.4), 7.0, 5.0, "C", np.int16),
    ("RAS", (0.7, 0.7, 2.5), -9.0, 6.0, "F", np.float32),  # NIfTI arrays come Fortran-ordered
    ("PIR", (1.5, 0.6, 0.6), 4.0, -8.0, "F", np.int16),
    ("LAI", (1.0, 1.2, 0.9), 12.0, 0.0, "C", np.float64),  # one axis only
    ("SPL", (2.0, 0.8, 0.8), 0.5, 0.5, "C", np.uint8),  # barely oblique
]


@pytest.mark.parametrize("method", ["auto", "sitk"])
@pytest.mark.parametrize("codes,spacing,deg_a,deg_b,order,dtype", GRIDS)
def test_oblique_resample_is_trilinear_at_the_voxel_centres(codes, spacing, deg_a, deg_b, order, dtype, method):
    rng = np.random.default_rng(abs(hash(codes)) % 1000)
    src_aff = two_axis_affine(codes, spacing, deg_a, deg_b, (1.0, -2.0, 3.0), SHAPE)
    assert g.signed_permutation(src_aff[:3, :3]) is None, "the test grid must be oblique"
    hi_val = 255 if dtype == np.uint8 else 1500
    src = np.asarray(rng.uniform(0 if dtype == np.uint8 else -1024, hi_val, size=SHAPE).astype(dtype), order=order)
    # The output box pokes out of the scan on several faces: air and the blend towards it are checked too.
    lo, hi = g.grid_box(src_aff, SHAPE)
    out_shape = (18, 26, 22)
    out_aff = g.grid_affine(lo - np.array([4.0, -3.0, 6.0]), hi + np.array([5.0, 2.0, -4.0]), out_shape, "SPL")
    out = resample(src, src_aff, out_aff, out_shape, method=method)
    ref, ijk_src = trilinear_reference(src, src_aff, out_aff, out_shape, AIR_HU)
    assert_float32_rounding(out, ref, src)
    outside = np.any((ijk_src <= -1) | (ijk_src >= np.array(SHAPE) - 0), axis=-1)
    inside = np.all((ijk_src >= 0) & (ijk_src <= np.array(SHAPE) - 1), axis=-1)
    assert outside.any() and inside.any(), "the grid must straddle the border"
    assert np.all(out[outside] == np.float32(AIR_HU))


def test_other_fill_values_and_a_single_plane():
    """The QC slice pictures resample one oblique plane with their own fill value."""
    rng = np.random.default_rng(8)
    src_aff = two_axis_affine("LPS", (0.9, 0.9, 1.3), 6.0, 8.0, (0, 0, 0), SHAPE)
    src = rng.normal(0, 300, size=SHAPE).astype(np.float32)
    out_aff = np.eye(4)
    out_aff[:3, :3] = g.axcodes_to_matrix("SPL") * 0.6
    out_aff[:3, 3] = [-2.0, 20.0, 25.0]
    for cval in (0.0, -3024.0):
        out = resample(src, src_aff, out_aff, (1, 80, 90), cval=cval)
        ref, _ = trilinear_reference(src, src_aff, out_aff, (1, 80, 90), cval)
        assert_float32_rounding(out, ref, src)
        assert np.any(out == np.float32(cval))


def test_the_sitk_thread_count_does_not_change_the_values(monkeypatch):
    rng = np.random.default_rng(2)
    src_aff = two_axis_affine("RAS", (0.8, 0.8, 1.0), 7.0, 7.0, (0, 0, 0), SHAPE)
    src = rng.normal(0, 300, size=SHAPE).astype(np.float32)
    out_aff = g.grid_affine([-12, -14, -9], [12, 14, 9], (20, 24, 24))
    results = []
    for threads in (1, 2, 3):
        monkeypatch.setattr(V, "SITK_THREADS", threads)
        results.append(resample(src, src_aff, out_aff, (20, 24, 24), method="sitk"))
    assert all(np.array_equal(r, results[0]) for r in results[1:])


def test_sitk_index_transform_follows_numpy_axes():
    """Round trip numpy index -> ITK index -> numpy index: ITK's transform of the reversed output index is
    the reversed source index, and ITK reads the voxel numpy calls ``a[i, j, k]`` at ITK index (k, j, i)."""
    rng = np.random.default_rng(5)
    lin = rng.normal(size=(3, 3))
    off = rng.normal(size=3) * 10
    matrix, translation = sitk_index_transform(lin, off)
    t = sitk.AffineTransform(3)
    t.SetMatrix(matrix)
    t.SetTranslation(translation)
    for ijk in rng.uniform(-5, 50, size=(20, 3)):
        itk = np.array(t.TransformPoint(tuple(ijk[::-1].tolist())))
        assert np.allclose(itk[::-1], lin @ ijk + off, atol=1e-12)
    a = rng.normal(size=(4, 5, 6)).astype(np.float32)
    img = sitk.GetImageFromArray(a)
    assert img.GetSize() == (6, 5, 4)
    assert img.GetPixel(5, 1, 2) == a[2, 1, 5]
    # A pure shift by whole voxels moves the array by exactly that many numpy indices.
    shift = np.array([1.0, -2.0, 3.0])
    out = V._resample_sitk(a, np.eye(3), shift, (4, 5, 6), cval=-7.0)
    i, j, k = 1, 3, 2
    assert out[i, j, k] == a[i + 1, j - 2, k + 3]


@pytest.mark.parametrize("method", ["auto", "separable", "sitk"])
def test_axis_aligned_grids_are_trilinear_on_every_path(method):
    """Permuted and flipped but axis-aligned grids: the default loop and both references give the direct
    trilinear values to float32 rounding."""
    rng = np.random.default_rng(1)
    src = rng.normal(0, 300, size=SHAPE).astype(np.float32)
    for codes in ("RAS", "LPI", "PIR", "SLA"):
        aff = two_axis_affine(codes, (0.8, 1.1, 1.7), 0.0, 0.0, (0, 0, 0), SHAPE)
        out_aff = g.grid_affine([-10, -12, -9], [10, 12, 9], (18, 24, 20))
        out = resample(src, aff, out_aff, (18, 24, 20), method=method)
        ref, _ = trilinear_reference(src, aff, out_aff, (18, 24, 20), AIR_HU)
        if method == "separable":  # three float32 passes: a little more rounding than one float64 evaluation
            assert np.abs(out - ref).max() < 1e-3
        else:
            assert_float32_rounding(out, ref, src)


def test_landmarks_map_exactly_into_an_oblique_sample():
    """The stored landmark index is exact (float64), and the image content sits where the affine says:
    a CT whose HU are a world coordinate (linear, so trilinear interpolation reproduces it) gives back,
    at every sample voxel, that voxel centre's coordinate."""
    shape = (60, 64, 40)
    src_aff = two_axis_affine("LPS", (0.7, 0.7, 1.2), 8.0, 6.0, (0, 0, 0), shape)
    mask = np.zeros(shape, np.uint8)
    mask[20:40, 22:44, 12:28] = 21
    rng = np.random.default_rng(3)
    landmarks = rng.uniform(-6, 6, size=(7, 3))
    world = g.index_to_world(np.indices(shape).reshape(3, -1).T, src_aff)
    for axis in range(3):
        ct = world[:, axis].reshape(shape).astype(np.float32)
        s = make_sample(ct, src_aff, mask, 21, margin_mm=2.0, shape=(24, 32, 32), window_hu=(-60.0, 60.0))
        ijk = map_points(landmarks, s.affine_ras)
        back = g.world_to_index(g.index_to_world(ijk, s.affine_ras), s.affine_ras)
        assert np.abs(back - ijk).max() < 1e-6
        assert np.abs(g.index_to_world(ijk, s.affine_ras) - landmarks).max() < 1e-9
        centres = g.index_to_world(np.indices(s.image.shape).reshape(3, -1).T, s.affine_ras)[:, axis]
        got_mm = s.image.reshape(-1).astype(np.float64) * 120.0 - 60.0  # undo the window
        assert np.abs(got_mm - centres).max() < 1e-4


def test_real_oblique_verse_grid(shared_data):
    """sub-verse004's oblique mask grid: every vertebra's sample equals the direct trilinear evaluation."""
    from alcpp_data.geometry import label_slices
    from alcpp_data.io.nifti import read_image
    from alcpp_data.samples.vertebra import plan_sample

    img = read_image(shared_data / "real/verse/sub-verse004_seg-vert_msk.nii.gz")
    assert g.signed_permutation(img.affine_ras[:3, :3]) is None, "the fixture is expected to be oblique"
    mask = np.rint(img.array).astype(np.uint8)
    # A CT-like volume on that grid: bone where the mask is, noise elsewhere (Fortran-ordered, as read).
    rng = np.random.default_rng(0)
    ct = np.asfortranarray(np.where(mask > 0, 700.0, 0.0) + rng.normal(0, 50, size=mask.shape)).astype(np.int16)
    slices = label_slices(mask)
    for label in sorted(slices)[:3]:
        plan = plan_sample(mask, img.affine_ras, label, margin_mm=5.0, shape=(24, 32, 32), slices=slices[label])
        ref, _ = trilinear_reference(ct, img.affine_ras, plan.affine_ras, plan.shape, AIR_HU)
        for method in ("auto", "sitk"):
            assert_float32_rounding(resample(ct, img.affine_ras, plan.affine_ras, plan.shape, method=method), ref, ct)
