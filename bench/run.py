"""Side-by-side benchmarks: alcpp-data against the peer a user would otherwise use, in one run.

Run with ``make bench`` (or ``python bench/run.py [--quick] [--only CASE ...]``).
Prints a table and writes ``bench/results.json``: for each case both timings
(median of repeats, with min and max), their ratio, the sizes involved, the
output agreement, and the machine. See bench/README.md for what each case
measures and where its floor is.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

WORK = HERE / "_work"


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return {
        "cores": os.cpu_count(),
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
    }


def timeit(fn, repeats: int, warmup: int = 1) -> dict:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return {"median_s": statistics.median(ts), "min_s": min(ts), "max_s": max(ts), "repeats": repeats}


def _cpu_s() -> float:
    """CPU seconds of this process and of its children that have been waited for (user + system)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def timeset(fns: dict, repeats: int, warmup: int = 1) -> dict:
    """Time several functions with their repeats interleaved (a, b, c, a, b, c, ...).

    On shared machines the speed drifts between seconds; interleaving exposes every
    contender to the same drift, so ratios within one run stay meaningful. A value
    may be a ``(setup, fn)`` pair: ``setup`` runs untimed before each call. Besides
    wall-clock seconds, the CPU seconds each call used (threads and child processes
    included) are recorded as ``cpu_median_s``.
    """
    pairs = {k: (v if isinstance(v, tuple) else (None, v)) for k, v in fns.items()}
    for _ in range(warmup):
        for setup, fn in pairs.values():
            if setup:
                setup()
            fn()
    ts = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, (setup, fn) in pairs.items():
            if setup:
                setup()
            c, t = _cpu_s(), time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
            cpu[k].append(_cpu_s() - c)
    return {k: {"median_s": statistics.median(v), "min_s": min(v), "max_s": max(v), "repeats": repeats,
                "cpu_median_s": statistics.median(cpu[k]), "samples_s": v, "cpu_samples_s": cpu[k]}
            for k, v in ts.items()}


def paired_ratio(a: dict, b: dict, key: str = "samples_s") -> float:
    """Median over repeats of a_i / b_i, for two contenders timed in the same rounds of :func:`timeset`.

    Each pair ran seconds apart, so it shares the machine's drift; the median of the pairs'
    ratios is steadier than the ratio of the two medians.
    """
    return statistics.median(x / y for x, y in zip(a[key], b[key]))


def scaled(t: dict, n: int) -> dict:
    """A timing (whole batch of ``n`` items) as seconds per item; repeat lists are scaled too."""
    return {k: (([x / n for x in v] if isinstance(v, list) else v / n) if k.endswith("_s") else v) for k, v in t.items()}


def row(case: str, ours: dict, peer: dict | None, peer_name: str, **extra) -> dict:
    out = {"case": case, "ours": ours, "peer_name": peer_name, "peer": peer}
    if peer is not None:
        out["ratio_peer_over_ours"] = peer["median_s"] / ours["median_s"]
    out.update(extra)
    return out


# ----------------------------------------------------------------------------- cases


def case_heatmaps(quick: bool) -> list[dict]:
    from monai.transforms import GenerateHeatmap

    from alcpp_data.samples.heatmaps import density_peak, gaussian_heatmaps

    shape = (72, 128, 128)
    rng = np.random.default_rng(0)
    pts = rng.uniform([8, 15, 15], [64, 113, 113], size=(7, 3))  # sub-voxel positions
    grid = np.indices(shape, dtype=np.float64)
    out = []
    buf = np.zeros((7, *shape), dtype=np.float32)
    for sigma in (2.0, 3.0):
        gen = GenerateHeatmap(sigma=sigma, spatial_shape=shape)
        # Not interleaved: MONAI's call takes over a second and leaves the memory of the next call cold
        # (this kernel reclaims pages idle for that long), which is not how a loader calls the renderer.
        # A fresh 33 MB array per call costs what the allocator makes it cost; rendering into a reused
        # buffer shows the rendering itself. Both are reported.
        peer_t = timeit(lambda: gen(pts), 2 if quick else 3)
        t = timeset({
            "ours": lambda: gaussian_heatmaps(pts, shape, sigma, "peak"),
            "into": lambda: gaussian_heatmaps(pts, shape, sigma, "peak", out=buf),
        }, 5 if quick else 30)
        ours_t, into_t = t["ours"], t["into"]
        ours = gaussian_heatmaps(pts, shape, sigma, "peak").astype(np.float64)
        dens = gaussian_heatmaps(pts, shape, sigma, "density").astype(np.float64)
        monai = np.asarray(gen(pts), dtype=np.float64)
        err_peak, err_dens, monai_err, offsets = 0.0, 0.0, 0.0, []
        for k, p in enumerate(pts):
            d2 = sum((grid[a] - p[a]) ** 2 for a in range(3))
            direct = np.exp(-d2 / (2 * sigma**2))
            err_peak = max(err_peak, float(np.abs(ours[k] - direct).max()))
            err_dens = max(err_dens, float(np.abs(dens[k] - direct * density_peak(sigma)).max() / density_peak(sigma)))
            monai_err = max(monai_err, float(np.abs(monai[k] - direct).max()))
            w = monai[k] / monai[k].sum()
            mean = np.array([(grid[a] * w).sum() for a in range(3)])
            offsets.append(float(np.linalg.norm(mean - p)))
        out.append(
            row(
                f"heatmaps sigma={sigma:g} (7 x 72x128x128)",
                ours_t,
                peer_t,
                "monai.GenerateHeatmap",
                max_abs_err_vs_eq3_peak_norm=err_peak,
                max_rel_err_vs_eq3_density=err_dens,
                monai_max_abs_err_vs_eq3=monai_err,
                monai_peak_offset_voxels_mean=float(np.mean(offsets)),
                monai_peak_offset_voxels_max=float(np.max(offsets)),
                ours_into_reused_buffer_ms=1e3 * into_t["median_s"],
                ratio_peer_over_ours_reused_buffer=peer_t["median_s"] / into_t["median_s"],
            )
        )
    return out


def realistic_scan(path_ct: Path, path_mask: Path, shape=(512, 512, 300), seed: int = 0) -> None:
    """A 512x512x300 int16 CT-sized scan with 17 vertebra-like labels, written once and reused."""
    from scipy import ndimage

    from alcpp_data.io.nifti import write_image

    if path_ct.exists() and path_mask.exists():
        return
    rng = np.random.default_rng(seed)
    aff = np.array([[-0.7, 0, 0, 180.0], [0, -0.7, 0, 180.0], [0, 0, 1.0, -150.0], [0, 0, 0, 1.0]])  # LPS-like
    # Smooth body plus noise: realistic compressibility for gzip.
    low = rng.normal(0, 1, size=(32, 32, 20)).astype(np.float32)
    field = ndimage.zoom(low, np.array(shape) / low.shape, order=1)
    ct = (40 + 120 * field + rng.normal(0, 20, size=shape)).astype(np.float32)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    outside = ((yy - 256) / 230.0) ** 2 + ((xx - 256) / 180.0) ** 2 > 1
    ct[outside] = -1024
    mask = np.zeros(shape, dtype=np.uint8)
    for k in range(17):
        z0 = 10 + k * 17
        sl = (slice(220, 330), slice(280, 420), slice(z0, z0 + 15))
        mask[sl] = 8 + k
        ct[sl] = np.maximum(ct[sl], 300 + 100 * field[sl])
    write_image(path_ct, np.rint(ct).astype(np.int16), aff)
    write_image(path_mask, mask, aff)


def case_loading(quick: bool) -> list[dict]:
    import nibabel as nib

    from alcpp_data.io.nifti import read_image

    ct, mask = WORK / "scan_ct.nii.gz", WORK / "scan_msk.nii.gz"
    realistic_scan(ct, mask)
    reps = 3 if quick else 5
    t = timeset({"ours": lambda: read_image(ct).array, "fdata": lambda: nib.load(str(ct)).get_fdata(),
                 "dataobj": lambda: np.asanyarray(nib.load(str(ct)).dataobj)}, reps)
    ours, fdata, dataobj = t["ours"], t["fdata"], t["dataobj"]
    a = read_image(ct).array
    identical = bool(np.array_equal(a, nib.load(str(ct)).get_fdata()))
    size = ct.stat().st_size
    busy = _beside_a_busy_thread(ct, reps)
    return [
        row("load 512x512x300 int16 .nii.gz", ours, fdata, "nibabel get_fdata()", bytes=size, bit_identical_hu=identical),
        row("load 512x512x300 int16 .nii.gz", ours, dataobj, "np.asanyarray(img.dataobj)", bytes=size, bit_identical_hu=identical),
        row("load that scan beside a busy Python thread", busy["ours"], busy["file"],
            "the same ISA-L reader fed from a file object", alone_s=ours["median_s"]),
    ]


def _beside_a_busy_thread(ct: Path, reps: int) -> dict:
    """read_image while another thread runs pure Python, against the ISA-L reader fed from a file object.

    A build inflates on one thread while another one works; a reader that must take the GIL for every
    block waits for the interpreter's switch interval each time the other thread holds it.
    """
    import threading

    import alcpp_data.io.nifti as nifti

    stop = threading.Event()

    def spin():
        x = 0
        while not stop.is_set():
            for i in range(1000):
                x += i

    def file_object_reader():
        saved = nifti._MemoryGzipReader
        nifti._MemoryGzipReader = None
        try:
            nifti.read_image(ct)
        finally:
            nifti._MemoryGzipReader = saved

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        return timeset({"ours": lambda: nifti.read_image(ct), "file": file_object_reader}, reps)
    finally:
        stop.set()
        th.join()


def case_preprocess(quick: bool) -> list[dict]:
    """Per vertebra: box -> 72x128x128 windowed sample, ours vs the MONAI chain a user would write."""
    import torch
    from monai.data import MetaTensor
    from monai.transforms import Orientation, Resize, ScaleIntensityRange, SpatialCrop

    from alcpp_data.geometry import label_slices
    from alcpp_data.io.nifti import read_image
    from alcpp_data.samples.vertebra import make_sample

    ct_p, mask_p = WORK / "scan_ct.nii.gz", WORK / "scan_msk.nii.gz"
    realistic_scan(ct_p, mask_p)
    ct = read_image(ct_p)
    mask = read_image(mask_p).array
    slices = label_slices(mask)
    labels = sorted(slices)
    reps = 2 if quick else 3

    def ours_all():
        for lab in labels:
            make_sample(ct.array, ct.affine_ras, mask, lab, margin_mm=0.0, slices=slices[lab])

    img = MetaTensor(torch.from_numpy(ct.array.astype(np.float32))[None], affine=torch.from_numpy(ct.affine_ras))
    orient = Orientation(axcodes="SPL", labels=(("L", "R"), ("P", "A"), ("I", "S")))
    scale = ScaleIntensityRange(a_min=-200, a_max=600, b_min=0, b_max=1, clip=True)
    resize = Resize((72, 128, 128), mode="trilinear")
    m_img = MetaTensor(torch.from_numpy(mask)[None], affine=torch.from_numpy(ct.affine_ras))

    def monai_all():
        o = orient(img)
        om = orient(m_img)[0].numpy()
        for lab, s in label_slices(om).items():
            crop = SpatialCrop(roi_start=[x.start for x in s], roi_end=[x.stop for x in s])(o)
            resize(scale(crop))

    t = timeset({"ours": ours_all, "peer": monai_all}, reps)
    ours_t, peer_t = t["ours"], t["peer"]
    # Same outputs? Compare one vertebra (order: resample, then window, as ours does).
    lab = labels[8]
    s = make_sample(ct.array, ct.affine_ras, mask, lab, margin_mm=0.0, slices=slices[lab])
    o = orient(img)
    os_ = label_slices(orient(m_img)[0].numpy())[lab]
    crop = SpatialCrop(roi_start=[x.start for x in os_], roi_end=[x.stop for x in os_])(o)
    m_same_order = scale(resize(crop))[0].numpy()
    m_chain_order = resize(scale(crop))[0].numpy()
    # Where Resize upsamples, torch replicates the crop's edge voxels beyond their centres while we
    # interpolate towards the real neighbouring data: compare where both interpolate inside the crop.
    keep = []
    for k, n_out in enumerate((72, 128, 128)):
        n_in = crop.shape[1 + k]
        x = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
        keep.append((x >= 0) & (x <= n_in - 1))
    inner = np.ix_(*keep)
    n = len(labels)
    return [
        row(
            f"preprocess {n} vertebrae of a 512x512x300 scan (per scan)",
            ours_t,
            peer_t,
            "MONAI Orientation+SpatialCrop+ScaleIntensityRange(clip)+Resize",
            vertebrae=n,
            ours_ms_per_vertebra=1e3 * ours_t["median_s"] / n,
            peer_ms_per_vertebra=1e3 * peer_t["median_s"] / n,
            max_abs_diff_same_order_interior=float(np.abs(s.image - m_same_order)[inner].max()),
            max_abs_diff_monai_window_first_interior=float(np.abs(s.image - m_chain_order)[inner].max()),
            max_abs_diff_at_upsampled_edges=float(np.abs(s.image - m_same_order).max()),
        )
    ]


LEVELS_T11_L5 = ("T11", "T12", "L1", "L2", "L3", "L4", "L5")
LEVELS_T1_L5 = tuple(f"T{i}" for i in range(1, 13)) + tuple(f"L{i}" for i in range(1, 6))


def realistic_cohort(root: Path, n: int = 3, *, levels=LEVELS_T11_L5, spacing=(0.7, 0.7, 1.0),
                     tilt_deg: tuple[float, float] = (0.0, 0.0), lordosis_deg: float | None = None) -> Path:
    """``n`` CT-sized scans (512x512x300, LPS) with phantom vertebrae ``levels`` and their A-G files.

    A synth phantom is embedded in a full-size field of view (body outline, soft tissue, air,
    noise) so reading and decompressing cost what a clinical scan costs. Written once, then reused.
    ``tilt_deg`` rotates each whole scan (grid, landmarks, centroids) about the world's R and S axes
    through the grid centre: an oblique grid, as real oblique sagittal scans have. Without a tilt the
    grid is axis-aligned (0.7x0.7x1.0 mm by default). ``lordosis_deg``: the phantom's total curve (None:
    its default, which for a window reaching into the lumbar spine curls a long window far past anatomy).
    """
    from alcpp_data.geometry import index_to_world
    from alcpp_data.phantom.cohort import SubjectSpec, write_subject
    from alcpp_data.phantom.render import Phantom, make_phantom

    if (root / "done").exists():
        return root
    if root.exists():
        shutil.rmtree(root)
    shape = (512, 512, 300)
    seed = 99
    for i in range(n):
        while True:  # the next seed whose phantom fits the field of view
            seed += 1
            ph = make_phantom(seed, axcodes="LPS", spacing=spacing, oblique_deg=0.0, levels=levels,
                              lordosis_deg=lordosis_deg)
            if all(s <= B for s, B in zip(ph.ct.shape, shape)):
                break
        rng = np.random.default_rng(i)
        big = np.full(shape, -1024, dtype=np.int16)
        yy, xx = np.mgrid[: shape[0], : shape[1]]
        body = ((yy - 256) / 240.0) ** 2 + ((xx - 256) / 170.0) ** 2 <= 1
        tissue = rng.normal(40, 20, size=(shape[0], shape[1], 1)).astype(np.float32)
        big[body] = np.rint(tissue[body]).astype(np.int16)
        off = [(B - s) // 2 for B, s in zip(shape, ph.ct.shape)]
        sl = tuple(slice(o, o + s) for o, s in zip(off, ph.ct.shape))
        big[sl] = ph.ct
        mask = np.zeros(shape, dtype=np.uint8)
        mask[sl] = ph.mask
        aff = ph.affine_ras.copy()
        aff[:3, 3] = index_to_world(-np.asarray(off, dtype=float), ph.affine_ras)
        rot, centre = _tilt(tilt_deg), index_to_world((np.asarray(shape) - 1) / 2.0, aff)
        aff[:3, :3] = rot @ aff[:3, :3]
        aff[:3, 3] = rot @ (aff[:3, 3] - centre) + centre
        turn = lambda pts: (np.asarray(pts) - centre) @ rot.T + centre  # noqa: E731
        big_ph = Phantom(ct=big, mask=mask, affine_ras=aff,
                         landmarks_ras_mm={k: turn(v) for k, v in ph.landmarks_ras_mm.items()},
                         centroids_ras_mm={k: turn(v) for k, v in ph.centroids_ras_mm.items()},
                         partial=ph.partial, levels=ph.levels)
        spec = SubjectSpec(subject=f"bench{i:02d}", seed=seed, options={"spacing": tuple(spacing), "axcodes": "LPS"})
        write_subject(root, spec, big_ph)
    (root / "done").write_text("ok")
    return root


def _tilt(deg: tuple[float, float]) -> np.ndarray:
    """Rotation by ``deg[0]`` about the world's R axis, then ``deg[1]`` about its S axis."""
    a, b = np.deg2rad(deg)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    return rz @ rx


def _read_pair(paths) -> None:
    from alcpp_data.io.nifti import read_image

    read_image(paths[0])
    read_image(paths[1])


def _build_breakdown(src: Path, scans) -> dict:
    """Where one scan's work goes (ms per scan), by wrapping the steps process_scan calls.

    The steps run one after another here (the scan read whole by ``read_scan``, one sample thread), so
    this shows what each step costs, not how the build overlaps them: there the CT inflates on a
    background thread while the mask is read and the samples are built as its slabs arrive.
    "read_ct_mask_label_boxes" is ``read_scan``: the CT inflating on the calling thread while the mask is
    read and its label boxes found on a second one.
    """
    import functools

    import alcpp_data.build.scan_job as B

    steps = {"read_ct_mask_label_boxes": "read_scan", "label_checks": "_check_landmarks", "box_and_grid": "plan_sample",
             "crop_resample_window_quantize": "render_quantized", "finish_shard_fsync_sha256": "_write_shards"}
    acc = {k: 0.0 for k in steps}
    saved = {name: getattr(B, name) for name in steps.values()}

    def wrap(key, fn):
        @functools.wraps(fn)
        def inner(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc[key] += time.perf_counter() - t
        return inner

    for key, name in steps.items():
        setattr(B, name, wrap(key, saved[name]))
    try:
        t0 = time.perf_counter()
        for r in scans:
            B.process_scan(r, B.BuildConfig(), src.resolve(), WORK / "ds_breakdown")
        total = time.perf_counter() - t0
    finally:
        for name, fn in saved.items():
            setattr(B, name, fn)
    out = {k: 1e3 * v / len(scans) for k, v in acc.items()}
    out["other"] = 1e3 * total / len(scans) - sum(out.values())
    out["total"] = 1e3 * total / len(scans)
    return out


def case_build(quick: bool) -> list[dict]:
    """Whole build per scan vs the decode floor (read CT + mask only), at --jobs 1 and 2."""
    from alcpp_data.build.config import BuildConfig
    from alcpp_data.build.run import build_dataset
    from alcpp_data.io.nifti import BufferPool, read_image
    from alcpp_data.io.verse import find_scans

    n_scans = 2 if quick else 8  # enough for two workers to reach their steady state (buffers reused)
    src = realistic_cohort(WORK / f"cohort{n_scans}", n=n_scans)
    scans = find_scans(src).scans

    def floor():
        for r in scans:
            read_image(r.ct)
            read_image(r.mask)

    def floor_reused_buffers():
        # The same reads into buffers reused from scan to scan (as the build does): no fresh memory to fault in.
        pool = BufferPool()
        for r in scans:
            taken: list = []
            read_image(r.ct, buffers=pool, taken=taken)
            read_image(r.mask, buffers=pool, taken=taken)
            for b in taken:
                pool.give(b)

    reps = 1 if quick else 5

    def floor_parallel():
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(2, mp_context=mp.get_context("fork")) as pool:
            list(pool.map(_read_pair, [(str(r.ct), str(r.mask)) for r in scans]))

    def build(jobs):
        target = WORK / f"ds_jobs{jobs}"

        def clear():
            shutil.rmtree(target, ignore_errors=True)

        def run():
            build_dataset(src, target, BuildConfig(), jobs=jobs, progress=False, log=lambda m: None)
        return clear, run

    # Two sets of rounds. (1) the floor, the same reads into reused buffers, the --jobs 1 build. (2) for the
    # scaling, the floor and --jobs 1 against their two-process counterparts. They are kept apart because
    # a two-process build leaves ~130 MB of freshly written shards whose writeback and page reclaim land in
    # whatever runs next: interference between contenders, not drift that interleaving could even out.
    t = timeset({"floor": floor, "floor_reused": floor_reused_buffers, 1: build(1)}, reps, warmup=0)
    scaling = timeset({"floor": floor, "floor2": floor_parallel, 1: build(1), 2: build(2)}, reps, warmup=0)
    breakdown = _build_breakdown(src, scans)
    floor_t = t["floor"]
    out = []
    times = {1: t[1], 2: scaling[2]}
    n = len(scans)

    per_scan = {k: scaled(v, n) for k, v in times.items()}
    floor_scan = scaled(floor_t, n)
    samples = sum(1 for _ in (WORK / "ds_jobs1" / "shards").iterdir())
    out.append(row("build per scan, --jobs 1 (vs decode floor)", per_scan[1], floor_scan, "decode floor: read CT + mask",
                   scans=n, ratio_build_over_floor=paired_ratio(times[1], floor_t),
                   ratio_build_over_floor_reused_buffers=paired_ratio(times[1], t["floor_reused"]),
                   floor_reused_buffers_ms_per_scan=1e3 * t["floor_reused"]["median_s"] / n,
                   cpu_ratio_build_over_floor=paired_ratio(times[1], floor_t, "cpu_samples_s"),
                   **{f"ms_per_scan_{k}": v for k, v in breakdown.items()},
                   ct_bytes=int(np.mean([r.ct.stat().st_size for r in scans]))))
    jobs1_in_scaling = scaled(scaling[1], n)
    out.append(row("build per scan, --jobs 2 (wall clock / scans)", per_scan[2], jobs1_in_scaling, "the same build at --jobs 1",
                   scans=n, speedup_jobs2_over_jobs1=paired_ratio(scaling[1], scaling[2]),
                   decode_floor_speedup_2_processes=paired_ratio(scaling["floor"], scaling["floor2"]),
                   ratio_jobs2_over_floor_2_processes=paired_ratio(scaling[2], scaling["floor2"]),
                   cpu_s_per_scan_jobs1=jobs1_in_scaling["cpu_median_s"], cpu_s_per_scan_jobs2=per_scan[2]["cpu_median_s"],
                   cores_busy_jobs1=jobs1_in_scaling["cpu_median_s"] / jobs1_in_scaling["median_s"],
                   cores_busy_jobs2=per_scan[2]["cpu_median_s"] / per_scan[2]["median_s"],
                   shards_written=samples))
    return out


def _sitk_render_quantized(ct, affine_ras, plan, *, window_hu, window_order, out):
    """The build's per-vertebra step as it was before the compiled loop: SimpleITK resampling for oblique grids,
    then the window and quantisation as separate passes (axis-aligned grids unchanged)."""
    import alcpp_data.samples.vertebra as V
    from alcpp_data.geometry import index_map, signed_permutation
    from alcpp_data.samples.trilinear import window_quantize

    if signed_permutation(index_map(affine_ras, plan.affine_ras)[:3, :3]) is not None:
        return V.render_quantized(ct, affine_ras, plan, window_hu=window_hu, window_order=window_order, out=out)
    hu = V.resample(ct, affine_ras, plan.affine_ras, plan.shape, method="sitk")
    return window_quantize(hu, window_hu, out=out)


def case_oblique(quick: bool) -> list[dict]:
    """Oblique grids: the same 17-vertebra scans axis-aligned and tilted (7 deg about R, 5 about S).

    Per cohort, the --jobs 1 build against its decode floor (interleaved rounds); on the tilted cohort the
    build with the oblique step as it was (SimpleITK, then window and quantise) as the peer; and per vertebra
    the compiled trilinear loop against SimpleITK and scipy ``affine_transform`` on the same source blocks,
    with the largest differences between them.
    """
    import alcpp_data.build.scan_job as B
    from alcpp_data.build.config import BuildConfig
    from alcpp_data.build.run import build_dataset
    from alcpp_data.io.nifti import read_image
    from alcpp_data.io.verse import find_scans

    n = 2 if quick else 4
    opts = dict(levels=LEVELS_T1_L5, spacing=(0.7, 0.7, 1.6))
    cohorts = {"aligned": realistic_cohort(WORK / f"cohort17_aligned{n}", n=n, **opts),
               "oblique": realistic_cohort(WORK / f"cohort17_tilt7_5_{n}", n=n, tilt_deg=(7.0, 5.0), **opts)}
    scans = {k: find_scans(v).scans for k, v in cohorts.items()}
    reports: dict = {}

    def floor(kind):
        def run():
            for r in scans[kind]:
                read_image(r.ct)
                read_image(r.mask)
        return run

    def build(kind, step=None):
        target = WORK / f"ds_{kind}_{'sitk' if step else 'now'}"

        def run():
            saved = B.render_quantized
            B.render_quantized = step or saved
            try:
                reports[kind, step] = build_dataset(cohorts[kind], target, BuildConfig(), jobs=1, progress=False,
                                                    log=lambda m: None)
            finally:
                B.render_quantized = saved
        return (lambda: shutil.rmtree(target, ignore_errors=True)), run

    reps = 1 if quick else 3
    fns = {"floor_aligned": floor("aligned"), "build_aligned": build("aligned"), "floor_oblique": floor("oblique"),
           "build_oblique": build("oblique"), "build_oblique_sitk": build("oblique", _sitk_render_quantized)}
    t = timeset(fns, reps, warmup=0)
    out = []
    for kind in ("aligned", "oblique"):
        rep = reports[kind, None]
        out.append(row(f"build per scan, --jobs 1, 17 vertebrae, {kind} grids", scaled(t[f"build_{kind}"], n),
                       scaled(t[f"floor_{kind}"], n), "decode floor: read CT + mask",
                       scans=n, samples=rep.samples, skipped=len(rep.skipped), problems=len(rep.problems),
                       ratio_build_over_floor=paired_ratio(t[f"build_{kind}"], t[f"floor_{kind}"])))
    out.append(row("build per scan, oblique grids: compiled loop vs SimpleITK", scaled(t["build_oblique"], n),
                   scaled(t["build_oblique_sitk"], n), "the same build, SimpleITK + window + quantize per vertebra",
                   ratio_sitk_build_over_floor=paired_ratio(t["build_oblique_sitk"], t["floor_oblique"])))
    out.extend(_oblique_per_vertebra(scans["oblique"][0], scans["aligned"][0], 3 if quick else 7))
    return out


def _oblique_per_vertebra(scan_oblique, scan_aligned, reps: int) -> list[dict]:
    """Per vertebra on one tilted scan, same source blocks: the compiled loop (now) vs SimpleITK (the path
    before) and scipy affine_transform (the one before that); fused with window + quantize vs SimpleITK then
    window + quantize."""
    from scipy import ndimage

    import alcpp_data.samples.vertebra as V
    from alcpp_data.build.config import BuildConfig
    from alcpp_data.geometry import index_map, label_slices
    from alcpp_data.io.nifti import read_image
    from alcpp_data.samples.trilinear import window_quantize

    def plans(scan):
        ct, mask = read_image(scan.ct), read_image(scan.mask).array
        sl = label_slices(mask)
        return ct, [V.plan_sample(mask, ct.affine_ras, lab, margin_mm=BuildConfig().margin_mm, slices=sl[lab]) for lab in sorted(sl)]

    ct, pl = plans(scan_oblique)
    src, aff = ct.array.T, ct.affine_ras[:, [2, 1, 0, 3]]  # the C-ordered view resample() works on

    def scipy_path():
        res = []
        for p in pl:
            lo, hi = V.source_bounds(aff, p.affine_ras, p.shape)
            m = index_map(aff, p.affine_ras)
            block = V._source_block(src, lo, hi, V.AIR_HU)
            res.append(ndimage.affine_transform(block, m[:3, :3], offset=m[:3, 3] - lo, output_shape=p.shape, order=1,
                                                mode="nearest", prefilter=False, output=np.float32))
        return res

    def resample(method):
        return lambda: [V.resample(ct.array, ct.affine_ras, p.affine_ras, p.shape, method=method) for p in pl]

    def fused():
        return [V.render_quantized(ct.array, ct.affine_ras, p)[0] for p in pl]

    def sitk_then_window_quantize():
        return [window_quantize(V.resample(ct.array, ct.affine_ras, p.affine_ras, p.shape, method="sitk"),
                                V.WINDOW_HU)[0] for p in pl]

    ct_a, pl_a = plans(scan_aligned)

    def aligned(method):
        def run():
            for p in pl_a:
                V.resample(ct_a.array, ct_a.affine_ras, p.affine_ras, p.shape, method=method)
        return run

    fused()  # compiled (or loaded from numba's cache) before timing
    t = timeset({"now": resample("general"), "sitk": resample("sitk"), "scipy": scipy_path, "fused": fused,
                 "sitk_wq": sitk_then_window_quantize, "aligned": aligned("auto"),
                 "aligned_numpy": aligned("separable")}, reps)
    now, sitk = resample("general")(), resample("sitk")()
    diff_sitk = max(float(np.abs(a - b).max()) for a, b in zip(now, sitk))
    diff_scipy = max(float(np.abs(a - b).max()) for a, b in zip(now, scipy_path()))
    counts = max(int(np.abs(a.astype(np.int32) - b).max()) for a, b in zip(fused(), sitk_then_window_quantize()))
    k = len(pl)
    return [row(f"oblique resampling per vertebra (72x128x128, {k} vertebrae)", scaled(t["now"], k),
                scaled(t["sitk"], k), "SimpleITK ResampleImageFilter (before)", max_abs_diff_hu_vs_sitk=diff_sitk,
                max_abs_diff_hu_vs_scipy=diff_scipy, ms_per_vertebra_scipy_affine_transform=1e3 * t["scipy"]["median_s"] / k,
                ms_per_vertebra_axis_aligned_plane_loop=1e3 * t["aligned"]["median_s"] / len(pl_a),
                ms_per_vertebra_axis_aligned_numpy_separable=1e3 * t["aligned_numpy"]["median_s"] / len(pl_a),
                ratio_oblique_over_axis_aligned=(t["now"]["median_s"] / k) / (t["aligned"]["median_s"] / len(pl_a))),
            row(f"oblique vertebra resampled + windowed + quantised ({k} vertebrae)", scaled(t["fused"], k),
                scaled(t["sitk_wq"], k), "SimpleITK, then window + quantize", max_diff_quantised_counts=counts)]


def _current_dataset(root) -> bool:
    """A dataset built earlier in WORK is there and of the format this code reads (else it is rebuilt)."""
    from alcpp_data.shards.format import FORMAT_VERSION

    path = root / "manifest.json"
    return path.exists() and json.loads(path.read_text()).get("format_version") == FORMAT_VERSION


def case_loader(quick: bool) -> list[dict]:
    """ShardDataset samples/s with heatmaps (random order), 0 and 2 workers, vs reading the bytes with numpy."""
    import torch
    from torch.utils.data import DataLoader

    from alcpp_data import ShardDataset
    from alcpp_data.build.config import BuildConfig
    from alcpp_data.build.run import build_dataset

    src = WORK / "phantom8"
    ds_dir = WORK / "ds_loader"
    if not _current_dataset(ds_dir):
        from alcpp_data.phantom.cohort import write_cohort

        write_cohort(src, 8, 0, progress=False, clean=True)
        build_dataset(src, ds_dir, BuildConfig(), jobs=2, progress=False, log=lambda m: None, overwrite=True)
    ds = ShardDataset(ds_dir)
    n = len(ds)
    rng = np.random.default_rng(0)
    order = rng.permutation(n).tolist() * (2 if quick else 6)

    def ours():
        for i in order:
            ds[i]

    def floor():
        # The same bytes, numpy only: memory-map the shard, copy the row, convert to float32.
        for i in order:
            sh = np.load(ds_dir / ds._shard[i], mmap_mode="r")
            np.asarray(sh[ds._row[i]], dtype=np.float32)

    t = timeset({"ours": ours, "floor": floor}, 3)
    t_ours, t_floor = t["ours"], t["floor"]
    n_items = len(order)
    rows_ = [row("loader: ds[i] with heatmaps, random order (per sample)",
                 scaled(t_ours, n_items),
                 scaled(t_floor, n_items),
                 "numpy floor: mmap + copy of the image bytes only",
                 samples_per_s_per_core=n_items / t_ours["median_s"],
                 bytes_per_sample_on_disk=int(sum((ds_dir / f).stat().st_size for f in set(ds._shard)) / n))]
    # Floor for collated dense heatmaps: stacking two fresh (7, 72, 128, 128) float32 arrays into a new
    # batch tensor, i.e. only the memory traffic any loader of dense float32 targets must pay.
    def collate_floor():
        for _ in range(n // 2):
            torch.stack([torch.zeros(7, 72, 128, 128), torch.zeros(7, 72, 128, 128)])

    t_cf = timeit(collate_floor, 3)
    per = lambda t: scaled(t, n)  # noqa: E731
    for heat in (True, False):
        ds_h = ShardDataset(ds_dir, heatmaps=heat)
        for workers in (0, 2):
            dl = DataLoader(ds_h, batch_size=2, sampler=torch.utils.data.RandomSampler(ds_h), num_workers=workers,
                            persistent_workers=workers > 0)
            for _ in dl:
                break

            def epoch():
                for _ in dl:
                    pass

            t = timeit(epoch, 2 if quick else 3, warmup=1)
            what = "with heatmaps" if heat else "image + coordinates (targets rendered on the device)"
            rows_.append(row(f"loader: DataLoader batch 2, {workers} workers, {what} (per sample)", per(t),
                             per(t_cf) if heat else None, "floor: collating fresh dense float32 heatmaps" if heat else "-",
                             samples_per_s=n / t["median_s"]))
            del dl
    return rows_


def case_shard_formats(quick: bool) -> list[dict]:
    """The shard-format decision: read time per random sample and bytes per sample, same images."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from alcpp_data import ShardDataset
    from alcpp_data.shards.format import dequantize

    ds_dir = WORK / "ds_loader"
    if not _current_dataset(ds_dir):
        case_loader(True)
    ds = ShardDataset(ds_dir, heatmaps=False)
    imgs = np.stack([ds[i]["image"][0] for i in range(len(ds))])
    n = len(imgs)
    fmt_dir = WORK / "formats"
    shutil.rmtree(fmt_dir, ignore_errors=True)
    fmt_dir.mkdir(parents=True)
    q = np.rint(imgs * 65535).astype(np.uint16)
    np.save(fmt_dir / "u16.npy", q)
    np.save(fmt_dir / "f16.npy", imgs.astype(np.float16))
    np.savez_compressed(fmt_dir / "u16.npz", **{f"s{i}": q[i] for i in range(n)})
    table = pa.table({"image": pa.array([q[i].tobytes() for i in range(n)], type=pa.binary())})
    pq.write_table(table, fmt_dir / "u16_zstd.parquet", compression="zstd", row_group_size=1)
    order = np.random.default_rng(0).permutation(n).tolist() * (1 if quick else 3)
    reps = 3

    def read_npy():
        m = np.load(fmt_dir / "u16.npy", mmap_mode="r")
        for i in order:
            dequantize(m[i])

    def read_f16():
        m = np.load(fmt_dir / "f16.npy", mmap_mode="r")
        for i in order:
            np.asarray(m[i], dtype=np.float32)

    def read_npz():
        z = np.load(fmt_dir / "u16.npz")
        for i in order:
            dequantize(z[f"s{i}"])

    def read_parquet():
        f = pq.ParquetFile(fmt_dir / "u16_zstd.parquet")
        for i in order:
            b = f.read_row_group(i, columns=["image"]).column(0)[0].as_py()
            dequantize(np.frombuffer(b, dtype=np.uint16).reshape(72, 128, 128))

    rows_ = []
    base = None
    formats = [
        ("npy uint16, memory-mapped (chosen)", read_npy, "u16.npy", "exact to 7.7e-6"),
        ("npy float16, memory-mapped", read_f16, "f16.npy", "error up to 2.4e-4 near 1.0"),
        ("npz uint16, deflate", read_npz, "u16.npz", "inflates a whole member per read"),
        ("parquet uint16, zstd, one row group per sample", read_parquet, "u16_zstd.parquet", "decompresses per read"),
    ]
    times = timeset({name: fn for name, fn, _, _ in formats}, reps)
    for name, fn, path, note in formats:
        t = times[name]
        per = scaled(t, len(order))
        size = (fmt_dir / path).stat().st_size / n
        if base is None:
            base = per
            rows_.append(row(f"shard read: {name}", per, None, "-", bytes_per_sample=int(size), note=note))
        else:
            rows_.append(row(f"shard read: {name}", base, per, name, bytes_per_sample=int(size), note=note))
    return rows_


def case_loader_rate(quick: bool) -> list[dict]:
    """Samples/s per core, plain and augmented, against one GPU's consumption (bench/loader.py)."""
    sys.path.insert(0, str(HERE))
    from loader import case_loader_rate as loader_rate

    return loader_rate(quick)


def case_propose(quick: bool) -> list[dict]:
    """A-G proposals for 17 vertebrae against the decode floor (bench/proposals.py)."""
    from proposals import case_propose as run_case

    cohort = lambda root, **kw: realistic_cohort(root, lordosis_deg=20.0, **kw)  # noqa: E731 (a physiological curve)
    return run_case(quick, work=WORK, cohort=cohort, levels=LEVELS_T1_L5, timeset=timeset, row=row, scaled=scaled,
                    paired_ratio=paired_ratio)


CASES = {"heatmaps": case_heatmaps, "loading": case_loading, "preprocess": case_preprocess, "build": case_build,
         "oblique": case_oblique, "loader": case_loader, "loader-rate": case_loader_rate, "shards": case_shard_formats,
         "propose": case_propose}


def fmt_s(t: dict | None) -> str:
    if t is None:
        return "-"
    v = t["median_s"]
    return f"{v * 1e3:9.2f} ms" if v < 1 else f"{v:9.3f} s "


def print_table(rows: list[dict]) -> None:
    print(f"{'case':58s} {'ours':>12s} {'peer':>12s} {'peer/ours':>10s}  peer")
    for r in rows:
        ratio = r.get("ratio_peer_over_ours")
        rs = f"{ratio:9.1f}x" if ratio is not None else "         -"
        print(f"{r['case'][:58]:58s} {fmt_s(r['ours']):>12s} {fmt_s(r['peer']):>12s} {rs}  {r['peer_name']}")
        for k, v in r.items():
            if k in ("case", "ours", "peer", "peer_name", "ratio_peer_over_ours"):
                continue
            print(f"{'':4s}{k}: {v:.4g}" if isinstance(v, float) else f"{'':4s}{k}: {v}")


def _key(r: dict) -> str:
    return f"{r['case']} | {r['peer_name']}"


def aggregate(runs: list[list[dict]]) -> list[dict]:
    """Per case, across separate runs: every numeric figure's median, min and max.

    Each run is a separate process on the same machine; on shared VMs the speed of
    memory-heavy work drifts by up to 3x between minutes, so the spread across runs is
    reported rather than one run's figures.
    """
    out = []
    for r0 in runs[0]:
        key = _key(r0)
        same = [r for run in runs for r in run if _key(r) == key]
        agg = {"case": r0["case"], "peer_name": r0["peer_name"], "runs": len(same)}
        for field in sorted({k for r in same for k in r}):
            vals = [r.get(field) for r in same]
            if field in ("ours", "peer"):
                med = [v["median_s"] for v in vals if v]
                if med:
                    agg[field] = {"median_s": statistics.median(med), "min_s": min(med), "max_s": max(med),
                                  "runs": len(med)}
                else:
                    agg[field] = None
            elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
                agg[field] = {"median": statistics.median(vals), "min": min(vals), "max": max(vals)}
            elif field not in agg:
                agg[field] = vals[0]
        out.append(agg)
    return out


def print_aggregate(rows: list[dict]) -> None:
    print(f"{'case':58s} {'ours':>10s} {'peer':>10s}  {'peer/ours: median [min-max] over runs':s}")
    for r in rows:
        ratio = r.get("ratio_peer_over_ours")
        rs = f"{ratio['median']:7.1f}x [{ratio['min']:.1f}-{ratio['max']:.1f}]" if isinstance(ratio, dict) else "-"
        print(f"{r['case'][:58]:58s} {fmt_s(r.get('ours')):>10s} {fmt_s(r.get('peer')):>10s}  {rs}  {r['peer_name']}")
        for k, v in r.items():
            if k in ("case", "ours", "peer", "peer_name", "ratio_peer_over_ours", "runs"):
                continue
            if isinstance(v, dict) and "median" in v:
                print(f"{'':4s}{k}: {v['median']:.4g} [{v['min']:.4g}-{v['max']:.4g}]")
            else:
                print(f"{'':4s}{k}: {v}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repeats, one run")
    ap.add_argument("--runs", type=int, default=3, help="separate runs (processes) to aggregate (default 3)")
    ap.add_argument("--only", nargs="*", choices=sorted(CASES), help="run only these cases")
    ap.add_argument("--out", default=str(HERE / "results.json"))
    args = ap.parse_args(argv)
    WORK.mkdir(parents=True, exist_ok=True)
    runs = 1 if args.quick else max(1, args.runs)
    if runs > 1:
        per_run = []
        for i in range(runs):
            tmp = WORK / f"run{i + 1}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--runs", "1", "--out", str(tmp)]
            cmd += ["--only", *args.only] if args.only else []
            print(f"=== run {i + 1}/{runs}", file=sys.stderr, flush=True)
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            per_run.append(json.loads(tmp.read_text())["rows"])
        rows = aggregate(per_run)
        print_aggregate(rows)
        result = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M"), "runs": runs, "aggregate": rows,
                  "per_run": per_run}
    else:
        import torch

        torch.set_num_threads(max(1, os.cpu_count() or 1))
        rows = []
        for name in args.only or list(CASES):
            print(f"== {name}", file=sys.stderr, flush=True)
            rows.extend(CASES[name](args.quick))
        print_table(rows)
        result = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M"), "runs": 1, "rows": rows}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
