"""``alcpp-data status TREE``: the annotation worklist, one line per scan and the totals.

Per scan: the vertebrae in the mask, those with all of A-G in the landmark file, a proposal waiting
for review, check-labels' errors and warnings (the same checks, one code path), and whether ``build``
(with the options given) will take it and why not. The work is done by
:func:`alcpp_data.worklist.status.scan_status`; this module parses arguments and prints.
Exit status: 0 (whatever the worklist holds), 2 usage error.
"""

from __future__ import annotations

import sys
from pathlib import Path

from alcpp_data.cli.common import UsageError, add_label_map, emit_json, output_closed


def register(sub) -> None:
    p = sub.add_parser(
        "status",
        help="the annotation worklist of a tree: what is annotated, what waits for review, what build will take",
        description=(
            "For every scan of a VerSe tree, flat folder or scan-table CSV (found as build finds them): the "
            "vertebrae in its mask, those with all seven points, a proposal waiting for review, check-labels' "
            "errors and warnings, and whether build (with the options given) will take it, and why not. "
            "Reads CT headers and masks only, in parallel with --jobs. Exit status 0; 2 usage error."
        ),
    )
    p.add_argument("tree", metavar="TREE", help="VerSe tree, flat folder or scan-table CSV")
    p.add_argument("--json", default=None, metavar="FILE|-", help="write the worklist as JSON (- = stdout; the table goes to stderr)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    add_label_map(p, "numbering of the masks")
    p.add_argument("--keep-partial", action="store_true", help="answer for 'build --keep-partial'")
    p.add_argument("--allow-unlabelled", action="store_true", help="answer for 'build --allow-unlabelled'")
    p.add_argument("--sop-warnings-fail", action="store_true", help="answer for 'build --sop-warnings-fail'")
    p.add_argument("--sop", default=None, metavar="TOML", help="rules file (default: the repository's sop/landmarks.toml)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=run)


def run(args) -> int:
    from alcpp_data.labels.sop import SopError, load_sop
    from alcpp_data.worklist.status import scan_status, worklist_json

    if not Path(args.tree).exists():
        raise UsageError(f"{args.tree}: no such file or directory")
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    try:
        sop = load_sop(args.sop)
    except SopError as exc:
        raise UsageError(str(exc)) from None
    wl = scan_status(args.tree, label_map=args.label_map, jobs=args.jobs, progress=not args.quiet,
                     keep_partial=args.keep_partial, allow_unlabelled=args.allow_unlabelled,
                     sop_warnings_fail=args.sop_warnings_fail, sop=sop)
    out = sys.stderr if args.json == "-" else sys.stdout
    try:
        emit_json(worklist_json(wl), args.json)
    except OSError as exc:
        raise UsageError(f"--json {args.json}: cannot write ({exc.strerror or exc})") from None
    try:
        print("\n".join(worklist_lines(wl)), file=out)
        out.flush()
    except BrokenPipeError:  # `status TREE | head`: the reader has what it wanted
        output_closed(out)
    return 0


_HEAD = f"{'SCAN':<30} {'STAGE':<12} {'MASK':>4} {'A-G':>4} {'ERR':>4} {'WARN':>4}  BUILD"


def _build_cell(row) -> str:
    if row.build_takes:
        n, lab = len(row.build_vertebrae), len(row.build_labelled)
        left = len([s for s in row.build_left_out if s["vertebra"]])
        return f"{n} vertebra{'e' if n != 1 else ''} ({lab} labelled)" + (f", {left} left out" if left else "")
    return "no"


def _next_step(row) -> str:
    """What to do next for a scan that is not done, one line (empty when done)."""
    if row.stage == "to propose":
        return "no landmark file: alcpp-data propose TREE writes a proposal to review"
    if row.stage == "to review":
        target = row.save_as or "the file the scan table's landmarks column names"
        return f"review {row.proposal} in 3D Slicer, save it as {target}"
    if row.stage == "to fix":
        rules = row.error_rules or row.warning_rules
        what = ", ".join(f"{k} {v}" for k, v in rules.items())
        return f"fix {what}: alcpp-data check-labels {row.landmarks} says what and where"
    if row.stage == "to complete":
        names = ", ".join(row.vertebrae_to_annotate)
        return f"A-G missing on {names}: annotate them (or build --allow-unlabelled keeps them without landmarks)"
    if row.stage in ("no mask", "unusable"):
        return row.build_reason
    return ""


def _row_line(row) -> str:
    checked = row.landmarks is not None
    cells = [f"{row.scan_id[:30]:<30}", f"{row.stage:<12}", f"{len(row.vertebrae_in_mask):>4}",
             f"{len(row.vertebrae_complete) if checked else '-':>4}", f"{row.errors if checked else '-':>4}",
             f"{row.warnings if checked else '-':>4}", f" {_build_cell(row)}"]
    return " ".join(cells)


def _count(n: int, word: str, plural: str | None = None) -> str:
    return f"{n} {word if n == 1 else (plural or word + 's')}"


def worklist_lines(wl) -> list[str]:
    """The printed worklist: one line per scan (and what to do next beneath it), discovery's problems, the totals."""
    t = wl.totals
    lines: list[str] = []
    if wl.scans:
        lines.append(_HEAD)
    for row in wl.scans:
        lines.append(_row_line(row))
        step = _next_step(row)
        if step:
            lines.append(f"    -> {step}")
    for p in wl.problems:
        lines.append(f"problem: {p['file']}: {p['reason']}")
    if not wl.scans:
        lines.append(f"status: no scans in {wl.root}: {wl.hint}")
        return lines
    stages = ", ".join(f"{n} {s}" for s, n in t.stages.items() if n)
    lines.append(f"{_count(t.scans, 'scan')} ({t.with_mask} with a mask): {stages}")
    lines.append(f"vertebrae: {t.vertebrae_in_mask} in masks, {t.vertebrae_complete} with all of A-G; "
                 f"{_count(t.proposals_waiting, 'proposal')} waiting for review")
    rules = ", ".join(f"{k} {v}" for k, v in t.by_rule.items())
    lines.append(f"check-labels: {_count(t.landmark_files, 'landmark file')}, {t.scans_with_errors} with errors, "
                 f"{t.scans_with_warnings} with warnings ({_count(t.errors, 'error')}, {_count(t.warnings, 'warning')})"
                 + (f"; by rule: {rules}" if rules else ""))
    lines.append(f"build will take {_count(t.build_scans, 'scan')}, {t.build_vertebrae} vertebrae "
                 f"({t.build_labelled} with A-G)" + (f"; {_count(t.problems, 'file problem')} found while searching"
                                                     if t.problems else ""))
    return lines
