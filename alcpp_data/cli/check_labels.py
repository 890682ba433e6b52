"""``alcpp-data check-labels PATH...``: check A-G landmark files against the SOP and say what to fix.

PATH is a landmark file (``.mrk.json``, ``.fcsv``, ``.csv``) or a VerSe tree /
scan table (every landmark file in it, each with its CT and mask). The work is
done by :mod:`alcpp_data.labels.checker`, the pictures by :mod:`alcpp_data.qc.findings`;
this module parses arguments and prints.
Exit status: 0 no errors (warnings allowed), 1 at least one error or a folder /
scan table with no landmark file in it (one line says what was looked for), 2 usage error.
"""

from __future__ import annotations

import os
import sys
import textwrap
from pathlib import Path

from alcpp_data.cli.common import UsageError, add_label_map, emit_json, output_closed

WIDTH = 100
_IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".mha", ".dcm")


def register(sub) -> None:
    p = sub.add_parser(
        "check-labels",
        help="check A-G landmark files against the SOP (exit 1 on errors)",
        description=(
            "Check landmark files (.mrk.json, .fcsv, .csv) or every landmark file of a VerSe tree against the "
            "SOP's rules (sop/landmarks.toml). Without --ct/--mask the image checks are skipped and said to be."
        ),
    )
    p.add_argument("paths", nargs="+", metavar="PATH", help="landmark file, VerSe tree folder or scan-table CSV")
    p.add_argument("--ct", default=None, help="the CT the landmarks were placed on (single landmark file only)")
    p.add_argument("--mask", default=None, help="its vertebra mask (single landmark file only)")
    add_label_map(p, "numbering of the mask's labels")
    p.add_argument("--json", default=None, metavar="FILE|-", help="write the findings as JSON (- = stdout, no table)")
    p.add_argument("--png", default=None, metavar="DIR", help="write a QC picture for each finding with a location")
    p.add_argument("--sop", default=None, metavar="TOML", help="rules file (default: the repository's sop/landmarks.toml)")
    p.add_argument("--strict", action="store_true", help="warnings count as errors for the exit status")
    p.add_argument("--jobs", type=int, default=1, help="worker processes for trees (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="list clean files too")
    p.set_defaults(func=run)


def _is_scan_table(path: Path) -> bool:
    """A CSV whose header names ct and mask columns is a scan table, not a landmark CSV."""
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            for line in fh:
                if line.strip() and not line.startswith("#"):
                    cols = {c.strip().lower() for c in line.split(",")}
                    return {"ct", "mask"} <= cols
    except OSError:
        return False
    return False


def _classify(paths: list[str]) -> list[tuple[str, Path]]:
    out = []
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise UsageError(f"{raw}: no such file or directory")
        if p.is_dir() or (p.suffix.lower() == ".csv" and _is_scan_table(p)):
            out.append(("tree", p))
        elif p.name.lower().endswith(_IMAGE_SUFFIXES):
            raise UsageError(f"{raw}: an image, not a landmark file (give it with --ct or --mask)")
        else:
            out.append(("file", p))
    return out


def _check_image_arg(path: str | None, what: str) -> None:
    if path is None:
        return
    from alcpp_data.io.image import ImageReadError
    from alcpp_data.io.nifti import read_header

    try:
        read_header(path)
    except ImageReadError as exc:
        raise UsageError(f"--{what}: {exc}") from None


def run(args) -> int:
    from alcpp_data.labels.checker import check_tree, inspect_file
    from alcpp_data.labels.report import findings_document
    from alcpp_data.labels.sop import SopError, load_sop

    targets = _classify(args.paths)
    if (args.ct or args.mask) and (len(targets) != 1 or targets[0][0] != "file"):
        raise UsageError("--ct and --mask go with exactly one landmark file, not a tree or several files")
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    _check_image_arg(args.ct, "ct")
    _check_image_arg(args.mask, "mask")
    try:
        sop = load_sop(args.sop)
    except SopError as exc:
        raise UsageError(str(exc)) from None
    png = Path(args.png) if args.png else None
    draw = None
    if png is not None:
        from alcpp_data.qc.findings import draw_findings as draw

        try:
            png.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"--png {args.png}: cannot create the folder ({exc.strerror or exc})") from None
    table_out = sys.stderr if args.json == "-" else sys.stdout
    show_table = args.json != "-"
    reports, empty = [], []
    for kind, path in targets:
        if kind == "file":
            rep = inspect_file(path, ct_path=args.ct, mask_path=args.mask, label_map=args.label_map, sop=sop,
                               picture_dir=png, draw=draw)
            reports.append(rep)
            if show_table:
                _print_report(rep, Path.cwd(), args.verbose, table_out)
        else:
            found = 0
            for rep in check_tree(path, label_map=args.label_map, sop=sop, picture_dir=png, draw=draw, jobs=args.jobs,
                                  progress=not args.quiet):
                reports.append(rep)
                found += _is_landmark_report(rep)
                if show_table:
                    _print_report(rep, path if path.is_dir() else path.parent, args.verbose, table_out)
            if not found:
                empty.append(path)
    doc = findings_document(reports, sop)
    summary = doc["summary"]
    for path in empty:
        print(f"check-labels: {nothing_to_check(path)}", file=sys.stderr)
    failed = summary["errors"] > 0 or (args.strict and summary["warnings"] > 0) or bool(empty)
    summary["exit_status"] = 1 if failed else 0
    image_failed = bool(args.ct or args.mask) and any(f.rule == "image-unreadable" for r in reports for f in r.findings)
    if image_failed:
        summary["exit_status"] = 2
    try:
        emit_json(doc, args.json)
    except OSError as exc:
        raise UsageError(f"--json {args.json}: cannot write ({exc.strerror or exc})") from None
    for line in summary_lines(summary, png):
        print(line, file=sys.stderr if args.json == "-" else sys.stdout)
    return summary["exit_status"]


def _is_landmark_report(rep) -> bool:
    """A report on a landmark file, not on a search problem (an image with no landmarks, a bad table row).

    The checker gives every landmark file either its images or a reason why the image checks were skipped.
    """
    return bool(rep.skipped) or rep.ct is not None or rep.mask is not None or any(f.rule != "scan-files" for f in rep.findings)


_POINT_FILE_ENDINGS = (".mrk.json", ".fcsv")


def _point_files_by_other_names(root: Path, limit: int = 20000) -> list[Path]:
    """Slicer point files under ``root`` that a tree search does not take (names without ``_landmarks``)."""
    found, seen = [], 0
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            seen += 1
            if name.lower().endswith(_POINT_FILE_ENDINGS):
                found.append(Path(dirpath) / name)
        if seen > limit:
            break
    return found


def nothing_to_check(path: Path) -> str:
    """The line for a folder or scan table in which no landmark file was found: what was looked for."""
    from alcpp_data.io.verse import LANDMARK_SUFFIXES  # the names discovery and check_tree take

    if not path.is_dir():
        return (f"{path}: no landmark files to check: the scan table names none (its optional 'landmarks' column "
                f"gives each scan's .mrk.json, .fcsv or .csv file)")
    wanted = ", ".join(f"*{s}" for s in LANDMARK_SUFFIXES)
    line = f"{path}: no landmark files to check: looked for files named {wanted}"
    others = _point_files_by_other_names(path)
    if others:
        shown = ", ".join(str(p.relative_to(path)) for p in others[:2]) + (", ..." if len(others) > 2 else "")
        line += (f"; found {len(others)} point file{'s' if len(others) != 1 else ''} by other names ({shown}): "
                 f"give {'them' if len(others) != 1 else 'it'} as PATH, or rename to <scan>_landmarks.mrk.json")
    return line


# ----------------------------------------------------------------------------- printing


def _display_path(path: Path, root: Path) -> str:
    try:
        rel = os.path.relpath(path, root)
    except ValueError:
        return str(path)
    return rel if not rel.startswith("..") else str(path)


def _fmt_num(v: float, unit: str = "") -> str:
    if unit not in ("mm", "deg") and float(v).is_integer():
        return str(int(v))
    return f"{v:.1f}" if abs(v) < 1000 else f"{v:.3g}"


def value_vs_bound(d: dict) -> str:
    """``"-11.0 mm (allowed >= 2 mm)"`` from a finding's value, unit and bound."""
    value, unit, bound = d.get("value"), d.get("unit") or "", d.get("bound") or {}
    lo, hi = bound.get("min"), bound.get("max")
    if lo is not None and hi is not None:
        need = f"{lo:g} to {hi:g}" if lo < 0 else f"{lo:g}-{hi:g}"
    elif lo is not None:
        need = f">= {lo:g}"
    elif hi is not None:
        need = f"<= {hi:g}"
    else:
        need = ""
    if isinstance(value, (int, float)):
        text = f"{_fmt_num(float(value), unit)} {unit}".rstrip()
    elif value is not None:
        text = repr(value)
    else:
        text = ""
    if need:
        allowed = f"allowed {need} {unit}".rstrip()
        text = f"{text} ({allowed})" if text else allowed
    return text


def _wrap(text: str, indent: int) -> list[str]:
    return textwrap.wrap(text, width=WIDTH, initial_indent=" " * indent, subsequent_indent=" " * (indent + 2),
                         break_on_hyphens=False) or [" " * indent]


def format_report(rep, root: Path, verbose: bool = False) -> list[str]:
    """The lines printed for one file: a header, then findings grouped by vertebra (file-level first)."""
    errs, warns = rep.count("error"), rep.count("warning")
    if not rep.findings and not verbose:
        return []
    head = _display_path(rep.path, root)
    bits = []
    if rep.subject:
        bits.append(f"subject {rep.subject}")
    if rep.vertebrae:
        bits.append(f"{len(rep.vertebrae)} vertebra{'e' if len(rep.vertebrae) != 1 else ''}")
    counts = f"{errs} error{'s' if errs != 1 else ''}, {warns} warning{'s' if warns != 1 else ''}"
    lines = [f"{head}", f"  {'; '.join(bits + [counts]) if bits else counts}" + ("" if rep.findings else ": clean")]
    groups: dict[str, list] = {}
    for f in rep.findings:
        key = f.vertebra or "(file)"
        if f.subject and f.subject != rep.subject:
            key = f"{f.subject} {key}"
        groups.setdefault(key, []).append(f)
    for key, items in groups.items():
        lines.append(f"  {key}")
        for f in items:
            d = f.to_dict()
            what = [f"{f.severity.upper():<8}", f.rule]
            if f.landmark:
                what.append(f"[{f.landmark}]")
            vb = value_vs_bound(d)
            first = "    " + " ".join(what)
            if vb:
                first += f"  {vb}"
            lines.extend(_wrap(first.strip(), 4) if len(first) > WIDTH else [first])
            lines.extend(_wrap(f.message + (f" ({f.where})" if f.where else ""), 13))
            if f.hint:
                lines.extend(_wrap(f"-> {f.hint}", 13))
    return lines


def _print_report(rep, root: Path, verbose: bool, out) -> None:
    lines = format_report(rep, root, verbose)
    if not lines:
        return
    try:
        print("\n".join(lines), file=out)
        out.flush()
    except BrokenPipeError:  # `check-labels TREE | head`: stop printing, finish the work (and --json)
        output_closed(out)


def summary_lines(summary: dict, png: Path | None) -> list[str]:
    """The closing lines: what was checked, what was found, what was skipped and why."""
    n = summary["files"]
    found = (
        f"{summary['errors']} error{'s' if summary['errors'] != 1 else ''}, "
        f"{summary['warnings']} warning{'s' if summary['warnings'] != 1 else ''}, {summary['infos']} info"
    )
    lines = [
        f"checked {n} file{'s' if n != 1 else ''} ({summary['vertebrae']} vertebrae, {summary['points']} points): {found}; "
        f"{summary['files_with_errors']} file{'s' if summary['files_with_errors'] != 1 else ''} with errors, "
        f"{summary['files_clean']} clean"
    ]
    if summary["skipped"]:
        by_reason: dict[str, list[str]] = {}
        for s in summary["skipped"]:
            by_reason.setdefault(f"{s['reason']}, {s['files']} file{'s' if s['files'] != 1 else ''}", []).append(s["check"])
        for why, checks in by_reason.items():
            lines.extend(textwrap.wrap(f"skipped: {', '.join(checks)} ({why})", width=WIDTH, subsequent_indent="  "))
    if png is not None:
        lines.append(f"wrote {summary['pictures']} QC picture{'s' if summary['pictures'] != 1 else ''} to {png}")
    if summary.get("by_rule"):
        lines.extend(textwrap.wrap("by rule: " + ", ".join(f"{k} {v}" for k, v in summary["by_rule"].items()),
                                   width=WIDTH, subsequent_indent="  "))
    return lines
