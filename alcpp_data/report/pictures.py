"""The report's thumbnails: axial and sagittal slices through a vertebra's landmarks, cached by content.

A thumbnail is a world-aligned slice made by :func:`alcpp_data.qc.draw.world_slice` (the QC pictures'
slicing, so an oblique scan is cut exactly and both views follow 3D Slicer's display conventions:
axial with anterior up and the patient's right on the left, sagittal with superior up and anterior on
the left). Only the grey picture is written (JPEG); the landmarks, their letters and the orientation
letters are drawn over it by the page from the pixel positions :func:`overlay` gives, so a changed
point never costs a new picture and the points stay sharp at any zoom.

Each picture's file is named by a digest of what it shows (:func:`picture_key`: the content identity
of its source, e.g. the shard's sha256 and row, and the slice's geometry), so a report written again
after a rebuild that changed nothing makes no picture at all (:class:`PictureCache`).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from alcpp_data.anatomy.landmarks import LETTERS
from alcpp_data.io.atomic import replacing
from alcpp_data.qc.draw import VIEWS, slice_affine, world_slice

__all__ = ["RENDER_VERSION", "THUMB_PX", "ViewSpec", "views_for", "slice_geometry", "picture_key", "render_view",
           "overlay", "orientation_letters", "PictureCache", "picture_entry"]

#: Bumped whenever the pictures change for the same inputs (a new look invalidates every cached file).
RENDER_VERSION = 1
#: Pixels along a picture's longer side.
THUMB_PX = 176
#: Points within this distance of a slice are drawn solid, farther ones as faint rings (mm).
NEAR_MM = 2.5

_OPPOSITE = {"R": "L", "L": "R", "A": "P", "P": "A", "S": "I", "I": "S"}
_KEY = re.compile(r"^[0-9a-f]{20}\.(jpg|json)$")
#: The mask outline's colour (the QC pictures' outline colour).
OUTLINE_RGB = (77, 204, 255)


@dataclass(frozen=True)
class ViewSpec:
    """One slice to draw: ``view`` ("axial" or "sagittal") through ``center_ras_mm`` (the picture's centre),
    ``half_mm`` half the picture's (height, width) in mm, ``pixel_mm`` its pixel size."""

    view: str
    center_ras_mm: tuple[float, float, float]
    half_mm: tuple[float, float]
    pixel_mm: float

    def as_list(self) -> list:
        return [self.view, [round(v, 4) for v in self.center_ras_mm], [round(v, 4) for v in self.half_mm],
                round(self.pixel_mm, 6)]


def _mean_of(points_ras_mm: np.ndarray, letters: str) -> np.ndarray | None:
    rows = [LETTERS.index(k) for k in letters]
    p = np.asarray(points_ras_mm, dtype=np.float64).reshape(7, 3)[rows]
    ok = np.all(np.isfinite(p), axis=1)
    return p[ok].mean(axis=0) if ok.any() else None


def views_for(points_ras_mm: np.ndarray | None, lo_ras_mm, hi_ras_mm, *, long_px: int = THUMB_PX) -> list[ViewSpec]:
    """The axial and sagittal slices of a vertebra whose box is ``lo_ras_mm``..``hi_ras_mm`` (RAS mm corners).

    The axial slice lies at the mean height of A, B, C and F (mid body, mid pedicle), the sagittal one
    on the midline (mean R of A, B and G); each picture shows the whole box, both at one pixel size
    (``long_px`` pixels along the box's longest side). Without points the slices pass through the box centre.
    """
    lo = np.minimum(np.asarray(lo_ras_mm, dtype=np.float64), np.asarray(hi_ras_mm, dtype=np.float64))
    hi = np.maximum(np.asarray(lo_ras_mm, dtype=np.float64), np.asarray(hi_ras_mm, dtype=np.float64))
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    pixel_mm = max(float(2.0 * half.max()) / long_px, 0.05)
    pts = None if points_ras_mm is None else np.asarray(points_ras_mm, dtype=np.float64).reshape(7, 3)
    axial_c, sag_c = centre.copy(), centre.copy()
    if pts is not None:
        level = _mean_of(pts, "ABCF")
        mid = _mean_of(pts, "ABG")
        if level is not None:
            axial_c[2] = level[2]
        if mid is not None:
            sag_c[0] = mid[0]
    # axial rows run anterior -> posterior (world y), columns right -> left (world x);
    # sagittal rows superior -> inferior (world z), columns anterior -> posterior (world y)
    return [
        ViewSpec("axial", tuple(float(v) for v in axial_c), (float(half[1]), float(half[0])), pixel_mm),
        ViewSpec("sagittal", tuple(float(v) for v in sag_c), (float(half[2]), float(half[1])), pixel_mm),
    ]


def slice_geometry(spec: ViewSpec) -> tuple[np.ndarray, int, int]:
    """(affine (4, 4) mapping (0, row, col) -> RAS mm, rows, cols) of the picture ``spec`` describes: the
    grid :func:`alcpp_data.qc.draw.world_slice` samples (:func:`alcpp_data.qc.draw.slice_affine`)."""
    return slice_affine(spec.center_ras_mm, spec.view, half_size_mm=spec.half_mm, pixel_mm=spec.pixel_mm)


def picture_key(identity: str, spec: ViewSpec, style: str = "") -> str:
    """The file name stem of a picture: a digest of its source's content ``identity``, the slice and ``style``."""
    payload = json.dumps([RENDER_VERSION, identity, spec.as_list(), style], sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def _outline(mask: np.ndarray, mask_affine_ras: np.ndarray, label: int, aff: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows, cols) bool: the edge of ``label`` on the picture's grid (nearest-voxel look-up, no resampling of labels)."""
    rr, cc = np.mgrid[0:rows, 0:cols]
    world = aff[:3, 1][None, None] * rr[..., None] + aff[:3, 2][None, None] * cc[..., None] + aff[:3, 3]
    inv = np.linalg.inv(np.asarray(mask_affine_ras, dtype=np.float64))
    ijk = np.rint(world @ inv[:3, :3].T + inv[:3, 3]).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.asarray(mask.shape[:3])), axis=-1)
    lab = np.zeros((rows, cols), dtype=bool)
    idx = ijk[inside]
    lab[inside] = np.asarray(mask)[idx[:, 0], idx[:, 1], idx[:, 2]] == label
    core = lab.copy()
    core[1:, :] &= lab[:-1, :]
    core[:-1, :] &= lab[1:, :]
    core[:, 1:] &= lab[:, :-1]
    core[:, :-1] &= lab[:, 1:]
    return lab & ~core


def render_view(
    volume: np.ndarray,
    affine_ras: np.ndarray,
    spec: ViewSpec,
    *,
    window: tuple[float, float] = (0.0, 1.0),
    cval: float | None = None,
    outline: tuple[np.ndarray, np.ndarray, int] | None = None,
) -> np.ndarray:
    """The picture of ``spec`` cut from ``volume`` (I, J, K) with index -> RAS mm ``affine_ras``.

    Returns (rows, cols) uint8, grey values ``window`` (low, high) -> 0..255, or (rows, cols, 3) RGB when
    ``outline`` = (mask, mask affine_ras, label) adds that label's edge. Outside the volume: ``cval``
    (default the window's low end, black).
    """
    lo, hi = window
    sv = world_slice(volume, affine_ras, np.asarray(spec.center_ras_mm), spec.view, half_size_mm=spec.half_mm,
                     pixel_mm=spec.pixel_mm, cval=lo if cval is None else cval)
    grey = np.clip((sv.image - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    if outline is None:
        return grey
    rows, cols = grey.shape
    edge = _outline(outline[0], outline[1], int(outline[2]), sv.affine_ras, rows, cols)
    rgb = np.repeat(grey[..., None], 3, axis=2)
    rgb[edge] = OUTLINE_RGB
    return rgb


def orientation_letters(view: str) -> list[str]:
    """[top, bottom, left, right]: the patient directions at the picture's four edges."""
    _, row_code, col_code = VIEWS[view]
    return [_OPPOSITE[row_code], row_code, _OPPOSITE[col_code], col_code]


def overlay(spec: ViewSpec, points: Mapping[str, np.ndarray]) -> list[list]:
    """``[[letter, x, y, off_mm], ...]``: each finite point's pixel column ``x`` and row ``y`` on the picture
    and its distance from the slice plane in mm; points that fall outside the picture are left out."""
    aff, rows, cols = slice_geometry(spec)
    inv = np.linalg.inv(aff)
    out = []
    for letter, p in points.items():
        p = np.asarray(p, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            continue
        q = inv[:3, :3] @ p + inv[:3, 3]
        off, r, c = float(q[0]) * spec.pixel_mm, float(q[1]), float(q[2])
        if -0.5 <= r <= rows - 0.5 and -0.5 <= c <= cols - 0.5:
            out.append([letter, round(c, 1), round(r, 1), round(abs(off), 1)])
    return out


def picture_entry(src: str, spec: ViewSpec, points: Mapping[str, np.ndarray]) -> dict:
    """What the page needs to show one picture: file, size, view, orientation letters, points, pixel size."""
    _, rows, cols = slice_geometry(spec)
    return {"src": src, "w": cols, "h": rows, "view": spec.view, "o": orientation_letters(spec.view),
            "p": overlay(spec, points), "mm": round(spec.pixel_mm, 4)}


class PictureCache:
    """The pictures folder of a report: a picture is written only when no file of its key is there.

    ``made`` and ``reused`` count both cases; :meth:`prune` removes the pictures this report no longer uses
    (only files named as this class names them: ``<20 hex digits>.jpg`` and ``.json``).
    """

    def __init__(self, folder: str | Path, *, quality: int = 88):
        self.folder = Path(folder)
        self.quality = quality
        self.used: set[str] = set()
        self.made = 0
        self.reused = 0

    def name(self, key: str) -> str:
        return f"{key}.jpg"

    def has(self, key: str) -> bool:
        """Whether the picture ``key`` is already there (it then counts as used and reused)."""
        if (self.folder / self.name(key)).is_file():
            self.used.add(self.name(key))
            self.reused += 1
            return True
        return False

    def put(self, key: str, pixels: np.ndarray) -> Path:
        """Write ``pixels`` ((rows, cols) grey or (rows, cols, 3) RGB uint8) as the picture ``key``, atomically."""
        import PIL.Image  # matplotlib's own image library (a dependency of it), always beside it

        path = self.folder / self.name(key)
        with replacing(path, suffix=".jpg") as tmp:
            PIL.Image.fromarray(np.ascontiguousarray(pixels)).save(tmp, format="JPEG", quality=self.quality)
        self.used.add(self.name(key))
        self.made += 1
        return path

    def get_json(self, key: str):
        """A small JSON record cached under ``key`` (e.g. a mask's label boxes), or None when there is none."""
        path = self.folder / f"{key}.json"
        try:
            value = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        self.used.add(path.name)
        return value

    def put_json(self, key: str, value) -> None:
        from alcpp_data.io.markups import write_json_atomic

        path = self.folder / f"{key}.json"
        self.folder.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, value, indent=None)
        self.used.add(path.name)

    def prune(self) -> int:
        """Delete the cached pictures not used by this report; returns how many."""
        gone = 0
        if not self.folder.is_dir():
            return 0
        for p in self.folder.iterdir():
            if _KEY.match(p.name) and p.name not in self.used and p.is_file() and not p.is_symlink():
                p.unlink()
                gone += 1
        return gone
