"""Landmarks for a new scan: CT + vertebra mask + checkpoint -> A-G points in RAS mm per vertebra.

Each requested vertebra is cropped, resampled and windowed by
:func:`alcpp_data.samples.vertebra.make_sample` with the dataset configuration stored in
the checkpoint (margin, shape, window), the very call ``build`` makes, so the
net sees a new scan exactly as it saw its training crops. The mask is read by
:func:`alcpp_data.io.scan.load_mask` (float masks rounded, foreign numbering
translated with ``label_map``). The net's heatmaps are decoded by
:mod:`alcpp_data.model.decode` and mapped to RAS mm through each crop's
``affine_ras``.

:func:`write_prediction` writes ``PRED.mrk.json`` (one Slicer point list,
labels ``<vertebra>-<letter>``, LPS as Slicer writes) and ``PRED.json`` beside
it: per vertebra and landmark the RAS position, the sample index, the
heatmap's peak height and the confidence: that height clipped to [0, 1]
(:func:`confidence_of`; the net is trained on peak-1 targets, so about 1 is
confident, while a network output can peak below 0 or above 1).

:attr:`ScanPrediction.notes` holds what the readers noted about the scan (qform
and sform apart, a numbering that cannot be checked: ``Scan.notes``), one line
each naming the file; ``predict`` prints them.

Tree mode (:func:`predict_tree`, ``alcpp-data predict CHECKPOINT TREE``): every scan that
``build`` would find in TREE and that has no landmark file yet gets the model's landmarks as an
annotation proposal, ``<scan id>_landmarks-proposed.mrk.json``
(:data:`alcpp_data.proposals.PROPOSAL_SUFFIX`) beside its mask, in the format of ``propose``
(:func:`alcpp_data.proposals.document.write_proposal`; method ``"model"``, each point's
confidence its heatmap's). An annotator's landmark file is never written over; a proposal
already there is kept unless ``replace``; vertebrae touching the scan border are left out and
named, as ``propose`` does. ``build`` never reads a proposal file as ground truth.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from alcpp_data.anatomy.landmarks import LETTERS, format_label
from alcpp_data.anatomy.vertebrae import VERSE_NAMES, label_of, name_of, sort_key
from alcpp_data.model.checkpoints import load_checkpoint
from alcpp_data.model.decode import decode_heatmaps_torch, points_to_ras
from alcpp_data.model.runtime import amp_dtype, resolve_device, to_input

__all__ = ["PredictError", "VertebraPrediction", "ScanPrediction", "predict_scan", "write_prediction", "sidecar_path",
           "confidence_of"]

#: Labels without A-G landmarks (sacrum, coccyx).
_NO_LANDMARKS = {26, 27}


def confidence_of(peaks) -> np.ndarray:
    """Per-landmark confidence in [0, 1] from decoded heatmap peak heights (NaN stays NaN).

    The net learns peak-1 Gaussian targets, so a height of 1 is a perfect peak and 0 is no
    peak at all. A raw network output is not bounded: a peak at or below 0 (the whole
    channel is negative: nothing found) is confidence 0, a peak above 1 is as confident as
    a perfect target, 1. In between the height is the confidence.
    """
    return np.clip(np.asarray(peaks, dtype=np.float64), 0.0, 1.0)


class PredictError(Exception):
    """The scan cannot be predicted at all (unreadable files, grids that differ): a one-line reason."""


@dataclass(frozen=True)
class VertebraPrediction:
    """One vertebra: ``points_ras_mm`` / ``points_ijk`` (7, 3) rows A-G, ``peaks`` (7,), the crop's ``affine_ras``.

    ``peaks`` are the raw heatmap heights; :attr:`confidence` maps them to [0, 1].
    """

    vertebra: str
    label: int
    points_ras_mm: np.ndarray
    points_ijk: np.ndarray
    peaks: np.ndarray
    affine_ras: np.ndarray
    partial: bool

    @property
    def confidence(self) -> np.ndarray:
        """(7,) per-landmark confidence in [0, 1] (:func:`confidence_of` of ``peaks``)."""
        return confidence_of(self.peaks)


@dataclass
class ScanPrediction:
    """All vertebrae of one scan, and one-line notes on what was left out."""

    ct: Path
    mask: Path
    checkpoint: Path | None
    config_hash: str | None
    vertebrae: list[VertebraPrediction] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # the readers' notes on the CT and mask, one line each

    def table(self) -> dict[str, np.ndarray]:
        """``{vertebra: (7, 3) RAS mm}`` (what :mod:`alcpp_data.planning.planes` takes)."""
        return {v.vertebra: v.points_ras_mm for v in self.vertebrae}


def _resolve_vertebrae(present: dict[int, object], wanted: Sequence[str] | None, mask_path: Path) -> tuple[list[int], list[str]]:
    problems = []
    if wanted is None:
        labels = [l for l in present if l in VERSE_NAMES and l not in _NO_LANDMARKS]
        return sorted(labels, key=sort_key), problems
    labels = []
    have = ", ".join(name_of(l) for l in sorted((l for l in present if l in VERSE_NAMES), key=sort_key)) or "none"
    for name in wanted:
        label = label_of(name)
        if label in _NO_LANDMARKS:
            problems.append(f"{mask_path}: {name} has no A-G landmarks; skipped")
        elif label not in present:
            problems.append(f"{mask_path}: {name} is not in the mask (vertebrae present: {have}); skipped")
        elif label not in labels:
            labels.append(label)
    return labels, problems


def predict_scan(
    checkpoint: str | os.PathLike | tuple[torch.nn.Module, dict],
    ct_path: str | os.PathLike,
    mask_path: str | os.PathLike,
    *,
    vertebrae: Sequence[str] | None = None,
    label_map: str = "verse",
    device: str | torch.device = "auto",
    batch_size: int = 2,
    method: str = "logparabola",
    amp: bool | None = None,
) -> ScanPrediction:
    """Predict the landmarks of every requested vertebra of one scan.

    Parameters
    ----------
    checkpoint : a checkpoint path, or ``(model, payload)`` as :func:`alcpp_data.model.checkpoints.load_checkpoint` returns
    ct_path, mask_path : CT (HU) and vertebra mask NIfTI files on one grid
    vertebrae : names to predict (default: every vertebra in the mask but sacrum and coccyx)
    label_map : the mask's numbering, ``"verse"`` or ``"totalsegmentator"``
    device : ``"auto"``, ``"cpu"`` or ``"cuda"``
    batch_size : crops per forward pass
    method : decoding method (:data:`alcpp_data.model.decode.METHODS`)

    Raises
    ------
    PredictError when a file is unreadable or the CT and mask grids differ. A
    requested vertebra that the mask lacks is a problem line; the others go on.
    """
    from alcpp_data.io.scan import ScanError, foreign_labels_note, read_scan

    dev = resolve_device(str(device)) if not isinstance(device, torch.device) else device
    model, ckpt, ckpt_path = _open_model(checkpoint, dev)
    cfg = ckpt["dataset"]["config"]
    shape = tuple(int(s) for s in cfg["shape"])
    ct_path, mask_path = Path(ct_path), Path(mask_path)
    try:
        scan = read_scan(ct_path, mask_path, label_map)  # exactly as build reads a scan
    except ScanError as exc:
        raise PredictError(str(exc)) from None
    slices = scan.slices
    labels, problems = _resolve_vertebrae(slices, vertebrae, mask_path)
    result = ScanPrediction(ct_path, mask_path, ckpt_path, ckpt["dataset"].get("config_hash"), [], problems,
                            list(scan.notes))
    note = foreign_labels_note(mask_path, slices, label_map)
    if note:
        result.problems.append(note)
    if vertebrae is None and not labels:
        found = ", ".join(map(str, sorted(slices))) or "none"
        result.problems.append(f"{mask_path}: no vertebra labels (VerSe 1-25, 28) in the mask; labels found: {found}")
    dtype = amp_dtype(dev, amp)
    channels_last = bool(ckpt.get("train_config", {}).get("channels_last", True))
    if channels_last:
        model = model.to(memory_format=torch.channels_last_3d)
    for start in range(0, len(labels), max(1, int(batch_size))):
        chunk = labels[start : start + max(1, int(batch_size))]
        _predict_chunk(model, scan, chunk, cfg, shape, dev, dtype, channels_last, method, result,
                       target_peak=float(ckpt.get("targets", {}).get("peak", 1.0)))
    return result


def _open_model(checkpoint, dev: torch.device) -> tuple[torch.nn.Module, dict, Path | None]:
    """(model in eval mode on ``dev``, checkpoint payload, checkpoint path or None) from a path or ``(model, payload)``."""
    if isinstance(checkpoint, tuple):
        model, ckpt = checkpoint
        ckpt_path = None
        model = model.to(dev)
    else:
        ckpt_path = Path(checkpoint)
        model, ckpt = load_checkpoint(ckpt_path, dev)
    model.eval()
    return model, ckpt, ckpt_path


def _predict_chunk(model, scan, chunk: list[int], cfg: dict, shape: tuple[int, ...], dev: torch.device, dtype,
                   channels_last: bool, method: str, result: ScanPrediction, target_peak: float = 1.0) -> None:
    """Crop the vertebrae ``chunk`` as ``build`` does, run the net once on them, append their predictions to ``result``.

    Peak heights are divided by ``target_peak`` (the checkpoint's ``targets.peak``), so they are in peak-1
    units whether the net learned peak-1 or eq. 3 density targets.
    """
    from alcpp_data.samples.vertebra import plan_sample, render_quantized
    from alcpp_data.shards.format import dequantize

    # The image the net sees is the one training read: the stored uint16 sample (render_quantized, as build
    # writes it) decoded as ShardDataset decodes it, so training and prediction inputs agree bit for bit.
    plans, images = [], []
    for label in chunk:
        plan = plan_sample(scan.mask, scan.ct.affine_ras, label, margin_mm=float(cfg["margin_mm"]), shape=shape,
                           slices=scan.slices[label])
        q, bad = render_quantized(scan.ct.array, scan.ct.affine_ras, plan, window_hu=tuple(cfg["window_hu"]),
                                  window_order=str(cfg.get("window_order", "after")))
        if bad:
            result.problems.append(f"{result.mask}: {name_of(label)}: the CT holds NaN or infinite values in its box "
                                   f"({bad} voxels set to 0); its landmarks may be off")
        plans.append(plan)
        images.append(dequantize(q))
    x = to_input(torch.from_numpy(np.stack(images)), dev, channels_last)
    with torch.no_grad(), torch.autocast(dev.type, dtype=dtype, enabled=dtype is not None):
        out = model(x)
    ijk, peaks = decode_heatmaps_torch(out.float(), method)
    ijk = ijk.cpu().numpy().astype(np.float64)
    peaks = peaks.cpu().numpy().astype(np.float64) / target_peak
    for k, (label, s) in enumerate(zip(chunk, plans)):
        ras = points_to_ras(ijk[k], s.affine_ras)
        result.vertebrae.append(VertebraPrediction(name_of(label), int(label), ras, ijk[k], peaks[k], s.affine_ras, s.box.partial))
        if s.box.partial:
            result.problems.append(f"{result.mask}: {name_of(label)} touches the scan border (partial); its landmarks may be off")


def sidecar_path(out_path: str | os.PathLike) -> Path:
    """``PRED.mrk.json`` -> ``PRED.json`` (the confidence file beside the markups)."""
    p = Path(out_path)
    name = p.name
    for suffix in (".mrk.json", ".json", ".fcsv"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return p.with_name(name + ".json")


def write_prediction(result: ScanPrediction, out_path: str | os.PathLike) -> tuple[Path, Path]:
    """Write ``out_path`` (``.mrk.json``, LPS, labels ``L3-A``) and its ``.json`` sidecar; returns both paths."""
    from alcpp_data.io.markups import write_json_atomic, write_points

    out_path = Path(out_path)
    labels, points, desc = [], [], []
    for v in result.vertebrae:
        for i, letter in enumerate(LETTERS):
            labels.append(format_label(v.vertebra, letter))
            points.append(v.points_ras_mm[i])
            desc.append(f"SPU-Net, confidence {v.confidence[i]:.3f}")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    write_points(out_path, labels, pts, name="SPU-Net landmarks", descriptions=desc)
    side = sidecar_path(out_path)
    if side == out_path:
        side = out_path.with_name(out_path.name + ".confidence.json")
    doc = {
        "markups": out_path.name,
        "ct": str(result.ct),
        "mask": str(result.mask),
        "checkpoint": None if result.checkpoint is None else str(result.checkpoint),
        "dataset_config_hash": result.config_hash,
        "coordinate_system": "RAS",
        "units": "mm",
        "confidence": "the landmark heatmap's peak height clipped to [0, 1] (the net is trained on peak-1 Gaussians: "
        "~1 is confident, 0 is no peak); peak_height is the unclipped value",
        "vertebrae": [
            {
                "vertebra": v.vertebra,
                "label": v.label,
                "partial": v.partial,
                "sample_affine_ras": [[round(float(a), 6) for a in row] for row in v.affine_ras],
                "landmarks": [
                    {
                        "label": format_label(v.vertebra, letter),
                        "letter": letter,
                        "position_ras_mm": [round(float(c), 4) for c in v.points_ras_mm[i]],
                        "sample_ijk": [round(float(c), 4) for c in v.points_ijk[i]],
                        "confidence": round(float(v.confidence[i]), 5) if np.isfinite(v.peaks[i]) else None,
                        "peak_height": round(float(v.peaks[i]), 5) if np.isfinite(v.peaks[i]) else None,
                    }
                    for i, letter in enumerate(LETTERS)
                ],
            }
            for v in result.vertebrae
        ],
        "problems": list(result.problems),
        "notes": list(result.notes),
    }
    write_json_atomic(side, doc)
    return out_path, side


# ----------------------------------------------------------------------------- tree mode: proposals


def proposal_path(scan_id: str, mask_path: str | os.PathLike) -> Path:
    """Where the proposal for a scan goes: ``<scan id>_landmarks-proposed.mrk.json`` beside its mask."""
    from alcpp_data.proposals.tree import proposal_file

    return proposal_file(scan_id, mask_path)


def as_proposal(result: ScanPrediction, *, model_name: str = "SPU-Net"):
    """A :class:`~alcpp_data.proposals.result.ScanProposal` (method ``"model"``) of a prediction.

    Each point's confidence is :attr:`VertebraPrediction.confidence` (heatmap peak in [0, 1]) and its note
    the raw peak height. Vertebrae touching the scan border are left out, as ``propose`` leaves them out:
    they are in ``skipped`` with the reason. The prediction's notes and problems become the proposal's notes.
    """
    from alcpp_data.proposals.result import ScanProposal, VertebraProposal

    out = ScanProposal(source=Path(result.ct), method="model", notes=[*result.notes, *result.problems])
    for v in result.vertebrae:
        if v.partial:
            out.skipped.append((v.vertebra, "touches the scan border (cut by the field of view); not proposed"))
            continue
        conf, notes = {}, {}
        for i, letter in enumerate(LETTERS):
            if np.isfinite(v.peaks[i]):
                conf[letter] = float(v.confidence[i])
                notes[letter] = f"{model_name} heatmap peak {v.peaks[i]:.3f}"
        out.vertebrae.append(VertebraProposal(v.vertebra, np.asarray(v.points_ras_mm, dtype=np.float64), conf, notes))
    return out


@dataclass
class TreeReport:
    """What :func:`predict_tree` did: one entry per scan it looked at, and discovery's problems.

    ``written``: (scan id, proposal path, vertebrae proposed); ``kept``: (scan id, path) proposals already there;
    ``annotated``: scan ids with a landmark file (left alone); ``failed``: (file, one-line reason);
    ``lines``: every note, problem and skipped vertebra, one line each naming its file.
    """

    written: list[tuple[str, Path, int]] = field(default_factory=list)
    kept: list[tuple[str, Path]] = field(default_factory=list)
    annotated: list[str] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)
    hint: str = ""  # discovery's hint when it found no scan
    scans: int = 0  # scans discovery found


def predict_tree(
    checkpoint: str | os.PathLike,
    src: str | os.PathLike,
    *,
    vertebrae: Sequence[str] | None = None,
    label_map: str = "verse",
    device: str = "auto",
    batch_size: int = 2,
    method: str = "logparabola",
    replace: bool = False,
    progress: bool = True,
) -> TreeReport:
    """Proposals from the model for every scan of ``src`` (as ``build`` finds them) with no landmark file yet.

    Parameters
    ----------
    checkpoint : best.pt / last.pt of a run (read once)
    src : a VerSe-layout tree, a flat folder or a scan table (:func:`alcpp_data.io.verse.find_scans`)
    replace : write over proposals already there (never over a landmark file)
    other parameters : as :func:`predict_scan`

    A scan that cannot be read is one ``failed`` line; the other scans go on.
    """
    from alcpp_data.io.markups import MarkupsError
    from alcpp_data.io.progress import progress as progress_bar
    from alcpp_data.io.verse import find_scans
    from alcpp_data.proposals.document import write_proposal
    from alcpp_data.proposals.tree import has_landmarks

    dev = resolve_device(str(device))
    model, ckpt = load_checkpoint(Path(checkpoint), dev)
    found = find_scans(src)
    report = TreeReport(hint=found.hint, scans=len(found.scans))
    report.failed.extend(found.problems)
    todo = []
    for rec in found.scans:
        if rec.mask is None:
            report.failed.append((rec.ct, "no vertebra mask found for this scan; not proposed"))
        elif has_landmarks(rec):
            report.annotated.append(rec.scan_id)
        else:
            todo.append(rec)
    bar = progress_bar(total=len(todo), desc="predict", unit="scan", enabled=progress)
    try:
        for rec in todo:
            out = proposal_path(rec.scan_id, rec.mask)
            if out.exists() and not replace:
                report.kept.append((rec.scan_id, out))
                bar.update(1)
                continue
            try:
                result = predict_scan((model, ckpt), rec.ct, rec.mask, vertebrae=vertebrae, label_map=label_map,
                                      device=dev, batch_size=batch_size, method=method)
            except PredictError as exc:
                report.failed.append((rec.mask, str(exc)))
                bar.update(1)
                continue
            prop = as_proposal(result)
            prop.source = Path(rec.ct)
            report.lines.extend(prop.notes)
            report.lines.extend(f"{rec.mask}: {name} {why}" for name, why in prop.skipped)
            if not prop.vertebrae:
                report.failed.append((rec.mask, "no vertebra could be proposed; nothing written"))
            else:
                try:
                    write_proposal(out, prop)
                except (OSError, MarkupsError) as exc:
                    report.failed.append((out, f"cannot write ({exc})"))
                else:
                    report.written.append((rec.scan_id, out, len(prop.vertebrae)))
            bar.update(1)
    finally:
        bar.close()
    return report
