"""The window-order switch: window after resampling (default, unchanged) or window the source CT first."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from alcpp_data import geometry as g
from alcpp_data.samples.vertebra import AIR_HU, WINDOW_HU, make_sample, plan_sample, render_sample
from tests.test_sample import CASES, sampled, source_affine


def _window_np(hu):
    lo, hi = WINDOW_HU
    return np.clip((np.asarray(hu, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)


def _trilinear(values, src_aff, out_aff, shape, cval):
    """scipy's trilinear interpolation of ``values`` at the output voxel centres, ``cval`` beyond the array."""
    m = g.index_map(src_aff, out_aff)
    idx = np.indices(shape).reshape(3, -1).astype(np.float64)
    coords = m[:3, :3] @ idx + m[:3, 3:4]
    return ndimage.map_coordinates(np.asarray(values, dtype=np.float64), coords, order=1, mode="grid-constant",
                                   cval=cval).reshape(shape)


def _scene(codes, spacing, oblique, order="C"):
    """A CT whose values cross both window edges, and a vertebra box that leaves the scan on one side."""
    shape = (60, 60, 40)
    src_aff = source_affine(codes, spacing, oblique, shape=shape)
    ct = np.asarray(3.0 * sampled(src_aff, shape) - 100.0, order=order)
    mask = np.zeros(shape, np.uint8)
    mask[20:34, 0:20, 12:26] = 20  # touches the border: the margin reaches past the scan
    return ct, src_aff, mask


@pytest.mark.parametrize("codes,spacing,oblique", CASES[::2])
@pytest.mark.parametrize("order", ["C", "F"])
def test_before_is_the_windowed_source_resampled(codes, spacing, oblique, order):
    ct, src_aff, mask = _scene(codes, spacing, oblique, order)
    plan = plan_sample(mask, src_aff, 20, margin_mm=6.0, shape=(24, 32, 32))
    got = render_sample(ct, src_aff, plan, window_order="before").image
    want = _trilinear(_window_np(ct), src_aff, plan.affine_ras, plan.shape, cval=0.0)  # window(AIR_HU) = 0
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=2e-5)


@pytest.mark.parametrize("codes,spacing,oblique", CASES[1::2])
def test_after_is_the_resampled_ct_windowed_and_stays_the_default(codes, spacing, oblique):
    ct, src_aff, mask = _scene(codes, spacing, oblique)
    plan = plan_sample(mask, src_aff, 20, margin_mm=6.0, shape=(24, 32, 32))
    after = render_sample(ct, src_aff, plan, window_order="after").image
    np.testing.assert_allclose(after, _window_np(_trilinear(ct, src_aff, plan.affine_ras, plan.shape, AIR_HU)), atol=2e-5)
    assert np.array_equal(after, render_sample(ct, src_aff, plan).image)
    assert np.array_equal(after, make_sample(ct, src_aff, mask, 20, margin_mm=6.0, shape=(24, 32, 32)).image)


def test_unknown_window_order_is_refused():
    ct, src_aff, mask = _scene("RAS", (1.0, 1.0, 1.0), 0.0)
    with pytest.raises(ValueError, match="window_order"):
        make_sample(ct, src_aff, mask, 20, margin_mm=2.0, shape=(8, 8, 8), window_order="during")


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    from alcpp_data.io.scan import read_scan
    from alcpp_data.io.verse import find_scans
    from alcpp_data.phantom.cohort import write_cohort

    tmp = tmp_path_factory.mktemp("window_order")
    write_cohort(tmp / "phantom", 1, 0, progress=False)
    rec = find_scans(tmp / "phantom").scans[0]
    return {"tmp": tmp, "rec": rec, "scan": read_scan(rec.ct, rec.mask, "verse")}


def test_the_two_orders_differ_by_the_measured_amount_on_a_phantom(phantom):
    """docs/paper_readings.md quotes this difference: a few % of voxels differ by more than 0.01."""
    scan = phantom["scan"]
    fractions, worst = [], 0.0
    for label in sorted(l for l in scan.slices if 1 <= l <= 25)[:3]:
        a, b = (make_sample(scan.ct.array, scan.ct.affine_ras, scan.mask, label, margin_mm=4.0, shape=(40, 64, 64),
                            slices=scan.slices[label], window_order=o).image for o in ("after", "before"))
        d = np.abs(a.astype(np.float64) - b)
        fractions.append(float(np.mean(d > 0.01)))
        worst = max(worst, float(d.max()))
        inside = (a > 0.02) & (a < 0.98)  # well inside the window the orders agree to rounding ...
        assert np.median(d[inside]) < 1e-6
    assert 0.005 < np.mean(fractions) < 0.10, fractions  # ... but not where a voxel straddles a window edge
    assert worst <= 1.0


def test_window_order_goes_build_to_manifest_to_predict(phantom, monkeypatch):
    from alcpp_data import __version__
    from alcpp_data.anatomy.vertebrae import name_of
    from alcpp_data.build.config import BuildConfig, sop_digest
    from alcpp_data.cli import main
    from alcpp_data.data.dataset import ShardDataset
    from alcpp_data.model.predict import predict_scan
    from alcpp_data.model.train import TrainConfig, train
    from alcpp_data.samples import vertebra
    from alcpp_data.shards.format import FORMAT_VERSION, config_digest, dequantize, quantize

    tmp, rec, scan = phantom["tmp"], phantom["rec"], phantom["scan"]
    shape = (16, 32, 32)
    rc = main(["build", str(tmp / "phantom"), str(tmp / "before"), "--shape", "16,32,32", "--split", "1,0,0",
               "--window-order", "before", "--quiet"])
    assert rc in (0, 3)
    manifest = json.loads((tmp / "before" / "manifest.json").read_text())
    assert manifest["config"]["window_order"] == "before"
    after = BuildConfig(shape=shape, split=(1.0, 0.0, 0.0))
    assert BuildConfig.from_dict(manifest["config"]) == BuildConfig(shape=shape, split=(1.0, 0.0, 0.0), window_order="before")
    assert manifest["config_hash"] != after.digest()
    assert manifest["config_hash"] == config_digest(manifest["config"], sop_digest(), FORMAT_VERSION, __version__)

    ds = ShardDataset(tmp / "before", heatmaps=False)
    s = ds[0]
    label = next(l for l in scan.slices if name_of(l) == s["vertebra"])
    want = make_sample(scan.ct.array, scan.ct.affine_ras, scan.mask, label, margin_mm=4.0, shape=shape,
                       slices=scan.slices[label], window_order="before").image
    np.testing.assert_array_equal(np.asarray(s["image"][0]), dequantize(quantize(want)))

    run = train(tmp / "before", tmp / "run", TrainConfig(width=2, max_steps=1, device="cpu", progress=False), log=lambda m: None)
    seen, images = [], {}
    real = vertebra.render_quantized

    def spy(ct, affine, plan, **k):
        seen.append(k.get("window_order"))
        out = real(ct, affine, plan, **k)
        images[plan.box.label] = out[0].copy()
        return out

    monkeypatch.setattr(vertebra, "render_quantized", spy)
    predict_scan(run.last, rec.ct, rec.mask, device="cpu")
    assert seen and set(seen) == {"before"}
    # what predict fed the net is, bit for bit, what training read for that vertebra
    np.testing.assert_array_equal(dequantize(images[label]), np.asarray(s["image"][0]))
