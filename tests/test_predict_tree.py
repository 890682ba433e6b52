"""predict in tree mode: the model's landmarks as proposals beside each unannotated scan, never over an annotator's file."""

from __future__ import annotations

import shutil

import nibabel as nib
import numpy as np
import pytest

from alcpp_data.anatomy.landmarks import LETTERS
from alcpp_data.cli import main
from alcpp_data.io.markups import read_points
from alcpp_data.io.verse import find_scans
from alcpp_data.model.predict import (
    as_proposal,
    predict_scan,
    predict_tree,
    proposal_path,
)
from alcpp_data.proposals import PROPOSAL_SUFFIX

SHAPE = (16, 32, 32)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A two-subject phantom tree, a dataset of it and a checkpoint after 2 CPU steps."""
    from alcpp_data.build.config import BuildConfig
    from alcpp_data.build.run import build_dataset
    from alcpp_data.model.train import TrainConfig, train
    from alcpp_data.phantom.cohort import write_cohort

    tmp = tmp_path_factory.mktemp("predict_tree")
    write_cohort(tmp / "phantom", 2, 0, progress=False)
    build_dataset(tmp / "phantom", tmp / "ds", BuildConfig(shape=SHAPE, split=(1.0, 0.0, 0.0)), progress=False,
                  log=lambda m: None)
    res = train(tmp / "ds", tmp / "run", TrainConfig(width=2, max_steps=2, device="cpu", progress=False),
                log=lambda m: None)
    return {"tmp": tmp, "ckpt": res.last}


@pytest.fixture
def tree(trained, tmp_path):
    """A copy of the phantom tree whose first scan has lost its landmark file (the second keeps its own)."""
    src = tmp_path / "tree"
    shutil.copytree(trained["tmp"] / "phantom", src)
    scans = find_scans(src).scans
    assert len(scans) == 2 and all(r.landmarks is not None for r in scans)
    scans[0].landmarks.unlink()
    return src, find_scans(src).scans


def test_a_proposal_is_written_beside_the_unannotated_mask_only(trained, tree):
    src, (todo, annotated) = tree
    before = annotated.landmarks.read_bytes()
    rep = predict_tree(trained["ckpt"], src, device="cpu", progress=False)
    out = todo.mask.parent / f"{todo.scan_id}{PROPOSAL_SUFFIX}"
    assert [(s, p) for s, p, _ in rep.written] == [(todo.scan_id, out)] and out.is_file()
    assert rep.annotated == [annotated.scan_id]
    assert annotated.landmarks.read_bytes() == before  # the annotator's file untouched
    assert not (annotated.mask.parent / f"{annotated.scan_id}{PROPOSAL_SUFFIX}").exists()
    # the proposal is the model's prediction of that scan, in the proposal format: LPS, SOP labels, confidence
    pred = predict_scan(trained["ckpt"], todo.ct, todo.mask, device="cpu")
    whole = [v for v in pred.vertebrae if not v.partial]
    pf = read_points(out)
    assert pf.coordinate_system == "LPS"
    assert [p.label for p in pf.points] == [f"{v.vertebra}-{c}" for v in whole for c in LETTERS]
    got = np.array([p.position_ras_mm for p in pf.points])
    np.testing.assert_allclose(got, np.concatenate([v.points_ras_mm for v in whole]), atol=1e-3)
    conf = np.concatenate([v.confidence for v in whole])
    for cp, c in zip(pf.points, conf):
        assert "proposal (model)" in cp.description and f"confidence {c:.2f}" in cp.description
    # discovery still sees no landmark file for that scan: a proposal is never ground truth
    assert find_scans(src).scans[0].landmarks is None


def test_a_second_run_keeps_the_proposal_unless_told_to_replace_it(trained, tree):
    src, (todo, _) = tree
    out = proposal_path(todo.scan_id, todo.mask)
    predict_tree(trained["ckpt"], src, device="cpu", progress=False)
    out.write_text(out.read_text().replace("proposal (model)", "proposal (model) moved by hand"))
    edited = out.read_bytes()
    rep = predict_tree(trained["ckpt"], src, device="cpu", progress=False)
    assert rep.written == [] and rep.kept == [(todo.scan_id, out)] and out.read_bytes() == edited
    rep = predict_tree(trained["ckpt"], src, device="cpu", progress=False, replace=True)
    assert [p for _, p, _ in rep.written] == [out] and out.read_bytes() != edited


def test_a_landmark_file_beside_the_mask_is_never_written_over(trained, tree):
    src, (todo, _) = tree
    hand = todo.mask.parent / f"{todo.scan_id}_landmarks.fcsv"  # another name discovery reads
    hand.write_text("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
                    "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n")
    rep = predict_tree(trained["ckpt"], src, device="cpu", progress=False)
    assert rep.written == [] and todo.scan_id in rep.annotated
    assert not proposal_path(todo.scan_id, todo.mask).exists()


def test_a_scan_table_naming_a_landmark_file_not_yet_made_gets_a_proposal(trained, tree, tmp_path):
    """predict, propose and status answer "annotated?" the same way (proposals.tree.has_landmarks): a table row
    naming the landmark file the annotator will save is not annotated yet; a row whose file exists is."""
    from alcpp_data.proposals.tree import has_landmarks

    src, (todo, annotated) = tree
    table = tmp_path / "scans.csv"
    later = tmp_path / "later" / f"{todo.scan_id}_landmarks.mrk.json"
    table.write_text("subject,ct,mask,landmarks\n"
                     f"{todo.subject},{todo.ct},{todo.mask},{later}\n"
                     f"{annotated.subject},{annotated.ct},{annotated.mask},{annotated.landmarks}\n")
    recs = {r.scan_id: r for r in find_scans(table).scans}
    assert [has_landmarks(recs[todo.scan_id]), has_landmarks(recs[annotated.scan_id])] == [False, True]
    rep = predict_tree(trained["ckpt"], table, device="cpu", progress=False)
    assert [sid for sid, _, _ in rep.written] == [todo.scan_id] and rep.annotated == [annotated.scan_id]
    assert not later.exists()  # the proposal goes beside the mask, never to the landmark file's name


def test_cli_tree_mode_prints_the_scan_notes_and_exit_statuses(trained, tree, capsys):
    src, (todo, _) = tree
    # qform 40 mm off the sform: the reader keeps the sform and notes it; predict must print that note
    img = nib.load(todo.mask)
    qform = img.affine.copy()
    qform[2, 3] += 40.0
    img.set_qform(qform, code=1)
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj), img.affine, img.header), todo.mask)
    code = main(["predict", str(trained["ckpt"]), str(src), "--device", "cpu", "--quiet"])
    cap = capsys.readouterr()
    assert code in (0, 3)
    assert f"{todo.mask}: qform and sform disagree" in cap.err
    assert f"wrote {proposal_path(todo.scan_id, todo.mask)}" in cap.out
    assert "1 proposals written, 0 kept, 1 scans already annotated" in cap.out
    assert main(["predict", str(trained["ckpt"]), str(src), "--device", "cpu", "--quiet"]) in (0, 3)
    assert "a proposal is already there; kept" in capsys.readouterr().err
    empty = src.parent / "empty"
    empty.mkdir()
    assert main(["predict", str(trained["ckpt"]), str(empty), "--device", "cpu", "--quiet"]) == 1
    assert "no scans found" in capsys.readouterr().err
    assert main(["predict", str(trained["ckpt"]), str(src), "--out", "x.mrk.json"]) == 2
    assert main(["predict", str(trained["ckpt"]), str(todo.ct), "--device", "cpu"]) == 2  # a CT file is not a tree


def test_cli_one_scan_mode_prints_the_scan_notes(trained, tree, tmp_path, capsys):
    src, (todo, _) = tree
    img = nib.load(todo.ct)
    qform = img.affine.copy()
    qform[0, 3] += 30.0
    img.set_qform(qform, code=1)
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj), img.affine, img.header), todo.ct)
    out = tmp_path / "pred.mrk.json"
    code = main(["predict", str(trained["ckpt"]), str(todo.ct), "--mask", str(todo.mask), "--out", str(out),
                 "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 0 and out.is_file()
    notes = [line for line in err.splitlines() if "qform and sform disagree" in line]
    assert len(notes) == 1 and notes[0].startswith(f"{todo.ct}: ")


def test_as_proposal_keeps_confidence_in_0_1_and_names_the_model(trained, tree):
    _, (todo, _) = tree
    pred = predict_scan(trained["ckpt"], todo.ct, todo.mask, device="cpu")
    prop = as_proposal(pred)
    assert prop.method == "model" and prop.vertebrae
    for vp in prop.vertebrae:
        assert set(vp.confidence) == set(LETTERS)
        assert all(0.0 <= c <= 1.0 for c in vp.confidence.values())
        assert all("heatmap peak" in n for n in vp.notes.values())


def _cut_through_the_top_vertebra(ct_path, mask_path) -> str:
    """Crop CT and mask (one grid) through the middle of the most cranial vertebra; its name."""
    from alcpp_data.anatomy.vertebrae import name_of, sort_key
    from alcpp_data.geometry import label_slices

    ct, mask = nib.load(ct_path), nib.load(mask_path)
    m = np.asarray(mask.dataobj)
    top = min((l for l in label_slices(m) if 1 <= l <= 25), key=sort_key)
    axis = int(np.argmax(np.abs(mask.affine[2, :3])))  # the array axis nearest to Superior
    sl = label_slices(m)[top][axis]
    mid = (sl.start + sl.stop) // 2
    towards_head = mask.affine[2, axis] > 0
    keep = [slice(None)] * 3
    keep[axis] = slice(0, mid) if towards_head else slice(mid, None)
    shift = np.eye(4)
    shift[axis, 3] = 0 if towards_head else mid
    for img, path in ((ct, ct_path), (mask, mask_path)):
        arr = np.asarray(img.dataobj)[tuple(keep)]
        out = nib.Nifti1Image(arr, img.affine @ shift)
        out.set_qform(img.affine @ shift, code=1)
        nib.save(out, path)
    return name_of(top)


def test_a_vertebra_cut_by_the_field_of_view_is_left_out_and_named(trained, tree):
    src, (todo, _) = tree
    cut = _cut_through_the_top_vertebra(todo.ct, todo.mask)
    pred = predict_scan(trained["ckpt"], todo.ct, todo.mask, device="cpu")
    partial = [v.vertebra for v in pred.vertebrae if v.partial]  # its neighbour's extent may reach the cut too
    assert cut in partial and len(partial) < len(pred.vertebrae)
    rep = predict_tree(trained["ckpt"], src, device="cpu", progress=False)
    labels = {p.label.split("-")[0] for p in read_points(proposal_path(todo.scan_id, todo.mask)).points}
    assert labels == {v.vertebra for v in pred.vertebrae if not v.partial}
    for name in partial:
        assert f"{todo.mask}: {name} touches the scan border (cut by the field of view); not proposed" in rep.lines
