"""``alcpp-data report PATH --out DIR``: one web page showing a whole data set or annotation tree.

PATH is a built data set (OUT of ``build``) or a source tree / scan table (as ``build``,
``check-labels`` and ``status`` find it). The work is done by :mod:`alcpp_data.report`; this module
parses arguments and prints. Exit status: 0 written, 2 usage error (PATH not reportable, a data set of
another format), 3 written but some inputs could not be shown (each named on stderr).
"""

from __future__ import annotations

import sys
from pathlib import Path

from alcpp_data.cli.common import UsageError, add_label_map


def register(sub) -> None:
    p = sub.add_parser(
        "report",
        help="write a web page (DIR/index.html) showing every sample or vertebra, its points and findings",
        description=(
            "Write DIR/index.html and its pictures: for a data set its summary, skip list, a gallery of every "
            "sample (filters by split, level, subject, finding), the SOP distances per level and the heatmap "
            "settings; for a source tree the annotation worklist, each vertebra's annotated or proposed points and "
            "the label checks' findings on their pictures. Opens from disk, no server or network. Pictures of an "
            "earlier report in DIR are reused when their content did not change."
        ),
    )
    p.add_argument("path", metavar="PATH", help="data set folder (OUT of build), source tree or scan-table CSV")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write index.html and its pictures into")
    p.add_argument("--open", action="store_true", help="open the page in the default browser when written")
    add_label_map(p, "numbering of a tree's mask labels")
    p.add_argument("--jobs", type=int, default=1, help="worker processes for a tree's checks (default 1)")
    p.add_argument("--sop", default=None, metavar="TOML", help="rules file (default: the repository's sop/landmarks.toml)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from alcpp_data.labels.sop import SopError, load_sop
    from alcpp_data.report.write import ReportError, write_report

    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    try:
        sop = load_sop(args.sop)
    except SopError as exc:
        raise UsageError(str(exc)) from None
    try:
        result = write_report(args.path, args.out, sop=sop, label_map=args.label_map, jobs=args.jobs,
                              progress=not args.quiet)
    except ReportError as exc:
        raise UsageError(str(exc)) from None
    for line in result.problems:
        print(f"report: {line}", file=sys.stderr)
    what = "samples" if result.kind == "dataset" else "vertebrae"
    print(f"wrote {result.index} ({result.items} {what}; pictures: {result.made} drawn, {result.reused} reused)")
    if args.open:
        import webbrowser

        if not webbrowser.open(Path(result.index).resolve().as_uri()):
            print(f"report: no browser could be started; open {result.index} yourself", file=sys.stderr)
    return 3 if result.problems else 0
