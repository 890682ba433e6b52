"""``alcpp-data propose``: A-G proposals from a vertebra mask (and the CT), for annotators to correct in 3D Slicer.

Two forms:

* ``propose MASK --out FILE.mrk.json [--ct CT] [--subregions SUBREG] [--vertebrae L1,L3]``: one scan.
  Exit status 0 every vertebra and point proposed, 3 some vertebrae or points left out (listed),
  1 nothing could be proposed (nothing written), 2 usage error.
* ``propose TREE [--jobs N] [--redo]``: every scan of a VerSe tree, flat folder or scan table without
  a landmark file gets ``<scan id>_landmarks-proposed.mrk.json`` beside its mask
  (:mod:`alcpp_data.proposals.tree`). Exit status 0 all proposed, 3 some scans, vertebrae or points
  left out, 1 nothing could be proposed, 2 usage error.

The work is done by :mod:`alcpp_data.proposals`; this module parses arguments and prints.
"""

from __future__ import annotations

import sys
from pathlib import Path

from alcpp_data.cli.common import UsageError, add_label_map, parse_vertebra_list


def register(sub) -> None:
    p = sub.add_parser(
        "propose",
        help="propose A-G on every vertebra of a mask (or of every unannotated scan of a tree) for review in Slicer",
        description=(
            "Place A-G on every complete vertebra of a vertebra mask by the SOP's rules and write a 3D Slicer "
            "point list (LPS) to review. MASK and --out: one scan. TREE (a VerSe tree, flat folder or scan-table "
            "CSV): every scan without a landmark file gets <scan id>_landmarks-proposed.mrk.json beside its mask; "
            "scans with a landmark file are never touched, existing proposals are kept (--redo writes them again). "
            "A proposal is never read as ground truth: save the reviewed file as <scan id>_landmarks.mrk.json. "
            "Exit status: 0 all proposed, 3 some vertebrae/points/scans left out, 1 nothing proposed, 2 usage error."
        ),
    )
    p.add_argument("path", metavar="MASK|TREE", help="vertebra mask (NIfTI), or a VerSe tree / flat folder / scan-table CSV")
    p.add_argument("--ct", default=None, help="the mask's CT (NIfTI or DICOM series folder): sharper proposals (MASK only)")
    p.add_argument("--subregions", default=None, metavar="SUBREG",
                   help="VerSe/TPTBox subregion mask on the mask's grid (MASK only; in a tree a *_seg-subreg_msk / "
                        "*_seg-spine_msk file beside a *_seg-vert_msk mask is used)")
    p.add_argument("--vertebrae", default=None, help="comma-separated names, e.g. L1,L3 (default: every vertebra)")
    add_label_map(p, "numbering of the mask's labels")
    p.add_argument("--out", default=None, metavar="FILE.mrk.json", help="proposal file to write (MASK only)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing --out file (never one named like a landmark file, *_landmarks.mrk.json)")
    p.add_argument("--png", default=None, metavar="DIR",
                   help="draw the proposals (axial and sagittal slices through the points, one row per vertebra) "
                        "as PNG pictures into DIR (MASK only)")
    p.add_argument("--jobs", type=int, default=1,
                   help="worker processes: scans of a TREE, or the vertebrae of one MASK (default 1)")
    p.add_argument("--redo", action="store_true", help="write existing proposals again (TREE only; landmark files are never touched)")
    p.add_argument("--quiet", action="store_true", help="no progress display (TREE only)")
    p.set_defaults(func=run)


def _is_tree(path: Path) -> bool:
    return path.is_dir() or path.suffix.lower() == ".csv"


def run(args) -> int:
    path = Path(args.path)
    if not path.exists():
        raise UsageError(f"{args.path}: no such file or directory")
    vertebrae = parse_vertebra_list(args.vertebrae)
    if _is_tree(path):
        given = [f"--{n}" for n in ("ct", "subregions", "out", "png") if getattr(args, n) is not None] + (["--force"] if args.force else [])
        if given:
            raise UsageError(f"{', '.join(given)} go with one MASK, not a tree (a tree's scans bring their own files)")
        if args.jobs < 1:
            raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
        return _run_tree(path, args, vertebrae)
    if args.redo:
        raise UsageError("--redo goes with a TREE, not one MASK")
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    return _run_one(path, args, vertebrae)


# ----------------------------------------------------------------------------- one scan


def _check_out(out: str | None, force: bool) -> Path:
    from alcpp_data.io.verse import LANDMARK_SUFFIXES
    from alcpp_data.proposals import PROPOSAL_SUFFIX

    if out is None:
        raise UsageError("--out FILE.mrk.json is required with a MASK (a TREE writes beside each mask)")
    target = Path(out)
    if not target.name.endswith(".mrk.json"):
        raise UsageError(f"--out {out}: a proposal is a Slicer point list; name it *.mrk.json")
    if target.name.endswith(LANDMARK_SUFFIXES):
        what = "is an annotator's landmark file, which a proposal never replaces" if target.exists() else \
            "is named like a landmark file, which build would take as ground truth before anyone reviewed it"
        raise UsageError(f"--out {out}: {what} (not even with --force); name it *{PROPOSAL_SUFFIX} and save it "
                         "under the landmark name once reviewed")
    if target.is_dir():
        raise UsageError(f"--out {out}: is a folder")
    if target.exists() and not force:
        raise UsageError(f"--out {out}: exists; use --force to replace it")
    return target


def _check_image(path: str | None, what: str) -> None:
    if path is None:
        return
    from alcpp_data.io.image import ImageReadError
    from alcpp_data.io.nifti import read_header

    if not Path(path).exists():
        raise UsageError(f"--{what} {path}: no such file or directory")
    try:
        read_header(path)
    except ImageReadError as exc:
        raise UsageError(f"--{what}: {exc}") from None


def _print_proposal(proposal, target: Path) -> int:
    """The lines of a single-scan proposal written to ``target``; the exit status."""
    from alcpp_data.anatomy.landmarks import format_label

    placed = sum(len(vp.placed()) for vp in proposal.vertebrae)
    unplaced = [(format_label(vp.name, c), vp.notes.get(c) or "no rule could place it")
                for vp in proposal.vertebrae for c in vp.missing()]
    names = ", ".join(vp.name for vp in proposal.vertebrae)
    n = len(proposal.vertebrae)
    print(f"wrote {target}: {n} vertebra{'e' if n != 1 else ''} ({names}), {placed} points, "
          f"method {proposal.method}; review it in 3D Slicer (docs/annotation.md)")
    if proposal.skipped:
        print("left out: " + "; ".join(f"{n} ({r})" for n, r in proposal.skipped))
    for label, why in unplaced:
        print(f"not placed: {label}: {why}")
    for note in proposal.notes:
        print(f"note: {note}", file=sys.stderr)
    return 3 if (proposal.skipped or unplaced) else 0


def _run_one(mask: Path, args, vertebrae) -> int:
    from alcpp_data.io.scan import ScanError
    from alcpp_data.proposals import scan as proposer
    from alcpp_data.proposals.document import write_proposal

    if mask.is_dir():
        raise UsageError(f"{args.path}: a folder is a TREE; a DICOM series goes with --ct, the mask is a NIfTI file")
    target = _check_out(args.out, args.force)
    _check_image(args.ct, "ct")
    _check_image(args.subregions, "subregions")
    try:
        proposal = proposer.propose_scan(mask, ct_path=args.ct, subregion_path=args.subregions,
                                         label_map=args.label_map, vertebrae=vertebrae, workers=args.jobs)
    except ScanError as exc:
        print(f"alcpp-data propose: {exc.file}: {exc.reason}", file=sys.stderr)
        return 1
    if not any(vp.placed() for vp in proposal.vertebrae):
        why = "; ".join(f"{n} ({r})" for n, r in proposal.skipped) or "the mask holds no vertebra to propose"
        print(f"alcpp-data propose: {mask}: nothing proposed, nothing written: {why}", file=sys.stderr)
        for note in proposal.notes:
            print(f"note: {note}", file=sys.stderr)
        return 1
    try:
        write_proposal(target, proposal)
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None
    status = _print_proposal(proposal, target)
    if args.png:
        for path in _pictures(proposal, mask, args):
            print(f"wrote {path}")
    return status


def _pictures(proposal, mask: Path, args) -> list[Path]:
    """The proposal drawn on the CT (or on the mask alone) by :func:`alcpp_data.qc.proposals.draw_proposals`."""
    from alcpp_data.io.scan import load_mask, read_scan
    from alcpp_data.qc.proposals import draw_proposals

    if args.ct:
        scan = read_scan(Path(args.ct), mask, args.label_map)
        ct, labels, affine = scan.ct, scan.mask, scan.ct.affine_ras
    else:
        ct = None
        labels, affine = load_mask(mask, args.label_map)
    return draw_proposals(proposal, args.png, ct=ct, mask=labels, mask_affine_ras=affine)


# ----------------------------------------------------------------------------- a tree


def _run_tree(root: Path, args, vertebrae) -> int:
    from alcpp_data.proposals.tree import propose_tree

    def log(line: str) -> None:
        print(line, file=sys.stderr)

    report = propose_tree(root, label_map=args.label_map, vertebrae=vertebrae, jobs=args.jobs, redo=args.redo,
                          progress=not args.quiet, log=log)
    if not report.scans:
        print(f"alcpp-data propose: no scans in {root}: {report.hint}", file=sys.stderr)
        return 1
    for line in tree_summary(report):
        print(line)
    return report.exit_status


def tree_summary(report) -> list[str]:
    """The closing lines of tree mode: what was written, kept, left alone, and what failed."""
    written = [s for s in report.scans if s.outcome in ("written", "refreshed")]
    vertebrae = sum(len(s.vertebrae) for s in written)
    points = sum(s.points for s in written)
    unplaced = sum(len(s.unplaced) for s in written)
    left_out = sum(len(s.left_out) for s in written)
    head = (f"proposed {len(written)} scan{'s' if len(written) != 1 else ''} ({vertebrae} vertebrae, {points} points"
            f"{f', {unplaced} not placed' if unplaced else ''}{f', {left_out} vertebrae left out' if left_out else ''}) "
            f"in {report.seconds:.1f} s")
    counts = [(report.count("refreshed"), "written again (--redo)"), (report.count("kept"), "kept (proposal already there)"),
              (report.count("annotated"), "left alone (landmark file there)"), (report.count("no mask"), "without a mask"),
              (report.count("nothing proposed"), "with nothing to propose"), (report.count("failed"), "failed (listed above)")]
    lines = [head] + [f"  {n} scan{'s' if n != 1 else ''} {what}" for n, what in counts if n]
    if report.problems:
        lines.append(f"  {len(report.problems)} file problem{'s' if len(report.problems) != 1 else ''} found while "
                     "searching (listed above)")
    if written or report.count("kept"):
        lines.append("next: review each *_landmarks-proposed.mrk.json in 3D Slicer and save it as "
                     "<scan id>_landmarks.mrk.json (docs/annotation.md); 'alcpp-data status' lists what is left")
    return lines
