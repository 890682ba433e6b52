"""``alcpp-data build SRC OUT``: VerSe tree (or scan table) -> dataset folder."""

from __future__ import annotations

import sys
from collections import Counter

from alcpp_data.cli.common import UsageError, add_label_map


def _fractions(value: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(v) for v in value.split(","))
    except ValueError:
        raise UsageError(f"--split {value!r}: expected three numbers like 0.6,0.2,0.2") from None
    if len(parts) != 3:
        raise UsageError(f"--split {value!r}: expected three numbers like 0.6,0.2,0.2")
    return parts  # type: ignore[return-value]


def _shape(value: str) -> tuple[int, int, int]:
    try:
        shape = tuple(int(v) for v in value.lower().replace("x", ",").split(","))
    except ValueError:
        raise UsageError(f"--shape {value!r}: expected three sizes like 72,128,128") from None
    if len(shape) != 3 or min(shape) < 2:
        raise UsageError(f"--shape {value!r}: expected three sizes >= 2 like 72,128,128")
    return shape  # type: ignore[return-value]


def _part(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        i, n = (int(v) for v in value.split("/"))
    except ValueError:
        raise UsageError(f"--part {value!r}: expected I/N, e.g. 2/8") from None
    return i, n


def register(sub) -> None:
    p = sub.add_parser(
        "build",
        help="crop, window and resize every vertebra; write shards, index and manifest",
        description="Build a landmark dataset from a VerSe tree (searched recursively), a flat folder of "
        "<name>.nii.gz + <name>_seg.nii.gz, or a CSV scan table (subject,ct,mask[,landmarks]). "
        "Exit status: 0 all used, 3 some skipped, 1 nothing built, 2 usage error, 130 / 143 stopped by SIGINT / "
        "SIGTERM (rerun to resume).",
    )
    p.add_argument("src", help="VerSe tree, flat folder or scan-table CSV")
    p.add_argument("out", help="dataset folder to write (resumed when it holds the same configuration)")
    p.add_argument("--jobs", type=int, default=1,
                   help="worker processes (default 1; each reads a scan's mask on a second thread while it inflates the CT)")
    p.add_argument("--shape", default="72,128,128",
                   help="sample shape along S, P, L (default 72,128,128 as in the paper; smaller for quick experiments)")
    p.add_argument("--sigma", type=float, default=2.0, help="heatmap sigma in output voxels (default 2.0)")
    p.add_argument("--margin-mm", type=float, default=4.0, help="box margin around the vertebra mask (default 4 mm)")
    p.add_argument("--heatmap-norm", choices=["density", "peak"], default="density",
                   help="density: eq. 3 of the paper (default); peak: Gaussian scaled to peak 1")
    p.add_argument("--heatmaps", choices=["render", "dense"], default="render",
                   help="render: the reader renders targets from coordinates (default); dense: also store float32 heatmaps")
    p.add_argument("--window-order", choices=["after", "before"], default="after",
                   help="after: window the resampled sample (default); before: window the source CT, then resample")
    p.add_argument("--split", default="0.6,0.2,0.2", help="train,val,test fractions by subject (default 0.6,0.2,0.2)")
    p.add_argument("--seed", type=int, default=0, help="split seed (default 0)")
    add_label_map(p, "numbering of the vertebra masks")
    p.add_argument("--allow-unlabelled", action="store_true", help="keep vertebrae without landmarks (has_landmarks=False)")
    p.add_argument("--keep-partial", action="store_true", help="keep vertebrae whose mask touches the scan border")
    p.add_argument("--sop-warnings-fail", action="store_true", help="leave out vertebrae with label-check warnings too")
    p.add_argument("--part", default=None, metavar="I/N", help="build only part I of N (by subject), for cluster arrays")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset in OUT built with another configuration")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from alcpp_data.build.config import BuildConfig, BuildError, BuildInterrupted
    from alcpp_data.build.run import build_dataset

    try:
        cfg = BuildConfig(
            shape=_shape(args.shape),
            margin_mm=args.margin_mm,
            sigma=args.sigma,
            heatmap_norm=args.heatmap_norm,
            heatmaps=args.heatmaps,
            split=_fractions(args.split),
            seed=args.seed,
            allow_unlabelled=args.allow_unlabelled,
            keep_partial=args.keep_partial,
            label_map=args.label_map,
            sop_warnings_fail=args.sop_warnings_fail,
            window_order=args.window_order,
        )
        report = build_dataset(
            args.src, args.out, cfg, jobs=args.jobs, part=_part(args.part), overwrite=args.overwrite, progress=not args.quiet
        )
    except BuildError as exc:
        raise UsageError(str(exc)) from None
    except BuildInterrupted as exc:  # workers stopped and the lock released; finished scans are kept
        print(f"alcpp-data build: {exc}", file=sys.stderr)
        return 128 + exc.signum
    if report.scans == 0:  # say what was looked for and what SRC holds instead of "built 0 samples from 0 scans"
        print(f"alcpp-data build: nothing to build in {args.src}: {report.nothing_found}", file=sys.stderr)
        return 1
    split = ", ".join(f"{k} {v}" for k, v in report.per_split.items())
    print(f"built {report.samples} samples ({split}) from {report.scans} scans "
          f"({report.reused} reused) in {report.seconds:.1f} s -> {report.out}")
    if report.skipped:
        reasons = Counter(s["reason"].split(" (")[0].split(";")[0] for s in report.skipped)
        print(f"skipped {len(report.skipped)} vertebrae/scans (details above and in manifest.json):")
        for reason, n in reasons.most_common(8):
            print(f"  {n:4d}  {reason}")
    if report.problems:
        print(f"{len(report.problems)} file problems found while searching SRC (listed above)")
    for note in report.notes[:10]:
        print(f"note: {note}", file=sys.stderr)
    print(f"config hash {report.config_hash}; exit status {report.exit_status}")
    return report.exit_status
