"""The bad-input corpus: every damaged scan is reported with its file and reason; the rest still builds."""

from __future__ import annotations

import gzip
import io
import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from alcpp_data.build.config import BuildConfig, BuildError
from alcpp_data.build.run import build_dataset
from alcpp_data.build.state import STATE_DIR
from alcpp_data.io.nifti import write_image
from alcpp_data.shards.index import read_index, read_manifest
from alcpp_data.shards.verify import verify_dataset

AFF = np.array([[-1.0, 0, 0, 20.0], [0, -1.0, 0, 20.0], [0, 0, 1.5, -30.0], [0, 0, 0, 1.0]])
SHAPE = (40, 40, 40)


def good_scan(seed=0):
    """A small CT with two vertebra-like bone blocks (labels L1 = 20 above L2 = 21), off the border."""
    rng = np.random.default_rng(seed)
    ct = rng.normal(40, 20, size=SHAPE)
    mask = np.zeros(SHAPE, np.uint8)
    mask[10:30, 8:20, 20:30] = 20  # array axis 2 points superior (AFF): L1 lies above L2
    mask[10:30, 8:20, 5:15] = 21
    ct[mask > 0] += 500
    return np.rint(ct).astype(np.int16), mask


def put(root: Path, subject: str, ct=None, mask=None, *, ct_aff=AFF, mask_aff=AFF, split="01_training", raw_ct=None,
        centroids=None, landmarks=None):
    raw = root / split / "rawdata" / subject
    der = root / split / "derivatives" / subject
    raw.mkdir(parents=True, exist_ok=True)
    der.mkdir(parents=True, exist_ok=True)
    if raw_ct is not None:
        (raw / f"{subject}_ct.nii.gz").write_bytes(raw_ct)
    elif ct is not None:
        write_image(raw / f"{subject}_ct.nii.gz", ct, ct_aff)
    if mask is not None:
        write_image(der / f"{subject}_seg-vert_msk.nii.gz", mask, mask_aff)
    if centroids is not None:
        (der / f"{subject}_seg-subreg_ctd.json").write_text(json.dumps(centroids))
    if landmarks is not None:
        (der / f"{subject}_landmarks.mrk.json").write_text(landmarks)
    return raw / f"{subject}_ct.nii.gz"


def put_good_cohort(root: Path, n: int, prefix: str) -> Path:
    """``n`` good unlabelled scans (:func:`good_scan` seeds 0..n-1) as subjects ``<prefix>0``, ... in a VerSe tree."""
    for i in range(n):
        put(root, f"{prefix}{i:02d}" if n > 10 else f"{prefix}{i}", *good_scan(i))
    return root


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    ct, mask = good_scan()
    put(root, "sub-good01", ct, mask)
    put(root, "sub-good02", *good_scan(1))
    # Truncated gzip.
    p = put(root, "sub-trunc", ct, mask)
    p.write_bytes(p.read_bytes()[:2000])
    # Header promising more voxels than the file holds.
    img = nib.Nifti1Image(ct, AFF)
    buf = io.BytesIO()
    hdr = img.header.copy()
    hdr.set_data_shape((40, 40, 80))
    hdr.set_data_offset(352)  # a well-formed offset: what is wrong here is the dims alone
    buf.write(hdr.binaryblock + b"\0" * 4 + ct.tobytes(order="F"))
    put(root, "sub-dims", raw_ct=gzip.compress(buf.getvalue()), mask=mask)
    # CT / mask grids differ: shape, spacing, position.
    put(root, "sub-shape", ct, mask[:, :, :39])
    put(root, "sub-spacing", ct, mask, mask_aff=AFF @ np.diag([1.0, 1.0, 1.2, 1.0]))
    shifted = AFF.copy()
    shifted[0, 3] += 5.0
    put(root, "sub-offset", ct, mask, mask_aff=shifted)
    # Float masks: one with non-integer values (refused), one with rounding noise (accepted).
    fm = mask.astype(np.float64)
    fm[15, 10, 7] = 20.5
    put(root, "sub-floatbad", ct, fm)
    put(root, "sub-floatok", ct, mask.astype(np.float64) + 1e-6)
    # Labels outside the VerSe range next to a good one.
    odd = mask.copy()
    odd[odd == 21] = 99
    put(root, "sub-labels", ct, odd)
    # NaN inside one vertebra's box, metal-like huge values in the other.
    fct = ct.astype(np.float32)
    fct[20, 12, 25] = np.nan  # in L1
    fct[20, 12, 10] = 30000.0  # in L2
    put(root, "sub-nanhu", fct, mask)
    # Centroid JSON with a NaN entry, and one with an invalid direction.
    put(root, "sub-ctdnan", ct, mask, centroids=[{"direction": ["L", "P", "S"]}, {"label": 20, "X": np.nan, "Y": 1, "Z": 2}])
    put(root, "sub-ctddir", ct, mask, centroids=[{"direction": ["Q", "P", "S"]}, {"label": 20, "X": 1, "Y": 1, "Z": 2}])
    # A landmark file with no CT.
    (root / "01_training/derivatives/sub-orphan").mkdir(parents=True)
    (root / "01_training/derivatives/sub-orphan/sub-orphan_landmarks.mrk.json").write_text("{}")
    # The same scan in two split folders.
    put(root, "sub-good01", ct, mask, split="02_validation")
    # An empty label: the scan has no vertebra voxels at all.
    put(root, "sub-empty", ct, np.zeros(SHAPE, np.uint8))
    # A CT without a mask.
    put(root, "sub-nomask", ct, None)
    out = root / "out"
    report = build_dataset(root, out, BuildConfig(allow_unlabelled=True), progress=False, log=lambda m: None)
    return root, out, report


def reasons(out: Path) -> str:
    m = read_manifest(out)
    lines = [f"{s['file']}: {s['vertebra']}: {s['reason']}" for s in m["skipped"]]
    lines += [f"{p['file']}: {p['reason']}" for p in m["problems"]]
    lines += m["notes"]
    return "\n".join(lines)


def test_good_scans_build_and_status_says_some_skipped(corpus):
    root, out, report = corpus
    index = read_index(out)
    for sub in ("sub-good01", "sub-good02", "sub-floatok", "sub-ctdnan", "sub-ctddir"):
        assert set(index.loc[index["scan_id"] == sub, "vertebra"]) == {"L1", "L2"}, sub
    assert report.exit_status == 3
    assert verify_dataset(out) == []


@pytest.mark.parametrize(
    "subject,needle",
    [
        ("sub-trunc", "truncated|unreadable"),
        ("sub-dims", r"sub-dims_ct\.nii\.gz: .*grids differ.*the CT.s header claims more voxels"),  # seen from the headers
        ("sub-shape", "grids differ.*shapes"),
        ("sub-spacing", "grids differ.*affines"),
        ("sub-offset", "grids differ.*affines"),
        ("sub-floatbad", "non-integer values.*20.5"),
        ("sub-empty", ""),
        ("sub-nomask", "no vertebra mask"),
    ],
)
def test_each_damaged_scan_is_named_with_its_reason(corpus, subject, needle):
    import re

    root, out, _ = corpus
    text = reasons(out)
    lines = [l for l in text.splitlines() if subject in l]
    index = read_index(out)
    assert not (index["scan_id"] == subject).any()
    if subject == "sub-empty":
        return  # no vertebra at all: nothing to build, nothing to skip
    assert lines, f"no message names {subject}:\n{text}"
    assert any(re.search(needle, l) for l in lines), lines


def test_partial_damage_keeps_the_rest_of_the_scan(corpus):
    root, out, _ = corpus
    index = read_index(out)
    text = reasons(out)
    # NaN HU inside L1's box: L1 skipped with a reason; L2 (holding the 30000 HU voxel) built and windowed.
    assert set(index.loc[index["scan_id"] == "sub-nanhu", "vertebra"]) == {"L2"}
    assert "sub-nanhu" in text and "NaN" in text
    # L1's row was written and then dropped: the shard holds L2's sample alone, as rendered on its own.
    from alcpp_data.io.scan import read_scan
    from alcpp_data.samples.vertebra import plan_sample, render_quantized

    row = index[index["scan_id"] == "sub-nanhu"].iloc[0]
    shard = np.load(out / row["shard"])
    scan = read_scan(root / row["source_ct"], root / row["source_mask"], "verse")
    plan = plan_sample(scan.mask, scan.ct.affine_ras, int(row["vertebra_label"]), margin_mm=BuildConfig().margin_mm,
                       slices=scan.slices[int(row["vertebra_label"])])
    assert shard.shape[0] == 1 and row["shard_row"] == 0
    assert np.array_equal(shard[0], render_quantized(scan.ct.array, scan.ct.affine_ras, plan)[0])
    # Foreign labels are ignored with a note, the VerSe one is built.
    assert set(index.loc[index["scan_id"] == "sub-labels", "vertebra"]) == {"L1"}
    assert "labels 99 are not VerSe" in text


def test_centroid_and_discovery_problems_are_reported(corpus):
    _, out, _ = corpus
    text = reasons(out)
    assert "sub-ctdnan_seg-subreg_ctd.json: centroid of label 20 is not finite" in text
    assert "sub-ctddir_seg-subreg_ctd.json: invalid direction" in text
    assert "sub-orphan_landmarks.mrk.json: landmark file has no CT" in text
    assert "scan id sub-good01 also found at" in text


def test_no_partial_files_left(corpus):
    _, out, _ = corpus
    leftovers = [p for p in out.rglob("*") if ".tmp-" in p.name]
    assert leftovers == []


def test_full_disk_loses_only_that_scan(tmp_path, monkeypatch):
    """The disk fills while sub-b's rows are written to its shard: only sub-b is lost, nothing half-written
    stays, and a rerun (disk freed) completes it and removes a temporary file a killed build left."""
    import os

    from alcpp_data.io.atomic import temp_path

    root = tmp_path / "src"
    put(root, "sub-a", *good_scan(0))
    put(root, "sub-b", *good_scan(1))
    real = os.pwrite

    def full_for_b(fd, data, offset):
        if offset > 0 and "sub-b" in os.readlink(f"/proc/self/fd/{fd}"):  # the header goes in, the rows do not
            raise OSError(28, "No space left on device")
        return real(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", full_for_b)
    out = tmp_path / "out"
    report = build_dataset(root, out, BuildConfig(allow_unlabelled=True), progress=False, log=lambda m: None)
    index = read_index(out)
    assert set(index["scan_id"]) == {"sub-a"}
    assert any("No space left on device" in s["reason"] and s["scan_id"] == "sub-b" for s in report.skipped)
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]
    monkeypatch.setattr(os, "pwrite", real)
    stale = temp_path(out / "shards" / "sub-b.npy")
    stale.with_name(stale.name.replace(str(os.getpid()), "99999999")).write_bytes(b"partial")  # a killed build's
    # The rerun (disk freed) cleans the leftover and completes sub-b.
    report = build_dataset(root, out, BuildConfig(allow_unlabelled=True), progress=False, log=lambda m: None)
    assert set(read_index(out)["scan_id"]) == {"sub-a", "sub-b"} and report.reused == 1
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]
    assert verify_dataset(out) == []


def test_unwritable_output_is_a_clear_usage_error(tmp_path, monkeypatch):
    root = tmp_path / "src"
    put(root, "sub-a", *good_scan(0))
    target = tmp_path / "file-not-folder"
    target.write_text("x")
    with pytest.raises(BuildError, match="file-not-folder.*cannot write"):
        build_dataset(root, target / "out", BuildConfig(allow_unlabelled=True), progress=False)


def test_other_config_in_out_is_refused(tmp_path):
    root = tmp_path / "src"
    put(root, "sub-a", *good_scan(0))
    out = tmp_path / "out"
    build_dataset(root, out, BuildConfig(allow_unlabelled=True), progress=False, log=lambda m: None)
    with pytest.raises(BuildError, match="another configuration"):
        build_dataset(root, out, BuildConfig(allow_unlabelled=True, sigma=3.0), progress=False)
    build_dataset(root, out, BuildConfig(allow_unlabelled=True, sigma=3.0), progress=False, overwrite=True, log=lambda m: None)
    assert read_manifest(out)["config"]["sigma"] == 3.0


@pytest.mark.parametrize("stream_ct", [False, True])
def test_read_scan_names_the_ct_when_ct_and_mask_are_both_bad(tmp_path, stream_ct):
    """CT and mask are read on two threads: the mask's error must not hide the CT's, nor the CT's be lost."""
    from alcpp_data.io.scan import ScanError, read_scan

    ct, mask = good_scan()
    bad_mask = mask.astype(np.float32)
    bad_mask[0, 0, 0] = 0.5
    ct_path = put(tmp_path, "sub-both", ct, bad_mask)
    ct_path.write_bytes(ct_path.read_bytes()[:3000])
    mask_path = tmp_path / "01_training" / "derivatives" / "sub-both" / "sub-both_seg-vert_msk.nii.gz"
    with pytest.raises(ScanError) as info:
        read_scan(ct_path, mask_path, "verse", stream_ct=stream_ct)
    assert info.value.file == ct_path and "truncated" in info.value.reason
    write_image(ct_path, ct, AFF)  # a good CT: now the mask is the one named
    with pytest.raises(ScanError) as info:
        read_scan(ct_path, mask_path, "verse", stream_ct=stream_ct)
    assert info.value.file == mask_path and "non-integer" in info.value.reason


@pytest.mark.parametrize("stream_ct", [False, True])
def test_read_scan_boxes_are_those_of_the_mask_on_the_ct_grid(tmp_path, stream_ct):
    """A mask stored in another axis order is put onto the CT's grid, and its label boxes follow it."""
    from alcpp_data.geometry import label_slices
    from alcpp_data.io.scan import read_scan

    ct, mask = good_scan()
    ct_path = put(tmp_path, "sub-perm", ct)
    # The same voxels with array axes 0 and 2 swapped and axis 1 reversed: a different affine, same world.
    perm = np.ascontiguousarray(mask.transpose(2, 1, 0)[:, ::-1, :])
    aff = AFF[:, [2, 1, 0, 3]].copy()
    aff[:3, 3] += AFF[:3, 1] * (SHAPE[1] - 1)
    aff[:3, 1] = -AFF[:3, 1]
    mask_path = tmp_path / "m.nii.gz"
    write_image(mask_path, perm, aff)
    scan = read_scan(ct_path, mask_path, "verse", stream_ct=stream_ct)
    scan.ct_ready()
    assert np.array_equal(scan.mask, mask) and np.array_equal(scan.ct.array, ct)
    assert scan.slices == label_slices(mask) and set(scan.slices) == {20, 21}
    scan.close()


def _threads(monkeypatch, n):
    import alcpp_data.build.run as b

    monkeypatch.setattr(b, "_sample_threads", lambda workers: n)


def test_streamed_and_whole_reads_build_the_same_dataset(corpus, tmp_path, monkeypatch):
    """With cores to spare the build samples the CT while it inflates; the dataset is the same, bad scans included."""
    import alcpp_data.build.scan_job as b

    root, _, _ = corpus
    outs = {}
    for n in (1, 2):  # one thread: the scan read whole; two: the CT streamed
        _threads(monkeypatch, n)
        streamed = []
        real = b._read_for
        monkeypatch.setattr(b, "_read_for", lambda *a, **k: (streamed.append(k.get("stream_ct")), real(*a, **k))[1])
        outs[n] = tmp_path / f"t{n}"
        build_dataset(root, outs[n], BuildConfig(allow_unlabelled=True), progress=False, log=lambda m: None)
        assert set(streamed) == {n > 1}
        monkeypatch.setattr(b, "_read_for", real)
    a, z = read_manifest(outs[1]), read_manifest(outs[2])
    assert sorted(map(str, a["skipped"])) == sorted(map(str, z["skipped"])) and a["notes"] == z["notes"]
    ia, iz = read_index(outs[1]), read_index(outs[2])
    assert list(ia["sample_id"]) == list(iz["sample_id"])
    for rel in sorted({r for r in ia["shard"]}):
        assert np.array_equal(np.load(outs[1] / rel), np.load(outs[2] / rel)), rel


def test_ct_cut_after_the_last_vertebra_is_still_refused_when_streamed(tmp_path, monkeypatch):
    """Every sample can be built before the cut shows: the scan is refused all the same, naming the CT."""
    _threads(monkeypatch, 2)
    shape = (40, 40, 120)
    rng = np.random.default_rng(5)
    ct = np.rint(rng.normal(40, 400, size=shape)).astype(np.int16)  # noise: the stream's bytes track the slabs
    mask = np.zeros(shape, np.uint8)
    mask[10:30, 8:20, 4:12] = 20  # all within the first slabs
    root = tmp_path / "src"
    p = put(root, "sub-late", ct, mask)
    put(root, "sub-ok", *good_scan(1))
    p.write_bytes(p.read_bytes()[: int(p.stat().st_size * 0.9)])
    report = build_dataset(root, tmp_path / "out", BuildConfig(allow_unlabelled=True), progress=False, log=lambda m: None)
    assert set(read_index(tmp_path / "out")["scan_id"]) == {"sub-ok"}
    late = [s for s in report.skipped if s["scan_id"] == "sub-late"]
    assert len(late) == 1 and late[0]["file"].endswith("sub-late_ct.nii.gz") and "truncated" in late[0]["reason"]


@pytest.mark.parametrize("culprit", ["mask", "centroids", "landmarks"])
def test_unexpected_error_loses_only_that_scan_and_names_the_file_that_failed(tmp_path, monkeypatch, culprit):
    """A bug met while reading one input reaches the report as an 'unexpected error' for that scan only,
    naming that input (the mask on its reading thread, the centroids, the landmarks), not the CT."""
    import alcpp_data.build.scan_job as job
    import alcpp_data.io.scan as scan

    root = tmp_path / "src"
    put(root, "sub-a", *good_scan(0))
    ct_b = put(root, "sub-b", *good_scan(1), centroids=[{"direction": ["L", "P", "S"]}, {"label": 20, "X": 1, "Y": 2, "Z": 3}],
               landmarks="{}")
    put(root, "sub-c", *good_scan(2))
    der = ct_b.parent.parent.parent / "derivatives" / "sub-b"
    owner, name, file = {"mask": (scan, "read_mask", der / "sub-b_seg-vert_msk.nii.gz"),
                         "centroids": (job, "read_centroids", der / "sub-b_seg-subreg_ctd.json"),
                         "landmarks": (job, "read_points", der / "sub-b_landmarks.mrk.json")}[culprit]
    real = getattr(owner, name)

    def buggy(path, *a, **kw):
        if "sub-b" in str(path):
            raise RuntimeError("planted bug")
        return real(path, *a, **kw)

    monkeypatch.setattr(owner, name, buggy)
    report = build_dataset(root, tmp_path / "out", BuildConfig(allow_unlabelled=True), progress=False, log=lambda m: None)
    assert set(read_index(tmp_path / "out")["scan_id"]) == {"sub-a", "sub-c"}
    (bad,) = [s for s in report.skipped if s["scan_id"] == "sub-b"]
    assert "unexpected error (RuntimeError: planted bug)" in bad["reason"] and bad["file"] == str(file)


@pytest.mark.parametrize("stream_ct", [False, True])
def test_a_damaged_deflate_stream_is_a_bad_file_named_like_any_other(tmp_path, stream_ct):
    """ISA-L's own error for corrupt data is a read error: the CT is still named before the mask."""
    from alcpp_data.io.scan import ScanError, read_scan
    from tests.test_nifti import _bad_deflate_block

    ct, _ = good_scan()
    big_mask = np.zeros(SHAPE, np.uint16)  # the CT's grid; 16 bits so the damage lies past the header's read-ahead
    big_mask[10:30, 10:30, 10:30] = 20
    ct_path = put(tmp_path, "sub-bad", ct)
    mask_path = _bad_deflate_block(tmp_path / "m.nii.gz", big_mask)
    write_image(ct_path, ct, AFF)
    with pytest.raises(ScanError) as info:
        read_scan(ct_path, mask_path, "verse", stream_ct=stream_ct)
    assert info.value.file == mask_path and "voxel data unreadable" in info.value.reason
    ct_path.write_bytes(ct_path.read_bytes()[:3000])  # now both are bad: the CT is named
    with pytest.raises(ScanError) as info:
        read_scan(ct_path, mask_path, "verse", stream_ct=stream_ct)
    assert info.value.file == ct_path and "truncated" in info.value.reason


# ----------------------------------------------------------------------------- ids, tables, folders, centroids


def _listing(folder: Path, skip: Path) -> dict[str, tuple[int, int] | None]:
    """Every file (with its size and modification time) and folder under ``folder``, ``skip`` left out."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p == skip or skip in p.parents:
            continue
        st = p.lstat()
        out[str(p.relative_to(folder))] = None if p.is_dir() else (st.st_size, st.st_mtime_ns)
    return out


def test_scan_table_with_unsafe_ids_builds_the_good_rows_and_writes_only_in_out(tmp_path):
    """`../../escape`, absolute paths, `site1/0042`, 300 characters, NUL, empty: each row refused in one line."""
    from alcpp_data.cli import main

    work = tmp_path / "work"
    src = work / "src"
    src.mkdir(parents=True)
    ct, mask = good_scan()
    write_image(src / "a.nii.gz", ct, AFF)
    write_image(src / "a_seg.nii.gz", mask, AFF)
    bad = ["../../escape", str(tmp_path / "abs"), "site1/0042", "x" * 300, "nul\0id", ".", "..", "a\\b"]
    rows = ["subject,ct,mask,scan_id", "p0,a.nii.gz,a_seg.nii.gz,good0"]
    rows += [f"p{i + 1},a.nii.gz,a_seg.nii.gz,{b}" for i, b in enumerate(bad)]
    rows += ["../up,a.nii.gz,a_seg.nii.gz,good1", ",a.nii.gz,a_seg.nii.gz,good2", "p9,a.nii.gz,a_seg.nii.gz,good3"]
    (src / "scans.csv").write_text("\n".join(rows) + "\n")
    out = work / "out"
    before = _listing(tmp_path, out)
    log = []
    report = build_dataset(src / "scans.csv", out, BuildConfig(allow_unlabelled=True), progress=False, log=log.append)
    assert _listing(tmp_path, out) == before  # nothing written (or deleted) outside OUT
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["good0.npy", "good3.npy"]
    assert sorted(p.name for p in (out / STATE_DIR).glob("*.json")) == ["good0.json", "good3.json"]
    assert report.exit_status == 3 and set(read_index(out)["scan_id"]) == {"good0", "good3"}
    refused = [m for m in log if "scans.csv: line " in m]
    assert len(refused) == len(bad) + 2 and all("\n" not in m and len(m) < 400 for m in refused)
    assert verify_dataset(out) == []
    # The command line says the same and ends with status 3; a rerun is refused nothing and reuses both scans.
    assert main(["build", str(src / "scans.csv"), str(out), "--allow-unlabelled", "--quiet"]) == 3
    assert _listing(tmp_path, out) == before


def test_the_build_refuses_to_form_a_path_from_an_unsafe_id(tmp_path):
    """The guard where ids become paths: a ScanRecord made by hand with an unsafe id writes nothing anywhere."""
    from alcpp_data.build.scan_job import _read_and_build
    from alcpp_data.build.state import record_path
    from alcpp_data.io.names import UnsafeIdError
    from alcpp_data.io.nifti import BufferPool
    from alcpp_data.io.verse import ScanRecord

    with pytest.raises(UnsafeIdError, match="starts with '.'"):
        record_path(tmp_path / "out", "../escape")
    src = tmp_path / "src"
    ct_path = put(src, "sub-a", *good_scan())
    mask_path = src / "01_training/derivatives/sub-a/sub-a_seg-vert_msk.nii.gz"
    out = tmp_path / "deep" / "out"
    (out / "shards").mkdir(parents=True)
    before = _listing(tmp_path, out)
    rec = ScanRecord("../../../escape", "sub-a", ct_path, mask_path, None, None, "subject")
    record = _read_and_build((rec, BuildConfig(allow_unlabelled=True), src, out), BufferPool())
    assert record["rows"] == [] and "UnsafeIdError" in record["skipped"][0]["reason"]
    assert _listing(tmp_path, out) == before and list((out / "shards").iterdir()) == []


def test_bad_centroid_files_cost_only_their_centroids(tmp_path):
    """Infinity / 1e400 labels, 1e400 coordinates, NaN, 100000-deep nesting, VerSe 2019 files: one line each, no
    unexpected error, and every vertebra is still built."""
    entries = {
        "inf": '[{"direction": ["L","P","S"]}, {"label": Infinity, "X": 1, "Y": 2, "Z": 3}]',
        "big": '[{"direction": ["L","P","S"]}, {"label": 1e400, "X": 1, "Y": 2, "Z": 3}]',
        "far": '[{"direction": ["L","P","S"]}, {"label": 20, "X": 1e400, "Y": 2, "Z": 3}]',
        "nan": '[{"direction": ["L","P","S"]}, {"label": 20, "X": NaN, "Y": 2, "Z": 3}]',
        "deep": "[" * 100000 + "]" * 100000,
        "v19": '[{"label": 20, "X": 19.0, "Y": 14.0, "Z": 10.0}]',
    }
    root = tmp_path / "src"
    for name, text in entries.items():
        ct_path = put(root, f"sub-{name}", *good_scan())
        (ct_path.parent.parent.parent / "derivatives" / f"sub-{name}" / f"sub-{name}_seg-subreg_ctd.json").write_text(text)
    log = []
    report = build_dataset(root, tmp_path / "out", BuildConfig(allow_unlabelled=True), progress=False, log=log.append)
    index = read_index(tmp_path / "out")
    assert len(index) == 2 * len(entries) and report.skipped == []
    notes = "\n".join(report.notes)
    for name, needle in [("inf", "label inf is not a positive whole number"), ("big", "label inf is not"),
                         ("far", "centroid of label 20 is not finite"), ("nan", "centroid of label 20 is not finite"),
                         ("deep", "nested too deeply"), ("v19", "VerSe 2019")]:
        assert any(f"sub-{name}_seg-subreg_ctd.json: " in n and needle in n for n in report.notes), (name, notes)
    assert "unexpected error" not in notes + "\n".join(log)


def test_unreadable_subject_folder_costs_only_its_scans(tmp_path, monkeypatch):
    """PermissionError on one subject's folder (simulated: the tests run as root) is one line; the rest builds."""
    import os

    root = tmp_path / "src"
    put(root, "sub-a", *good_scan(0))
    put(root, "sub-b", *good_scan(1))
    denied = root / "01_training/rawdata/sub-b"
    real = os.scandir

    def scandir(path="."):
        if os.fspath(path) == str(denied):
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    log = []
    report = build_dataset(root, tmp_path / "out", BuildConfig(allow_unlabelled=True), progress=False, log=log.append)
    assert set(read_index(tmp_path / "out")["scan_id"]) == {"sub-a"} and report.exit_status == 3
    assert log == [f"{denied}: folder unreadable (Permission denied); the files in it are skipped"]
