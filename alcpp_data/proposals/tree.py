"""Tree mode of ``propose``: a proposal beside the mask of every scan of a tree that has no landmark file yet.

Scans are found exactly as ``build`` finds them (:func:`alcpp_data.io.verse.find_scans`: the VerSe
layout, flat folders, a scan table). For each scan with a vertebra mask and no landmark file,
``<scan id>_landmarks-proposed.mrk.json`` (:data:`alcpp_data.proposals.PROPOSAL_SUFFIX`) is written
beside the mask, atomically. The rules:

* an annotator's file is never touched: a scan with a landmark file is left alone, and the only
  file ever written is the proposal's own name, which no reader takes for a landmark file
  (discovery looks for :data:`alcpp_data.io.verse.LANDMARK_SUFFIXES` only);
* a scan that already has a proposal keeps it (a rerun resumes where the last one stopped);
  ``redo=True`` writes the proposals again (still only for scans without a landmark file);
* one bad scan costs only that scan: its outcome says why, naming the file; the others go on;
* ``jobs > 1`` proposes scans in worker processes; a worker that dies costs the scans it had not
  finished (a rerun proposes them).

A proposal becomes ground truth only when an annotator has reviewed it in 3D Slicer and saved
it as ``<scan id>_landmarks.mrk.json`` (:func:`landmark_target`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from alcpp_data.anatomy.landmarks import format_label
from alcpp_data.io.names import checked_id
from alcpp_data.io.verse import LANDMARK_SUFFIXES, ScanRecord, find_scans
from alcpp_data.proposals import PROPOSAL_SUFFIX

__all__ = ["OUTCOMES", "ScanOutcome", "TreeReport", "has_landmarks", "landmark_target", "outcome_lines",
           "propose_one", "propose_tree", "proposal_path"]

#: What happened to one scan, in the order the summary lists them.
OUTCOMES = ("written", "refreshed", "kept", "annotated", "no mask", "nothing proposed", "failed")


def proposal_file(scan_id: str, mask_path) -> Path:
    """``<scan id>_landmarks-proposed.mrk.json`` beside the mask: the one rule ``propose`` and ``predict`` share."""
    return Path(mask_path).parent / f"{checked_id(scan_id)}{PROPOSAL_SUFFIX}"


def proposal_path(rec: ScanRecord) -> Path | None:
    """Where the proposal of ``rec`` lives: ``<scan id>_landmarks-proposed.mrk.json`` beside its mask (None: no mask)."""
    if rec.mask is None:
        return None
    return proposal_file(rec.scan_id, rec.mask)


def landmark_target(rec: ScanRecord) -> Path | None:
    """The name an annotator saves the reviewed proposal under, so that ``build`` finds it.

    The VerSe layout and flat folders: ``<scan id>_landmarks.mrk.json`` beside the mask (discovery
    looks there). A scan table: the file its ``landmarks`` column names, None when it names none
    (the row then needs one).
    """
    if rec.layout == "table":
        return rec.landmarks
    if rec.mask is None:
        return None
    return rec.mask.parent / f"{checked_id(rec.scan_id)}{LANDMARK_SUFFIXES[0]}"


def has_landmarks(rec: ScanRecord) -> bool:
    """Whether the scan has been annotated: the landmark file discovery paired with it exists (a scan table
    may name one that is not there yet), or a landmark file of a name discovery reads lies beside its mask
    (hand work that a scan table does not point at). ``propose``, ``predict`` and ``status`` all ask this."""
    if rec.landmarks is not None and os.path.lexists(rec.landmarks):
        return True
    if rec.mask is None:
        return False
    return any(os.path.lexists(rec.mask.parent / f"{checked_id(rec.scan_id)}{suffix}") for suffix in LANDMARK_SUFFIXES)


@dataclass
class ScanOutcome:
    """What tree mode did with one scan.

    Attributes
    ----------
    scan_id, mask : the scan and its vertebra mask (None: it has none)
    outcome : one of :data:`OUTCOMES`
    proposal : the proposal file written or kept (None when there is none)
    vertebrae : vertebrae proposed (names, cranial to caudal)
    points : points placed
    unplaced : ``"L3-C: reason"`` for each point no rule could place
    left_out : ``(vertebra, reason)`` for each vertebra left out (cut by the field of view, ...)
    message : for ``failed`` and ``nothing proposed``: one line naming the file and the reason
    notes : the proposer's remarks, each naming its file
    """

    scan_id: str
    mask: Path | None
    outcome: str
    proposal: Path | None = None
    vertebrae: list[str] = field(default_factory=list)
    points: int = 0
    unplaced: list[str] = field(default_factory=list)
    left_out: list[tuple[str, str]] = field(default_factory=list)
    message: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """Nothing was left out: every vertebra of the mask proposed, every point placed."""
        return not self.unplaced and not self.left_out


@dataclass
class TreeReport:
    """The outcome of :func:`propose_tree`: one :class:`ScanOutcome` per scan found, in scan-id order."""

    root: Path
    scans: list[ScanOutcome] = field(default_factory=list)
    problems: list[tuple[Path, str]] = field(default_factory=list)  # discovery's, one line each
    hint: str = ""  # when no scan was found: what was looked for
    seconds: float = 0.0

    def count(self, outcome: str) -> int:
        return sum(1 for s in self.scans if s.outcome == outcome)

    @property
    def exit_status(self) -> int:
        """0 every scan that needed one has a complete proposal; 3 something was left out; 1 nothing could be proposed."""
        if not self.scans:
            return 1
        needed = [s for s in self.scans if s.outcome not in ("annotated", "no mask")]
        made = [s for s in needed if s.outcome in ("written", "refreshed", "kept")]
        if needed and not made:
            return 1
        partial = any(not s.complete for s in made) or len(made) < len(needed) or self.problems
        return 3 if partial else 0


def _describe(rec: ScanRecord, proposal, path: Path, outcome: str) -> ScanOutcome:
    """The outcome of one scan from the :class:`~alcpp_data.proposals.result.ScanProposal` written."""
    out = ScanOutcome(rec.scan_id, rec.mask, outcome, proposal=path, left_out=list(proposal.skipped),
                      notes=list(proposal.notes))
    for vp in proposal.vertebrae:
        out.vertebrae.append(vp.name)
        placed = vp.placed()
        out.points += len(placed)
        for letter in vp.missing():
            why = vp.notes.get(letter) or "no rule could place it"
            out.unplaced.append(f"{format_label(vp.name, letter)}: {why}")
    return out


def _propose_scan():
    """The proposer (looked up at each call, so that a test may stand in its own)."""
    from alcpp_data.proposals import scan

    return scan.propose_scan


def _subregion_mask(mask: Path) -> Path | None:
    """A subregion mask beside a VerSe/TPTBox vertebra mask (``seg-vert`` -> ``seg-subreg`` or ``seg-spine``)."""
    if "seg-vert" not in mask.name:
        return None
    for kind in ("seg-subreg", "seg-spine"):
        cand = mask.with_name(mask.name.replace("seg-vert", kind, 1))
        if cand.is_file():
            return cand
    return None


def _with_or_without_ct(rec: ScanRecord, label_map: str, vertebrae: list[str] | None):
    """The scan's proposal with its CT; from the mask alone (and a note) when the CT is what cannot be used."""
    from alcpp_data.io.scan import ScanError

    propose = _propose_scan()
    subregions = _subregion_mask(rec.mask)
    try:
        return propose(rec.mask, ct_path=rec.ct, subregion_path=subregions, label_map=label_map, vertebrae=vertebrae)
    except ScanError as exc:
        if rec.ct is None or Path(exc.file) != Path(rec.ct):
            raise
        proposal = propose(rec.mask, ct_path=None, subregion_path=subregions, label_map=label_map,
                           vertebrae=vertebrae)
        proposal.notes.insert(0, f"{exc.file}: CT not used ({exc.reason}); proposed from the mask alone")
        return proposal


def propose_one(rec: ScanRecord, *, label_map: str = "verse", vertebrae: Sequence[str] | None = None,
                redo: bool = False) -> ScanOutcome:
    """Propose one scan of a tree, if it needs a proposal; never raises for bad input.

    Returns the scan's outcome: ``annotated`` (it has a landmark file: nothing written), ``no mask``,
    ``kept`` (a proposal is there already and ``redo`` is False), ``written`` / ``refreshed``,
    ``nothing proposed`` (no vertebra could be proposed: nothing written) or ``failed``.
    """
    from alcpp_data.io.scan import ScanError
    from alcpp_data.proposals.document import write_proposal

    if has_landmarks(rec):
        return ScanOutcome(rec.scan_id, rec.mask, "annotated")
    target = proposal_path(rec)
    if target is None:
        return ScanOutcome(rec.scan_id, None, "no mask", message=f"{rec.ct}: no vertebra mask found for this scan")
    if not target.name.endswith(PROPOSAL_SUFFIX) or target.name.endswith(LANDMARK_SUFFIXES):  # a guard, never true
        raise AssertionError(f"{target}: not a proposal file name")
    existed = os.path.lexists(target)
    if existed and not redo:
        return ScanOutcome(rec.scan_id, rec.mask, "kept", proposal=target)
    try:
        proposal = _with_or_without_ct(rec, label_map, list(vertebrae) if vertebrae else None)
    except ScanError as exc:
        return ScanOutcome(rec.scan_id, rec.mask, "failed", message=f"{exc.file}: {exc.reason}")
    except Exception as exc:  # noqa: BLE001 - a bug or an unforeseen input must not stop the tree
        return ScanOutcome(rec.scan_id, rec.mask, "failed",
                           message=f"{rec.mask}: unexpected error ({type(exc).__name__}: {exc}); please report it")
    out = _describe(rec, proposal, target, "refreshed" if existed else "written")
    if not out.points:
        why = "; ".join(f"{n}: {r}" for n, r in out.left_out) or "the mask holds no vertebra"
        return ScanOutcome(rec.scan_id, rec.mask, "nothing proposed", left_out=out.left_out, notes=out.notes,
                           message=f"{rec.mask}: no vertebra could be proposed ({why}); nothing written")
    try:
        write_proposal(target, proposal)
    except OSError as exc:
        return ScanOutcome(rec.scan_id, rec.mask, "failed",
                           message=f"{exc.filename or target}: cannot write the proposal ({exc.strerror or exc})")
    return out


def _one(task) -> ScanOutcome:
    rec, label_map, vertebrae, redo = task
    return propose_one(rec, label_map=label_map, vertebrae=vertebrae, redo=redo)


def _run(tasks: list[tuple], jobs: int, done: Callable[[ScanOutcome], None]) -> None:
    """``_one(task)`` for every task, in ``jobs`` worker processes when there are several; ``done`` as each ends."""
    if jobs <= 1 or len(tasks) <= 1:
        for t in tasks:
            done(_one(t))
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(max_workers=min(jobs, len(tasks))) as pool:
        futures = {pool.submit(_one, t): t for t in tasks}
        for fut in as_completed(futures):
            try:
                done(fut.result())
            except BrokenProcessPool:  # a worker died (out of memory?): its scans are reported, a rerun resumes
                rec = futures[fut][0]
                done(ScanOutcome(rec.scan_id, rec.mask, "failed",
                                 message=f"{rec.mask}: the worker process proposing this scan died; rerun to resume"))


def propose_tree(
    root: str | os.PathLike,
    *,
    label_map: str = "verse",
    vertebrae: Sequence[str] | None = None,
    jobs: int = 1,
    redo: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> TreeReport:
    """Write a proposal beside the mask of every scan of ``root`` that has no landmark file (see the module docstring).

    Parameters
    ----------
    root : VerSe tree, flat folder or scan-table CSV (as ``build`` takes it)
    label_map : numbering of the masks (``verse`` or ``totalsegmentator``)
    vertebrae : propose only these vertebrae (names); None: every vertebra of each mask
    jobs : worker processes
    redo : write the proposals again where they exist (never where a landmark file exists)
    progress : a progress display on stderr (:func:`alcpp_data.io.progress.progress`)
    log : receives one line per scan that failed or had something left out, as it ends

    Returns
    -------
    :class:`TreeReport`, scans in scan-id order.
    """
    from alcpp_data.io.progress import progress as progress_display

    t0 = time.perf_counter()
    disc = find_scans(root)
    report = TreeReport(Path(root), problems=list(disc.problems), hint=disc.hint)
    for path, reason in disc.problems:
        if log is not None:
            log(f"{path}: {reason}")
    tasks = [(rec, label_map, list(vertebrae) if vertebrae else None, redo) for rec in disc.scans]
    bar = progress_display(total=len(tasks), desc="propose", unit="scan", enabled=progress and bool(tasks))
    by_id: dict[str, ScanOutcome] = {}

    def done(out: ScanOutcome) -> None:
        by_id[out.scan_id] = out
        if log is not None:
            for line in outcome_lines(out):
                log(line)
        bar.update(1)

    try:
        _run(tasks, jobs, done)
    finally:
        bar.close()
    report.scans = [by_id[rec.scan_id] for rec in disc.scans if rec.scan_id in by_id]
    report.seconds = time.perf_counter() - t0
    return report


def outcome_lines(out: ScanOutcome) -> list[str]:
    """The lines printed for a scan that failed or had something left out, and its notes (none for a clean one)."""
    notes = [f"note: {n}" for n in out.notes]
    if out.outcome in ("failed", "nothing proposed"):
        return [out.message] + notes
    if out.outcome not in ("written", "refreshed") or out.complete:
        return notes
    bits = []
    if out.left_out:
        bits.append("left out " + ", ".join(f"{n} ({r})" for n, r in out.left_out))
    if out.unplaced:
        names = [u.split(":", 1)[0] for u in out.unplaced]
        bits.append(f"{len(names)} point{'s' if len(names) != 1 else ''} not placed ({', '.join(names)})")
    return [f"{out.proposal}: " + "; ".join(bits)] + notes
