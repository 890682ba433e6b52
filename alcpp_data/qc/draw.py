"""World-aligned slices through a point, for any source orientation, and point overlays.

Views follow radiological display conventions so pictures look as they do in
3D Slicer: axial (patient's right on the left of the picture, anterior up),
coronal (right on the left, superior up), sagittal (anterior on the left,
superior up). A slice is resampled from the volume with the same trilinear
code as the samples (:func:`alcpp_data.samples.vertebra.resample`), so it is exact for
oblique scans too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from alcpp_data.geometry import axcodes_to_matrix, world_to_index
from alcpp_data.io.atomic import replacing
from alcpp_data.samples.vertebra import resample

__all__ = ["VIEWS", "SliceView", "slice_affine", "world_slice", "label_colors", "save_figure"]

#: For each view: (normal axis code, row direction code, column direction code).
VIEWS = {
    "axial": ("S", "P", "L"),
    "coronal": ("P", "I", "L"),
    "sagittal": ("L", "I", "P"),
}


@dataclass(frozen=True)
class SliceView:
    """A 2D picture of a plane through ``center_ras_mm``.

    ``image`` (rows, cols) float32; ``affine_ras`` maps (0, row, col) -> RAS mm.
    """

    name: str
    image: np.ndarray
    affine_ras: np.ndarray
    center_ras_mm: np.ndarray

    def to_pixels(self, points_ras_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) RAS mm -> (rowcol (N, 2) pixel coordinates, off-plane distance (N,) mm)."""
        ijk = world_to_index(np.asarray(points_ras_mm, dtype=np.float64).reshape(-1, 3), self.affine_ras)
        spacing = float(np.linalg.norm(self.affine_ras[:3, 0]))
        return ijk[:, 1:], ijk[:, 0] * spacing

    def extent(self) -> tuple[float, float, float, float]:
        """Matplotlib ``imshow`` extent in pixel units (left, right, bottom, top)."""
        rows, cols = self.image.shape
        return (-0.5, cols - 0.5, rows - 0.5, -0.5)


def slice_affine(center_ras_mm, view: str, *, half_size_mm: float | tuple[float, float] = 40.0,
                 pixel_mm: float = 0.5) -> tuple[np.ndarray, int, int]:
    """The grid of a world-aligned slice picture: (affine (4, 4) mapping (0, row, col) -> RAS mm, rows, cols).

    ``center_ras_mm`` (3,) sits at the picture centre; ``view`` one of :data:`VIEWS`; ``half_size_mm``
    half the picture height and width (one value or (rows, cols)); ``pixel_mm`` the pixel size.
    """
    if view not in VIEWS:
        raise ValueError(f"view must be one of {sorted(VIEWS)}, got {view!r}")
    hr, hc = (half_size_mm, half_size_mm) if np.isscalar(half_size_mm) else half_size_mm
    rows, cols = int(round(2 * hr / pixel_mm)) + 1, int(round(2 * hc / pixel_mm)) + 1
    dirs = axcodes_to_matrix("".join(VIEWS[view]))
    center = np.asarray(center_ras_mm, dtype=np.float64).reshape(3)
    aff = np.eye(4)
    aff[:3, :3] = dirs * pixel_mm
    aff[:3, 3] = center - dirs[:, 1] * pixel_mm * (rows - 1) / 2 - dirs[:, 2] * pixel_mm * (cols - 1) / 2
    return aff, rows, cols


def world_slice(
    volume: np.ndarray,
    affine_ras: np.ndarray,
    center_ras_mm: np.ndarray,
    view: str,
    *,
    half_size_mm: float | tuple[float, float] = 40.0,
    pixel_mm: float = 0.5,
    cval: float = -1024.0,
) -> SliceView:
    """Resample a world-aligned slice of ``volume`` through ``center_ras_mm``.

    Parameters
    ----------
    volume : (I, J, K) array; affine_ras : (4, 4) its index -> RAS mm
    center_ras_mm : (3,) the slice passes through this point, which sits at the picture centre
    view : ``"axial"``, ``"coronal"`` or ``"sagittal"``
    half_size_mm : half the picture height and width (one value or (rows, cols))
    pixel_mm : pixel size
    """
    aff, rows, cols = slice_affine(center_ras_mm, view, half_size_mm=half_size_mm, pixel_mm=pixel_mm)
    center = np.asarray(center_ras_mm, dtype=np.float64).reshape(3)
    img = resample(volume, affine_ras, aff, (1, rows, cols), cval=cval)[0]
    return SliceView(view, img, aff, center)


def label_colors() -> dict[str, tuple[float, float, float]]:
    """One fixed colour per landmark letter, shared by every picture."""
    return {
        "A": (1.0, 0.2, 0.2),
        "B": (1.0, 0.6, 0.0),
        "C": (0.2, 0.9, 0.2),
        "D": (0.0, 0.7, 0.5),
        "E": (0.3, 0.5, 1.0),
        "F": (0.6, 0.3, 1.0),
        "G": (1.0, 1.0, 0.2),
    }


def save_figure(fig, path: str | os.PathLike, **savefig_kwargs) -> Path:
    """Write a matplotlib figure as PNG atomically (temporary name, then rename) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with replacing(path, suffix=".png") as tmp:  # matplotlib picks the format from the name
            fig.savefig(tmp, **savefig_kwargs)
    finally:
        plt.close(fig)
    return path
