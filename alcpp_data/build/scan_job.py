"""One scan's part of the build: read it, check its landmarks, sample every vertebra, write its shard(s) and record.

:func:`process_scan` is the work itself; :func:`_read_and_build` and :func:`_pooled_worker` are how the build
runs it (in the build's process or in a worker process), and :func:`_worker` makes sure that one bad scan, or a
bug, only ever loses that scan.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from alcpp_data.anatomy.landmarks import LETTERS, landmark_table
from alcpp_data.anatomy.vertebrae import VERSE_NAMES, name_of, sort_key
from alcpp_data.build.config import BuildConfig
from alcpp_data.build.state import claim, fingerprint, record_path
from alcpp_data.geometry import box_touches_border
from alcpp_data.io.markups import MarkupsError, read_points, write_json_atomic
from alcpp_data.io.names import checked_id
from alcpp_data.io.nifti import BufferPool
from alcpp_data.io.scan import Scan, ScanError, foreign_labels_note, read_scan
from alcpp_data.io.verse import CentroidError, ScanRecord, read_centroids
from alcpp_data.samples.heatmaps import gaussian_heatmaps
from alcpp_data.samples.vertebra import map_points, plan_sample, points_inside, render_quantized, source_bounds
from alcpp_data.shards.format import RowWriter, write_npy_atomic

__all__ = ["process_scan"]

_NON_VERTEBRA = {26: "sacrum", 27: "coccyx"}


class _Todo(NamedTuple):
    """A vertebra that passed every check needing no sample: what building it needs."""

    name: str
    label: int
    box_slices: tuple
    partial: bool
    points: np.ndarray | None
    has: bool


def _rel(path: Path | None, root: Path) -> str:
    if path is None:
        return ""
    return os.path.relpath(path, root)


def _skip(rec: ScanRecord, vertebra: str | None, file: Path | None, reason: str, findings=()) -> dict:
    return {
        "scan_id": rec.scan_id,
        "subject": rec.subject,
        "vertebra": vertebra,
        "file": str(file) if file is not None else None,
        "reason": reason,
        "findings": list(findings),
    }


def _new_record(rec: ScanRecord, cfg: BuildConfig) -> dict:
    return {
        "scan_id": rec.scan_id,
        "subject": rec.subject,
        "config_hash": cfg.digest(),
        "inputs": fingerprint([rec.ct, rec.mask, rec.landmarks, rec.centroids]),
        "rows": [],
        "skipped": [],
        "notes": [],
        "findings": [],
        "files": {},
    }


def _check_landmarks(pf, ct, mask, affine, subject, cfg, slices) -> tuple[dict[str | None, list[dict]], list[dict]]:
    """Run the SOP checks: ({vertebra: blocking findings}, all findings as dicts)."""
    from alcpp_data.labels.engine import check_points

    findings = check_points(pf, ct=ct, mask=mask, affine_ras=affine, subject=subject, slices=slices)
    blocking: dict[str | None, list[dict]] = {}
    all_f = []
    for f in findings:
        d = f.to_dict()
        all_f.append(d)
        if d["severity"] == "error" or (cfg.sop_warnings_fail and d["severity"] == "warning"):
            blocking.setdefault(d.get("vertebra"), []).append(d)
    return blocking, all_f


def _read_for(rec: ScanRecord, cfg: BuildConfig, buffers: BufferPool | None = None, taken: list | None = None,
              stream_ct: bool = False) -> "Scan | ScanError | None":
    """The scan's CT and mask, or the ScanError naming the bad file, or None when the scan has no mask.

    ``stream_ct``: the CT may still be inflating when this returns (see :func:`read_scan`).
    """
    if rec.mask is None:
        return None
    try:
        return read_scan(rec.ct, rec.mask, cfg.label_map, buffers=buffers, taken=taken, stream_ct=stream_ct)
    except ScanError as exc:
        return exc


def _scan_or_skip(rec: ScanRecord, cfg: BuildConfig, scan: "Scan | ScanError | None", skipped: list) -> Scan | None:
    """The scan read (here when ``scan`` is None), or None with the reason it cannot be used added to ``skipped``."""
    if rec.mask is None:
        skipped.append(_skip(rec, None, rec.ct, "no vertebra mask found beside this CT (expected ..._seg-vert_msk.nii.gz)"))
        return None
    if scan is None:
        scan = _read_for(rec, cfg)
    if isinstance(scan, ScanError):
        skipped.append(_skip(rec, None, scan.file, scan.reason))
        return None
    return scan


def _landmarks(rec: ScanRecord, cfg: BuildConfig, scan: Scan, present: dict[str, int], record: dict
               ) -> tuple[dict[str, np.ndarray], dict[str | None, list[dict]]]:
    """The scan's landmarks by vertebra and the findings blocking each (None: the whole scan).

    Adds the SOP findings to ``record``, a note when the landmark file is unusable, and a skip for each
    vertebra the file names but the mask does not hold.
    """
    table: dict[str, np.ndarray] = {}
    blocking: dict[str | None, list[dict]] = {}
    if rec.landmarks is None:
        return table, blocking
    try:
        pf = read_points(rec.landmarks)
    except MarkupsError as exc:
        reason = f"landmark file unusable ({exc.rule}): {exc.reason}"
        blocking[None] = [{"rule": exc.rule, "severity": "error", "message": exc.reason, "file": str(rec.landmarks)}]
        record["notes"].append(f"{rec.landmarks}: {reason}")
        return table, blocking
    table = landmark_table(pf, subject=rec.subject if pf.format == "csv" else None)
    blocking, record["findings"] = _check_landmarks(pf, scan.ct, scan.mask, scan.ct.affine_ras, rec.subject, cfg,
                                                    scan.slices)
    for name in table:
        if name not in present:
            record["skipped"].append(
                _skip(rec, name, rec.landmarks, f"the landmark file names {name}, which the mask does not hold"))
    return table, blocking


def _centroids(rec: ScanRecord, scan: Scan, notes: list[str]) -> dict[int, np.ndarray]:
    """The scan's VerSe body centroids (RAS mm) by label; notes for an unreadable file or a centroid off its label."""
    centroids: dict[int, np.ndarray] = {}
    if rec.centroids is None:
        return centroids
    affine, shape, mask = scan.ct.affine_ras, scan.ct.array.shape, scan.mask
    cnotes: list[str] = []
    try:
        centroids = read_centroids(rec.centroids, affine, shape, notes=cnotes)
    except CentroidError as exc:
        notes.append(str(exc))
    notes.extend(cnotes)
    for label, c in centroids.items():
        if label in scan.slices:
            ijk = np.rint(np.linalg.solve(affine, np.append(c, 1.0))[:3]).astype(int)
            inside = np.all(ijk >= 0) and np.all(ijk < shape) and mask[tuple(ijk)] == label
            if not inside:
                notes.append(
                    f"{rec.centroids}: centroid of {name_of(label) if label in VERSE_NAMES else label} lies outside its "
                    "mask label (is the direction header right?)"
                )
    return centroids


def _decide(rec: ScanRecord, cfg: BuildConfig, scan: Scan, name: str, label: int, table: dict[str, np.ndarray],
            blockers: list[dict]) -> "dict | _Todo":
    """One vertebra's fate from the checks that need no sample: a skip, or what building it needs."""
    if label in _NON_VERTEBRA:
        return _skip(rec, name, rec.mask, f"{_NON_VERTEBRA[label]}: landmarks A-G are not defined for it")
    box_slices = scan.slices[label]
    partial = box_touches_border(box_slices, scan.mask.shape)
    if partial and not cfg.keep_partial:
        return _skip(rec, name, rec.mask, "vertebra touches the scan border (partial); use --keep-partial to keep it")
    points = table.get(name)
    has = points is not None and bool(np.all(np.isfinite(points)))
    if blockers:
        rules = ", ".join(sorted({b["rule"] for b in blockers}))
        return _skip(rec, name, rec.landmarks, f"label check failed ({rules})", blockers)
    if not has:
        if points is not None:
            missing = [LETTERS[i] for i in range(7) if not np.all(np.isfinite(points[i]))]
            reason = f"landmarks {', '.join(missing)} missing"
            if not cfg.allow_unlabelled:
                return _skip(rec, name, rec.landmarks, reason)
        elif not cfg.allow_unlabelled:
            why = "no landmark file" if rec.landmarks is None else "no landmarks for this vertebra"
            return _skip(rec, name, rec.landmarks or rec.ct, f"{why}; use --allow-unlabelled to keep it")
    return _Todo(name, label, box_slices, partial, points, has)


def _render_samples(shard: np.ndarray, ct: np.ndarray, affine: np.ndarray, plans: Sequence, cfg: BuildConfig,
                    threads: int, ready: Callable[[int], None] | None = None,
                    done: Callable[[int], None] | None = None) -> list[int]:
    """Render every plan's quantised image straight into its row of ``shard`` ((n, *shape) uint16) on up to
    ``threads`` threads; return each row's count of voxels that are not finite.

    ``ready(stop)`` blocks until the CT's slabs ``[..., :stop]`` are read (a CT still inflating): the
    samples are then built in the order their voxels arrive, each as soon as its slabs are in.
    ``done(i)`` is called (on the thread that built it) once row ``i`` is complete.
    """
    stops = [int(np.clip(source_bounds(affine, p.affine_ras, p.shape)[1][2], 0, ct.shape[2])) for p in plans]
    bad = [0] * len(plans)

    def one(i: int) -> None:
        if ready is not None:
            ready(stops[i])
        bad[i] = render_quantized(ct, affine, plans[i], window_hu=cfg.window_hu, window_order=cfg.window_order,
                                  out=shard[i])[1]
        if done is not None:
            done(i)

    order = sorted(range(len(plans)), key=stops.__getitem__)
    if threads <= 1 or len(plans) <= 1:
        for i in order:
            one(i)
    else:
        with ThreadPoolExecutor(max_workers=min(threads, len(plans)), thread_name_prefix="alcpp-sample") as pool:
            list(pool.map(one, order))
    return bad


def _landmarks_in_sample(rec: ScanRecord, cfg: BuildConfig, d: _Todo, sample_affine: np.ndarray
                         ) -> "tuple[np.ndarray, np.ndarray] | dict":
    """The vertebra's landmarks as (sample indices, RAS mm), NaN when it has none; a skip when one falls outside."""
    if not d.has:
        return np.full((7, 3), np.nan), np.full((7, 3), np.nan)
    ijk = map_points(d.points, sample_affine)
    inside = points_inside(ijk, cfg.shape)
    if not np.all(inside):
        out_letters = ", ".join(LETTERS[i] for i in np.flatnonzero(~inside))
        return _skip(rec, d.name, rec.landmarks, f"landmark {out_letters} lies outside the vertebra's crop box (grow --margin-mm?)")
    return ijk, np.asarray(d.points, dtype=np.float64)


def _row(rec: ScanRecord, d: _Todo, ijk: np.ndarray, ras: np.ndarray, sample_affine: np.ndarray, box,
         centroid: np.ndarray | None, scan: Scan, src_root: Path, shard_row: int) -> dict:
    """The sample's index row (all but the shard columns, filled once the shard is written)."""
    affine, shape = scan.ct.affine_ras, scan.ct.array.shape
    return {
        "sample_id": f"{rec.scan_id}_{d.name}",
        "subject": rec.subject,
        "scan_id": rec.scan_id,
        "vertebra": d.name,
        "vertebra_label": int(d.label),
        "has_landmarks": bool(d.has),
        "landmarks_ijk": [float(v) for v in np.asarray(ijk).reshape(-1)],
        "landmarks_ras_mm": [float(v) for v in ras.reshape(-1)],
        "affine_ras": [float(v) for v in sample_affine.reshape(-1)],
        "spacing_mm": [float(v) for v in np.linalg.norm(sample_affine[:3, :3], axis=0)],
        "box_lo_ras_mm": [float(v) for v in box.lo_ras_mm],
        "box_hi_ras_mm": [float(v) for v in box.hi_ras_mm],
        "partial": bool(d.partial),
        "centroid_ras_mm": [float(v) for v in (centroid if centroid is not None else np.full(3, np.nan))],
        "source_ct": _rel(rec.ct, src_root),
        "source_mask": _rel(rec.mask, src_root),
        "source_landmarks": _rel(rec.landmarks, src_root),
        "source_shape": [int(s) for s in shape],
        "source_affine_ras": [float(v) for v in affine.reshape(-1)],
        "shard_row": shard_row,
    }


def _shard_names(rec: ScanRecord, cfg: BuildConfig) -> tuple[str, str]:
    """The scan's shard and dense-heatmap shard names (relative to OUT; the second is '' without dense heatmaps)."""
    shard_rel = f"shards/{checked_id(rec.scan_id)}.npy"  # guard: discovery refuses ids that are not safe file names
    return shard_rel, (f"shards/{rec.scan_id}.heatmaps.npy" if cfg.heatmaps == "dense" else "")


def _assemble(rec: ScanRecord, cfg: BuildConfig, scan: Scan, src_root: Path, out_root: Path, decided: list,
              threads: int, centroids: dict[int, np.ndarray], skipped: list
              ) -> tuple[np.ndarray | None, "RowWriter | OSError | None", list, list]:
    """Build the scan's samples: (the uint16 shard array, its writer, index rows, dense heatmaps), in
    vertebra order; every skip added to ``skipped``, in vertebra order.

    A vertebra whose landmarks fall outside its crop box is skipped before its sample is rendered; one
    whose sample holds non-finite values after. Each row goes to the shard's temporary file as soon as it
    is rendered (:class:`RowWriter`); the writer is the OSError that stopped it, if one did.
    """
    fate: list = []  # per entry of decided: a skip, or (todo, plan, ijk, ras)
    for d in decided:
        if isinstance(d, dict):
            fate.append(d)
            continue
        plan = plan_sample(scan.mask, scan.ct.affine_ras, d.label, margin_mm=cfg.margin_mm, shape=cfg.shape,
                           slices=d.box_slices)
        coords = _landmarks_in_sample(rec, cfg, d, plan.affine_ras)
        fate.append(coords if isinstance(coords, dict) else (d, plan, *coords))
    todo = [f for f in fate if not isinstance(f, dict)]
    shard = np.empty((len(todo), *cfg.shape), dtype=np.uint16)
    writer: RowWriter | OSError | None = None
    if todo:
        shard_rel, heat_rel = _shard_names(rec, cfg)
        try:
            claim(out_root, rec.scan_id, [shard_rel] + ([heat_rel] if heat_rel else []))  # the files are the build's
            writer = RowWriter(out_root / shard_rel, shard)
        except OSError as exc:
            writer = exc
    try:
        bad = _render_samples(shard, scan.ct.array, scan.ct.affine_ras, [f[1] for f in todo], cfg, threads,
                              scan.ct_ready, writer.put if isinstance(writer, RowWriter) else None)
        scan.ct_ready()  # a CT cut short after the last vertebra is still refused, as when read whole
    except BaseException:
        if isinstance(writer, RowWriter):
            writer.abort()
        raise
    nan_skip = {id(f): _skip(rec, f[0].name, rec.ct, "the CT holds NaN or infinite values inside this vertebra's box")
                for f, n in zip(todo, bad) if n}
    if nan_skip:  # rare: drop those rows (a copy of the rest)
        shard = shard[[i for i, n in enumerate(bad) if not n]]
    rows, heat = [], []
    for f in fate:
        if isinstance(f, dict) or id(f) in nan_skip:
            skipped.append(nan_skip.get(id(f), f))
            continue
        d, plan, ijk, ras = f
        if cfg.heatmaps == "dense":
            heat.append(gaussian_heatmaps(ijk, cfg.shape, cfg.sigma, cfg.heatmap_norm))
        rows.append(_row(rec, d, ijk, ras, plan.affine_ras, plan.box, centroids.get(d.label), scan, src_root, len(rows)))
    return (shard if rows else None), writer, rows, heat


def _write_shards(rec: ScanRecord, cfg: BuildConfig, out_root: Path, shard: np.ndarray | None,
                  writer: "RowWriter | OSError | None", heat: list, rows: list[dict], record: dict) -> list[dict]:
    """Finish the scan's shard (and write its dense heatmap shard) into ``record["files"]``; the rows, now
    naming their shard.

    A write that fails leaves nothing behind, returns no rows, and marks the record for a retry.
    """
    if shard is None:
        if isinstance(writer, RowWriter):
            writer.abort()  # every row was dropped
        return rows
    shard_rel, heat_rel = _shard_names(rec, cfg)
    try:
        if isinstance(writer, OSError):
            raise writer
        if shard is writer.array:
            digest, size = writer.commit()
        else:  # rows were dropped after they were written: the rows kept, written whole
            writer.abort()
            digest, size = write_npy_atomic(out_root / shard_rel, shard)
        record["files"][shard_rel] = {"sha256": digest, "bytes": size}
        if heat:
            digest, size = write_npy_atomic(out_root / heat_rel, np.stack(heat))
            record["files"][heat_rel] = {"sha256": digest, "bytes": size}
    except OSError as exc:
        # Nothing half-written stays behind (temporary names are removed); the scan is reported.
        for rel in record["files"]:
            (out_root / rel).unlink(missing_ok=True)
        record["files"] = {}
        where = exc.filename or (out_root / shard_rel)
        record["skipped"].append(
            _skip(rec, None, Path(str(where)), f"cannot write shard ({exc.strerror or exc}); {len(rows)} samples lost"))
        record["retry"] = True  # not a property of the inputs: a rerun tries again
        return []
    for r in rows:
        r["shard"] = shard_rel
        r["heatmap_shard"] = heat_rel
    return rows


def process_scan(
    rec: ScanRecord, cfg: BuildConfig, src_root: Path, out_root: Path, *, scan: "Scan | ScanError | None" = None,
    threads: int = 1,
) -> dict:
    """Build every vertebra of one scan; write its shard(s); return its record (never raises for bad input).

    ``scan`` is the scan as already read by :func:`read_scan` (or the ScanError it raised); without it
    the scan is read here. ``threads``: threads that build the scan's samples side by side.
    """
    t0 = time.perf_counter()
    record = _new_record(rec, cfg)
    scan = _scan_or_skip(rec, cfg, scan, record["skipped"])
    if scan is None:
        return record
    record["notes"].extend(scan.notes)  # what the readers accepted with a note (qform/sform apart, ...)
    note = foreign_labels_note(rec.mask, scan.slices, cfg.label_map)
    if note:
        record["notes"].append(note)
    present = {name_of(l): l for l in scan.slices if l in VERSE_NAMES}
    table, blocking = _landmarks(rec, cfg, scan, present, record)
    centroids = _centroids(rec, scan, record["notes"])
    # Which vertebrae to build: the checks that need no sample come first, in vertebra order.
    decided = [_decide(rec, cfg, scan, name, label, table, blocking.get(None, []) + blocking.get(name, []))
               for name, label in sorted(present.items(), key=lambda kv: sort_key(kv[1]))]
    # The samples themselves, on ``threads`` threads (the resampling loops release the GIL).
    try:
        shard, writer, rows, heat = _assemble(rec, cfg, scan, src_root, out_root, decided, threads, centroids,
                                              record["skipped"])
    except ScanError as exc:  # the CT's voxels, read while the samples were built, are unreadable
        return {**record, "rows": [], "skipped": [_skip(rec, None, exc.file, exc.reason)], "notes": [], "findings": [],
                "files": {}}
    record["rows"] = _write_shards(rec, cfg, out_root, shard, writer, heat, rows, record)
    record["seconds"] = round(time.perf_counter() - t0, 3)
    return record


# ----------------------------------------------------------------------------- running it, one bad scan at a time


def _read_safe(args, buffers: BufferPool, taken: list, stream_ct: bool) -> "Scan | ScanError | Exception | None":
    rec, cfg = args[0], args[1]
    try:
        return _read_for(rec, cfg, buffers, taken, stream_ct=stream_ct)
    except Exception as exc:  # reported by _worker, like any other unexpected error
        return exc


def _read_and_build(args, buffers: BufferPool, threads: int = 1) -> dict:
    """Read one scan into ``buffers``, build it, write its record, and hand the buffers back.

    With ``threads`` > 1 (cores to spare), the CT inflates on a background thread while the mask is read
    and the samples are built, ``threads`` at a time, as the CT's slabs arrive. With one, the scan is read
    whole first: where worker processes already fill the cores, streaming only adds thread switching
    (10 % slower at ``--jobs 2`` on 2 cores, bench/README.md).
    """
    taken: list = []
    scan = None
    try:
        scan = _read_safe(args, buffers, taken, stream_ct=threads > 1)
        return _worker(args, scan, threads)
    finally:
        if isinstance(scan, Scan):
            scan.close()  # the CT's reader may still be writing into a buffer
        for buf in taken:
            buffers.give(buf)


_PROCESS_BUFFERS: BufferPool | None = None  # a worker process's pool, kept from one scan to the next


def _pooled_worker(args, threads: int = 1) -> dict:
    """A worker process's task: :func:`_read_and_build` with this process's buffer pool."""
    global _PROCESS_BUFFERS
    if _PROCESS_BUFFERS is None:
        _PROCESS_BUFFERS = BufferPool()
    return _read_and_build(args, _PROCESS_BUFFERS, threads)


# The functions that read one input each: the innermost of them on an error's traceback names the file to blame.
_READERS = {"_landmarks": "landmarks", "read_points": "landmarks", "_centroids": "centroids",
            "read_centroids": "centroids", "_mask_and_boxes": "mask", "read_mask": "mask", "load_mask": "mask"}


def _failed_input(rec: ScanRecord, exc: BaseException) -> Path:
    """The input file an unexpected error arose in (landmarks, centroids, mask), else the CT."""
    import traceback

    for frame in reversed(traceback.extract_tb(exc.__traceback__)):
        kind = _READERS.get(frame.name)
        if kind is not None and getattr(rec, kind) is not None:
            return getattr(rec, kind)
    return rec.ct


def _worker(args, scan: "Scan | ScanError | Exception | None", threads: int = 1) -> dict:
    """Build one scan already read (or the error reading it raised) and write its record; never raises."""
    rec, cfg, src_root, out_root = args
    try:
        if isinstance(scan, Exception) and not isinstance(scan, ScanError):
            raise scan
        record = process_scan(rec, cfg, src_root, out_root, scan=scan, threads=threads)
    except Exception as exc:  # a bug or an unforeseen input must not take the other scans down
        record = {
            "scan_id": rec.scan_id, "subject": rec.subject, "config_hash": cfg.digest(), "inputs": {},
            "rows": [], "notes": [], "findings": [], "files": {},
            "skipped": [_skip(rec, None, _failed_input(rec, exc),
                              f"unexpected error ({type(exc).__name__}: {exc}); please report it")],
        }
        return record  # not recorded: a rerun tries this scan again
    if record.pop("retry", False):
        return record
    try:
        write_json_atomic(record_path(out_root, rec.scan_id), record, indent=None, allow_nan=True)
    except OSError as exc:
        record["notes"].append(f"{record_path(out_root, rec.scan_id)}: cannot write build record ({exc.strerror or exc}); "
                               "a rerun will build this scan again")
    return record
