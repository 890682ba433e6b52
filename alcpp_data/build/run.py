"""Scans -> samples -> shards: the dataset build, resumable, parallel, partitionable.

:func:`build_dataset` finds the scans under SRC, processes each one
(:func:`alcpp_data.build.scan_job.process_scan`: read CT and mask, check landmarks against the SOP,
crop every vertebra as :func:`alcpp_data.samples.vertebra.make_sample` does, map A-G into
its grid), writes one shard per scan plus a small record under ``.build/``,
and finally writes ``index.parquet`` and ``manifest.json``
(:func:`alcpp_data.build.finalize.finalize`).

With cores to spare (``--jobs 1`` on a multi-core machine), a scan's CT is
streamed: it inflates on a background thread while the mask is read, the
checks run, and each vertebra is sampled as soon as the CT slabs it reads are
in (:func:`alcpp_data.io.scan.read_scan` with ``stream_ct``). Worker processes that
fill the cores read each scan whole instead.

Guarantees:

* every file is written under a temporary name and renamed when complete; a
  record is written only after its shard, the manifest only after everything
  it lists: a build killed at any moment and rerun ends with the same bytes
  as an uninterrupted build;
* ``--jobs N`` gives byte-identical output to ``--jobs 1`` (each scan is
  processed independently and the index is sorted), and a streamed CT the
  same output as one read whole;
* a rerun with the same configuration reuses every scan whose record and
  inputs are unchanged;
* one bad scan never stops the others: it is skipped with a one-line reason
  that names the file, and listed in the manifest; a worker process that
  dies costs its scan one retry (:mod:`alcpp_data.build.workers`);
* SIGINT and SIGTERM stop the build cleanly (:class:`BuildInterrupted`):
  workers killed and reaped, the lock released, finished scans kept; and no
  worker outlives a build killed with SIGKILL, nor keeps its lock;
* the build deletes only files it wrote (:func:`alcpp_data.build.state.written_files`)
  and writes nothing outside OUT.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from alcpp_data.build.config import BuildConfig, BuildError, BuildInterrupted, config_difference, part_of
from alcpp_data.build.finalize import finalize
from alcpp_data.build.scan_job import _pooled_worker, _read_and_build, _skip
from alcpp_data.build.state import STATE_DIR, clean_temporaries, locked, reusable
from alcpp_data.build.workers import run_pool
from alcpp_data.io.atomic import temp_path
from alcpp_data.io.nifti import BufferPool
from alcpp_data.io.verse import Discovery, ScanRecord, find_scans
from alcpp_data.samples.trilinear import warm_up
from alcpp_data.shards.index import read_manifest

__all__ = ["BuildReport", "build_dataset", "progress_bar"]


@dataclass
class BuildReport:
    out: Path
    config_hash: str
    scans: int = 0
    reused: int = 0
    samples: int = 0
    per_split: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)
    problems: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    seconds: float = 0.0
    #: when no scan was built: what discovery looked for and what SRC holds (or why this part holds none)
    nothing_found: str | None = None

    @property
    def exit_status(self) -> int:
        if self.samples == 0:
            return 1
        return 3 if (self.skipped or self.problems) else 0


def progress_bar(total: int, enabled: bool, initial: int = 0):
    """Progress over scans on stderr: a bar on a terminal, a plain line every few seconds in a log."""
    from alcpp_data.io.progress import progress

    return progress(total=total, initial=initial, desc="build", unit="scan", enabled=enabled, leave=True)


def _sample_threads(workers: int) -> int:
    """Threads each worker builds a scan's samples with: the cores the workers leave idle, at most 4."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(4, cores // max(1, workers)))


def _run_scans(args: list, jobs: int, done: Callable[[dict], None], log: Callable[[str], None]) -> None:
    """Build every scan of ``args``: one after another in this process, or in ``jobs`` worker processes.

    In this process, scans inflate into buffers reused from one scan to the next (freed with the build).
    Tried and measured no faster here, so not kept: a two-thread pipeline inflating scan N+1 while
    building scan N (1.51x the decode floor against 1.39x, 8 interleaved rounds, before the CT was
    streamed), and writing scan N's files on a thread while scan N+1 streams (paired ratio 1.006-1.02,
    22 rounds).

    In workers (:func:`alcpp_data.build.workers.run_pool`), a worker that dies costs its scan one retry;
    a scan that kills its worker twice is skipped (not recorded: a rerun tries it again).
    """
    workers = min(jobs, len(args))
    threads = _sample_threads(workers)
    if args:
        warm_up()  # the resampling loops compiled (or loaded from numba's cache) once, before any fork
    if workers <= 1:
        buffers = BufferPool()
        for a in args:
            done(_read_and_build(a, buffers, threads))
        return

    def died(i: int, pid: int, reason: str) -> None:
        rec, out = args[i][0], args[i][3]
        clean_temporaries(out, pid)
        log(f"{rec.ct}: the worker process building this scan {reason}; building it again")

    def lost(i: int, reason: str) -> None:
        rec, cfg = args[i][0], args[i][1]
        done({"scan_id": rec.scan_id, "subject": rec.subject, "config_hash": cfg.digest(), "inputs": {},
              "rows": [], "notes": [], "findings": [], "files": {},
              "skipped": [_skip(rec, None, rec.ct, f"the worker process building this scan {reason}, twice; "
                                                   "a rerun tries it again")]})

    run_pool(args, functools.partial(_pooled_worker, threads=threads), workers, done, lost, died)


@contextlib.contextmanager
def _interruptible():
    """SIGINT and SIGTERM raise :class:`BuildInterrupted` (once; a second signal is ignored while the build
    stops its workers and releases the lock). Only in the main thread, where Python runs signal handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, _frame):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise BuildInterrupted(signum)

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def _discovery_id(disc: Discovery) -> str:
    return hashlib.sha256("\n".join(r.scan_id for r in disc.scans).encode()).hexdigest()[:16]


def _problem_part(path: str, count: int) -> int:
    from alcpp_data.io.verse import subject_of

    name = Path(path).name
    return part_of(subject_of(name.split("_landmarks")[0]), count)


def _check_arguments(src: str | os.PathLike, jobs: int, part: tuple[int, int] | None) -> None:
    if not Path(src).exists():
        raise BuildError(f"{src}: no such file or directory")
    if jobs < 1:
        raise BuildError(f"--jobs must be >= 1, got {jobs}")
    if part is not None and not (part[1] >= 1 and 1 <= part[0] <= part[1]):
        raise BuildError(f"--part must be I/N with 1 <= I <= N, got {part[0]}/{part[1]}")


def _check_out(out: Path, cfg: BuildConfig, cfg_hash: str, overwrite: bool) -> None:
    """Create ``out`` and prove it writable; refuse a dataset there built with another configuration."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / STATE_DIR).mkdir(exist_ok=True)
        probe = temp_path(out / STATE_DIR / "probe")
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise BuildError(f"{out}: cannot write to the output folder ({exc.strerror or exc})") from None
    if not (out / "manifest.json").is_file() or overwrite:
        return
    try:
        old = read_manifest(out)
    except (OSError, ValueError) as exc:
        raise BuildError(f"{out / 'manifest.json'}: unreadable ({exc}); use --overwrite to replace the dataset") from None
    if old.get("config_hash") != cfg_hash:
        raise BuildError(f"{out} was built with another configuration: {config_difference(old, cfg)}; "
                         "use another OUT or --overwrite")


def _find(src_p: Path, part: tuple[int, int] | None, log: Callable[[str], None]
          ) -> tuple[str, list[ScanRecord], list[tuple[str, str]], str | None]:
    """(discovery id, the scans of this part, the file problems of this part, why there are none), the problems
    logged."""
    disc = find_scans(src_p)
    scans = disc.scans
    problems = [(str(p), r) for p, r in disc.problems]
    if part is not None:
        scans = [r for r in scans if part_of(r.subject, part[1]) == part[0]]
        problems = [(p, r) for p, r in problems if _problem_part(p, part[1]) == part[0]]
    for p, r in problems:
        log(f"{p}: {r}")
    why = None
    if not scans:
        why = disc.hint or (f"part {part[0]}/{part[1]} holds none of the {len(disc.scans)} scans found "
                            "(parts go by subject)")
    return _discovery_id(disc), scans, problems, why


def _build_scans(out: Path, scans: list[ScanRecord], cfg: BuildConfig, cfg_hash: str, src_root: Path, jobs: int,
                 progress: bool, log: Callable[[str], None], records: dict[str, dict]) -> tuple[dict[str, dict], int]:
    """Every scan's record, reused or built now (skips logged as they happen), into ``records``, and how many
    were reused."""
    todo = []
    notes: list[str] = []
    for rec in scans:
        old = reusable(out, rec, cfg_hash, notes)
        if old is not None:
            records[rec.scan_id] = old
        else:
            todo.append(rec)
    for note in notes:
        log(note)
    reused = len(records)
    bar = progress_bar(len(scans), progress, initial=reused)

    def done(record: dict) -> None:
        records[record["scan_id"]] = record
        for s in record["skipped"]:
            log(f"{s['file'] or s['scan_id']}: {s['vertebra'] + ': ' if s['vertebra'] else ''}{s['reason']}")
        bar.update(1)
        bar.set_postfix(samples=sum(len(r["rows"]) for r in records.values()), refresh=False)

    try:
        _run_scans([(rec, cfg, src_root, out) for rec in todo], jobs, done, log)
    finally:
        bar.close()
    return records, reused


def build_dataset(
    src: str | os.PathLike,
    out: str | os.PathLike,
    cfg: BuildConfig = BuildConfig(),
    *,
    jobs: int = 1,
    part: tuple[int, int] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> BuildReport:
    """Build (or resume) a dataset from a VerSe tree or scan table.

    Parameters
    ----------
    src : VerSe tree (searched recursively), flat folder, or scan-table CSV
    out : dataset folder (created)
    cfg : the build configuration
    jobs : worker processes
    part : ``(i, n)`` builds only the scans of subjects in part i of n (1-based), for cluster arrays
    overwrite : replace a dataset in ``out`` that was built with another configuration
    progress : show a progress bar on stderr
    log : callable receiving one-line messages as skips happen (default: stderr)
    """
    t0 = time.perf_counter()
    _check_arguments(src, jobs, part)
    src_p = Path(src)
    src_root = src_p.resolve() if src_p.is_dir() else src_p.resolve().parent
    out = Path(out).resolve()
    cfg_hash = cfg.digest()
    _check_out(out, cfg, cfg_hash, overwrite)
    log = log or (lambda m: print(m, file=sys.stderr))
    records: dict = {}
    try:
        with _interruptible(), locked(out, log):
            clean_temporaries(out)
            disc_id, scans, problems, nothing_found = _find(src_p, part, log)
            records, reused = _build_scans(out, scans, cfg, cfg_hash, src_root, jobs, progress, log, records)
            try:
                manifest = finalize(out, [records[r.scan_id] for r in scans], cfg, source_root=src_root,
                                    discovery_id=disc_id, problems=problems, part=part, log=log)
            except OSError as exc:
                raise BuildError(
                    f"{exc.filename or out}: cannot write the dataset index/manifest ({exc.strerror or exc}); "
                    "finished scans are kept, rerun to complete"
                ) from None
    except BuildInterrupted as exc:
        raise BuildInterrupted(exc.signum, f"{out}: build interrupted by {signal.Signals(exc.signum).name} "
                               f"after {len(records)} scans; workers stopped, lock released; "
                               "rerun the same command to resume") from None
    return BuildReport(
        out=out, config_hash=cfg_hash, scans=len(scans), reused=reused, samples=manifest["counts"]["samples"],
        per_split=manifest["counts"]["samples_per_split"], skipped=manifest["skipped"], problems=manifest["problems"],
        notes=manifest["notes"], seconds=time.perf_counter() - t0, nothing_found=nothing_found,
    )
