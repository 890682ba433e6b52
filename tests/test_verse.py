"""VerSe trees and centroid JSON."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from alcpp_data.geometry import world_to_index
from alcpp_data.io.nifti import read_image
from alcpp_data.io.verse import CentroidError, find_scans, read_centroids, subject_of


def touch(path, text=""):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_subject_layout_in_varied_split_folders(tmp_path):
    for split, sub, prefix in [
        ("01_training", "sub-verse004", "sub-verse004"),
        ("dataset-verse19training/nested", "sub-gl003", "sub-gl003_dir-ax"),
        ("02_validation", "sub-verse500", "sub-verse500_split-verse267"),
    ]:
        root = tmp_path / split
        touch(root / "rawdata" / sub / f"{prefix}_ct.nii.gz")
        touch(root / "derivatives" / sub / f"{prefix}_seg-vert_msk.nii.gz")
        touch(root / "derivatives" / sub / f"{prefix}_seg-subreg_ctd.json")
        touch(root / "derivatives" / sub / f"{prefix}_seg-vert_snp.png")
    touch(tmp_path / "02_validation/derivatives/sub-verse500/sub-verse500_split-verse267_landmarks.mrk.json")
    disc = find_scans(tmp_path)
    assert [r.scan_id for r in disc.scans] == ["sub-gl003_dir-ax", "sub-verse004", "sub-verse500_split-verse267"]
    by = {r.scan_id: r for r in disc.scans}
    assert by["sub-verse500_split-verse267"].subject == "sub-verse500"
    assert by["sub-verse500_split-verse267"].landmarks is not None
    assert by["sub-verse004"].landmarks is None and by["sub-verse004"].mask is not None
    assert all(r.centroids is not None for r in disc.scans)
    assert disc.problems == []


def test_2019_centroid_name_and_missing_derivatives(tmp_path):
    touch(tmp_path / "rawdata/sub-verse010/sub-verse010_ct.nii.gz")
    touch(tmp_path / "derivatives/sub-verse010/sub-verse010_seg-vb_ctd.json")
    touch(tmp_path / "rawdata/sub-verse011/sub-verse011_ct.nii.gz")  # no derivatives at all
    disc = find_scans(tmp_path)
    by = {r.scan_id: r for r in disc.scans}
    assert by["sub-verse010"].centroids.name.endswith("_seg-vb_ctd.json")
    assert by["sub-verse011"].mask is None


def test_problems_are_reported_not_raised(tmp_path):
    for split in ("a", "b"):  # the same scan in two split folders
        touch(tmp_path / split / "rawdata/sub-x1/sub-x1_ct.nii.gz")
        touch(tmp_path / split / "derivatives/sub-x1/sub-x1_seg-vert_msk.nii.gz")
    touch(tmp_path / "a/derivatives/sub-x2/sub-x2_landmarks.mrk.json")  # landmarks without CT
    disc = find_scans(tmp_path)
    assert [r.scan_id for r in disc.scans] == ["sub-x1"]
    reasons = " | ".join(f"{p.name}: {r}" for p, r in disc.problems)
    assert "also found at" in reasons and "sub-x2_landmarks.mrk.json: landmark file has no CT" in reasons


def test_flat_and_table_layouts(tmp_path):
    touch(tmp_path / "flat/verse004.nii.gz")
    touch(tmp_path / "flat/verse004_seg.nii.gz")
    touch(tmp_path / "flat/verse004_landmarks.mrk.json")
    disc = find_scans(tmp_path / "flat")
    assert [(r.scan_id, r.subject, r.layout) for r in disc.scans] == [("verse004", "verse004", "flat")]
    assert disc.scans[0].landmarks is not None
    table = touch(tmp_path / "scans.csv", "subject,ct,mask,landmarks\npat1,flat/verse004.nii.gz,flat/verse004_seg.nii.gz,\n"
                  "pat1,flat/verse004.nii.gz,flat/verse004_seg.nii.gz,\n,x.nii.gz,y.nii.gz,\n")
    disc = find_scans(table)
    assert len(disc.scans) == 1 and disc.scans[0].ct == (tmp_path / "flat/verse004.nii.gz").resolve()
    assert len(disc.problems) == 2


def test_subject_of():
    assert subject_of("sub-verse500_split-verse267_dir-ax") == "sub-verse500"
    assert subject_of("verse004_CT-iso") == "verse004"


def test_real_centroids_land_in_their_vertebra(shared_data):
    mask = read_image(shared_data / "real/verse/sub-verse004_seg-vert_msk.nii.gz")
    cents = read_centroids(shared_data / "real/verse/sub-verse004_seg-subreg_ctd.json", mask.affine_ras, mask.shape)
    assert sorted(cents) == list(range(16, 25))
    m = np.rint(mask.array).astype(int)
    for label, p in cents.items():
        ijk = np.rint(world_to_index(p, mask.affine_ras)).astype(int)
        assert m[tuple(ijk)] == label


@pytest.mark.parametrize("own", ["RAS", "LPS", "PIR", "LAS"])
@pytest.mark.parametrize("direction", ["PIR", "RAS", "ASL"])
def test_centroid_direction_differs_from_image(tmp_path, own, direction):
    """Write centroids the VerSe way (in an image reoriented by nibabel), read them through our own axes."""
    from alcpp_data.geometry import axcodes_to_matrix

    shape = (20, 24, 16)
    aff = np.eye(4)
    aff[:3, :3] = axcodes_to_matrix(own) @ np.diag([0.8, 1.1, 1.7])
    aff[:3, 3] = [10.0, -20.0, 30.0]
    img = nib.Nifti1Image(np.zeros(shape, np.uint8), aff)
    ornt = nib.orientations.ornt_transform(nib.io_orientation(aff), nib.orientations.axcodes2ornt(tuple(direction)))
    re = img.as_reoriented(ornt)
    q = np.array([3.4, 7.1, 5.5])
    truth = (re.affine @ np.append(q, 1.0))[:3]
    doc = [{"direction": list(direction)}, {"label": 22, "X": q[0], "Y": q[1], "Z": q[2]},
           {"label": 23, "X": float("nan"), "Y": 1.0, "Z": 2.0}]
    path = tmp_path / "c.json"
    path.write_text(json.dumps(doc))
    notes = []
    got = read_centroids(path, aff, shape, notes=notes)
    assert list(got) == [22] and np.allclose(got[22], truth)
    assert any("label 23" in n for n in notes)


@pytest.mark.parametrize("doc,match", [
    ([{"label": 1, "X": 1, "Y": 2, "Z": 3}], "direction"),
    ([{"direction": ["P", "I"]}], "three axis codes"),
    ([{"direction": ["P", "P", "R"]}], "invalid direction"),
    ([{"direction": ["X", "Y", "Z"]}], "invalid direction"),
    ({"direction": 1}, "direction"),
])
def test_bad_centroid_files(tmp_path, doc, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CentroidError, match=match):
        read_centroids(path, np.eye(4), (5, 5, 5))
    path.write_text("{nope")
    with pytest.raises(CentroidError, match="unreadable"):
        read_centroids(path, np.eye(4), (5, 5, 5))
