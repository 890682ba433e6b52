"""The compiled trilinear loop and its fused window + quantisation (alcpp_data.samples.trilinear).

References are computed here independently: ``scipy.ndimage.map_coordinates`` (order 1) at the mapped
output voxel centres, in float64, and numpy's own window and quantisation functions.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from alcpp_data import geometry as g
from alcpp_data.samples import trilinear as T
from alcpp_data.samples.vertebra import AIR_HU, plan_sample, render_quantized, render_sample, window
from alcpp_data.shards.format import quantize


def _reference(block: np.ndarray, lin: np.ndarray, off: np.ndarray, shape_out) -> np.ndarray:
    ijk = np.indices(shape_out).reshape(3, -1).astype(np.float64)
    pts = lin @ ijk + off[:, None]
    return ndimage.map_coordinates(block.astype(np.float64), pts, order=1, mode="nearest").reshape(shape_out)


def _random_map(rng, block_shape, shape_out):
    """A rotated, scaled map whose output grid lies inside the block (with room for every stencil)."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    lin = q * rng.uniform(0.2, 0.6, size=3)
    corners = np.array(np.meshgrid(*[(0, s - 1) for s in shape_out], indexing="ij")).reshape(3, -1)
    span = lin @ corners
    off = -span.min(axis=1) + rng.uniform(0.0, 1.0, size=3)
    need = np.floor((span + off[:, None]).max(axis=1)) + 2
    assert np.all(need <= np.asarray(block_shape)), "test map too large for the block"
    return lin, off


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int16, np.uint8])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trilinear_equals_float64_interpolation_to_float32_rounding(dtype, seed):
    rng = np.random.default_rng(seed)
    block = rng.uniform(-1024, 1500, size=(30, 34, 28))
    if dtype == np.uint8:
        block = rng.uniform(0, 255, size=block.shape)
    block = block.astype(dtype)
    shape_out = (9, 12, 11)
    lin, off = _random_map(rng, block.shape, shape_out)
    out = T.trilinear(block, lin, off, shape_out)
    ref = _reference(block, lin, off, shape_out)
    assert out.dtype == np.float32 and out.shape == shape_out
    ulp = float(np.spacing(np.float32(np.abs(block).max())))
    assert np.abs(out - ref).max() <= ulp  # one rounding to float32 (a float64 evaluation)


@pytest.mark.parametrize("perm", [(0, 1, 2), (2, 0, 1), (1, 2, 0), (2, 1, 0)])
@pytest.mark.parametrize("signs", [(1, 1, 1), (-1, 1, -1)])
def test_axis_aligned_maps_take_the_plane_loop_and_equal_float64_interpolation(perm, signs):
    """Output axes along source axes (any permutation, flips, up- and downsampling): the plane-by-plane loop
    gives the float64 trilinear values to float32 rounding, and its fused form quantize(window(...)) exactly."""
    rng = np.random.default_rng(sum(perm) + signs[0])
    block = rng.uniform(-1024, 1500, size=(30, 32, 34)).astype(np.float32)
    shape_out = (17, 21, 12)
    steps = np.array([0.35, 1.3, 0.9])  # up-, down- and in-between sampling
    lin = np.zeros((3, 3))
    for k, s in enumerate(perm):
        lin[s, k] = signs[k] * steps[k]
    corners = np.array(np.meshgrid(*[(0, n - 1) for n in shape_out], indexing="ij")).reshape(3, -1)
    off = -(lin @ corners).min(axis=1) + rng.uniform(0.05, 0.95, size=3)
    assert T._aligned_tables(lin, off, shape_out) is not None
    out = T.trilinear(block, lin, off, shape_out)
    ref = _reference(block, lin, off, shape_out)
    assert np.abs(out - ref).max() <= float(np.spacing(np.float32(1500)))
    q, bad = T.trilinear_window_quantize(block, lin, off, shape_out, (-200.0, 600.0))
    assert bad == 0 and np.array_equal(q, quantize(window(out)))


def test_whole_voxel_shifts_and_flips_give_source_voxels_exactly():
    rng = np.random.default_rng(3)
    block = rng.normal(0, 300, size=(8, 9, 10)).astype(np.float32)
    lin = np.array([[-1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])  # axis 0 flipped, axes 1 and 2 swapped
    off = np.array([6.0, 1.0, 2.0])
    out = T.trilinear(block, lin, off, (5, 6, 5))
    i, j, k = np.indices((5, 6, 5))
    assert np.array_equal(out, block[6 - i, 1 + k, 2 + j])


def test_a_stencil_outside_the_block_is_refused_before_any_read():
    block = np.zeros((6, 6, 6), np.float32)
    with pytest.raises(ValueError, match="outside the source block"):
        T.trilinear(block, np.eye(3), np.array([0.0, 0.0, 1.5]), (5, 5, 5))  # reaches index 6.5 on axis 2
    with pytest.raises(ValueError, match="outside the source block"):
        T.trilinear(block, np.eye(3), np.array([-0.25, 0.0, 0.0]), (2, 2, 2))
    with pytest.raises(ValueError, match="not finite"):
        T.trilinear(block, np.eye(3) * np.nan, np.zeros(3), (2, 2, 2))
    T.trilinear(block, np.eye(3), np.array([0.0, 0.0, 0.5]), (5, 5, 5))  # the last stencil still fits


def test_out_must_match_shape_and_dtype():
    block = np.zeros((6, 6, 6), np.float32)
    with pytest.raises(ValueError, match="out must be"):
        T.trilinear(block, np.eye(3) * 0.5, np.ones(3), (3, 3, 3), out=np.empty((3, 3, 4), np.float32))
    with pytest.raises(ValueError, match="out must be"):
        T.trilinear_window_quantize(block, np.eye(3) * 0.5, np.ones(3), (3, 3, 3), (-200, 600),
                                    out=np.empty((3, 3, 3), np.float32))


@pytest.mark.parametrize("window_hu", [(-200.0, 600.0), (-1000.0, 2000.0), (0.0, 1.0)])
def test_fused_window_and_quantisation_equal_numpys_bit_for_bit(window_hu):
    rng = np.random.default_rng(4)
    block = rng.uniform(-1100, 1600, size=(40, 40, 40)).astype(np.float32)
    if window_hu == (0.0, 1.0):
        block = rng.uniform(-0.1, 1.1, size=block.shape).astype(np.float32)
    # values exactly on the window edges and on quantisation half steps
    block.reshape(-1)[:4] = [window_hu[0], window_hu[1], window_hu[0] + (window_hu[1] - window_hu[0]) * 0.5 / 65535, 0]
    lin, off = _random_map(rng, block.shape, (20, 24, 22))
    hu = T.trilinear(block, lin, off, (20, 24, 22))
    q, bad = T.trilinear_window_quantize(block, lin, off, (20, 24, 22), window_hu)
    assert bad == 0 and q.dtype == np.uint16
    assert np.array_equal(q, quantize(window(hu, *window_hu)))
    q2, bad2 = T.window_quantize(block, window_hu)
    assert bad2 == 0 and np.array_equal(q2, quantize(window(block, *window_hu)))


def test_non_finite_values_are_counted_and_stored_as_zero():
    img = np.array([[[0.0, np.nan, np.inf, -np.inf, 300.0]]], np.float32)
    q, bad = T.window_quantize(img, (-200.0, 600.0))
    assert bad == 3
    assert q[0, 0, 1] == q[0, 0, 2] == q[0, 0, 3] == 0
    assert q[0, 0, 4] == quantize(window(np.float32([300.0])))[0]
    block = np.zeros((6, 6, 6), np.float32)
    block[3, 3, 3] = np.nan
    q, bad = T.trilinear_window_quantize(block, np.eye(3), np.ones(3), (4, 4, 4), (-200.0, 600.0))
    # every output voxel whose 2x2x2 stencil holds the NaN (even with weight 0, as in any trilinear code)
    touched = np.zeros((4, 4, 4), bool)
    touched[1:3, 1:3, 1:3] = True
    assert bad == 8
    assert np.all(q[touched] == 0) and np.all(q[~touched] == quantize(window(np.float32([0.0])))[0])


def _oblique_ct(shape=(70, 64, 36)):
    aff = np.eye(4)
    t = np.deg2rad(8.0)
    rot = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    aff[:3, :3] = rot @ g.axcodes_to_matrix("LPS") @ np.diag([0.8, 0.8, 1.5])
    rng = np.random.default_rng(5)
    ct = np.asfortranarray(rng.normal(100, 400, size=shape)).astype(np.int16)
    mask = np.zeros(shape, np.uint8)
    mask[20:50, 18:46, 8:28] = 20
    return ct, mask, aff


@pytest.mark.parametrize("oblique", [True, False])
@pytest.mark.parametrize("window_order", ["after", "before"])
def test_render_quantized_is_the_stored_form_of_render_sample(oblique, window_order):
    """What the build writes equals quantize(render_sample(...).image), oblique or not, either window order."""
    ct, mask, aff = _oblique_ct()
    if not oblique:
        aff = np.diag([-0.8, -0.8, 1.5, 1.0])
    plan = plan_sample(mask, aff, 20, margin_mm=4.0, shape=(24, 32, 30))
    expected = quantize(render_sample(ct, aff, plan, window_order=window_order).image)
    row = np.empty((2, 24, 32, 30), np.uint16)  # written into a shard's row, as the build does
    got, bad = render_quantized(ct, aff, plan, window_order=window_order, out=row[1])
    assert bad == 0 and got.base is not None
    assert np.array_equal(row[1], expected)


def test_render_quantized_blends_towards_air_outside_the_scan():
    """A box that leaves the scan: outside, the stored value is the window of air (0)."""
    ct, mask, aff = _oblique_ct()
    mask[:] = 0
    mask[:12, 18:46, 8:28] = 20  # touches the scan's first face
    plan = plan_sample(mask, aff, 20, margin_mm=15.0, shape=(20, 20, 20))
    q, _ = render_quantized(ct, aff, plan)
    assert (q == 0).any()
    assert np.array_equal(q, quantize(render_sample(ct, aff, plan).image))
    assert np.float32(window(np.float32([AIR_HU]))[0]) == 0


def test_the_loops_work_where_no_cache_folder_can_be_written(tmp_path):
    """A read-only install with no writable home: numba finds no cache folder; the loops still run."""
    import subprocess
    import sys

    script = (
        "import numba.core.caching as c\n"
        "for k in (c.InTreeCacheLocator, c.UserWideCacheLocator, c.IPythonCacheLocator, c.ZipCacheLocator):\n"
        "    k.from_function = classmethod(lambda cls, f, p: None)\n"
        "import numba\n"
        "assert not numba.config.CACHE_DIR\n"
        "import numpy as np\n"
        "from alcpp_data.samples.trilinear import trilinear\n"
        "out = trilinear(np.arange(27, dtype=np.float32).reshape(3, 3, 3), np.eye(3) * 0.5, np.full(3, 0.5), (2, 2, 2))\n"
        "print(numba.config.CACHE_DIR, float(out[1, 1, 1]))\n"
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                         env={"PATH": "/usr/bin:/bin", "NUMBA_CACHE_DIR": "", "HOME": str(tmp_path)})
    assert res.returncode == 0, res.stderr[-2000:]
    cache_dir, value = res.stdout.split()
    assert "alcpp-numba-" in cache_dir
    assert float(value) == 13.0  # block index (1, 1, 1) of arange(27): 9 + 3 + 1
