"""DICOM CT series as input: SimpleITK/GDCM reading, converted to the package's RAS frame here.

A CT series is a folder of single-slice DICOM files (any transfer syntax
GDCM decodes: uncompressed, JPEG, JPEG-LS, JPEG 2000, RLE). What comes out
is the same :class:`~alcpp_data.io.image.Image` the NIfTI reader gives:

* ``array`` in array axis order ``(x, y, z)`` = (column, row, slice), as
  nibabel gives a NIfTI file (and as a NIfTI written by SimpleITK or Slicer
  from this series would read), in HU (rescale slope/intercept applied);
  int16 when that holds the values exactly, else float32;
* ``affine_ras`` mapping that array's indices to RAS mm, built from the
  slice headers by :func:`stack_geometry` and
  :func:`sitk_geometry_to_affine_ras` (LPS -> RAS negates the first two rows).

The geometry is taken from every slice's Image Position/Orientation (Patient),
not only from the first two files, and a series that a single affine cannot
describe is refused with a one-line reason naming the folder: one slice only,
mixed orientations or sizes, duplicate positions, missing slices (a gap),
uneven slice spacing, gantry tilt (slices sliding sideways), multi-frame
(enhanced) files, localizers, colour images, non-CT modalities. Silent
mis-geometry is worse than refusing.

DICOM reading through SimpleITK lives in this module (the oblique resampler in
``samples/vertebra.py`` uses SimpleITK on plain index grids, never in LPS); LPS never leaves this module.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from alcpp_data.geometry import corner_centres
from alcpp_data.io.image import Image, ImageReadError

__all__ = [
    "ARRAY_AXIS_ORDER",
    "DicomGrid",
    "StackGeometry",
    "is_dicom_path",
    "list_series",
    "read_dicom_header",
    "read_dicom_series",
    "sitk_geometry_to_affine_ras",
    "affine_ras_to_sitk_geometry",
    "stack_geometry",
]

#: LPS <-> RAS: negate x and y (its own inverse).
_FLIP_LPS = np.diag([-1.0, -1.0, 1.0])

#: Array axis order of the returned arrays: (column, row, slice), like nibabel's NIfTI arrays.
ARRAY_AXIS_ORDER = "xyz"

_DICOM_SUFFIXES = (".dcm", ".dicom", ".ima")
_NIFTI_SUFFIXES = (".nii", ".nii.gz")
_ENHANCED_CT = "1.2.840.10008.5.1.4.1.1.2.1"  # Enhanced CT Image Storage (multi-frame)

# Tags read from each slice (SimpleITK's "gggg|eeee" keys).
_TAG_MODALITY = "0008|0060"
_TAG_SOP_CLASS = "0008|0016"
_TAG_IMAGE_TYPE = "0008|0008"
_TAG_DESCRIPTION = "0008|103e"
_TAG_POSITION = "0020|0032"
_TAG_ORIENTATION = "0020|0037"
_TAG_FRAMES = "0028|0008"
_TAG_SLOPE = "0028|1053"
_TAG_INTERCEPT = "0028|1052"


# ----------------------------------------------------------------------------- pure geometry


def _axis_columns(array_axis_order: str) -> list[int]:
    order = array_axis_order.lower()
    if sorted(order) != ["x", "y", "z"]:
        raise ValueError(f"array_axis_order must be a permutation of 'xyz', got {array_axis_order!r}")
    return ["xyz".index(c) for c in order]


def sitk_geometry_to_affine_ras(
    origin_lps_mm: Sequence[float],
    spacing_mm: Sequence[float],
    direction: Sequence[float],
    array_axis_order: str = ARRAY_AXIS_ORDER,
) -> np.ndarray:
    """The index -> RAS mm affine of an array taken from a SimpleITK image.

    SimpleITK (ITK) places image index ``(x, y, z)`` at the LPS point
    ``origin + D @ diag(spacing) @ (x, y, z)``, with ``D`` the row-major 3x3
    ``direction`` whose columns are the LPS unit vectors of the image's x, y
    and z axes. RAS is LPS with x and y negated, so the RAS matrix is that
    one with its first two rows negated. ``sitk.GetArrayFromImage`` returns
    the voxels in ``(z, y, x)`` order (``array_axis_order="zyx"``); its
    transpose ``(x, y, z)`` is what this package's readers return (``"xyz"``).
    Each array axis takes the column of the ITK axis it runs along.

    Parameters
    ----------
    origin_lps_mm : (3,) LPS mm of the centre of voxel (0, 0, 0) (``img.GetOrigin()``)
    spacing_mm : (3,) mm per index step along ITK x, y, z (``img.GetSpacing()``)
    direction : 9 floats, row-major (``img.GetDirection()``), or a (3, 3) array
    array_axis_order : which ITK axis each array axis runs along, a permutation of ``"xyz"``

    Returns
    -------
    affine_ras : (4, 4) float64, array index -> RAS mm

    >>> a = sitk_geometry_to_affine_ras((10, 20, 30), (0.5, 0.5, 2.0), (1, 0, 0, 0, 1, 0, 0, 0, 1), "zyx")
    >>> a[:3].tolist()  # array axis 0 = ITK z (towards S), axis 2 = ITK x (towards L)
    [[0.0, 0.0, -0.5, -10.0], [0.0, -0.5, 0.0, -20.0], [2.0, 0.0, 0.0, 30.0]]
    """
    origin = np.asarray(origin_lps_mm, dtype=np.float64).reshape(3)
    spacing = np.asarray(spacing_mm, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3, 3)
    cols = _axis_columns(array_axis_order)
    lps = d @ np.diag(spacing)
    aff = np.eye(4)
    aff[:3, :3] = _FLIP_LPS @ lps[:, cols]
    aff[:3, 3] = _FLIP_LPS @ origin
    return aff


def affine_ras_to_sitk_geometry(
    affine_ras: np.ndarray, array_axis_order: str = ARRAY_AXIS_ORDER
) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
    """Inverse of :func:`sitk_geometry_to_affine_ras`: ``(origin, spacing, direction)`` for SimpleITK.

    Parameters
    ----------
    affine_ras : (4, 4) array index -> RAS mm
    array_axis_order : which ITK axis each array axis runs along

    Returns
    -------
    origin_lps_mm (3,), spacing_mm (3,), direction (9,) row-major; the columns of
    ``direction`` are unit vectors (an affine with shear gives a non-orthogonal one).
    """
    aff = np.asarray(affine_ras, dtype=np.float64)
    if aff.shape != (4, 4):
        raise ValueError(f"affine_ras must have shape (4, 4), got {aff.shape}")
    cols = _axis_columns(array_axis_order)
    lps = np.empty((3, 3))
    lps[:, cols] = _FLIP_LPS @ aff[:3, :3]
    spacing = np.linalg.norm(lps, axis=0)
    if np.any(spacing <= 0):
        raise ValueError("affine_ras has a zero column")
    direction = lps / spacing
    origin = _FLIP_LPS @ aff[:3, 3]
    return tuple(origin.tolist()), tuple(spacing.tolist()), tuple(direction.reshape(-1).tolist())


@dataclass(frozen=True)
class StackGeometry:
    """Geometry of a validated slice stack, in SimpleITK's terms (LPS).

    Attributes
    ----------
    order : (N,) int, the slices sorted by position along the slice normal (indices into the input)
    origin_lps_mm : (3,) centre of the first pixel of the first sorted slice
    spacing_mm : (3,) column step, row step, slice step (mm)
    direction : (3, 3) columns = LPS unit vectors along columns (x), rows (y), slices (z)
    """

    order: np.ndarray
    origin_lps_mm: np.ndarray
    spacing_mm: np.ndarray
    direction: np.ndarray

    def affine_ras(self, array_axis_order: str = ARRAY_AXIS_ORDER) -> np.ndarray:
        return sitk_geometry_to_affine_ras(self.origin_lps_mm, self.spacing_mm, self.direction, array_axis_order)


def stack_geometry(
    positions_lps_mm: np.ndarray,
    row_cosine: Sequence[float],
    column_cosine: Sequence[float],
    pixel_spacing_xy_mm: Sequence[float],
    tol_voxel: float = 0.1,
) -> StackGeometry:
    """One regular grid for a stack of slices, or ``ValueError`` saying why there is none.

    Slices are sorted by their position along the normal ``n = row x column``
    (so the slice axis points along ``n``, like ITK's). The stack is accepted
    when every slice lies within ``tol_voxel`` of a voxel of one regular grid:
    along ``n`` at ``first + k * step`` (``step`` from the first and last
    slice), and sideways on the line through the first slice along ``n``.

    Parameters
    ----------
    positions_lps_mm : (N, 3) Image Position (Patient) of each slice, LPS mm
    row_cosine, column_cosine : (3,) each, the two halves of Image Orientation (Patient):
        LPS directions of increasing column index (x) and of increasing row index (y)
    pixel_spacing_xy_mm : (2,) mm between columns and between rows (x, y)
    tol_voxel : tolerance as a fraction of the slice step (along ``n``) or of the
        smaller pixel spacing (sideways)

    Returns
    -------
    :class:`StackGeometry`

    Raises
    ------
    ValueError
        fewer than 2 slices, non-orthonormal cosines, duplicate positions, a gap
        (missing slices), uneven spacing, or slices sliding sideways (gantry tilt).
    """
    pos, row, col, psp = _checked_stack_inputs(positions_lps_mm, row_cosine, column_cosine, pixel_spacing_xy_mm)
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    along = (pos - pos[0]) @ normal
    order = np.argsort(along, kind="stable")
    pos, along = pos[order], along[order]
    along = along - along[0]
    step = _regular_step(along, tol_voxel)
    _check_no_tilt(pos, along, normal, float(psp.min()), tol_voxel)
    direction = np.column_stack([row, col, normal])
    return StackGeometry(order, pos[0].copy(), np.array([psp[0], psp[1], step]), direction)


def _checked_stack_inputs(positions_lps_mm, row_cosine, column_cosine, pixel_spacing_xy_mm):
    """:func:`stack_geometry`'s inputs as float arrays (cosines normalised), or ``ValueError`` saying what is wrong."""
    pos = np.asarray(positions_lps_mm, dtype=np.float64).reshape(-1, 3)
    row = np.asarray(row_cosine, dtype=np.float64).reshape(3)
    col = np.asarray(column_cosine, dtype=np.float64).reshape(3)
    psp = np.asarray(pixel_spacing_xy_mm, dtype=np.float64).reshape(2)
    count = len(pos)
    if count < 2:
        raise ValueError(f"a single slice ({count} file), not a volume")
    if not np.all(np.isfinite(pos)) or not np.all(np.isfinite(row)) or not np.all(np.isfinite(col)):
        raise ValueError("slice position or orientation is not finite")
    if not np.all(psp > 0):
        raise ValueError(f"pixel spacing {psp.tolist()} is not positive")
    if abs(np.linalg.norm(row) - 1) > 1e-3 or abs(np.linalg.norm(col) - 1) > 1e-3 or abs(row @ col) > 1e-3:
        raise ValueError("image orientation cosines are not two orthogonal unit vectors")
    return pos, row / np.linalg.norm(row), col / np.linalg.norm(col), psp


def _regular_step(along: np.ndarray, tol_voxel: float) -> float:
    """The slice step of sorted slice offsets ``along`` (first 0), or ``ValueError``: duplicates, a gap, uneven steps."""
    count = len(along)
    steps = np.diff(along)
    small = float(steps.min())
    if small < 1e-3:
        k = int(np.argmin(steps))
        raise ValueError(
            f"two slices share one position ({along[k]:.3f} mm along the slice normal; {int(np.sum(steps < 1e-3))} duplicates): "
            "several acquisitions or reconstructions mixed in one series?"
        )
    step = float(along[-1] / (count - 1))
    median = float(np.median(steps))
    resid = along - step * np.arange(count)
    if float(np.abs(resid).max()) > tol_voxel * min(step, median):
        big = int(np.argmax(steps))
        if steps[big] > 1.5 * median:
            missing = int(round(steps[big] / median)) - 1
            raise ValueError(
                f"a gap of {steps[big]:.3g} mm between sorted slices {big} and {big + 1} where the step is {median:.3g} mm "
                f"(about {missing} slice(s) missing); refusing rather than stretching the volume"
            )
        raise ValueError(
            f"uneven slice spacing: steps from {small:.3g} to {float(steps.max()):.3g} mm; a regular grid cannot hold it"
        )
    return step


def _check_no_tilt(pos: np.ndarray, along: np.ndarray, normal: np.ndarray, pixel_mm: float, tol_voxel: float) -> None:
    """``ValueError`` when the sorted slices slide sideways off the line along ``normal`` (gantry tilt)."""
    sideways = (pos - pos[0]) - np.outer(along, normal)
    drift = float(np.linalg.norm(sideways, axis=1).max())
    if drift > tol_voxel * pixel_mm:
        tilt = math.degrees(math.atan2(float(np.linalg.norm(sideways[-1])), float(along[-1])))
        raise ValueError(
            f"slices slide sideways by up to {drift:.3g} mm over the stack (gantry tilt of about {tilt:.2g} degrees): "
            "a tilted stack is not a regular grid; resample it first (e.g. dcm2niix corrects tilt)"
        )


# ----------------------------------------------------------------------------- files


def is_dicom_path(path: str | os.PathLike) -> bool:
    """True for a folder, a ``.dcm``/``.dicom``/``.ima`` file or a file with the DICOM preamble ("DICM" at byte 128).

    NIfTI names (``.nii``, ``.nii.gz``) are never opened.
    """
    path = Path(path)
    name = path.name.lower()
    if name.endswith(_NIFTI_SUFFIXES):
        return False
    if path.is_dir():
        return True
    if name.endswith(_DICOM_SUFFIXES):
        return True
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:] == b"DICM"


def _sitk():
    try:
        import SimpleITK as sitk
    except ImportError:  # pragma: no cover - SimpleITK is a dependency
        raise ImageReadError("reading DICOM needs SimpleITK (pip install SimpleITK)") from None
    return sitk


def _itk_reason(exc: BaseException) -> str:
    """ITK's multi-line exception text as one short line."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[-1] if lines else type(exc).__name__
    if "ITK ERROR" in text and ":" in text:
        text = text.split(":", 1)[-1].strip()
    return text[:200]


def _uid_text(uid: str) -> str:
    return uid if uid else "(no series UID)"


def list_series(folder: str | os.PathLike) -> dict[str, list[str]]:
    """``{series UID: file names sorted by GDCM}`` for the DICOM series directly in ``folder``."""
    sitk = _sitk()
    folder = Path(folder)
    try:
        ids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder))
    except RuntimeError as exc:
        raise ImageReadError(f"{folder}: cannot scan for DICOM files ({_itk_reason(exc)})") from None
    return {uid: list(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), uid)) for uid in ids}


@dataclass(frozen=True)
class _Slice:
    file: str
    size: tuple[int, ...]
    origin: tuple[float, float, float]
    spacing: tuple[float, ...]
    direction: tuple[float, ...]
    components: int
    tags: dict


def _read_slice(reader, file: str) -> _Slice:
    reader.SetFileName(file)
    reader.ReadImageInformation()
    tags = {}
    for key in (_TAG_MODALITY, _TAG_SOP_CLASS, _TAG_IMAGE_TYPE, _TAG_DESCRIPTION, _TAG_POSITION, _TAG_ORIENTATION,
                _TAG_FRAMES, _TAG_SLOPE, _TAG_INTERCEPT):
        if reader.HasMetaDataKey(key):
            tags[key] = reader.GetMetaData(key).strip()
    size = tuple(int(v) for v in reader.GetSize())
    return _Slice(file, size, tuple(reader.GetOrigin()), tuple(reader.GetSpacing()), tuple(reader.GetDirection()),
                  int(reader.GetNumberOfComponents()), tags)


def _describe(folder: Path, uid: str, files: list[str]) -> str:
    sitk = _sitk()
    reader = sitk.ImageFileReader()
    reader.SetImageIO("GDCMImageIO")
    try:
        s = _read_slice(reader, files[0])
        what = f"{s.tags.get(_TAG_MODALITY, '?')}, {len(files)} file(s)"
        if s.tags.get(_TAG_DESCRIPTION):
            what += f", {s.tags[_TAG_DESCRIPTION]!r}"
    except RuntimeError:
        what = f"{len(files)} file(s), unreadable header"
    return f"{_uid_text(uid)} ({what})"


def _series_files(path: Path, series_uid: str | None) -> tuple[Path, str, list[str]]:
    """(folder, series UID, files) of the series ``path`` names (a folder, or one file of the series)."""
    if not path.exists():
        raise ImageReadError(f"{path}: file or folder not found")
    folder = path if path.is_dir() else path.parent
    series = list_series(folder)
    if not series:
        try:
            subdirs = sorted(p.name for p in folder.iterdir() if p.is_dir()) if path.is_dir() else []
        except OSError as exc:
            raise ImageReadError(f"{path}: folder unreadable ({exc.strerror or exc})") from None
        hint = f" (it has subfolders {', '.join(subdirs[:5])}{'...' if len(subdirs) > 5 else ''}: give the folder that holds the slices)" if subdirs else ""
        raise ImageReadError(f"{path}: no DICOM image files found{' in this folder' if path.is_dir() else ''}{hint}")
    if not path.is_dir():
        me = os.path.abspath(path)
        owners = [uid for uid, files in series.items() if me in {os.path.abspath(f) for f in files}]
        if not owners:
            raise ImageReadError(f"{path}: not a DICOM image file GDCM can read")
        if series_uid is not None and series_uid not in owners:
            raise ImageReadError(f"{path}: the file belongs to series {_uid_text(owners[0])}, not {series_uid}")
        series_uid = owners[0]
    elif series_uid is None and len(series) > 1:
        listing = "; ".join(_describe(folder, uid, files) for uid, files in series.items())
        raise ImageReadError(
            f"{path}: the folder holds {len(series)} DICOM series: {listing}; "
            "give one file of the wanted series (or series_uid=...) instead of the folder"
        )
    if series_uid is None:
        series_uid = next(iter(series))
    if series_uid not in series:
        raise ImageReadError(
            f"{path}: no series {series_uid} here; series found: {', '.join(_uid_text(u) for u in series)}"
        )
    return folder, series_uid, series[series_uid]


def _float_tag(text: str | None) -> float | None:
    if text is None or text == "":
        return None
    try:
        return float(text.split("\\")[0])
    except ValueError:
        return None


def _check_slices(path: Path, slices: list[_Slice]) -> None:
    first = slices[0]
    modality = first.tags.get(_TAG_MODALITY, "")
    if modality and modality.upper() != "CT":
        raise ImageReadError(f"{path}: modality is {modality}, not CT")
    for s in slices:
        name = Path(s.file).name
        frames = _float_tag(s.tags.get(_TAG_FRAMES))
        if s.tags.get(_TAG_SOP_CLASS) == _ENHANCED_CT or (frames is not None and frames > 1) or (len(s.size) > 2 and s.size[2] > 1):
            n = int(frames) if frames is not None else (s.size[2] if len(s.size) > 2 else "?")
            raise ImageReadError(
                f"{path}: {name} is a multi-frame (enhanced) CT file with {n} frames; only classic one-slice-per-file "
                "series are read: convert it first (e.g. dcm2niix)"
            )
        if "LOCALIZER" in s.tags.get(_TAG_IMAGE_TYPE, "").upper():
            raise ImageReadError(f"{path}: {name} is a localizer (scout) image, not a CT slice")
        if s.components != 1:
            raise ImageReadError(f"{path}: {name} has {s.components} colour components; CT slices are greyscale")
        if _TAG_POSITION not in s.tags or _TAG_ORIENTATION not in s.tags:
            raise ImageReadError(f"{path}: {name} lacks Image Position/Orientation (Patient): the slice cannot be placed in space")
        if s.size[:2] != first.size[:2]:
            raise ImageReadError(f"{path}: slices differ in size ({Path(first.file).name} {first.size[:2]}, {name} {s.size[:2]})")
        if not np.allclose(s.direction, first.direction, atol=1e-4):
            raise ImageReadError(f"{path}: slices differ in orientation ({Path(first.file).name} vs {name})")
        if not np.allclose(s.spacing[:2], first.spacing[:2], rtol=1e-4, atol=1e-6):
            raise ImageReadError(
                f"{path}: slices differ in pixel spacing ({Path(first.file).name} {first.spacing[:2]}, {name} {s.spacing[:2]})"
            )


@dataclass(frozen=True)
class DicomGrid:
    """A DICOM series' grid without its voxels (what ``check-labels --ct`` needs).

    ``shape`` and ``affine`` mirror the attributes of a nibabel image so that
    header-only callers of :func:`alcpp_data.io.nifti.read_header` work on both.

    Attributes
    ----------
    shape : (3,) ints, array shape in array axis order ``(x, y, z)``
    affine_ras : (4, 4) array index -> RAS mm
    path : the folder (or file) given
    series_uid : the series read
    files : slice files in array order (slice ``k`` of the array is ``files[k]``)
    rescale_float : True when rescale slopes or intercepts are non-integer or differ between slices (read as float)
    """

    shape: tuple[int, int, int]
    affine_ras: np.ndarray
    path: Path
    series_uid: str
    files: tuple[str, ...]
    rescale_float: bool = False

    @property
    def affine(self) -> np.ndarray:
        return self.affine_ras


def read_dicom_header(path: str | os.PathLike, series_uid: str | None = None) -> DicomGrid:
    """Grid of a DICOM CT series from its slice headers (no pixel data decoded).

    Parameters
    ----------
    path : the series folder, or any one file of the series (picks that file's series)
    series_uid : which series, when the folder holds several

    Raises
    ------
    ImageReadError with a one-line reason naming ``path``.
    """
    sitk = _sitk()
    path = Path(path)
    folder, uid, files = _series_files(path, series_uid)
    reader = sitk.ImageFileReader()
    reader.SetImageIO("GDCMImageIO")
    slices = []
    for f in files:
        try:
            slices.append(_read_slice(reader, f))
        except RuntimeError as exc:
            raise ImageReadError(f"{path}: {Path(f).name} unreadable ({_itk_reason(exc)})") from None
    _check_slices(path, slices)
    first = slices[0]
    d = np.asarray(first.direction, dtype=np.float64).reshape(3, 3)
    try:
        geo = stack_geometry(np.array([s.origin for s in slices]), d[:, 0], d[:, 1], first.spacing[:2])
    except ValueError as exc:
        raise ImageReadError(f"{path}: {exc}") from None
    ordered = tuple(files[i] for i in geo.order)
    slopes = {_float_tag(s.tags.get(_TAG_SLOPE)) or 1.0 for s in slices}
    inters = {_float_tag(s.tags.get(_TAG_INTERCEPT)) or 0.0 for s in slices}
    rescale_float = len(slopes) > 1 or len(inters) > 1 or any(v != int(v) for v in slopes | inters)
    shape = (int(first.size[0]), int(first.size[1]), len(files))
    return DicomGrid(shape, geo.affine_ras(ARRAY_AXIS_ORDER), path, uid, ordered, rescale_float)


def _hu_dtype(array: np.ndarray) -> np.ndarray:
    """int16 when it holds the values exactly, else float32 (integers beyond int16 stay integer)."""
    info = np.iinfo(np.int16)
    if array.size == 0:
        return array.astype(np.int16)
    lo, hi = array.min(), array.max()
    if array.dtype.kind in "iu":
        if array.dtype == np.int16:
            return array
        return array.astype(np.int16) if lo >= info.min and hi <= info.max else array
    if np.all(np.isfinite(array)) and lo >= info.min and hi <= info.max and np.array_equal(array, np.rint(array)):
        return array.astype(np.int16)
    return array.astype(np.float32)


def read_dicom_series(path: str | os.PathLike, series_uid: str | None = None) -> Image:
    """Read a DICOM CT series into an :class:`~alcpp_data.io.image.Image` (HU, RAS affine).

    Parameters
    ----------
    path : the series folder, or any one file of the series (picks that file's series)
    series_uid : which series, when the folder holds several

    Returns
    -------
    Image with ``array`` (columns, rows, slices) in HU: int16 when exact, else
    float32; ``affine_ras`` maps that array's indices to RAS mm; ``path`` as given.

    Raises
    ------
    ImageReadError
        No or several series, unreadable or non-CT slices, one slice, mixed
        geometry, gaps, uneven spacing, gantry tilt, multi-frame files; the
        one-line reason names ``path``.
    """
    sitk = _sitk()
    path = Path(path)
    grid = read_dicom_header(path, series_uid)
    reader = sitk.ImageSeriesReader()
    reader.SetImageIO("GDCMImageIO")
    reader.SetFileNames(list(grid.files))
    if grid.rescale_float:
        reader.SetOutputPixelType(sitk.sitkFloat64)
    try:
        img = reader.Execute()
    except RuntimeError as exc:
        raise ImageReadError(f"{path}: pixel data unreadable ({_itk_reason(exc)})") from None
    if img.GetNumberOfComponentsPerPixel() != 1 or img.GetDimension() != 3:
        raise ImageReadError(f"{path}: not a greyscale 3D series (SimpleITK read {img.GetDimension()}D, "
                             f"{img.GetNumberOfComponentsPerPixel()} components)")
    # SimpleITK's own geometry must agree with the one validated from every slice header.
    itk_affine = sitk_geometry_to_affine_ras(img.GetOrigin(), img.GetSpacing(), img.GetDirection(), ARRAY_AXIS_ORDER)
    shape = tuple(int(v) for v in img.GetSize())
    corners = corner_centres(shape)
    corners = np.c_[corners, np.ones(len(corners))]
    dev = float(np.abs(corners @ itk_affine.T - corners @ grid.affine_ras.T).max()) if shape == grid.shape else math.inf
    if dev > 0.1 * float(np.linalg.norm(grid.affine_ras[:3, :3], axis=0).min()):
        raise ImageReadError(f"{path}: SimpleITK's geometry disagrees with the slice headers ({dev:.3g} mm); not read")
    array = sitk.GetArrayFromImage(img).transpose(2, 1, 0)  # (z, y, x) -> (x, y, z), Fortran-ordered like nibabel's
    return Image(array=_hu_dtype(array), affine_ras=grid.affine_ras, path=path)
