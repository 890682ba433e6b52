"""``alcpp-data predict CHECKPOINT CT --mask MASK --out PRED.mrk.json`` (one scan) or ``predict CHECKPOINT TREE``.

With ``--mask`` one scan is predicted into ``--out``; without it the second argument is a source tree
(or scan table, as ``build`` reads it) and every scan without a landmark file gets the model's landmarks
as a proposal beside its mask (``<scan id>_landmarks-proposed.mrk.json``), for an annotator to review.
"""

from __future__ import annotations

import sys
from pathlib import Path

from alcpp_data.cli.common import UsageError, add_label_map, parse_vertebra_list


def register(sub) -> None:
    p = sub.add_parser(
        "predict",
        help="predict A-G landmarks with a trained SPU-Net: one scan (Slicer markups, LPS), or proposals for every "
        "unannotated scan of a tree",
        description="One scan (with --mask and --out): crop each vertebra of the mask exactly as 'build' does (with "
        "the checkpoint's dataset configuration), run the net, and write one Slicer point list with labels "
        "<vertebra>-<letter> (LPS) plus a JSON file beside it with RAS positions and per-landmark confidence (heatmap "
        "peak height, clipped to [0, 1]). A tree (no --mask): every scan 'build' finds in TREE that has no landmark "
        "file gets <scan id>_landmarks-proposed.mrk.json beside its mask, in the format of 'propose' (descriptions "
        "say it is a model proposal and give each point's confidence); landmark files are never written over, a "
        "proposal already there is kept unless --replace-proposals, vertebrae touching the scan border are left out. "
        "Exit status: 0 all done, 3 some vertebrae or scans skipped, 1 nothing predicted, 2 usage error.",
    )
    p.add_argument("checkpoint", help="best.pt or last.pt of a training run")
    p.add_argument("ct", metavar="CT|TREE", help="CT (NIfTI file or DICOM series folder, HU) with --mask; without "
                   "--mask a source tree or scan table as 'build' reads it")
    p.add_argument("--mask", default=None, help="vertebra mask NIfTI on the CT's grid (one-scan mode)")
    p.add_argument("--vertebrae", default=None, help="comma-separated names, e.g. L1,L2 (default: every vertebra in the mask)")
    add_label_map(p, "numbering of the mask")
    p.add_argument("--out", default=None, metavar="PRED.mrk.json",
                   help="one-scan mode: markups file to write; PRED.json goes beside it")
    p.add_argument("--replace-proposals", "--redo", dest="replace_proposals", action="store_true",
                   help="tree mode: write over proposal files already there (never over landmark files); "
                        "--redo as in 'propose'")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.add_argument("--batch-size", type=int, default=2, help="vertebrae per forward pass (default 2)")
    p.add_argument("--decode", default="logparabola", choices=["logparabola", "parabola", "argmax"],
                   help="sub-voxel refinement of the heatmap maximum (default logparabola)")
    p.add_argument("--quiet", action="store_true", help="tree mode: no progress display")
    p.set_defaults(func=run)


def run(args) -> int:
    vertebrae = parse_vertebra_list(args.vertebrae)
    if args.mask is None:
        if args.out is not None:
            raise UsageError("--out is for one scan (with --mask); a tree's proposals go beside each scan's mask")
        return _run_tree(args, vertebrae)
    if args.out is None:
        raise UsageError("--out PRED.mrk.json is required with --mask (or give a tree without --mask)")
    if args.replace_proposals:
        raise UsageError("--replace-proposals is for tree mode (no --mask)")
    return _run_scan(args, vertebrae)


def _run_scan(args, vertebrae) -> int:
    from alcpp_data.io.markups import MarkupsError
    from alcpp_data.model.predict import PredictError, predict_scan, write_prediction
    from alcpp_data.model.runtime import TrainError

    if not str(args.out).endswith(".mrk.json"):
        raise UsageError(f"--out {args.out}: the prediction is a Slicer markups file; name it *.mrk.json")
    try:
        result = predict_scan(args.checkpoint, args.ct, args.mask, vertebrae=vertebrae, label_map=args.label_map,
                              device=args.device, batch_size=args.batch_size, method=args.decode)
    except (PredictError, TrainError) as exc:
        raise UsageError(str(exc)) from None
    for line in [*result.notes, *result.problems]:
        print(line, file=sys.stderr)
    if not result.vertebrae:
        print(f"{args.ct}: no vertebra predicted; nothing written", file=sys.stderr)
        return 1
    try:
        mrk, side = write_prediction(result, args.out)
    except (OSError, MarkupsError) as exc:
        raise UsageError(f"{args.out}: cannot write ({exc})") from None
    for v in result.vertebrae:
        conf = " ".join(f"{l}:{p:.2f}" for l, p in zip("ABCDEFG", v.confidence))
        print(f"{v.vertebra:>4}  confidence {conf}")
    print(f"wrote {mrk} ({7 * len(result.vertebrae)} points, LPS) and {side}")
    skipped = any("skipped" in p for p in result.problems)
    return 3 if skipped else 0


def _run_tree(args, vertebrae) -> int:
    from alcpp_data.model.predict import predict_tree
    from alcpp_data.model.runtime import TrainError

    src = Path(args.ct)
    if not (src.is_dir() or (src.is_file() and src.suffix.lower() == ".csv")):
        raise UsageError(f"{src}: without --mask the input must be a source tree (folder) or a .csv scan table; "
                         "for one scan give --mask MASK --out PRED.mrk.json")
    try:
        rep = predict_tree(args.checkpoint, src, vertebrae=vertebrae, label_map=args.label_map, device=args.device,
                           batch_size=args.batch_size, method=args.decode, replace=args.replace_proposals,
                           progress=not args.quiet)
    except TrainError as exc:
        raise UsageError(str(exc)) from None
    for line in rep.lines:
        print(line, file=sys.stderr)
    for path, reason in rep.failed:
        print(f"{path}: {reason}", file=sys.stderr)
    for scan_id, path in rep.kept:
        print(f"{path}: a proposal is already there; kept (--replace-proposals to write over it)", file=sys.stderr)
    for scan_id, path, n in rep.written:
        print(f"wrote {path} ({n} vertebrae, {7 * n} points, LPS)")
    if not rep.scans:
        print(f"{src}: no scans found{'; ' + rep.hint if rep.hint else ''}", file=sys.stderr)
        return 1
    print(f"{src}: {len(rep.written)} proposals written, {len(rep.kept)} kept, {len(rep.annotated)} scans already "
          f"annotated (left alone), {len(rep.failed)} problems")
    if rep.failed and not rep.written:
        return 1
    partial = rep.failed or any("not proposed" in line or "skipped" in line for line in rep.lines)
    return 3 if partial else 0
