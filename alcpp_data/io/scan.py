"""One scan: a CT and its vertebra mask read onto one voxel grid, with the mask's label boxes.

``build``, ``predict`` and ``check-labels`` read every mask through :func:`load_mask` (build and
predict through :func:`read_scan`, which calls it), so all see the same voxels: the mask reordered onto
the CT's array order when a tool wrote it in another one, foreign label numbering translated, float
masks rounded (or refused when they are not label maps), and one :class:`ScanError` naming the file
when something is wrong. Two checks judge what the files mean, not only whether they can be read:

- the mask's numbering: its labels' centroids along the head-foot axis must lie in the chosen
  ``label_map``'s order (:func:`alcpp_data.anatomy.vertebrae.numbering_mismatch`); a TotalSegmentator
  mask read with VerSe numbers, or the other way round, is refused naming the map that fits;
- the CT's values: an unscaled 8-bit CT cannot hold Hounsfield units, and a CT with one value
  everywhere (all zero, or a ``scl_slope`` near 0) holds nothing to learn from; both are refused
  (:func:`ct_implausible`).

What the readers accepted but a user should hear of (qform and sform apart, a numbering that cannot
be checked, a CT whose values are all >= 0, which looks like raw scanner values without their
rescale intercept: :func:`ct_unscaled_note`) comes back as :attr:`Scan.notes`.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alcpp_data.anatomy.vertebrae import (
    LABEL_MAPS,
    VERSE_NAMES,
    numbering_mismatch,
    numbering_note,
    relabel,
)
from alcpp_data.geometry import grids_match, label_slices, reorder_onto_grid
from alcpp_data.io.dicom import is_dicom_path
from alcpp_data.io.image import Image, ImageReadError
from alcpp_data.io.nifti import BufferPool, ImageRead, read_header, read_image

__all__ = [
    "Scan",
    "ScanError",
    "MaskNumberingError",
    "read_scan",
    "read_scan_header",
    "load_mask",
    "read_mask",
    "label_centroids_ras",
    "ct_implausible",
    "ct_unscaled_note",
    "foreign_labels_note",
]

class MaskNumberingError(ImageReadError):
    """A mask whose labels' head-foot order contradicts the chosen ``label_map`` (the message names the map that fits).

    ``hint``: what to do, for readers that show one (``check-labels``).
    """

    hint = "give the mask's numbering with --label-map (verse or totalsegmentator), or check its labels and orientation"


#: Every label some known numbering calls a vertebra: the only ones whose centroids the numbering check needs.
_VERTEBRA_LABELS = frozenset(l for table in LABEL_MAPS.values() for l in table)


def _as_labels(path: Path, m: np.ndarray) -> np.ndarray:
    """A mask's voxels as uint8/uint16 labels. Float masks are rounded; non-integer values refused."""
    if m.dtype.kind == "f":
        if not np.all(np.isfinite(m)):
            raise ImageReadError(f"{path}: mask holds non-finite values")
        r = np.rint(m)
        dev = np.abs(m - r)
        if float(dev.max(initial=0)) > 1e-3:
            at = np.unravel_index(int(np.argmax(dev)), m.shape)
            raise ImageReadError(f"{path}: mask has non-integer values (e.g. {float(m[at]):g} at voxel {tuple(int(i) for i in at)}): not a label map")
        m = r
    if m.dtype.kind not in "iuf":
        raise ImageReadError(f"{path}: mask dtype {m.dtype} is not numeric")
    if m.dtype not in (np.uint8, np.uint16):  # the common label dtypes need no range pass over the volume
        lo, top = (float(m.min(initial=0)), float(m.max(initial=0)))
        if lo < 0:
            raise ImageReadError(f"{path}: mask has negative labels (min {lo:g})")
        if top > 65535:
            raise ImageReadError(f"{path}: mask label {top:g} is out of range")
        m = m.astype(np.uint16 if top > 255 else np.uint8, copy=False)
    return m


def label_centroids_ras(mask: np.ndarray, slices: dict, affine_ras: np.ndarray, labels=None) -> dict[int, np.ndarray]:
    """``{label: centroid (R, A, S) mm}``: the mean of each label's voxels, counted within its box.

    A few percent of what finding the label boxes costs (:func:`alcpp_data.geometry.label_slices`): about
    15 ms against 0.3 s for a 17-vertebra 512x512x300 mask. ``labels``: only these (default: all of ``slices``).
    """
    affine_ras = np.asarray(affine_ras, dtype=np.float64)
    out = {}
    for label, box in slices.items():
        if labels is not None and label not in labels:
            continue
        inside = mask[box] == label
        ij = inside.sum(axis=2)  # two passes over the box: the (i, j) and k profiles of the label's voxels
        profiles = (ij.sum(axis=1), ij.sum(axis=0), inside.sum(axis=(0, 1)))
        n = profiles[0].sum()
        ijk = [b.start + (p @ np.arange(len(p))) / n for b, p in zip(box, profiles)]
        out[int(label)] = (affine_ras @ np.array([*ijk, 1.0]))[:3]
    return out


def _relabelled_slices(slices: dict, label_map) -> dict:
    """The label boxes of ``relabel(mask, label_map)`` from those of ``mask`` (no second pass over the voxels)."""
    table = LABEL_MAPS[label_map] if isinstance(label_map, str) else dict(label_map)
    out: dict[int, tuple[slice, slice, slice]] = {}
    for label, box in slices.items():
        dst = int(table.get(label, 0))
        if dst == 0:
            continue
        if dst in out:  # two labels mapped onto one: the union of their boxes
            box = tuple(slice(min(a.start, b.start), max(a.stop, b.stop)) for a, b in zip(out[dst], box))
        out[dst] = box
    return dict(sorted(out.items()))


def read_mask(path: Path, label_map: str, *, buffers: BufferPool | None = None, taken: list | None = None
              ) -> tuple[np.ndarray, np.ndarray, dict, tuple[str, ...]]:
    """(uint8 VerSe-label mask, its affine_ras, its label boxes, notes) of a vertebra mask file.

    Float masks are rounded (non-integer values refused). With a known ``label_map``, the labels'
    head-foot order is checked against it first: a mask that fits another numbering is refused with
    :class:`MaskNumberingError` (an :class:`ImageReadError`) naming the file and the map that fits.
    ``notes``: the reader's (qform and sform apart) and the numbering check's
    (:func:`alcpp_data.anatomy.vertebrae.numbering_note`).

    ``buffers``/``taken``: as for :func:`alcpp_data.io.nifti.read_image`.
    """
    img = read_image(path, buffers=buffers, taken=taken)
    m = _as_labels(path, img.array)
    slices = label_slices(m)
    notes = img.notes
    if not (isinstance(label_map, str) and label_map in LABEL_MAPS):
        mask = relabel(m, label_map)
        return mask, img.affine_ras, label_slices(mask), notes
    centroids = label_centroids_ras(m, slices, img.affine_ras, _VERTEBRA_LABELS)
    refusal = numbering_mismatch(centroids, label_map)
    if refusal:
        raise MaskNumberingError(f"{path}: {refusal}")
    note = numbering_note(centroids, label_map)
    if note:
        notes = (*notes, f"{path}: {note}")
    if label_map == "verse":
        return m, img.affine_ras, slices, notes
    return relabel(m, label_map), img.affine_ras, _relabelled_slices(slices, label_map), notes


def load_mask(path: Path, label_map: str, *, buffers: BufferPool | None = None, taken: list | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 VerSe-label mask, affine_ras) of a vertebra mask file: :func:`read_mask` without boxes and notes."""
    mask, affine, _, _ = read_mask(path, label_map, buffers=buffers, taken=taken)
    return mask, affine


class ScanError(Exception):
    """A CT / mask pair that cannot be used: ``file`` is the culprit, ``reason`` one line."""

    def __init__(self, file: Path, reason: str):
        self.file, self.reason = Path(file), reason
        super().__init__(f"{file}: {reason}")


@dataclass(frozen=True)
class Scan:
    """A CT and its vertebra mask on one voxel grid (what :func:`read_scan` gives).

    Attributes
    ----------
    ct : the CT image (array in array axis order, ``affine_ras``)
    mask : (I, J, K) uint8/uint16 VerSe-label mask on the CT's grid
    slices : ``{label: bounding slices}`` of every non-zero mask label (:func:`alcpp_data.geometry.label_slices`)
    notes : one line each, naming the file: what the readers accepted but a user should hear of (the
        CT's and the mask's ``Image.notes``, e.g. qform and sform apart; a numbering that cannot be checked;
        a CT with no value below 0, :func:`ct_unscaled_note`)
    """

    ct: Image
    mask: np.ndarray
    slices: dict[int, tuple[slice, slice, slice]]
    ct_reading: ImageRead | None = None  # set while the CT may still be inflating (``read_scan(stream_ct=True)``)
    notes: tuple[str, ...] = ()

    def ct_ready(self, stop: int | None = None) -> None:
        """Block until the CT's slabs ``[..., :stop]`` (all when None) hold their voxels.

        Raises :class:`ScanError` naming the CT when its voxels turn out unreadable, or (``stop`` None)
        not a CT worth learning from (:func:`ct_implausible`).
        """
        if self.ct_reading is not None:
            _wait_ct(self.ct_reading, stop)

    def close(self) -> None:
        """Wait until nothing writes into the scan's buffers any more (the CT's reader has ended)."""
        if self.ct_reading is not None:
            self.ct_reading.join()


def _reason(exc: ImageReadError) -> str:
    return str(exc).split(": ", 1)[-1]


#: A CT whose values span less than this (HU) holds one value everywhere.
_CONSTANT_SPAN_HU = 1.0


def ct_implausible(array: np.ndarray) -> str | None:
    """Why a CT's voxels cannot be Hounsfield units worth learning from, or None.

    Refused: 8-bit or boolean voxels stored without scaling (HU run from -1024 to over 3000), and
    one value everywhere (an all-zero image, or a ``scl_slope`` near 0 that scales every voxel to
    the intercept). The span is judged on every fourth voxel along each axis first (about 1 ms for a
    512x512x300 CT); only when that sample holds one value is the whole array read.
    """
    if array.dtype.kind == "b" or (array.dtype.kind in "iu" and array.dtype.itemsize == 1):
        return (f"CT voxels are {array.dtype} without scaling, which cannot hold Hounsfield units "
                "(-1024 to over 3000): not a CT in HU")
    if array.size == 0 or array.dtype.kind not in "iuf":
        return None
    for view in (array[::4, ::4, ::4], array):
        lo, hi = float(view.min()), float(view.max())
        if not hi - lo < _CONSTANT_SPAN_HU:  # NaN: not judged here
            return None
    if lo == hi == 0:
        return "every CT voxel is 0: an empty image, nothing to learn from"
    return (f"every CT voxel holds about {lo:.6g} (values span {hi - lo:.3g}): one value everywhere, nothing to "
            "learn from (a header scl_slope near 0 gives this)")


def ct_unscaled_note(array: np.ndarray, path) -> str | None:
    """A one-line note naming ``path`` when every CT voxel is >= 0, else None.

    A CT in Hounsfield units has air (-1000) or padding (-1024 and below) somewhere; stored values
    that are all >= 0 are most likely the scanner's raw values, exported without the rescale
    intercept (usually -1024) that turns them into HU, so air reads about 0 and bone about 1700.
    The scan is still used (the values may be meant so, e.g. a CT windowed to [0, ...]); the note
    says what to check. As :func:`ct_implausible`, every fourth voxel along each axis is looked at
    first; only when that sample holds no negative value is the whole array read.
    """
    if array.size == 0 or array.dtype.kind not in "iuf":
        return None
    for view in (array[::4, ::4, ::4], array):
        lo = float(view.min())
        if not lo >= 0:  # a negative value (or NaN, not judged here): not this case
            return None
    hi = float(array.max())
    return (f"{path}: every CT voxel is >= 0 (values {lo:.6g} to {hi:.6g}), so air reads near 0 instead of -1000 HU: "
            "probably raw scanner values exported without their rescale intercept; if so, set the intercept "
            "(usually -1024: NIfTI scl_inter, DICOM RescaleIntercept) or export again with it applied; used as it is")


def _unscaled_note_streamed(reading: ImageRead, img: Image) -> str | None:
    """:func:`ct_unscaled_note` of a CT that may still be inflating, without waiting for it in the usual case.

    A CT in HU has negative values in almost every slab, so the first slabs decide: with a negative
    value there, no note. Only when they hold none is the whole CT awaited (and judged, raising the
    :class:`ScanError` that names it) before the note is decided on every voxel.
    """
    if reading.streamed:
        first = _wait_ct(reading, 1)
        if not float(first.array[..., :1].min()) >= 0:
            return None
        img = _wait_ct(reading)
    return ct_unscaled_note(img.array, reading.path)


def _plausible_ct(img: Image, path: Path) -> Image:
    """``img``, or the :class:`ScanError` naming the CT when its voxels are not a CT (:func:`ct_implausible`)."""
    why = ct_implausible(img.array)
    if why:
        raise ScanError(path, why)
    return img


def _wait_ct(reading: ImageRead, stop: int | None = None) -> Image:
    """``reading.wait(stop)``, a bad CT raised as the :class:`ScanError` that names it.

    With ``stop`` None (every voxel read) the CT's values are judged too (:func:`ct_implausible`).
    """
    try:
        img = reading.wait(stop)
    except ImageReadError as exc:
        raise ScanError(reading.path, _reason(exc)) from None
    return img if stop is not None else _plausible_ct(img, reading.path)


def _mask_and_boxes(path: Path, label_map: str, buffers: BufferPool | None, taken: list | None):
    return read_mask(path, label_map, buffers=buffers, taken=taken)


def _onto_ct_grid(ct_img: Image, ct_path: Path, mask: np.ndarray, mask_aff: np.ndarray, mask_path: Path, slices: dict,
                  before_refusal=None) -> tuple[np.ndarray, dict]:
    """The mask and its label boxes on the CT's grid (reordered when only the axis order differs).

    Raises ScanError naming the mask when the grids differ otherwise; ``before_refusal()`` runs first.
    """
    mismatch = grids_match(ct_img.affine_ras, ct_img.shape, mask_aff, mask.shape)
    if not mismatch:
        return mask, slices
    same = reorder_onto_grid(mask, mask_aff, ct_img.affine_ras, ct_img.shape)
    if same is None:
        if before_refusal is not None:
            before_refusal()
        raise ScanError(mask_path, f"CT and mask grids differ ({mismatch}); CT is {ct_path}")
    return same, label_slices(same)


def _shapes_agree(ct_path: Path, mask_path: Path) -> None:
    """Refuse, from the two headers alone, a CT and mask whose shapes cannot be one grid in any axis order.

    Runs before any voxel is allocated, so a header that claims a huge mask (a gzip bomb) costs nothing
    when the CT's header already shows the mismatch. An unreadable header is left to the readers, which
    name the file with its reason (the CT first). DICOM series are left out: their slices bound their
    size, and reading a series' headers twice would cost what reading it costs.
    """
    if is_dicom_path(ct_path) or is_dicom_path(mask_path):
        return
    try:
        ct_shape = tuple(int(n) for n in read_header(ct_path).shape[:3])
        mask_shape = tuple(int(n) for n in read_header(mask_path).shape[:3])
    except ImageReadError:
        return
    if sorted(ct_shape) == sorted(mask_shape):
        return
    # The header claiming more voxels is the suspect (a damaged or crafted header), and the one that would cost
    # the memory: it is named; a mask that is merely smaller than its CT is named as before.
    if np.prod(ct_shape, dtype=np.float64) > np.prod(mask_shape, dtype=np.float64):
        raise ScanError(ct_path, f"CT and mask grids differ (shapes {ct_shape} and {mask_shape}, from their headers: "
                                 f"the CT's header claims more voxels); mask is {mask_path}")
    raise ScanError(mask_path, f"CT and mask grids differ (shapes {ct_shape} and {mask_shape}, from their headers); "
                               f"CT is {ct_path}")


def read_scan(ct_path: Path, mask_path: Path, label_map: str, *, buffers: BufferPool | None = None,
              taken: list | None = None, stream_ct: bool = False) -> Scan:
    """Read a CT and its vertebra mask onto one voxel grid, with the mask's label boxes.

    The mask is read and its label boxes found on a second thread while this
    one inflates the CT (the inflater does not hold the GIL), so the mask costs
    little wall time beyond the CT's decoding.

    The mask must hold the CT's voxels, possibly in another axis order (a DICOM CT beside a NIfTI mask
    made by another tool), which is undone exactly. ``build`` and ``predict`` both read scans here.

    ``buffers``/``taken``: inflate into buffers of this pool and list them in ``taken``, for the caller
    to give back when done with the scan (:class:`alcpp_data.io.nifti.BufferPool`).

    ``stream_ct``: return as soon as the mask and its boxes are ready, with the CT still inflating on
    a background thread (:class:`alcpp_data.io.nifti.ImageRead`); the caller waits for the slabs it
    needs with :meth:`Scan.ct_ready`, and calls :meth:`Scan.close` before giving the buffers back.

    Raises
    ------
    ScanError naming the unreadable or implausible file (the CT when both are; see the module
    docstring), or the mask when the grids differ.
    """
    ct_path, mask_path = Path(ct_path), Path(mask_path)
    _shapes_agree(ct_path, mask_path)
    if stream_ct:
        return _read_streaming(ct_path, mask_path, label_map, buffers, taken)
    mask_taken: list = []
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="alcpp-read-mask")
    mask_future = pool.submit(_mask_and_boxes, mask_path, label_map, buffers, mask_taken)
    pool.shutdown(wait=False)  # the thread ends with its one job
    try:
        try:
            ct_img = read_image(ct_path, buffers=buffers, taken=taken)
        except ImageReadError as exc:
            raise ScanError(ct_path, _reason(exc)) from None
        _plausible_ct(ct_img, ct_path)
        try:
            mask, mask_aff, slices, mask_notes = mask_future.result()
        except ImageReadError as exc:
            raise ScanError(mask_path, _reason(exc)) from None
        mask, slices = _onto_ct_grid(ct_img, ct_path, mask, mask_aff, mask_path, slices)
        unscaled = ct_unscaled_note(ct_img.array, ct_path)
        return Scan(ct=ct_img, mask=mask, slices=slices, notes=ct_img.notes + ((unscaled,) if unscaled else ()) + mask_notes)
    finally:
        if taken is not None:
            wait([mask_future])  # every buffer the mask thread took is listed before this returns
            taken.extend(mask_taken)


def read_scan_header(ct_path: Path, mask_path: Path, label_map: str) -> Scan:
    """:func:`read_scan` with the CT's header standing in for the CT: its grid (``read_grid``: shape, affine,
    header notes; no voxels) and the mask read onto it, with its label boxes.

    The same refusals in the same order as :func:`read_scan` (header shapes, the CT, the mask, grids that
    differ), each a :class:`ScanError` naming its file; what the CT's voxels would tell (an implausible or
    unscaled CT) is not looked at. For a worklist over many scans, where reading every CT would dominate.
    """
    from alcpp_data.io.nifti import read_grid  # the grid read_image would give, from the header alone

    ct_path, mask_path = Path(ct_path), Path(mask_path)
    _shapes_agree(ct_path, mask_path)
    try:
        grid = read_grid(ct_path)
    except ImageReadError as exc:
        raise ScanError(ct_path, _reason(exc)) from None
    try:
        mask, mask_aff, slices, mask_notes = read_mask(mask_path, label_map)
    except ImageReadError as exc:
        raise ScanError(mask_path, _reason(exc)) from None
    mask, slices = _onto_ct_grid(grid, ct_path, mask, mask_aff, mask_path, slices)  # type: ignore[arg-type]
    return Scan(ct=grid, mask=mask, slices=slices, notes=tuple(grid.notes) + tuple(mask_notes))  # type: ignore[arg-type]


def _read_streaming(ct_path: Path, mask_path: Path, label_map: str, buffers: BufferPool | None,
                    taken: list | None) -> Scan:
    """:func:`read_scan` with the CT inflating on a background thread while this one reads the mask."""
    try:
        reading = ImageRead(ct_path, buffers=buffers, taken=taken)
    except ImageReadError as exc:
        raise ScanError(ct_path, _reason(exc)) from None
    try:
        try:
            mask, mask_aff, slices, mask_notes = _mask_and_boxes(mask_path, label_map, buffers, taken)
        except ImageReadError as exc:
            _wait_ct(reading)  # the CT is named first when both files are unreadable
            raise ScanError(mask_path, _reason(exc)) from None
        ct_img = _wait_ct(reading, 0 if reading.streamed else None)  # streamed: the grid, voxels still coming
        # A CT whose voxels do not fill its own header is named before a mask on another grid.
        mask, slices = _onto_ct_grid(ct_img, ct_path, mask, mask_aff, mask_path, slices,
                                     before_refusal=lambda: _wait_ct(reading))
        unscaled = _unscaled_note_streamed(reading, ct_img)
    except BaseException:
        reading.join()  # nothing may write into the caller's buffers once this raises
        raise
    return Scan(ct=ct_img, mask=mask, slices=slices, ct_reading=reading if reading.streamed else None,
                notes=ct_img.notes + ((unscaled,) if unscaled else ()) + mask_notes)


def foreign_labels_note(mask_path: Path, slices: dict, label_map: str) -> str | None:
    """A one-line note for mask labels that are not VerSe vertebrae (ignored), with a numbering hint."""
    foreign = sorted(l for l in slices if l not in VERSE_NAMES)
    if not foreign:
        return None
    hint = ""
    if label_map == "verse" and any(29 <= l <= 50 for l in foreign):
        hint = " (labels 26-50 look like TotalSegmentator numbering: use --label-map totalsegmentator)"
    return f"{mask_path}: labels {', '.join(map(str, foreign))} are not VerSe vertebra labels (1-28); ignored{hint}"
