"""One scan's row of the worklist: what the mask holds, what the landmark file holds and what check-labels says of it,
and which vertebrae ``build`` will take.

Everything is read once per scan and only what the answer needs: the CT's header (never its voxels),
the mask, the landmark file. Two code paths are borrowed, not copied:

* the label checks are check-labels' own: :func:`alcpp_data.labels.checker.inspect_file`, called with the
  arguments :func:`~alcpp_data.labels.checker.check_tree` gives it for a file of a tree;
* the build's decision is the build's own functions (:mod:`alcpp_data.build.scan_job`): the landmark
  checks that block a vertebra, each vertebra's fate (sacrum, cut by the border, label check failed,
  landmarks missing) and whether its landmarks fit its crop box, run on the mask reordered onto the
  CT's grid exactly as :func:`alcpp_data.io.scan.read_scan` reorders it.

What needs the CT's voxels is left to ``build`` itself: a CT refused for its values
(:func:`alcpp_data.io.scan.ct_implausible`) or one holding NaN inside a vertebra's box.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from alcpp_data.anatomy.landmarks import landmark_table
from alcpp_data.anatomy.vertebrae import VERSE_NAMES, name_of, sort_key
from alcpp_data.build.config import BuildConfig
from alcpp_data.geometry import box_touches_border
from alcpp_data.io.markups import MarkupsError, read_points
from alcpp_data.io.scan import Scan, ScanError, foreign_labels_note, read_scan_header
from alcpp_data.io.verse import ScanRecord
from alcpp_data.labels.sop import Sop
from alcpp_data.proposals.tree import has_landmarks, landmark_target, proposal_path

__all__ = ["STAGES", "ScanStatus", "empty_row", "scan_row"]

#: Where a scan stands in the annotation loop, in the loop's order (see :attr:`ScanStatus.stage`).
STAGES = ("no mask", "unusable", "to propose", "to review", "to fix", "to complete", "done")


@dataclass
class ScanStatus:
    """One scan of the worklist. Every field is a JSON value (paths as text), so ``dataclasses.asdict`` is its JSON.

    Attributes
    ----------
    scan_id, subject, layout : as discovery found them (layout ``subject``, ``flat`` or ``table``)
    ct, mask : the scan's files (mask None: it has none)
    landmarks : the landmark file discovery pairs with the scan (None: none)
    proposal : the proposal file beside the mask, when there is one
    save_as : the name a reviewed proposal is saved under for ``build`` to find it (None: a scan-table
        row without a ``landmarks`` column)
    stage : one of :data:`STAGES`: ``no mask``; ``unusable`` (the mask or CT cannot be used, see
        ``build_reason``); ``to propose`` (no landmark file, no proposal); ``to review`` (a proposal
        waits); ``to fix`` (check-labels errors, or warnings under ``sop_warnings_fail``); ``to complete``
        (a vertebra that could be built lacks some of A-G); ``done``
    vertebrae_in_mask : names of the VerSe labels in the mask, cranial to caudal
    vertebrae_complete : vertebrae with all seven points in the landmark file
    vertebrae_to_annotate : vertebrae of the mask that build would take once annotated (A-G defined for
        them, not cut by the border unless ``keep_partial``) and that lack some of A-G
    proposal_waiting : a proposal is there and no landmark file
    errors, warnings : check-labels' counts for the landmark file (0 without one)
    error_rules, warning_rules : rule id -> count
    findings : check-labels' findings (``Finding.to_dict()``, as in ``check-labels --json``)
    checks_skipped : rule id -> why check-labels did not run it
    build_takes : ``build`` (with the options given) makes at least one sample of this scan
    build_vertebrae : the vertebrae it makes samples of; build_labelled: those of them with A-G
    build_left_out : ``{"vertebra", "file", "reason"}`` for each vertebra (or, vertebra None, the
        whole scan) build leaves out, in build's own words
    build_reason : why build takes nothing ("" when it takes some)
    notes : remarks of the readers, each naming its file
    """

    scan_id: str
    subject: str
    layout: str
    ct: str
    mask: str | None
    landmarks: str | None
    proposal: str | None
    save_as: str | None
    stage: str = "to propose"
    vertebrae_in_mask: list[str] = field(default_factory=list)
    vertebrae_complete: list[str] = field(default_factory=list)
    vertebrae_to_annotate: list[str] = field(default_factory=list)
    proposal_waiting: bool = False
    errors: int = 0
    warnings: int = 0
    error_rules: dict[str, int] = field(default_factory=dict)
    warning_rules: dict[str, int] = field(default_factory=dict)
    findings: list[dict] = field(default_factory=list)
    checks_skipped: dict[str, str] = field(default_factory=dict)
    build_takes: bool = False
    build_vertebrae: list[str] = field(default_factory=list)
    build_labelled: list[str] = field(default_factory=list)
    build_left_out: list[dict] = field(default_factory=list)
    build_reason: str = ""
    notes: list[str] = field(default_factory=list)


def _text(path: Path | None) -> str | None:
    return None if path is None else str(path)


def empty_row(rec: ScanRecord) -> ScanStatus:
    """The row of ``rec`` before anything is read: its files, the proposal beside its mask, where to save one."""
    prop = proposal_path(rec)
    prop = prop if prop is not None and os.path.lexists(prop) else None
    return ScanStatus(scan_id=rec.scan_id, subject=rec.subject, layout=rec.layout, ct=str(rec.ct), mask=_text(rec.mask),
                      landmarks=_text(rec.landmarks), proposal=_text(prop), save_as=_text(landmark_target(rec)),
                      proposal_waiting=prop is not None and not has_landmarks(rec))


# ----------------------------------------------------------------------------- check-labels


def _add_checks(row: ScanStatus, rec: ScanRecord, cfg: BuildConfig, sop: Sop, scan: Scan | ScanError | None) -> None:
    """check-labels on the scan's landmark file, as ``check-labels TREE`` runs it (header-only CT).

    When the scan's mask was read already (``scan``, on the CT's grid), the checks use it instead of
    reading the mask a second time; a scan that could not be read leaves the reading (and its finding)
    to the checker, as check-labels does.
    """
    if rec.landmarks is None:
        return
    from alcpp_data.labels.checker import inspect_file

    mask_image = (scan.mask, scan.ct.affine_ras) if isinstance(scan, Scan) else None
    rep = inspect_file(rec.landmarks, ct_path=rec.ct, mask_path=rec.mask, label_map=cfg.label_map, sop=sop,
                       subject=rec.subject, ct_voxels=False, in_tree=True, mask_image=mask_image)
    row.findings = [f.to_dict() for f in rep.findings]
    row.errors, row.warnings = rep.count("error"), rep.count("warning")
    row.error_rules = dict(Counter(f.rule for f in rep.findings if f.severity == "error"))
    row.warning_rules = dict(Counter(f.rule for f in rep.findings if f.severity == "warning"))
    row.checks_skipped = dict(rep.skipped)


# ----------------------------------------------------------------------------- the scan, headers and mask


def _read_headers(rec: ScanRecord, cfg: BuildConfig) -> Scan | ScanError | None:
    """The scan as :func:`alcpp_data.io.scan.read_scan_header` gives it (the ScanError naming the file it
    refuses), or None when the scan has no mask."""
    if rec.mask is None:
        return None
    try:
        return read_scan_header(rec.ct, rec.mask, cfg.label_map)
    except ScanError as exc:
        return exc


# ----------------------------------------------------------------------------- what build takes


def _left(skip: dict) -> dict:
    return {"vertebra": skip.get("vertebra"), "file": skip.get("file"), "reason": skip["reason"]}


def _annotatable(scan: Scan, cfg: BuildConfig, label: int) -> bool:
    """A vertebra build would take once annotated: A-G are defined for it, and it is whole (or partial ones are kept)."""
    from alcpp_data.build.scan_job import _NON_VERTEBRA

    if label in _NON_VERTEBRA:
        return False
    touches = box_touches_border(scan.slices[label], scan.mask.shape)
    return cfg.keep_partial or not touches


def _build_view(row: ScanStatus, rec: ScanRecord, cfg: BuildConfig, scan: Scan | ScanError | None
                ) -> tuple[dict[str, np.ndarray] | None, list[str]]:
    """Fill the row's ``build_*`` fields with build's own decisions; (the landmark table, the annotatable vertebrae).

    The table is None when build does not read the landmark file (no usable scan).
    """
    from alcpp_data.build.scan_job import (
        _decide,
        _landmarks,
        _landmarks_in_sample,
        _scan_or_skip,
    )
    from alcpp_data.samples.vertebra import plan_sample

    skipped: list[dict] = []
    usable = _scan_or_skip(rec, cfg, scan, skipped)
    if usable is None:
        row.build_left_out = [_left(s) for s in skipped]
        row.build_reason = "; ".join(f"{s['file']}: {s['reason']}" for s in skipped)
        return None, []
    row.notes.extend(usable.notes)
    note = foreign_labels_note(rec.mask, usable.slices, cfg.label_map)
    if note:
        row.notes.append(note)
    present = {name_of(lab): lab for lab in usable.slices if lab in VERSE_NAMES}
    order = sorted(present.items(), key=lambda kv: sort_key(kv[1]))
    row.vertebrae_in_mask = [name for name, _ in order]
    record: dict = {"notes": [], "skipped": [], "findings": []}
    table, blocking = _landmarks(rec, cfg, usable, present, record)
    row.notes.extend(record["notes"])
    left = list(record["skipped"])
    for name, label in order:
        d = _decide(rec, cfg, usable, name, label, table, blocking.get(None, []) + blocking.get(name, []))
        if not isinstance(d, dict):
            plan = plan_sample(usable.mask, usable.ct.affine_ras, d.label, margin_mm=cfg.margin_mm, shape=cfg.shape,
                               slices=d.box_slices)
            d = _landmarks_in_sample(rec, cfg, d, plan.affine_ras)
        if isinstance(d, dict):
            left.append(d)
            continue
        row.build_vertebrae.append(name)
        if np.all(np.isfinite(d[1])):
            row.build_labelled.append(name)
    row.build_left_out = [_left(s) for s in left]
    row.build_takes = bool(row.build_vertebrae)
    if not row.build_takes:
        row.build_reason = ("; ".join(f"{s['vertebra'] or 'scan'}: {s['reason']}" for s in left)
                            or f"{rec.mask}: the mask holds no vertebra label")
    return table, [name for name, label in order if _annotatable(usable, cfg, label)]


def _table_only(rec: ScanRecord) -> dict[str, np.ndarray]:
    """The landmark file's table when build would not read it (the scan is unusable): for the counts only."""
    if rec.landmarks is None:
        return {}
    try:
        pf = read_points(rec.landmarks)
    except MarkupsError:
        return {}
    return landmark_table(pf, subject=rec.subject if pf.format == "csv" else None)


def _stage(row: ScanStatus, rec: ScanRecord, cfg: BuildConfig, usable: bool) -> str:
    if rec.mask is None:
        return "no mask"
    if not usable:
        return "unusable"
    if not has_landmarks(rec):
        return "to review" if row.proposal_waiting else "to propose"
    if row.errors or (cfg.sop_warnings_fail and row.warnings):
        return "to fix"
    if row.vertebrae_to_annotate:
        return "to complete"
    return "done"


def scan_row(rec: ScanRecord, cfg: BuildConfig, sop: Sop) -> ScanStatus:
    """The worklist row of one scan (see :class:`ScanStatus`); never raises for bad input.

    ``cfg``: the build options the answer is for (label map, ``keep_partial``, ``allow_unlabelled``,
    ``sop_warnings_fail``, ``margin_mm``, ``shape``).
    """
    row = empty_row(rec)
    try:
        scan = _read_headers(rec, cfg)
        _add_checks(row, rec, cfg, sop, scan)
        table, annotatable = _build_view(row, rec, cfg, scan)
        if table is None:
            table = _table_only(rec)
        row.vertebrae_complete = [n for n, pts in table.items() if np.all(np.isfinite(pts))]
        row.vertebrae_to_annotate = [n for n in annotatable if n not in row.vertebrae_complete]
        row.stage = _stage(row, rec, cfg, isinstance(scan, Scan))
    except Exception as exc:  # noqa: BLE001 - a bug or an unforeseen input costs this row only
        where = rec.mask or rec.ct
        row.stage = "unusable" if rec.mask is not None else "no mask"
        row.build_takes, row.build_vertebrae, row.build_labelled = False, [], []
        row.build_reason = f"{where}: unexpected error ({type(exc).__name__}: {exc}); please report it"
    return row
